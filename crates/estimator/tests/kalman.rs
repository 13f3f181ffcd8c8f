//! The `kalman` method on runs generated directly from the measurement equations (the simulator
//! crate is not used): honest uncertainty with a constant per-run bias, gating of a faulty
//! channel, bad settings.

use std::f64::consts::TAU;
use std::path::Path;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use ratebench_core::config::SystematicTable;
use ratebench_core::{BenchConfig, Channel, SampleRow};
use ratebench_estimator::kalman::{KalmanEstimator, build};
use ratebench_estimator::{ChannelStatus, EstimatorError, RateEstimator};

/// Truth and error model of one generated run.
struct Run {
    rate_hz: f64,
    seconds: f64,
    osc: f64,
    radius: f64,
    g: f64,
    /// Gyro: unit in rad/s, scale, nominal bias, bias range, sigma.
    gyro: Option<(f64, f64, f64, f64, f64)>,
    /// Tangential: scale·mount, nominal bias, range, sigma.
    tangential: Option<(f64, f64, f64, f64)>,
    centripetal: Option<(f64, f64, f64, f64)>,
    /// Encoder sigma, counts per turn.
    encoder: Option<(f64, u64)>,
    table: Option<SystematicTable>,
    jerk_psd: f64,
    accel_sigma: f64,
    /// Gyro fault: from this time on, add this offset (gyro unit).
    gyro_fault: Option<(f64, f64)>,
    /// At this time the true rate jumps by this much (rad/s): a knock the motion model cannot
    /// follow.
    rate_jump: Option<(f64, f64)>,
}

fn systematic() -> SystematicTable {
    let pts = (0..64)
        .map(|i| {
            let a = TAU * i as f64 / 64.0;
            (a, 2e-5 * (3.0 * a).sin() + 1e-5 * a.cos())
        })
        .collect();
    SystematicTable::new(pts).unwrap()
}

fn generate(run: &Run, rng: &mut ChaCha8Rng) -> Vec<SampleRow> {
    let n = (run.seconds * run.rate_hz) as usize;
    let t0 = 1.0 / run.rate_hz;
    // The device clock's real period is T0/M_osc (eq. 10–11).
    let dt = t0 / run.osc;
    let unit = Normal::new(0.0, 1.0).unwrap();
    let per_run = |rng: &mut ChaCha8Rng, d: f64| {
        if d > 0.0 {
            rng.random_range(-d..=d)
        } else {
            0.0
        }
    };
    let bg = run.gyro.map(|g| per_run(rng, g.3)).unwrap_or(0.0);
    let bt = run.tangential.map(|g| per_run(rng, g.2)).unwrap_or(0.0);
    let bc = run.centripetal.map(|g| per_run(rng, g.2)).unwrap_or(0.0);
    let mut alpha: f64 = rng.random_range(0.0..TAU);
    let mut omega: f64 = rng.random_range(0.5..2.0);
    let mut eps: f64 = run.accel_sigma * unit.sample(rng);
    let mut rows = Vec::with_capacity(n);
    for i in 0..n {
        let t = i as f64 * t0;
        let mut row = SampleRow {
            t,
            omega_true: Some(omega),
            ..Default::default()
        };
        if let Some((u, m, b0, _, s)) = run.gyro {
            let mut y = m * omega / u + b0 + bg + s * unit.sample(rng);
            if let Some((tf, off)) = run.gyro_fault
                && t >= tf
            {
                y += off;
            }
            row.gyro = Some(y);
        }
        if let Some((mk, b0, _, s)) = run.tangential {
            row.accel_tangential =
                Some(mk * eps * run.radius / run.g + b0 + bt + s * unit.sample(rng));
        }
        if let Some((mk, b0, _, s)) = run.centripetal {
            row.accel_centripetal =
                Some(mk * omega * omega * run.radius / run.g + b0 + bc + s * unit.sample(rng));
        }
        if let Some((s, counts)) = run.encoder {
            let sys = run.table.as_ref().map(|t| t.error_at(alpha)).unwrap_or(0.0);
            let q = TAU / counts as f64;
            let read = ((alpha + sys + s * unit.sample(rng)) / q).round() * q;
            row.encoder = Some(read.rem_euclid(TAU));
        }
        rows.push(row);
        if let Some((tj, jump)) = run.rate_jump
            && t < tj
            && t + t0 >= tj
        {
            omega += jump;
        }
        // Piecewise-constant acceleration, random walk of white jerk.
        alpha += omega * dt + 0.5 * eps * dt * dt;
        omega += eps * dt;
        eps += (run.jerk_psd * dt).sqrt() * unit.sample(rng);
    }
    rows
}

