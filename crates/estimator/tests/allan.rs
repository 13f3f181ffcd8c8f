//! The overlapping Allan deviation against the `allantools` Python package on the same data
//! (`pip install allantools`). Without python3 or allantools the test says SKIPPED and passes,
//! unless `RATEBENCH_REQUIRE_TOOLS=1` (CI), where a missing tool fails it.

use std::process::Command;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use ratebench_core::{Channel, SampleRow};
use ratebench_estimator::allan::{
    BIAS_INSTABILITY_FACTOR, channel_adev, octave_factors, overlapping_adev_phase,
    overlapping_adev_rate,
};

fn require_tools() -> bool {
    std::env::var("RATEBENCH_REQUIRE_TOOLS").is_ok_and(|v| v == "1")
}

fn allantools_available() -> bool {
    let ok = Command::new("python3")
        .args(["-c", "import allantools"])
        .output()
        .is_ok_and(|o| o.status.success());
    if !ok {
        if require_tools() {
            panic!(
                "allantools not installed (python3 -m pip install allantools) and RATEBENCH_REQUIRE_TOOLS=1"
            );
        }
        eprintln!("SKIPPED: allantools not installed (python3 -m pip install allantools)");
    }
    ok
}

/// White noise plus a random walk plus a slow sinusoid: a curve with a minimum.
fn gyro_like(n: usize, seed: u64) -> Vec<f64> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let white = Normal::new(0.0, 0.3).unwrap();
    let walk = Normal::new(0.0, 0.002).unwrap();
    let mut b = 0.0;
    (0..n)
        .map(|i| {
            b += walk.sample(&mut rng);
            12.5 + white.sample(&mut rng) + b + 0.01 * (i as f64 * 1e-3).sin()
        })
        .collect()
}

/// Runs allantools.oadev on `path` (one value per line) and returns (tau, adev, n) rows.
fn allantools_oadev(
    path: &std::path::Path,
    rate: f64,
    data_type: &str,
    taus: &[f64],
) -> Vec<(f64, f64, usize)> {
    let taus: Vec<String> = taus.iter().map(|t| format!("{t:?}")).collect();
    let script = format!(
        "import numpy as np, allantools\n\
         d = np.loadtxt('{}')\n\
         t, a, e, n = allantools.oadev(d, rate={rate:?}, data_type='{data_type}', taus=np.array([{}]))\n\
         for x, y, k in zip(t, a, n): print(repr(float(x)), repr(float(y)), int(k))\n",
        path.display(),
        taus.join(",")
    );
    let out = Command::new("python3")
        .args(["-c", &script])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "python3 failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout)
        .unwrap()
        .lines()
        .map(|l| {
            let f: Vec<&str> = l.split_whitespace().collect();
            (
                f[0].parse().unwrap(),
                f[1].parse().unwrap(),
                f[2].parse().unwrap(),
            )
        })
        .collect()
}

fn write_column(dir: &std::path::Path, name: &str, v: &[f64]) -> std::path::PathBuf {
    let p = dir.join(name);
    let text: String = v.iter().map(|x| format!("{x:?}\n")).collect();
    std::fs::write(&p, text).unwrap();
    p
}

fn rel(a: f64, b: f64) -> f64 {
    (a - b).abs() / b.abs().max(f64::MIN_POSITIVE)
}

#[test]
fn rate_data_matches_allantools() {
    if !allantools_available() {
        return;
    }
    let tau0 = 0.01;
    let y = gyro_like(20_000, 1);
    let ours = overlapping_adev_rate(&y, tau0, &octave_factors(y.len() + 1));
    assert!(ours.len() >= 12, "{} points", ours.len());
    let dir = tempfile::tempdir().unwrap();
    let p = write_column(dir.path(), "y.txt", &y);
    let taus: Vec<f64> = ours.iter().map(|p| p.tau).collect();
    let theirs = allantools_oadev(&p, 1.0 / tau0, "freq", &taus);
    assert_eq!(theirs.len(), ours.len(), "{theirs:?}");
    for (o, t) in ours.iter().zip(&theirs) {
        assert!(rel(o.tau, t.0) < 1e-12, "tau {} vs {}", o.tau, t.0);
        assert!(
            rel(o.adev, t.1) < 1e-9,
            "tau {}: {} vs allantools {}",
            o.tau,
            o.adev,
            t.1
        );
        assert_eq!(o.terms, t.2, "terms at tau {}", o.tau);
    }
}

