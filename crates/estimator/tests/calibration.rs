//! Calibration on still and turn recordings generated directly from the measurement equations:
//! it must recover the scale factors and biases within their standard errors, over seeds.

use std::f64::consts::TAU;
use std::path::Path;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use ratebench_core::config::SystematicTable;
use ratebench_core::{BenchConfig, Channel, SampleRow};
use ratebench_estimator::EstimatorError;
use ratebench_estimator::calibration::{Calibration, CalibrationSettings, calibrate};

const RATE_HZ: f64 = 200.0;
const RADIUS: f64 = 0.15;
const G: f64 = 9.80665;
/// Far from 1 so that a wrong clock convention shows in the scale factors.
const OSC: f64 = 1.0 + 1e-4;
const DEG_S: f64 = std::f64::consts::PI / 180.0;

/// (scale, nominal bias, bias range, sigma) of gyro (deg/s), tangential and centripetal (g).
const GYRO: (f64, f64, f64, f64) = (1.0003, 0.2, 0.05, 0.01);
const TANG: (f64, f64, f64, f64) = (0.998, 3e-4, 2e-4, 1e-4);
const CENT: (f64, f64, f64, f64) = (1.002, -2e-4, 2e-4, 1e-4);
const ENC_SIGMA: f64 = 5e-6;
const COUNTS: u64 = 1 << 20;

fn table() -> SystematicTable {
    let pts = (0..32)
        .map(|i| {
            let a = TAU * i as f64 / 32.0;
            (a, 3e-5 * (2.0 * a).sin() + 1e-5 * (5.0 * a).cos())
        })
        .collect();
    SystematicTable::new(pts).unwrap()
}

fn config() -> BenchConfig {
    let text = format!(
        "[bench]\nradius_m = {RADIUS}\ng_m_s2 = {G}\nsample_rate_hz = {RATE_HZ}\nwindow_s = 0.5\n\
         oscillator_scale = {OSC}\n\
         [channels.gyro]\nunit = \"deg/s\"\nbias_range = {}\nsigma = {}\n\
         [channels.tangential]\nbias_range = {}\nsigma = {}\n\
         [channels.centripetal]\nbias_range = {}\nsigma = {}\n\
         [channels.encoder]\nsigma = {ENC_SIGMA}\ncounts_per_turn = {COUNTS}\n",
        GYRO.2, GYRO.3, TANG.2, TANG.3, CENT.2, CENT.3
    );
    let mut c = BenchConfig::from_toml(&text, "bench.toml", Path::new(".")).unwrap();
    c.encoder_systematic = Some(table());
    c
}

/// The per-run biases (total: nominal + drawn), gyro unit / g.
struct Truth {
    bias: [f64; 3],
}

/// Generates a recording following `profile`: (target rate rad/s, hold s) pairs, reached with
/// an acceleration of at most 1 rad/s², piecewise constant over each sample period.
fn record(profile: &[(f64, f64)], truth: &Truth, rng: &mut ChaCha8Rng) -> Vec<SampleRow> {
    let t0 = 1.0 / RATE_HZ;
    // The device clock's real period is T0/M_osc (eq. 10–11).
    let dt = t0 / OSC;
    let unit = Normal::new(0.0, 1.0).unwrap();
    let table = table();
    let q = TAU / COUNTS as f64;
    let mut alpha: f64 = 1.0;
    let mut omega: f64 = 0.0;
    let mut rows = Vec::new();
    let mut n = 0usize;
    for &(target, hold) in profile {
        let mut held = 0.0;
        while held < hold {
            let eps = ((target - omega) / dt).clamp(-1.0, 1.0);
            let sys = table.error_at(alpha);
            let enc = ((alpha + sys + ENC_SIGMA * unit.sample(rng)) / q).round() * q;
            rows.push(SampleRow {
                t: n as f64 * t0,
                gyro: Some(GYRO.0 * omega / DEG_S + truth.bias[0] + GYRO.3 * unit.sample(rng)),
                accel_tangential: Some(
                    TANG.0 * eps * RADIUS / G + truth.bias[1] + TANG.3 * unit.sample(rng),
                ),
                accel_centripetal: Some(
                    CENT.0 * omega * omega * RADIUS / G + truth.bias[2] + CENT.3 * unit.sample(rng),
                ),
                encoder: Some(enc.rem_euclid(TAU)),
                omega_true: Some(omega),
                encoder_time_u: None,
            });
            alpha += omega * dt + 0.5 * eps * dt * dt;
            omega += eps * dt;
            if (omega - target).abs() < 1e-12 {
                omega = target;
                held += dt;
            }
            n += 1;
        }
    }
    rows
}

