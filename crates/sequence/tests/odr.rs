//! The York fit against an independent implementation: scipy's `scipy.odr` (ODRPACK's
//! orthogonal distance regression, explicit model, weights 1/u²) on the same points.
//!
//! Needs `python3` with scipy (`pip install scipy`). Missing, the test prints `SKIPPED: ...` and
//! passes, unless `RATEBENCH_REQUIRE_TOOLS=1` (then it fails), as in `tests/src/tools.rs`.

use std::io::Write;
use std::process::{Command, Stdio};

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use ratebench_sequence::analysis::{FitPoint, york_fit};

fn tools_required() -> bool {
    std::env::var("RATEBENCH_REQUIRE_TOOLS").is_ok_and(|v| v == "1")
}

fn skip_or_fail(test: &str, why: &str) {
    if tools_required() {
        panic!("{test}: {why}, and RATEBENCH_REQUIRE_TOOLS=1 makes that a failure");
    }
    println!("SKIPPED: {test}: {why}");
}

const SCRIPT: &str = r#"
import json, sys, warnings
warnings.simplefilter("ignore")
import numpy as np
import scipy.odr as odr
sets = json.load(sys.stdin)
out = []
for pts in sets:
    x = np.array([p["x"] for p in pts]); ux = np.array([p["ux"] for p in pts])
    y = np.array([p["y"] for p in pts]); uy = np.array([p["uy"] for p in pts])
    data = odr.RealData(x, y, sx=ux, sy=uy)
    # analytic derivatives: with ODRPACK's default finite differences the intercept
    # converges only to ~1e-7 relative
    model = odr.Model(lambda b, x: b[0] * x + b[1],
                      fjacb=lambda b, x: np.vstack([x, np.ones_like(x)]),
                      fjacd=lambda b, x: np.full_like(x, b[0]))
    slope0 = np.polyfit(x, y, 1)
    beta0 = list(slope0)
    # ODRPACK may stop on its sum-of-squares test (info 1) a few 1e-9 short of the minimum:
    # restart it from its own solution until a run stops on the parameters
    for _ in range(5):
        fit = odr.ODR(data, model, beta0=beta0, sstol=1e-15, partol=1e-15, maxit=1000)
        fit.set_job(deriv=3)  # use the analytic derivatives as given
        run = fit.run()
        beta0 = list(run.beta)
        if run.info in (2, 3):
            break
    cov = run.cov_beta  # not scaled by the residual variance: from the stated u
    out.append({"slope": run.beta[0], "intercept": run.beta[1],
                "slope_u": float(np.sqrt(cov[0, 0])), "intercept_u": float(np.sqrt(cov[1, 1])),
                "info": int(run.info)})
json.dump(out, sys.stdout)
"#;

fn python_with_scipy(test: &str) -> Option<()> {
    let ok = Command::new("python3")
        .args(["-c", "import scipy.odr"])
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success());
    if !ok {
        skip_or_fail(test, "python3 with scipy not installed (pip install scipy)");
        return None;
    }
    Some(())
}

fn odr(sets: &[Vec<FitPoint>]) -> Vec<serde_json::Value> {
    let mut child = Command::new("python3")
        .args(["-c", SCRIPT])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let input = serde_json::to_vec(sets).unwrap();
    child.stdin.take().unwrap().write_all(&input).unwrap();
    let out = child.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "scipy.odr failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice::<Vec<serde_json::Value>>(&out.stdout).unwrap()
}

/// A sequence-like set: 11 rates of both signs, SF 1.0005, errors in both coordinates.
fn points(seed: u64, ux_scale: f64) -> Vec<FitPoint> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let z = Normal::new(0.0, 1.0).unwrap();
    [
        -100.0, -80.0, -50.0, -20.0, -10.0, 0.0, 10.0, 20.0, 50.0, 80.0, 100.0,
    ]
    .iter()
    .map(|&r| {
        let ux = ux_scale * (1.0 + 0.5 * (r / 100.0f64).abs());
        let zz: f64 = z.sample(&mut rng);
        let uy = 1e-3 * (1.0 + 0.2 * zz.abs());
        let x_true = r + 1e-3 * z.sample(&mut rng);
        let y_true = 1.0005 * x_true + 0.02 + 0.003 * (x_true / 100.0).powi(3);
        FitPoint {
            x: x_true + ux * z.sample(&mut rng),
            ux,
            y: y_true + uy * z.sample(&mut rng),
            uy,
        }
    })
    .collect()
}

