//! `SEQuence:RUN` with a `canopen-tpdo` DUT over SCPI (`docs/scpi.md`, `docs/sequence.md`).
//!
//! - `pyvisa_runs_a_sequence_on_a_can_dut`: `ratebench run --virtual --virtual-dut` as a
//!   process (the virtual DUT's parameters in the default ASCII format, so its pty DUT runs
//!   too), driven by pyvisa with the pyvisa-py backend: a sequence whose DUT node-ID is the
//!   bench's encoder's is refused with -224 naming `dut.link.node` (nothing moved, nothing
//!   written); then a short sequence with `dut.link.kind = "canopen-tpdo"` runs to DONE, read
//!   from the service's CAN tap with the virtual CAN DUT node on the bench's bus, and its
//!   fitted SF holds the DUT's true one within 3 u, with one TPDO per SYNC; a second CAN
//!   sequence after it (a fresh subscription to the tap) runs to DONE too, within 3 u.
//!   Skipped (`SKIPPED:`) without python3 + pyvisa + pyvisa-py, a failure then with
//!   `RATEBENCH_REQUIRE_TOOLS=1`.

use std::path::{Path, PathBuf};
use std::time::Duration;

use ratebench_system_tests::scpi::{ScpiOptions, ScpiService, fitted_sf, json, pyvisa_test, value};

/// The virtual DUT's true parameters (ASCII on its pty; the CAN node takes the same ones).
const DUT: &str = "scale_factor = 1.0005\nasymmetry = 0.0\nbias = 0.02\nwhite_noise = 0.02\n\
    bias_instability = 0.001\nbias_correlation_s = 0.5\nseed = 7\n";

/// Three steps of 3 s dwell, both signs (about 17 s on the table); the DUT's output an i32,
/// big-endian at byte 2 of an 8-byte TPDO 2 of node 0x30 (COB-ID 0x2B0), 1e-6 deg/s per LSB.
fn seq_toml(node: &str) -> String {
    format!(
        "unit = \"deg/s\"\naccel = 60.0\nsettle_s = 1.0\n[dut]\nname = \"can-dut\"\n\
         scale_factor = 1.0\nfull_scale = 100.0\noutput_unit = \"deg/s\"\n\
         link = {{ kind = \"canopen-tpdo\", node = {node}, tpdo = 2, length = 8, rate = \
         {{ byte_offset = 2, type = \"i32\", byte_order = \"big\", scale = 1e-6 }} }}\n\n\
         [[step]]\nrate = 30.0\ndwell_s = 3.0\n[[step]]\nrate = -30.0\ndwell_s = 3.0\n\
         [[step]]\nrate = 60.0\ndwell_s = 3.0\n"
    )
}

/// argv = port, the folder of the sequence files and outputs. A run that a quick stop of
/// the machine's load ends is run again, at most 3 times, for each of the two runs.
const SCRIPT: &str = r#"
d = sys.argv[2]
path = lambda name: os.path.join(d, name)
out("ready", wait_idle())
t.write("*CLS")
t.write(f'SEQ:RUN "{path("clash.toml")}","{path("out-clash")}"')
out("err_clash", t.query("SYST:ERR?"))
out("state_after_clash", t.query("STAT?"))
out("seq_after_clash", t.query("SEQ:STAT?").split(",")[0])
for run in ("a", "b"):
    for attempt in range(3):
        out(f"ready_{run}", wait_idle())
        t.write(f'SEQ:RUN "{path("seq.toml")}","{path(f"out-{run}-{attempt}")}"')
        out(f"err_run_{run}", t.query("SYST:ERR?"))
        end = time.time() + 120
        while time.time() < end:
            reply = t.query("SEQ:STAT?")
            if not reply.startswith("RUNNING"):
                break
            time.sleep(0.3)
        out(f"attempt_{run}", f"{attempt}: {reply} {t.query('SEQ:STAT:REAS?')}")
        if reply.startswith("DONE"):
            break
    out(f"final_{run}", reply)
    out(f"output_{run}", t.query("SEQ:OUTP?"))
t.close()
"#;

/// One run's checks: DONE 3 of 3, the true SF within 3 u, the DUT read from its TPDOs.
fn check_run(out: &str, run: &str, d: &Path) {
    assert!(
        value(out, &format!("err_run_{run}")).starts_with("0,"),
        "{out}"
    );
    let f: Vec<&str> = value(out, &format!("final_{run}")).split(',').collect();
    assert_eq!(f[..3], ["DONE", "3", "3"], "run {run}: {f:?}");
    let output = PathBuf::from(value(out, &format!("output_{run}")).trim_matches('"'));
    assert!(output.starts_with(d), "{}", output.display());
    // As in system_scpi.rs: the truth within 3 u; u under 5 % only says the fit means
    // something.
    fitted_sf(&output, &format!("CAN DUT over SCPI, run {run}"), 1.0005);
    let r = json(&output.join("run.json"));
    assert_eq!(r["complete"], true);
    assert_eq!(r["virtual_dut"]["scale_factor"], 1.0005);
    // One TPDO per SYNC (250 Hz) over about 20 s: thousands, none refused.
    let lines = r["dut_lines"].as_u64().expect("dut_lines");
    let rejected = r["dut_lines_rejected"]
        .as_u64()
        .expect("dut_lines_rejected");
    println!("run {run}: {lines} TPDOs decoded, {rejected} rejected");
    assert!(lines > 2000, "{lines} TPDOs");
    assert_eq!(rejected, 0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn pyvisa_runs_a_sequence_on_a_can_dut() {
    // Held to the end: the bench to this test alone, and the folder.
    let Some(t) = pyvisa_test("pyvisa_runs_a_sequence_on_a_can_dut").await else {
        return;
    };
    let d = t.dir.path();
    std::fs::write(d.join("seq.toml"), seq_toml("0x30")).expect("seq.toml");
    // Node 5 is the bench's encoder.
    std::fs::write(d.join("clash.toml"), seq_toml("5")).expect("clash.toml");
    let options = ScpiOptions {
        seed: 65,
        dut: Some(DUT.into()),
        ..ScpiOptions::default()
    };
    let service = ScpiService::start(d, &options).await;
    let out = service
        .client(&t, SCRIPT, &[d.as_os_str()], Duration::from_secs(600))
        .await;
    assert_eq!(value(&out, "ready"), "IDLE");
    let e = value(&out, "err_clash");
    assert!(
        e.starts_with("-224,\"Illegal parameter value;SEQ:RUN: ")
            && e.contains("dut.link.node = 5")
            && e.contains("encoder"),
        "{e}"
    );
    assert_eq!(value(&out, "state_after_clash"), "IDLE");
    assert_eq!(value(&out, "seq_after_clash"), "IDLE");
    assert!(!d.join("out-clash").exists(), "the refused run wrote");
    check_run(&out, "a", d);
    check_run(&out, "b", d);
    service.stop().await;
}