fn profile() -> Vec<(f64, f64)> {
    // Each hold covers at least 2.5 revolutions plus the blocks the detector drops.
    [0.8, 2.0, -1.2, 3.0]
        .into_iter()
        .map(|w: f64| (w, 2.5 * TAU / w.abs() + 2.0))
        .collect()
}

fn draw_truth(rng: &mut ChaCha8Rng) -> Truth {
    Truth {
        bias: [
            GYRO.1 + rng.random_range(-GYRO.2..=GYRO.2),
            TANG.1 + rng.random_range(-TANG.2..=TANG.2),
            CENT.1 + rng.random_range(-CENT.2..=CENT.2),
        ],
    }
}

fn run_one(seed: u64) -> (Calibration, Truth) {
    calibrate_drawn(&mut ChaCha8Rng::seed_from_u64(seed))
}

/// Draws a bench's truth, records a still and a turns run of it, and calibrates.
fn calibrate_drawn(rng: &mut ChaCha8Rng) -> (Calibration, Truth) {
    let truth = draw_truth(rng);
    let still = record(&[(0.0, 10.0)], &truth, rng);
    let turns = record(&profile(), &truth, rng);
    let cal = calibrate(
        &config(),
        &still,
        &turns,
        &CalibrationSettings::default(),
        ("bench.toml", "still.csv", "turns.csv"),
    )
    .unwrap();
    (cal, truth)
}