#[test]
fn york_agrees_with_scipy_odr() {
    let test = "york_agrees_with_scipy_odr";
    if python_with_scipy(test).is_none() {
        return;
    }
    // from a table much finer than the DUT to one much coarser; and Pearson-York's data
    let mut sets: Vec<Vec<FitPoint>> = Vec::new();
    for (i, ux) in [1e-5, 3e-4, 1e-3, 5e-3, 2e-2].iter().enumerate() {
        for seed in 0..4 {
            sets.push(points(100 * i as u64 + seed, *ux));
        }
    }
    let px = [0.0, 0.9, 1.8, 2.6, 3.3, 4.4, 5.2, 6.1, 6.5, 7.4];
    let wx = [
        1000.0, 1000.0, 500.0, 800.0, 200.0, 80.0, 60.0, 20.0, 1.8, 1.0,
    ];
    let py = [5.9, 5.4, 4.4, 4.6, 3.5, 3.7, 2.8, 2.8, 2.4, 1.5];
    let wy = [1.0, 1.8, 4.0, 8.0, 20.0, 20.0, 70.0, 70.0, 100.0, 500.0];
    sets.push(
        (0..10)
            .map(|i| FitPoint {
                x: px[i],
                ux: 1.0 / f64::sqrt(wx[i]),
                y: py[i],
                uy: 1.0 / f64::sqrt(wy[i]),
            })
            .collect(),
    );
    if let Ok(path) = std::env::var("RATEBENCH_ODR_DUMP") {
        std::fs::write(path, serde_json::to_vec(&sets).unwrap()).unwrap();
    }
    let reference = odr(&sets);
    let rel = |a: f64, b: f64| (a - b).abs() / b.abs().max(1e-300);
    let (mut worst_est, mut worst_u) = (0.0f64, 0.0f64);
    let mut on_sum_of_squares = 0;
    for (pts, r) in sets.iter().zip(&reference) {
        let f = york_fit(pts).unwrap();
        let get = |k: &str| r[k].as_f64().unwrap();
        // ODRPACK's info 1..=3: converged on sum of squares and/or parameters
        let info = r["info"].as_i64().unwrap();
        assert!((1..=3).contains(&info), "ODR info {info}");
        let e = rel(f.slope, get("slope")).max(rel(f.intercept, get("intercept")));
        let u = rel(f.slope_u, get("slope_u")).max(rel(f.intercept_u, get("intercept_u")));
        if info != 1 {
            worst_est = worst_est.max(e);
            worst_u = worst_u.max(u);
        }
        // ODRPACK stops on parameter convergence (info 2, 3) or on the sum of squares (info
        // 1), which resolves the minimum only to about sqrt(ε) relative: York's fixed point
        // is the exact minimum (a 40-digit mpmath minimisation of S on Pearson-York's data
        // agrees with it to 1e-15; ODR stops 3.5e-9 short there)
        let tol = if info == 1 { 2e-8 } else { 1e-9 };
        assert!(
            e < tol,
            "estimates differ by {e:e} (ODR info {info}): york {f:?}, odr {r}"
        );
        if info == 1 {
            on_sum_of_squares += 1;
        }
        // ODRPACK's covariance (unscaled) is its linearised one at the solution, over the
        // adjusted x: York's u are the same quantity
        assert!(u < tol, "u differ by {u:e}: york {f:?}, odr {r}");
    }
    println!(
        "york vs scipy.odr over {} sets: where ODR converged on the parameters, estimates within \
         {worst_est:.1e} relative, u within {worst_u:.1e}; {on_sum_of_squares} ODR run(s) stopped on the \
         sum of squares (within 2e-8)",
        sets.len()
    );
    assert!(
        on_sum_of_squares <= 2,
        "ODR converged on parameters too rarely to check 1e-9"
    );
}
