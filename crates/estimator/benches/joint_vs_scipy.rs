//! The joint `(θ, σ)` erf-law ML fit of one window: ratebench against scipy's Nelder–Mead on
//! the same windows, in one run, with the ratio.
//!
//! Run: `cargo bench -p ratebench-estimator --bench joint_vs_scipy`
//! (`RATEBENCH_JOINT_WINDOWS` sets the number of windows, 200 by default).
//!
//! It draws seeded windows of N = 100 samples of the erf law at d/σ = 5 (as the
//! `erf_location_and_sigma_d5/100` criterion bench), times [`fit_location`] with σ estimated
//! over all of them (best of five runs), then runs `scipy_joint.py` on the same windows
//! (`scipy.optimize.minimize(method = "Nelder-Mead")` on `(θ, ln σ)` from the same start, the
//! negative log-likelihood vectorised with numpy, timed inside the interpreter) and prints the
//! time a window and the ratio, and how far scipy's estimates are from ours (in σ). The load
//! average is printed with it, since the machine may be shared. Without python3 or scipy it
//! prints `SKIPPED:` for the peer and still times ratebench.

use std::fmt::Write as _;
use std::process::Command;
use std::time::Instant;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use ratebench_estimator::ErrorLaw;
use ratebench_estimator::ml::{LocationFit, MlSettings, fit_location};

const N: usize = 100;
const D: f64 = 5.0;
const SIGMA: f64 = 1.0;

fn load() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_else(|_| "unknown".into())
}

fn main() {
    // `cargo bench` passes `--bench`; `cargo test --benches` runs it once as a smoke test.
    let windows: usize = std::env::var("RATEBENCH_JOINT_WINDOWS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(200);
    let law = ErrorLaw::erf(D, SIGMA).expect("the erf law");
    let mut rng = ChaCha8Rng::seed_from_u64(15);
    let data: Vec<Vec<f64>> = (0..windows)
        .map(|k| {
            (0..N)
                .map(|_| 0.3 * k as f64 + law.sample(&mut rng))
                .collect()
        })
        .collect();
    let settings = MlSettings::default();
    let mut fits: Vec<LocationFit> = Vec::new();
    let mut best = f64::INFINITY;
    let mut each = vec![f64::INFINITY; windows];
    for _ in 0..5 {
        let t = Instant::now();
        fits = data
            .iter()
            .zip(&mut each)
            .map(|(y, best_one)| {
                let t = Instant::now();
                let f = fit_location(&law, std::hint::black_box(y), true, &settings);
                *best_one = best_one.min(t.elapsed().as_secs_f64());
                f
            })
            .collect();
        best = best.min(t.elapsed().as_secs_f64());
    }
    let ours = best / windows as f64;
    each.sort_by(f64::total_cmp);
    let converged = fits.iter().filter(|f| f.converged).count();
    let passes = fits.iter().map(|f| f64::from(f.iterations)).sum::<f64>() / windows as f64;
    println!(
        "ratebench joint (θ, σ) fit, N = {N}, d/σ = {D}: {:.1} µs a window, median {:.1} µs, \
         slowest {:.1} µs ({converged} of {windows} converged, {passes:.1} iterations a window; \
         load {})",
        ours * 1e6,
        each[windows / 2] * 1e6,
        each[windows - 1] * 1e6,
        load()
    );
    let dir = tempfile::tempdir().expect("a temporary directory");
    let input = dir.path().join("windows.csv");
    let output = dir.path().join("scipy.csv");
    let mut text = String::new();
    for y in &data {
        text.push_str(&format!("{D:?}"));
        for v in y {
            let _ = write!(text, ",{v:?}");
        }
        text.push('\n');
    }
    std::fs::write(&input, text).expect("write the windows");
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/benches/scipy_joint.py");
    let status = Command::new("python3")
        .arg(script)
        .arg(&input)
        .arg(&output)
        .status();
    match status {
        Ok(s) if s.success() => {}
        Ok(s) => {
            println!("SKIPPED: scipy Nelder-Mead ({script} exited with {s}: is scipy installed?)");
            return;
        }
        Err(e) => {
            println!("SKIPPED: scipy Nelder-Mead (python3: {e})");
            return;
        }
    }
    let text = std::fs::read_to_string(&output).expect("read scipy's output");
    let mut lines = text.lines();
    let theirs: f64 = lines
        .next()
        .and_then(|l| l.parse().ok())
        .expect("scipy's time a window");
    let (mut dt, mut ds) = (Vec::new(), Vec::new());
    for (line, f) in lines.zip(&fits) {
        let mut v = line.split(',').map(|x| x.parse::<f64>().expect("a number"));
        let (theta, s) = (v.next().expect("θ"), v.next().expect("σ"));
        if f.converged {
            dt.push((theta - f.location).abs() / f.sigma);
            ds.push((s - f.sigma).abs() / f.sigma);
        }
    }
    dt.sort_by(f64::total_cmp);
    ds.sort_by(f64::total_cmp);
    let (m, last) = (dt.len() / 2, dt.len().saturating_sub(1));
    println!(
        "scipy Nelder-Mead on (θ, ln σ): {:.1} µs a window; its estimates against ours \
         (Nelder-Mead's default tolerances), median and largest: θ {:.1e} and {:.1e} σ, σ \
         {:.1e} and {:.1e} of σ",
        theirs * 1e6,
        dt[m],
        dt[last],
        ds[m],
        ds[last]
    );
    println!(
        "ratio: ratebench is {:.1}x faster than scipy Nelder-Mead (load {})",
        theirs / ours,
        load()
    );
}