#[test]
fn recovers_scales_and_biases_within_their_standard_errors() {
    let scales = [GYRO.0, TANG.0, CENT.0];
    let mut z = Vec::new();
    let mut chi2 = Vec::new();
    for seed in 0..40 {
        let (cal, truth) = run_one(seed);
        assert_eq!(cal.turns.len(), 4, "seed {seed}: {:?}", cal.turns);
        for (t, target) in cal.turns.iter().zip([0.8, 2.0, -1.2, 3.0]) {
            assert!(t.revolutions >= 2, "{t:?}");
            assert!((t.rate_rad_s - target).abs() < 1e-5, "{t:?}");
            assert!(
                (t.angle_rad.abs() / TAU - t.revolutions as f64).abs() < 1e-3,
                "{t:?}"
            );
        }
        assert!(
            cal.iterations >= 2,
            "the refinement ran {} iterations",
            cal.iterations
        );
        chi2.push(cal.chi2_per_dof);
        for (k, ch) in [Channel::Gyro, Channel::Tangential, Channel::Centripetal]
            .into_iter()
            .enumerate()
        {
            let c = cal.channels.get(ch).unwrap();
            assert!(c.scale_se > 0.0 && c.bias_se > 0.0);
            let zs = (c.scale - scales[k]) / c.scale_se;
            let zb = (c.bias - truth.bias[k]) / c.bias_se;
            assert!(zs.abs() < 4.5 && zb.abs() < 4.5, "seed {seed} {ch}: {c:?}");
            z.push(zs);
            z.push(zb);
        }
    }
    for (j, name) in [
        "gyro scale",
        "gyro bias",
        "tangential scale",
        "tangential bias",
        "centripetal scale",
        "centripetal bias",
    ]
    .iter()
    .enumerate()
    {
        let v: Vec<f64> = z.iter().skip(j).step_by(6).copied().collect();
        let r = (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt();
        let m = v.iter().sum::<f64>() / v.len() as f64;
        eprintln!("calibration: {name}: RMS z = {r:.3}, mean z = {m:.3}");
        // 40 values each: the RMS has a standard deviation of about 0.11.
        assert!(
            (0.6..=1.45).contains(&r),
            "{name}: RMS of normalised errors {r}"
        );
    }
    let rms = (z.iter().map(|v| v * v).sum::<f64>() / z.len() as f64).sqrt();
    eprintln!(
        "calibration: RMS of normalised errors = {rms:.3} over {}",
        z.len()
    );
    assert!(
        (0.75..=1.25).contains(&rms),
        "RMS of normalised errors {rms}"
    );
    // The fit's chi²/dof (12 degrees of freedom each) averages to 1 when the stated variances
    // are right: its mean over the seeds has a standard deviation of about 0.1.
    let mean_chi2 = chi2.iter().sum::<f64>() / chi2.len() as f64;
    eprintln!("calibration: mean chi²/dof = {mean_chi2:.3}");
    assert!((0.7..=1.3).contains(&mean_chi2), "{chi2:?}");
}

#[test]
fn file_round_trip_and_apply() {
    let (cal, _) = run_one(99);
    let text = cal.to_toml().unwrap();
    assert!(text.contains("computed_at = \"20"), "{text}");
    assert!(
        text.contains("[channels.gyro]") && text.contains("[[turns]]"),
        "{text}"
    );
    let back = Calibration::from_toml(&text, "cal.toml").unwrap();
    assert_eq!(back, cal);
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("cal.toml");
    cal.save(&p).unwrap();
    assert_eq!(Calibration::load(&p).unwrap(), cal);

    let mut cfg = config();
    cal.apply(&mut cfg);
    let g = cfg.channels.gyro.as_ref().unwrap();
    let cg = cal.channels.gyro.as_ref().unwrap();
    assert_eq!(g.scale, cg.scale);
    assert_eq!(g.bias, cg.bias);
    assert_eq!(g.residual_bias_range(), cg.residual_bias_range);
    assert!((cg.residual_bias_range - 3f64.sqrt() * cg.bias_se).abs() < 1e-15);
    assert!(cg.residual_bias_range < GYRO.2 / 10.0);

    // Through `channels.<ch>.calibration`.
    let mut config = config();
    config.channels.tangential.as_mut().unwrap().calibration = Some(p.clone());
    Calibration::apply_configured(&mut config).unwrap();
    let t = config.channels.tangential.as_ref().unwrap();
    assert_eq!(t.scale, cal.channels.tangential.as_ref().unwrap().scale);
    assert_eq!(config.channels.gyro.as_ref().unwrap().scale, 1.0);

    // The same through a config file, as the commands and the service load it: the path is
    // taken from the config's folder.
    let bench = dir.path().join("bench.toml");
    std::fs::write(
        &bench,
        "[bench]\nradius_m = 0.15\nsample_rate_hz = 1000\nwindow_s = 0.1\n\
         [channels.tangential]\nsigma = 1e-5\ncalibration = \"cal.toml\"\n",
    )
    .unwrap();
    let loaded = ratebench_estimator::load_config(&bench).unwrap();
    let t = loaded.channels.tangential.as_ref().unwrap();
    assert_eq!(t.scale, cal.channels.tangential.as_ref().unwrap().scale);
    assert_eq!(t.bias, cal.channels.tangential.as_ref().unwrap().bias);
}

#[test]
fn bad_files_and_inputs_are_errors() {
    let (cal, truth) = run_one(7);
    let text = cal.to_toml().unwrap();
    let bad = text.replacen("scale = ", "scale = 0.0\nold_scale = ", 1);
    let e = Calibration::from_toml(&bad, "cal.toml")
        .unwrap_err()
        .to_string();
    assert!(e.contains("cal.toml") && e.contains("old_scale"), "{e}");
    let gyro_scale = format!("scale = {:?}", cal.channels.gyro.as_ref().unwrap().scale);
    let bad = text.replacen(&gyro_scale, "scale = 0.0", 1);
    let e = Calibration::from_toml(&bad, "cal.toml")
        .unwrap_err()
        .to_string();
    assert!(e.contains("channels.gyro.scale"), "{e}");

    let mut rng = ChaCha8Rng::seed_from_u64(8);
    let still = record(&[(0.0, 2.0)], &truth, &mut rng);
    let files = ("bench.toml", "still.csv", "turns.csv");
    let settings = CalibrationSettings::default();
    // A "turns" file that never turns.
    match calibrate(&config(), &still, &still, &settings, files) {
        Err(EstimatorError::Input(m)) => {
            assert!(m.contains("turns.csv") && m.contains("no turn"), "{m}")
        }
        other => panic!("{other:?}"),
    }
    // Turns without the encoder.
    let mut turns = record(&profile(), &truth, &mut rng);
    for r in &mut turns {
        r.encoder = None;
    }
    let e = calibrate(&config(), &still, &turns, &settings, files)
        .unwrap_err()
        .to_string();
    assert!(e.contains("encoder"), "{e}");
    // A still recording without the tangential channel.
    let mut still2 = still.clone();
    for r in &mut still2 {
        r.accel_tangential = None;
    }
    let e = calibrate(&config(), &still2, &turns, &settings, files)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("still.csv") && e.contains("accel_tangential"),
        "{e}"
    );
    // A "still" recording that turns: refused, with the figure and what was expected.
    let moving = record(&profile(), &truth, &mut rng);
    let e = calibrate(
        &config(),
        &moving,
        &turns_ok(&truth, &mut rng),
        &settings,
        files,
    )
    .unwrap_err()
    .to_string();
    for want in [
        "still.csv",
        "moves",
        "`encoder`",
        "χ²/dof = ",
        "about 1 (at most 4.00)",
    ] {
        assert!(e.contains(want), "`{want}` missing from {e}");
    }
    // Turns that are all shorter than a revolution.
    let short: Vec<(f64, f64)> = [0.5, 1.0].into_iter().map(|w| (w, 3.0)).collect();
    let turns = record(&short, &truth, &mut rng);
    let e = calibrate(&config(), &still, &turns, &settings, files)
        .unwrap_err()
        .to_string();
    assert!(e.contains("shorter than a revolution"), "{e}");
}

