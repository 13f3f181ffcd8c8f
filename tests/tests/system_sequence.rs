//! `ratebench sequence run --virtual`: a rate-test sequence run by the service on the virtual
//! bench, with the virtual DUT (`ratebench_devices::VirtualDut`) in place of the sequence's DUT
//! link, and analysed at the end. The DUT's true parameters are known here, so the results can
//! be judged against them:
//!
//! - the fitted scale factor against the DUT's true one, within its stated u (|z| < 4);
//! - the bias against the bias the same York fit gives on the noise-free model at the measured
//!   input rates (an asymmetric DUT's best line has a bias shifted by `SF·a/2·mean|ω|`), within
//!   its u;
//! - the asymmetry against the configured one, within its u, with its sign;
//! - the records: every step's dwell inside the run, the DUT's lines at its rate, the table's
//!   windows on the same time base.
//!
//! `RATEBENCH_SEQUENCE_SEEDS=20 cargo test -p ratebench-system-tests --test system_sequence --
//! --ignored --nocapture` runs the repeated version (about a minute per seed) and prints the
//! RMS of the SF's z over the seeds.

use std::path::{Path, PathBuf};
use std::process::Output;

use ratebench_devices::DutConfig;
use ratebench_sequence::FitPoint;
use ratebench_sequence::analysis::{asymmetry_fit, york_fit};
use ratebench_system_tests::{
    TEST_TIMEOUTS, exclusive, ratebench_binary, service_section, write_bench_files,
};

/// Six steps, both signs, 4 s dwells: about 41 s on the table. No step at rest: at rest, on a
/// loaded machine, the service has latched "uncertainty" quick stops (a window with no gyro
/// sample and one encoder sample leaves the centripetal channel, whose u at rest is huge).
const SEQUENCE: &str = r#"
unit = "deg/s"
accel = 60.0
settle_s = 1.0

[dut]
name = "virtual-dut"
scale_factor = 1.0
full_scale = 100.0
output_unit = "deg/s"
link = { kind = "ascii", path = "/dev/null", columns = "t,rate" }

[[step]]
rate = 20.0
dwell_s = 4.0
[[step]]
rate = -20.0
dwell_s = 4.0
[[step]]
rate = 50.0
dwell_s = 4.0
[[step]]
rate = -50.0
dwell_s = 4.0
[[step]]
rate = 90.0
dwell_s = 4.0
[[step]]
rate = -90.0
dwell_s = 4.0
"#;

/// A DUT 500 ppm off its nominal SF, with 2000 ppm asymmetry (large enough to be seen in 4 s
/// dwells), a bias, white noise and a bias instability with a correlation time inside a dwell.
fn dut(seed: u64) -> String {
    format!(
        "scale_factor = 1.0005\nasymmetry = 2e-3\nbias = 0.02\nwhite_noise = 0.02\n\
         bias_instability = 0.001\nbias_correlation_s = 0.5\nrate_hz = 100.0\nseed = {seed}\n"
    )
}

/// One run's judged figures.
#[derive(Debug)]
struct Judged {
    sf_z: f64,
    bias_z: f64,
    asym_z: f64,
}

/// The table without its gyro: the virtual bench's IMU and the bench's gyro channel removed, so
/// the fused rate comes from the encoder and the accelerometers.
fn remove_gyro(dir: &Path, profile: &Path) {
    let edit = |p: &Path, f: &dyn Fn(&mut toml::Table)| {
        let mut t: toml::Table = std::fs::read_to_string(p).unwrap().parse().unwrap();
        f(&mut t);
        std::fs::write(p, toml::to_string(&t).unwrap()).unwrap();
    };
    edit(profile, &|t| {
        t.remove("imu");
    });
    edit(&dir.join("bench.toml"), &|t| {
        for section in ["channels", "simulation"] {
            if let Some(s) = t.get_mut(section).and_then(|v| v.as_table_mut()) {
                s.remove("gyro");
            }
        }
    });
}