#[test]
fn phase_data_and_the_channel_path_match_allantools() {
    if !allantools_available() {
        return;
    }
    // An encoder-like angle: constant rate plus white angle noise, wrapped at 2π; the channel path
    // unwraps it, and allantools gets the unwrapped angle as phase.
    let tau0 = 0.001;
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let noise = Normal::new(0.0, 2e-6).unwrap();
    let n = 8192;
    let angle: Vec<f64> = (0..n)
        .map(|i| 3.0 * i as f64 * tau0 + noise.sample(&mut rng))
        .collect();
    let rows: Vec<SampleRow> = angle
        .iter()
        .enumerate()
        .map(|(i, a)| SampleRow {
            t: i as f64 * tau0,
            encoder: Some(a.rem_euclid(std::f64::consts::TAU)),
            ..Default::default()
        })
        .collect();
    let res = channel_adev(&rows, Channel::Encoder, None).unwrap();
    let direct = overlapping_adev_phase(&angle, tau0, &octave_factors(n));
    let dir = tempfile::tempdir().unwrap();
    let p = write_column(dir.path(), "x.txt", &angle);
    let taus: Vec<f64> = direct.iter().map(|p| p.tau).collect();
    let theirs = allantools_oadev(&p, 1.0 / tau0, "phase", &taus);
    assert_eq!(theirs.len(), res.points.len());
    for ((o, d), t) in res.points.iter().zip(&direct).zip(&theirs) {
        // Unwrapping reconstructs the angle up to rounding of ~1e-15 rad on values of ~25 rad.
        assert!(
            rel(o.adev, t.1) < 1e-6,
            "tau {}: {} vs {}",
            o.tau,
            o.adev,
            t.1
        );
        assert!(
            rel(d.adev, t.1) < 1e-9,
            "tau {}: {} vs {}",
            d.tau,
            d.adev,
            t.1
        );
        assert_eq!(d.terms, t.2);
    }
}

#[test]
fn read_offs_of_white_noise() {
    // White rate noise σ at τ0: ADEV = σ·sqrt(τ0/τ), so N = σ·sqrt(τ0).
    let tau0 = 0.005;
    let sigma = 0.2;
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let normal = Normal::new(0.0, sigma).unwrap();
    let rows: Vec<SampleRow> = (0..40_000)
        .map(|i| SampleRow {
            t: i as f64 * tau0,
            gyro: Some(normal.sample(&mut rng)),
            ..Default::default()
        })
        .collect();
    let res = channel_adev(&rows, Channel::Gyro, None).unwrap();
    let expected = sigma * tau0.sqrt();
    assert!(
        rel(res.angle_random_walk, expected) < 0.05,
        "{} vs {expected}",
        res.angle_random_walk
    );
    let min = res
        .points
        .iter()
        .map(|p| p.adev)
        .fold(f64::INFINITY, f64::min);
    assert_eq!(res.bias_instability, min / BIAS_INSTABILITY_FACTOR);
}

#[test]
fn uneven_or_too_short_input_is_an_error() {
    let mut rows: Vec<SampleRow> = (0..100)
        .map(|i| SampleRow {
            t: i as f64 * 0.01,
            gyro: Some(i as f64),
            ..Default::default()
        })
        .collect();
    rows[50].gyro = None;
    let e = channel_adev(&rows, Channel::Gyro, None)
        .unwrap_err()
        .to_string();
    assert!(e.contains("evenly spaced") && e.contains("t = 0.49"), "{e}");
    let e = channel_adev(&rows, Channel::Tangential, None)
        .unwrap_err()
        .to_string();
    assert!(e.contains("0 samples"), "{e}");
}