/// Calibrate, apply, estimate: with the calibration applied, the Kalman filter on a later
/// recording of the same run without the encoder (so the gyro bias is known only through the
/// calibration) states an uncertainty that covers the truth; without it, the nominal config's
/// bias (0) and range are wrong and the error is many times the stated uncertainty.
#[test]
fn calibrated_config_gives_honest_kalman_uncertainty() {
    use ratebench_estimator::RateEstimator;
    use ratebench_estimator::kalman::KalmanEstimator;
    let (mut z_cal, mut z_raw) = (Vec::new(), Vec::new());
    for seed in 200..280 {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (cal, truth) = calibrate_drawn(&mut rng);
        // A low-rate run (where the centripetal channel tells little) with the encoder gone.
        let mut run = record(&[(0.05, 3.0)], &truth, &mut rng);
        for r in &mut run {
            r.encoder = None;
        }
        let tail = &run[run.len() - 100..];
        let truth_mean = tail.iter().filter_map(|r| r.omega_true).sum::<f64>() / 100.0;
        for (applied, out) in [(true, &mut z_cal), (false, &mut z_raw)] {
            let mut cfg = config();
            cfg.channels.encoder = None;
            if applied {
                cal.apply(&mut cfg);
            }
            let mut est = KalmanEstimator::new(&cfg).unwrap();
            let n = run.len() - 100;
            est.estimate(0.0, 1.0, &run[..n]);
            let f = est.estimate(1.0, 2.0, tail).fused.unwrap();
            out.push((f.omega - truth_mean) / f.u);
        }
    }
    let rms = |v: &[f64]| (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt();
    let (rc, rr) = (rms(&z_cal), rms(&z_raw));
    eprintln!("calibration → kalman: RMS z calibrated {rc:.3}, uncalibrated {rr:.1}");
    // 80 runs: the RMS has a standard deviation of about 0.08.
    assert!((0.75..=1.25).contains(&rc), "calibrated: RMS z = {rc}");
    assert!(rr > 5.0, "uncalibrated: RMS z = {rr}");
}

/// A turns recording of the test profile.
fn turns_ok(truth: &Truth, rng: &mut ChaCha8Rng) -> Vec<SampleRow> {
    record(&profile(), truth, rng)
}