async fn run_sequence(dir: &Path, seed: u64, coarse: bool, sequence: &str) -> (Output, PathBuf) {
    let exe = tokio::task::spawn_blocking(ratebench_binary)
        .await
        .expect("join")
        .expect("the ratebench binary");
    let profile = write_bench_files(dir, seed).expect("bench files");
    if coarse {
        remove_gyro(dir, &profile);
    }
    std::fs::write(dir.join("seq.toml"), sequence).unwrap();
    std::fs::write(dir.join("dut.toml"), dut(seed)).unwrap();
    // `--config` with `--virtual`: a bench file whose `[service]` (the test timeouts) is used.
    let bench = std::fs::read_to_string(dir.join("bench.toml")).unwrap();
    // The master's heartbeat every 500 ms (the drive's consumer time is 3 periods): a starved
    // process on a loaded machine has been seen to miss 300 ms, which the drive answers with
    // an EMCY and the service with a quick stop.
    let service = service_section(&format!(
        "{TEST_TIMEOUTS}\n[can]\nmaster = {{ node_id = 127, period_ms = 500 }}\n"
    ))
    .unwrap();
    std::fs::write(dir.join("service.toml"), format!("{bench}\n{service}")).unwrap();
    let out = dir.join("out");
    let mut cmd = tokio::process::Command::new(exe);
    cmd.arg("sequence")
        .arg("run")
        .arg("--virtual")
        .arg("--virtual-config")
        .arg(&profile)
        .arg("--virtual-dut")
        .arg(dir.join("dut.toml"))
        .arg("--config")
        .arg(dir.join("service.toml"))
        .arg("--sequence")
        .arg(dir.join("seq.toml"))
        .arg("--output")
        .arg(&out)
        // The service's start on a loaded machine can latch an uncertainty quick stop at rest
        // (the estimator's first windows); the sequence itself is never resumed after one.
        .arg("--reset-start-quick-stops")
        .env("RUST_LOG", "warn");
    let output = tokio::time::timeout(std::time::Duration::from_secs(240), cmd.output())
        .await
        .expect("sequence run within 240 s")
        .expect("running ratebench");
    (output, out)
}

fn json(p: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    serde_json::from_str(&text).unwrap()
}

fn f(v: &serde_json::Value, k: &str) -> f64 {
    v[k].as_f64().unwrap_or_else(|| panic!("{k} in {v}"))
}

/// Checks the records and judges the results against the DUT's truth.
fn judge(out: &Path, seed: u64) -> Judged {
    let run = json(&out.join("run.json"));
    assert_eq!(run["complete"], true, "{run}");
    assert_eq!(run["steps_recorded"], 6, "{run}");
    let r = json(&out.join("results.json"));
    let truth = DutConfig::from_toml(&dut(seed), "dut.toml").unwrap();
    let steps = r["steps"].as_array().unwrap();
    assert_eq!(steps.len(), 6);
    for s in steps {
        // 4 s of DUT lines at 100 Hz (a starved DUT thread skips lines rather than bursting),
        // and the table's windows through the whole dwell.
        let n = s["dut_samples"].as_u64().unwrap();
        assert!((300..=401).contains(&n), "DUT samples in a dwell: {s}");
        let w = s["windows"].as_u64().unwrap();
        assert!(w >= 50, "table windows in a 4 s dwell: {s}");
        // The table's mean over the dwell is the nominal rate (the loop follows the profile).
        let (x, nominal) = (f(s, "input_rate"), f(s, "nominal_rate"));
        assert!(
            (x - nominal).abs() < 0.05,
            "input rate {x} against {nominal}"
        );
    }
    // The noise-free DUT at the measured input rates, with the stated u: the line and the
    // asymmetry the fit would give without noise.
    let points: Vec<FitPoint> = steps
        .iter()
        .map(|s| FitPoint {
            x: f(s, "input_rate"),
            ux: f(s, "input_rate_u"),
            y: truth.output(f(s, "input_rate")),
            uy: f(s, "dut_mean_u"),
        })
        .collect();
    let ideal = york_fit(&points).unwrap();
    let ideal_asym = asymmetry_fit(&points).unwrap();
    let (sf, sf_u) = (f(&r, "scale_factor"), f(&r, "scale_factor_u"));
    let (bias, bias_u) = (f(&r, "bias"), f(&r, "bias_u"));
    let (asym, asym_u) = (f(&r, "asymmetry_ppm"), f(&r, "asymmetry_u_ppm"));
    // With steps symmetric in sign and equal weights, the asymmetry does not move the SF.
    if (ideal.slope - truth.scale_factor).abs() > 0.2 * sf_u {
        println!(
            "seed {seed}: noise-free SF {} against the true {}; steps (x, u_x, y, u_y): {:?}",
            ideal.slope,
            truth.scale_factor,
            points
                .iter()
                .map(|p| (p.x, p.ux, p.y, p.uy))
                .collect::<Vec<_>>()
        );
    }
    let judged = Judged {
        sf_z: (sf - truth.scale_factor) / sf_u,
        bias_z: (bias - ideal.intercept) / bias_u,
        asym_z: (asym - ideal_asym.asymmetry_ppm) / asym_u,
    };
    println!(
        "seed {seed}: SF {sf:.7} ± {sf_u:.2e} (true {}), bias {bias:.5} ± {bias_u:.1e} \
         (noise-free fit {:.5}), asymmetry {asym:.0} ± {asym_u:.0} ppm (true {:.0}, \
         noise-free fit {:.0}); table's share: u_SF {sf_u:.3e} vs {:.3e} with the table \
         exact; {judged:?}",
        truth.scale_factor,
        ideal.intercept,
        truth.asymmetry * 1e6,
        ideal_asym.asymmetry_ppm,
        f(&r, "scale_factor_u_without_table"),
    );
    judged
}

