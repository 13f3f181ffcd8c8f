//! `ratebench sequence run --virtual` with a CANopen DUT: the sequence's DUT link is
//! `kind = "canopen-tpdo"`, the virtual DUT a node on the virtual bench's CAN bus
//! (`ratebench_devices::dut::VirtualCanDut`, `format = "canopen"`) answering each SYNC with a
//! TPDO in the configured layout, read by the runner through the service's CAN tap.
//!
//! - A short sequence recovers the DUT's true scale factor and bias within their stated u
//!   (|z| < 4, as `system_sequence.rs` judges the ASCII DUT), with one DUT sample per SYNC
//!   (250 Hz) through each dwell and no TPDO refused.
//! - A DUT node-ID or COB-ID of one of the bench's own nodes is refused naming the key and
//!   the node, before the table moves (no sequence started, no records).
//! - A bad layout or node-ID is refused naming the key, before the bench starts.

use std::path::{Path, PathBuf};
use std::process::Output;

use ratebench_devices::DutConfig;
use ratebench_system_tests::sequence::{f, json, run_virtual_sequence};
use ratebench_system_tests::{exclusive, ratebench_binary, write_bench_files};

/// Four steps, both signs, 3 s dwells: about 20 s on the table. The DUT's output in an i32,
/// big-endian at byte 2 of an 8-byte TPDO 2 (COB-ID 0x2B0), 1e-6 deg/s per LSB.
const SEQUENCE: &str = r#"
unit = "deg/s"
accel = 60.0
settle_s = 1.0

[dut]
name = "can-dut"
scale_factor = 1.0
full_scale = 100.0
output_unit = "deg/s"
link = { kind = "canopen-tpdo", node = 0x30, tpdo = 2, length = 8, rate = { byte_offset = 2, type = "i32", byte_order = "big", scale = 1e-6 } }

[[step]]
rate = 30.0
dwell_s = 3.0
[[step]]
rate = -30.0
dwell_s = 3.0
[[step]]
rate = 80.0
dwell_s = 3.0
[[step]]
rate = -80.0
dwell_s = 3.0
"#;

/// A DUT 500 ppm off its nominal SF, with a bias, white noise and a bias instability; its
/// noise's seed 7, or `RATEBENCH_CAN_DUT_SEED`.
fn dut() -> String {
    let seed = std::env::var("RATEBENCH_CAN_DUT_SEED").unwrap_or_else(|_| "7".into());
    format!(
        "format = \"canopen\"\nscale_factor = 1.0005\nbias = 0.02\nwhite_noise = 0.02\n\
         bias_instability = 0.001\nbias_correlation_s = 0.5\nseed = {seed}\n"
    )
}

/// The DUT's link in `SEQUENCE` replaced by `link`.
fn with_link(link: &str) -> String {
    let old = SEQUENCE
        .lines()
        .find(|l| l.starts_with("link = "))
        .expect("a link line");
    SEQUENCE.replace(old, link)
}

async fn run(dir: &Path, sequence: &str) -> (Output, PathBuf) {
    let profile = write_bench_files(dir, 7).expect("bench files");
    std::fs::write(dir.join("seq.toml"), sequence).unwrap();
    std::fs::write(dir.join("dut.toml"), dut()).unwrap();
    run_virtual_sequence(dir, &profile).await
}