fn config_for(run: &Run, extra: &str) -> BenchConfig {
    let mut text = format!(
        "[bench]\nradius_m = {}\ng_m_s2 = {}\nsample_rate_hz = {}\nwindow_s = 1.0\noscillator_scale = {}\n",
        run.radius, run.g, run.rate_hz, run.osc
    );
    if let Some((u, m, b0, d, s)) = run.gyro {
        let unit = if u == 1.0 {
            "rad/s"
        } else if (u - std::f64::consts::PI / 180.0).abs() < 1e-15 {
            "deg/s"
        } else {
            "deg/h"
        };
        text += &format!(
            "[channels.gyro]\nunit = \"{unit}\"\nscale = {m}\nbias = {b0}\nbias_range = {d}\nsigma = {s}\n"
        );
    }
    for (name, ch) in [
        ("tangential", run.tangential),
        ("centripetal", run.centripetal),
    ] {
        if let Some((mk, b0, d, s)) = ch {
            text += &format!(
                "[channels.{name}]\nscale = {mk}\nbias = {b0}\nbias_range = {d}\nsigma = {s}\n"
            );
        }
    }
    if let Some((s, counts)) = run.encoder {
        text += &format!("[channels.encoder]\nsigma = {s}\ncounts_per_turn = {counts}\n");
    }
    text += &format!(
        "[estimator.kalman]\njerk_psd = {}\ninitial_accel_sigma = {}\n{extra}",
        run.jerk_psd, run.accel_sigma
    );
    let mut c = BenchConfig::from_toml(&text, "test.toml", Path::new(".")).unwrap();
    c.encoder_systematic = run.table.clone();
    c
}

const DEG_H: f64 = std::f64::consts::PI / 180.0 / 3600.0;
const DEG_S: f64 = std::f64::consts::PI / 180.0;

/// Runs the filter over `rows` in 1 s windows; returns (error/u, error) of each window, against
/// the true rate at the window's last row.
/// The true rate a window reports: the mean of `omega_true` over its rows (`report = "mean"`, as
/// `compare` scores it) or its value at the last row (`report = "end"`).
fn truth_of(w: &[SampleRow], end: bool) -> f64 {
    if end {
        w.last().and_then(|r| r.omega_true).unwrap()
    } else {
        w.iter().filter_map(|r| r.omega_true).sum::<f64>() / w.len() as f64
    }
}

fn normalised_errors(
    est: &mut dyn RateEstimator,
    rows: &[SampleRow],
    rate_hz: f64,
    end: bool,
) -> Vec<f64> {
    let per = rate_hz as usize;
    let mut out = Vec::new();
    for (k, w) in rows.chunks(per).enumerate() {
        let e = est.estimate(k as f64, k as f64 + 1.0, w);
        let f = e.fused.expect("a fused rate");
        let truth = truth_of(w, end);
        assert!(f.u > 0.0 && f.u.is_finite());
        let weights: f64 = e
            .channels
            .iter()
            .flatten()
            .filter(|c| c.status == ChannelStatus::Used)
            .map(|c| c.weight)
            .sum();
        assert!((weights - 1.0).abs() < 1e-9, "weights sum to {weights}");
        out.push((f.omega - truth) / f.u);
    }
    out
}