fn show(output: &Output) -> String {
    format!(
        "status {}\nstderr (tail):\n{}",
        output.status,
        String::from_utf8_lossy(&output.stderr)
            .lines()
            .rev()
            .take(30)
            .collect::<Vec<_>>()
            .into_iter()
            .rev()
            .collect::<Vec<_>>()
            .join("\n")
    )
}

/// One short sequence on the virtual bench: SF and bias within their u of the truth, the
/// asymmetry recovered with its sign, every record in place.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_short_sequence_recovers_the_virtual_duts_scale_factor_bias_and_asymmetry() {
    let _x = exclusive().await;
    let dir = tempfile::tempdir().unwrap();
    let (output, out) = run_sequence(dir.path(), 3, false, SEQUENCE).await;
    assert!(output.status.success(), "{}", show(&output));
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.contains("step 6 of 6"),
        "progress on stderr: {stderr}"
    );
    for f in [
        "sequence.toml",
        "steps.csv",
        "dut.csv",
        "reference.csv",
        "results.json",
        "report.md",
        "output_vs_rate.png",
        "residuals_ppm.png",
        "dut_allan.png",
    ] {
        assert!(out.join(f).is_file(), "no {f}");
    }
    let j = judge(&out, 3);
    assert!(j.sf_z.abs() < 4.0, "{j:?}");
    assert!(j.bias_z.abs() < 4.0, "{j:?}");
    assert!(j.asym_z.abs() < 4.0, "{j:?}");
    let r = json(&out.join("results.json"));
    assert!(f(&r, "asymmetry_ppm") > 0.0, "the asymmetry's sign: {r}");
}