fn tail(output: &Output) -> String {
    let err = String::from_utf8_lossy(&output.stderr);
    let lines: Vec<&str> = err.lines().collect();
    format!(
        "status {}\n{}",
        output.status,
        lines[lines.len().saturating_sub(30)..].join("\n")
    )
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_can_dut_sequence_recovers_the_scale_factor_and_bias_within_their_u() {
    let _x = exclusive().await;
    let dir = tempfile::tempdir().unwrap();
    let (output, out) = run(dir.path(), SEQUENCE).await;
    assert!(output.status.success(), "{}", tail(&output));
    let rec = json(&out.join("run.json"));
    assert_eq!(rec["complete"], true, "{rec}");
    assert_eq!(rec["steps_recorded"], 4, "{rec}");
    let lines = rec["dut_lines"].as_u64().unwrap();
    let rejected = rec["dut_lines_rejected"].as_u64().unwrap();
    // The layout and the length are the DUT's: no TPDO refused.
    assert_eq!(rejected, 0, "{lines} TPDOs: {rec}");
    let r = json(&out.join("results.json"));
    let truth = DutConfig::from_toml(&dut(), "dut.toml").unwrap();
    let steps = r["steps"].as_array().unwrap();
    assert_eq!(steps.len(), 4);
    for s in steps {
        // One TPDO per SYNC (250 Hz) over a 3 s dwell, a few lost to a loaded machine.
        let n = s["dut_samples"].as_u64().unwrap();
        assert!((600..=760).contains(&n), "DUT samples in a dwell: {s}");
        let (x, nominal) = (f(s, "input_rate"), f(s, "nominal_rate"));
        assert!(
            (x - nominal).abs() < 0.05,
            "input rate {x} against {nominal}"
        );
        // The DUT's mean is its model at the table's rate (same time base: a shifted one
        // would take ramp samples into the dwell), within 5 u plus the bias instability.
        let y = f(s, "dut_mean");
        let u = f(s, "dut_mean_u");
        assert!(
            (y - truth.output(x)).abs() < 5.0 * u + 0.003,
            "step {s}: DUT mean {y} against the model's {}",
            truth.output(x)
        );
    }
    let (sf, sf_u) = (f(&r, "scale_factor"), f(&r, "scale_factor_u"));
    let (bias, bias_u) = (f(&r, "bias"), f(&r, "bias_u"));
    let sf_z = (sf - truth.scale_factor) / sf_u;
    let bias_z = (bias - truth.bias) / bias_u;
    println!(
        "CAN DUT: SF {sf:.7} ± {sf_u:.2e} (true {}), z {sf_z:.2}; bias {bias:.5} ± \
         {bias_u:.1e} (true {}), z {bias_z:.2}; {lines} TPDOs",
        truth.scale_factor, truth.bias
    );
    assert!(sf_z.abs() < 4.0, "SF z = {sf_z}");
    assert!(bias_z.abs() < 4.0, "bias z = {bias_z}");
}

/// A DUT on the bench's encoder node (5), or on the accelerometer's TPDO COB-ID (0x186), is
/// refused naming the key and the bench's node, once the bench's nodes are known and before
/// the service starts: no sequence started, no records.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_dut_node_or_cob_id_of_a_bench_node_is_refused_before_anything_moves() {
    let _x = exclusive().await;
    let rate = "rate = { byte_offset = 0, type = \"f32\", scale = 1.0 }";
    for (link, want) in [
        (
            format!("link = {{ kind = \"canopen-tpdo\", node = 5, {rate} }}"),
            ["dut.link.node = 5", "encoder"],
        ),
        (
            format!("link = {{ kind = \"canopen-tpdo\", node = 0x30, cob_id = 0x186, {rate} }}"),
            ["dut.link.cob_id = 0x186", "accelerometer"],
        ),
    ] {
        let dir = tempfile::tempdir().unwrap();
        let (output, out) = run(dir.path(), &with_link(&link)).await;
        let err = String::from_utf8_lossy(&output.stderr);
        assert!(!output.status.success(), "{link} accepted: {err}");
        for w in want {
            assert!(err.contains(w), "{w:?} not in: {err}");
        }
        assert!(!err.contains("sequence started"), "{err}");
        assert!(!out.join("run.json").exists(), "records written: {err}");
    }
}

/// A node-ID 0 or 128, or a field beyond the 8 data bytes, is refused naming the key before
/// the bench starts.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_bad_can_layout_or_node_is_refused_naming_the_key() {
    let exe = tokio::task::spawn_blocking(ratebench_binary)
        .await
        .expect("join")
        .expect("the ratebench binary");
    let f32_at = |o: u8| format!("rate = {{ byte_offset = {o}, type = \"f32\", scale = 1.0 }}");
    for (link, want) in [
        (
            format!(
                "link = {{ kind = \"canopen-tpdo\", node = 0, {} }}",
                f32_at(0)
            ),
            "dut.link.node = 0: must be 1..=127",
        ),
        (
            format!(
                "link = {{ kind = \"canopen-tpdo\", node = 128, {} }}",
                f32_at(0)
            ),
            "dut.link.node = 128: must be 1..=127",
        ),
        (
            format!(
                "link = {{ kind = \"canopen-tpdo\", node = 0x30, {} }}",
                f32_at(5)
            ),
            "dut.link.rate.byte_offset = 5: must be 0..=4",
        ),
        (
            format!(
                "link = {{ kind = \"canopen-tpdo\", node = 0x30, length = 2, {} }}",
                f32_at(0)
            ),
            "dut.link.length = 2: must be 4..=8",
        ),
    ] {
        let dir = tempfile::tempdir().unwrap();
        let seq = dir.path().join("seq.toml");
        std::fs::write(&seq, with_link(&link)).unwrap();
        let output = tokio::process::Command::new(&exe)
            .args(["sequence", "run", "--virtual", "--sequence"])
            .arg(&seq)
            .arg("--output")
            .arg(dir.path().join("out"))
            .output()
            .await
            .expect("running ratebench");
        let err = String::from_utf8_lossy(&output.stderr);
        assert!(!output.status.success(), "{link} accepted: {err}");
        assert!(err.contains(want), "{want:?} not in: {err}");
        assert!(!err.contains("virtual bench started"), "{err}");
        assert!(!dir.path().join("out").exists(), "{err}");
    }
}