fn rms(v: &[f64]) -> f64 {
    (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt()
}

fn four_channels() -> Run {
    Run {
        rate_hz: 100.0,
        seconds: 8.0,
        // Far from 1 so that a wrong clock convention shows.
        osc: 1.0 + 1e-4,
        radius: 0.15,
        g: 9.80665,
        gyro: Some((DEG_H, 1.0002, 3.0, 40.0, 2000.0)),
        tangential: Some((0.999, 1e-4, 5e-4, 2e-4)),
        centripetal: Some((1.001, -2e-4, 5e-4, 2e-4)),
        encoder: Some((2e-5, 1 << 22)),
        table: Some(systematic()),
        jerk_psd: 1e-4,
        accel_sigma: 0.05,
        gyro_fault: None,
        rate_jump: None,
    }
}

#[test]
fn uncertainty_is_honest_with_all_four_channels() {
    let run = four_channels();
    let config = config_for(&run, "");
    let mut all = Vec::new();
    for seed in 0..60 {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let rows = generate(&run, &mut rng);
        let mut est = build(&config).unwrap();
        all.extend(normalised_errors(est.as_mut(), &rows, run.rate_hz, false));
    }
    let r = rms(&all);
    eprintln!(
        "kalman, four channels: RMS of (ω̃ − ω)/u = {r:.3} over {} windows",
        all.len()
    );
    assert!(
        (0.85..=1.15).contains(&r),
        "RMS of (ω̃ − ω)/u = {r} over {}",
        all.len()
    );
}

/// `report = "end"`: the rate at the window's last row with `u = sqrt(P_ωω)`; on an accelerating
/// run it differs from the window mean, and each is honest against its own truth.
#[test]
fn end_of_window_report_is_honest_too() {
    let mut run = four_channels();
    run.accel_sigma = 0.5;
    let config = config_for(&run, "report = \"end\"\n");
    let mean_config = config_for(&run, "");
    let (mut z, mut z_wrong) = (Vec::new(), Vec::new());
    for seed in 500..530 {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let rows = generate(&run, &mut rng);
        let mut est = build(&config).unwrap();
        z.extend(normalised_errors(est.as_mut(), &rows, run.rate_hz, true));
        // The window mean scored against the end-of-window truth is far off: the two differ.
        let mut m = build(&mean_config).unwrap();
        z_wrong.extend(normalised_errors(m.as_mut(), &rows, run.rate_hz, true));
    }
    let r = rms(&z);
    eprintln!(
        "kalman, report = end: RMS of (ω̃ − ω)/u = {r:.3} over {}",
        z.len()
    );
    assert!((0.85..=1.15).contains(&r), "RMS = {r}");
    assert!(rms(&z_wrong) > 10.0, "{}", rms(&z_wrong));
}

/// Without the encoder the gyro's per-run bias cannot be told from the rate: the uncertainty
/// must then carry the d²/3 term, and it is honest only if it does.
#[test]
fn uncertainty_is_honest_when_the_bias_is_unobservable() {
    let run = Run {
        seconds: 3.0,
        gyro: Some((DEG_S, 1.0, 0.0, 0.05, 0.01)),
        tangential: Some((1.0, 0.0, 1e-4, 1e-4)),
        centripetal: None,
        encoder: None,
        table: None,
        ..four_channels()
    };
    let config = config_for(&run, "");
    // The same filter told that calibration left no bias: over-confident.
    let mut blind = config.clone();
    for c in [Channel::Gyro, Channel::Tangential] {
        let m = match c {
            Channel::Gyro => blind.channels.gyro.as_mut(),
            _ => blind.channels.tangential.as_mut(),
        };
        m.unwrap().residual_bias_range = Some(0.0);
    }
    let mut per_run = Vec::new();
    let mut blind_z = Vec::new();
    let mut u_ratio = Vec::new();
    for seed in 100..400 {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let rows = generate(&run, &mut rng);
        let mut est = KalmanEstimator::new(&config).unwrap();
        let z = normalised_errors(&mut est, &rows, run.rate_hz, false);
        per_run.push(*z.last().unwrap());
        let mut b = KalmanEstimator::new(&blind).unwrap();
        blind_z.push(
            *normalised_errors(&mut b, &rows, run.rate_hz, false)
                .last()
                .unwrap(),
        );
        // The bias term dominates: u is at least the bias's d/√3 in rad/s.
        u_ratio.push(est.rate().u / (0.05 / 3f64.sqrt() * DEG_S));
    }
    let r = rms(&per_run);
    eprintln!(
        "kalman, bias unobservable: RMS of (ω̃ − ω)/u = {r:.3} over {} runs",
        per_run.len()
    );
    assert!((0.85..=1.15).contains(&r), "RMS = {r}");
    let rb = rms(&blind_z);
    eprintln!("kalman, bias ignored: RMS = {rb:.3}");
    assert!(
        rb > 3.0,
        "ignoring the per-run bias must show as over-confidence: RMS = {rb}"
    );
    assert!(u_ratio.iter().all(|q| *q >= 0.99), "{u_ratio:?}");
}

#[test]
fn faulty_gyro_is_gated_out_and_counted() {
    let mut run = four_channels();
    run.seconds = 10.0;
    let sigma = 2000.0;
    run.gyro_fault = Some((5.0, 100.0 * sigma));
    let config = config_for(&run, "");
    let mut post = Vec::new();
    for seed in 1000..1010 {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let rows = generate(&run, &mut rng);
        let mut est = KalmanEstimator::new(&config).unwrap();
        for (k, w) in rows.chunks(100).enumerate() {
            let e = est.estimate(k as f64, k as f64 + 1.0, w);
            let g = e.channel(Channel::Gyro).unwrap();
            let f = e.fused.unwrap();
            let truth = truth_of(w, false);
            if k >= 5 {
                match &g.status {
                    ChannelStatus::Rejected(why) => assert!(why.contains("gated out"), "{why}"),
                    other => panic!("window {k}: gyro {other:?}"),
                }
                assert_eq!(g.weight, 0.0);
                post.push((f.omega - truth) / f.u);
            } else {
                assert_eq!(g.status, ChannelStatus::Used, "window {k}");
            }
        }
        assert!(est.rejected()[0] >= 500, "{:?}", est.rejected());
        assert!(est.rejected()[0] <= 501, "{:?}", est.rejected());
    }
    let r = rms(&post);
    eprintln!(
        "kalman, faulty gyro: RMS of (ω̃ − ω)/u after the fault = {r:.3} over {} windows",
        post.len()
    );
    assert!(r < 1.3, "RMS of normalised error after the fault = {r}");
    assert!(post.iter().all(|z| z.abs() < 4.5), "{post:?}");
}

#[test]
fn missing_channels_and_empty_windows() {
    let run = four_channels();
    let config = config_for(&run, "");
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut rows = generate(&run, &mut rng);
    for r in rows.iter_mut().skip(200).take(100) {
        r.gyro = None;
    }
    // A NaN that bypassed the CSV reader is rejected and counted, not folded into the state.
    rows[150].gyro = Some(f64::NAN);
    let mut est = KalmanEstimator::new(&config).unwrap();
    let e = est.estimate(0.0, 0.0, &[]);
    assert!(e.fused.is_none());
    assert_eq!(
        e.channel(Channel::Gyro).unwrap().status,
        ChannelStatus::Missing
    );
    let mut last = None;
    for (k, w) in rows.chunks(100).enumerate() {
        let e = est.estimate(k as f64, k as f64 + 1.0, w);
        if k == 2 {
            let g = e.channel(Channel::Gyro).unwrap();
            assert_eq!(g.status, ChannelStatus::Missing);
            assert_eq!(g.weight, 0.0);
        }
        last = Some(e);
    }
    assert_eq!(est.rejected()[0], 1, "{:?}", est.rejected());
    let e = last.unwrap();
    let truth = rows.last().unwrap().omega_true.unwrap();
    for c in Channel::ALL {
        let r = e.channel(c).unwrap();
        assert_eq!(r.status, ChannelStatus::Used, "{c}");
        // Each channel's own estimate is within 5 of its uncertainties of the truth (the
        // encoder's is the chord rate over the window: compare it with a loose bound).
        let bound = if c == Channel::Encoder {
            1e-2
        } else {
            5.0 * r.u
        };
        assert!(
            (r.omega - truth).abs() < bound,
            "{c}: {} vs {truth} ± {}",
            r.omega,
            r.u
        );
    }
}

#[test]
fn bad_settings_are_errors_naming_the_key() {
    let run = four_channels();
    for (extra, key) in [
        ("gate_chi2 = -1.0\n", "estimator.kalman.gate_chi2"),
        (
            "initial_rate_sigma = 0.0\n",
            "estimator.kalman.initial_rate_sigma",
        ),
    ] {
        let config = config_for(&run, extra);
        match KalmanEstimator::new(&config) {
            Err(EstimatorError::Config(e)) => assert!(e.to_string().contains(key), "{e}"),
            other => panic!("{other:?}"),
        }
    }
    let config = config_for(&run, "gate = 3.0\n");
    let e = KalmanEstimator::new(&config).unwrap_err().to_string();
    assert!(e.contains("estimator.kalman") && e.contains("gate"), "{e}");
    let mut config = config_for(&run, "");
    config.channels.gyro.as_mut().unwrap().sigma = Some(ratebench_core::config::Sigma::Estimate);
    let e = KalmanEstimator::new(&config).unwrap_err().to_string();
    assert!(e.contains("channels.gyro.sigma"), "{e}");
}

/// A jump of the true rate that the motion model (tight `jerk_psd`) cannot follow: every
/// rate-bearing channel is gated out until the filter declares itself lost, re-opens its rate and
/// angle, and tracks again within its uncertainty.
#[test]
fn filter_recovers_after_losing_track() {
    let mut run = four_channels();
    run.seconds = 10.0;
    run.rate_jump = Some((4.0, 0.5));
    let config = config_for(&run, "");
    let mut rng = ChaCha8Rng::seed_from_u64(77);
    let rows = generate(&run, &mut rng);
    let mut est = KalmanEstimator::new(&config).unwrap();
    let mut z = Vec::new();
    for (k, w) in rows.chunks(100).enumerate() {
        let e = est.estimate(k as f64, k as f64 + 1.0, w);
        if k >= 6 {
            let f = e.fused.unwrap();
            z.push((f.omega - truth_of(w, false)) / f.u);
        }
    }
    assert!(est.resets() >= 1, "resets {}", est.resets());
    assert!(z.iter().all(|v| v.abs() < 5.0), "{z:?}");
    // Without the recovery it stays lost.
    let mut stuck = KalmanEstimator::new(&config_for(&run, "reset_after = 0\n")).unwrap();
    let mut last = None;
    for (k, w) in rows.chunks(100).enumerate() {
        last = Some((
            stuck.estimate(k as f64, k as f64 + 1.0, w),
            truth_of(w, false),
        ));
    }
    let (e, truth) = last.unwrap();
    assert_eq!(stuck.resets(), 0);
    let lost = e
        .fused
        .is_none_or(|f| ((f.omega - truth) / f.u).abs() > 10.0);
    assert!(lost, "{:?} vs {truth}", e.fused);
}
