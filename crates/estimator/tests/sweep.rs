//! Honest where the rate changes (issue 14): the simulator's own equivalent of the issue's
//! sweep, 0.001 → 100 °/s in decades joined by 0.2 s linear ramps (up to 450 °/s²), with
//! per-run biases (gyro d = 2σ, accelerometers d = 2σ), the example bench's 24-bit encoder
//! with its systematic error table and poly-Gaussian noise, for `ml` and `kalman`.
//!
//! The dwell is 1 s at each rate (the 8 s would take minutes in a debug build); the
//! RMS of `z = (ω̃ − ω)/u` pools 40 runs, each with its own bias draws, so that the per-run
//! biases, which dominate `u` at the low rates, average as the law says. Steady windows start
//! 0.5 s after a ramp's end; ramp windows hold a ramp's start or end.

use std::path::Path;

use ratebench_core::profile::Profile;
use ratebench_core::samples::read_samples;
use ratebench_core::{BenchConfig, SampleRow};
use ratebench_estimator::{Method, build, windows};
use ratebench_sim::{SimConfig, run_profile};

const RATES: [f64; 6] = [0.001, 0.01, 0.1, 1.0, 10.0, 100.0];
const DWELL: f64 = 1.0;
const RAMP: f64 = 0.2;
const RUNS: u64 = 40;

/// The example bench's encoder has a random error whose sigma varies over the turn
/// (`f(α) = 1 + 0.3·cos(4α)`, the paper's Fig. 6), which the estimators' encoder model (one
/// sigma for the whole turn) does not have: both methods are judged with it in.
const SIGMA_HARMONICS: &str =
    "sigma_harmonics = [ { amplitude = 0.3, harmonic = 4, phase_rad = 0.0 } ]";

fn bench() -> BenchConfig {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../simulator/examples");
    let text = std::fs::read_to_string(dir.join("bench.toml")).unwrap();
    // A MEMS-grade gyro (so that the encoder carries the fused rate at the high rates), its
    // per-run bias d = 2σ; the accelerometers' d = 2σ.
    let gyro = "[channels.gyro]\nunit = \"deg/s\"\nscale = 1.00003\nbias = 0.0\n\
                bias_range = 0.04\nsigma = 0.02\n\n[channels.tangential]";
    let start = text.find("[channels.gyro]").unwrap();
    let end = text.find("[channels.tangential]").unwrap();
    let text = format!(
        "{}{gyro}{}",
        &text[..start],
        &text[end + "[channels.tangential]".len()..]
    )
    .replace("bias_range = 5e-5", "bias_range = 6e-5")
    .replace(
        "quantisation = 1e-3           # output LSB, °/h",
        "quantisation = 1e-6",
    );
    assert!(
        text.contains(SIGMA_HARMONICS),
        "the example bench's sigma_harmonics"
    );
    BenchConfig::from_toml(&text, "sweep.toml", &dir).unwrap()
}

fn profile() -> Profile {
    let mut text = String::from("unit = \"deg\"\n");
    let mut prev = 0.0;
    for r in RATES {
        let accel = (r - prev) / RAMP;
        text.push_str(&format!(
            "[[segment]]\nkind = \"ramp\"\nrate = {r}\naccel = {accel}\nduration = {}\n",
            DWELL + RAMP
        ));
        prev = r;
    }
    Profile::from_toml(&text, "sweep-profile.toml").unwrap()
}

fn simulated(bench: &BenchConfig, seed: u64) -> Vec<SampleRow> {
    let sim = SimConfig::from_section(&bench.file, bench.simulation.as_ref()).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("samples.csv");
    let file = std::io::BufWriter::new(std::fs::File::create(&path).unwrap());
    let duration = RATES.len() as f64 * (DWELL + RAMP);
    run_profile(bench, &sim, profile(), duration, seed, file, "samples.csv").unwrap();
    read_samples(&path).unwrap()
}

/// Where a window `[a, b)` lies: `Some(k)` steady at rate `k`, `None` for a ramp window, or
/// neither (a window just after a ramp, not counted).
enum Kind {
    Steady(usize),
    Ramp,
    Other,
}

fn kind(a: f64, b: f64) -> Kind {
    let seg = DWELL + RAMP;
    for k in 0..RATES.len() {
        let s = k as f64 * seg;
        for edge in [s, s + RAMP] {
            if a <= edge && edge < b {
                return Kind::Ramp;
            }
        }
    }
    let k = (a / seg).floor() as usize;
    if a - k as f64 * seg >= RAMP + 0.5 && b <= (k + 1) as f64 * seg {
        Kind::Steady(k)
    } else {
        Kind::Other
    }
}

/// `(Σz² per rate, windows per rate, Σz² over ramp windows, ramp windows)` of `method`.
fn pooled(method: Method, bench: &BenchConfig) -> ([f64; 6], [usize; 6], f64, usize) {
    let (mut s2, mut n, mut r2, mut rn) = ([0.0; 6], [0usize; 6], 0.0, 0usize);
    for seed in 0..RUNS {
        let rows = simulated(bench, 1000 + seed);
        let mut est = build(method, bench).unwrap();
        for w in windows(&rows, bench.window_s) {
            let rows = &rows[w.rows];
            let e = est.estimate(w.t_start, w.t_end, rows);
            let (Some(f), false) = (e.fused, rows.is_empty()) else {
                continue;
            };
            let truth = rows.iter().map(|r| r.omega_true.unwrap()).sum::<f64>() / rows.len() as f64;
            let z2 = ((f.omega - truth) / f.u).powi(2);
            match kind(w.t_start, w.t_end) {
                Kind::Steady(k) => {
                    s2[k] += z2;
                    n[k] += 1;
                }
                Kind::Ramp => {
                    r2 += z2;
                    rn += 1;
                }
                Kind::Other => {}
            }
        }
    }
    (s2, n, r2, rn)
}

fn check(method: Method, bench: &BenchConfig) {
    let (s2, n, r2, rn) = pooled(method, bench);
    let mut report = String::new();
    let mut ok = true;
    for k in 0..RATES.len() {
        let rms = (s2[k] / n[k] as f64).sqrt();
        report.push_str(&format!(
            "{} °/s: RMS(z) {rms:.3} over {}; ",
            RATES[k], n[k]
        ));
        ok &= (0.8..=1.2).contains(&rms);
    }
    let ramp = (r2 / rn as f64).sqrt();
    report.push_str(&format!("ramp windows: RMS(z) {ramp:.3} over {rn}"));
    ok &= ramp <= 1.5;
    println!("{method}: {report}");
    assert!(ok, "{method}: {report}");
    assert!(rn >= RUNS as usize * 10, "{rn} ramp windows");
}

#[test]
fn ml_is_honest_in_steady_and_ramp_windows_of_the_sweep() {
    check(Method::Ml, &bench());
}

/// `kalman` on the example bench itself, its encoder's sigma varying over the turn: at the low
/// rates the angle stays where that sigma is 1.3 times the model's, and only the filter's
/// check of its encoder innovations (pooled over its memory) keeps its u honest there.
#[test]
fn kalman_is_honest_in_steady_and_ramp_windows_of_the_sweep() {
    check(Method::Kalman, &bench());
}