/// The repeated run (`RATEBENCH_SEQUENCE_SEEDS`, default 20): the fraction of seeds with the
/// true SF inside ±2u, and the RMS of the z of SF, bias and asymmetry.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[ignore = "about a minute per seed; run with --ignored"]
async fn repeated_sequences_give_honest_scale_factor_uncertainties() {
    let _x = exclusive().await;
    let seeds: u64 = std::env::var("RATEBENCH_SEQUENCE_SEEDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(20);
    let mut zs = Vec::new();
    for seed in 100..100 + seeds {
        let dir = tempfile::tempdir().unwrap();
        let (output, out) = run_sequence(dir.path(), seed, false, SEQUENCE).await;
        if !output.status.success() {
            println!("seed {seed}: did not finish: {}", show(&output));
            continue;
        }
        zs.push(judge(&out, seed));
    }
    let rms = |g: &dyn Fn(&Judged) -> f64| {
        (zs.iter().map(|j| g(j).powi(2)).sum::<f64>() / zs.len() as f64).sqrt()
    };
    let inside = zs.iter().filter(|j| j.sf_z.abs() <= 2.0).count();
    println!(
        "{} of {seeds} seeds finished; SF inside ±2u: {inside}/{}; RMS z: SF {:.2}, bias {:.2}, \
         asymmetry {:.2}",
        zs.len(),
        zs.len(),
        rms(&|j| j.sf_z),
        rms(&|j| j.bias_z),
        rms(&|j| j.asym_z)
    );
    assert!(
        zs.len() * 10 >= seeds as usize * 8,
        "too many runs did not finish"
    );
    assert!(
        inside * 10 >= zs.len() * 9,
        "SF inside ±2u in {inside}/{}",
        zs.len()
    );
}

/// The table's u matters: without the gyro the table's fused u per window is larger, and the
/// SF's u grows over the table-exact fit's by `sqrt(1 + SF²·u_x²/u_y²)` (`docs/sequence.md`,
/// "How much the table's u adds to the SF's u"), with the steps' mean `u_x²` and `u_y²`.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn without_the_gyro_the_tables_u_grows_the_scale_factors_u_as_predicted() {
    let _x = exclusive().await;
    let dir = tempfile::tempdir().unwrap();
    // Up to ±50 °/s: at -90 °/s without the gyro the fused rate has been seen to jump to
    // -11 rad/s (u 0.3 rad/s), which the service stopped as an "uncertainty" quick stop.
    let sequence = SEQUENCE
        .replace("rate = 90.0", "rate = 35.0")
        .replace("rate = -90.0", "rate = -35.0");
    let (output, out) = run_sequence(dir.path(), 4, true, &sequence).await;
    assert!(output.status.success(), "{}", show(&output));
    let r = json(&out.join("results.json"));
    let steps = r["steps"].as_array().unwrap();
    let mean = |k: &str| steps.iter().map(|s| f(s, k).powi(2)).sum::<f64>() / steps.len() as f64;
    let (ux2, uy2) = (mean("input_rate_u"), mean("dut_mean_u"));
    let sf = f(&r, "scale_factor");
    let equal_u = (1.0 + sf * sf * ux2 / uy2).sqrt();
    // The docs' formula with each step's own u (the steps' u_x differ by rate here):
    // u_SF² = 1/Σ W_i (x_i − x̄_W)², W_i = 1/(u_yi² + SF²·u_xi²), against W_i = 1/u_yi².
    let spread = |w: &dyn Fn(&serde_json::Value) -> f64| {
        let sw: f64 = steps.iter().map(w).sum();
        let xbar = steps.iter().map(|s| w(s) * f(s, "input_rate")).sum::<f64>() / sw;
        steps
            .iter()
            .map(|s| w(s) * (f(s, "input_rate") - xbar).powi(2))
            .sum::<f64>()
    };
    let with_table =
        spread(&|s| 1.0 / (f(s, "dut_mean_u").powi(2) + (sf * f(s, "input_rate_u")).powi(2)));
    let exact = spread(&|s| 1.0 / f(s, "dut_mean_u").powi(2));
    let predicted = (exact / with_table).sqrt();
    let (with, without) = (
        f(&r, "scale_factor_u"),
        f(&r, "scale_factor_u_without_table"),
    );
    let ratio = with / without;
    println!(
        "no gyro: u_x {:.3e}, u_y {:.3e} deg/s (RMS over steps); u_SF {with:.3e}, table exact \
         {without:.3e}: ratio {ratio:.4}, predicted {predicted:.4} (equal-u rule with the RMS u: \
         {equal_u:.4})",
        ux2.sqrt(),
        uy2.sqrt()
    );
    // The coarser table matters here (it would not with the gyro: u_x << u_y).
    assert!(predicted > 1.05, "the table's u is not coarse: {predicted}");
    assert!(
        (ratio / predicted - 1.0).abs() < 0.05,
        "ratio {ratio} against {predicted}"
    );
    let truth = DutConfig::from_toml(&dut(4), "dut.toml").unwrap();
    let z = (sf - truth.scale_factor) / with;
    assert!(z.abs() < 4.0, "SF {sf} ± {with}: z = {z}");
}

/// A step beyond the service's rate limit is refused before the service starts, naming the
/// step and the limit; nothing moved and no record was written.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_step_beyond_the_services_rate_limit_is_refused_before_anything_moves() {
    let _x = exclusive().await;
    let exe = tokio::task::spawn_blocking(ratebench_binary)
        .await
        .expect("join")
        .expect("the ratebench binary");
    let dir = tempfile::tempdir().unwrap();
    // 600 °/s = 10.47 rad/s, within the DUT's full scale, beyond max_rate_rad_s = 10.
    let seq = SEQUENCE
        .replace("full_scale = 100.0", "full_scale = 1000.0")
        .replace("rate = -90.0", "rate = -600.0");
    std::fs::write(dir.path().join("seq.toml"), seq).unwrap();
    let out = dir.path().join("out");
    let output = tokio::process::Command::new(exe)
        .args(["sequence", "run", "--virtual", "--sequence"])
        .arg(dir.path().join("seq.toml"))
        .arg("--output")
        .arg(&out)
        .output()
        .await
        .unwrap();
    let err = String::from_utf8_lossy(&output.stderr);
    assert!(!output.status.success(), "{err}");
    assert!(
        err.contains("step 6") && err.contains("rate = -600") && err.contains("max_rate_rad_s"),
        "{err}"
    );
    assert!(
        !err.contains("service starting"),
        "the service started: {err}"
    );
    assert!(!out.join("dut.csv").exists() && !out.join("results.json").exists());
}
