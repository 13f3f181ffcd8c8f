//! The fusion methods on samples generated directly from the measurement equations: honest
//! uncertainty (`ml`) against the paper's over-confidence (`ml-paper`), every channel model, the
//! clock, dropouts and missing data, the estimates CSV, the windowing and the settings.

use std::f64::consts::TAU;
use std::path::Path;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use ratebench_core::config::SystematicTable;
use ratebench_core::{BenchConfig, Channel, SampleRow};
use ratebench_estimator::{
    ChannelStatus, EstimatesWriter, Method, RateEstimator, WindowEstimate, build, run_windows,
};

/// The bench used by most tests: all four channels, per-run biases.
const BENCH: &str = r#"
[bench]
radius_m = 0.2
sample_rate_hz = 1000
window_s = 0.1

[channels.gyro]
unit = "deg/s"
scale = 1.01
bias = 0.002
bias_range = 0.01
sigma = 0.02

[channels.tangential]
scale = 1.02
mount_factor = 0.98
bias = 1e-4
bias_range = 2e-5
sigma = 1e-4

[channels.centripetal]
scale = 0.99
mount_factor = 1.01
bias = -2e-4
bias_range = 1e-5
sigma = 5e-5

[channels.encoder]
counts_per_turn = 16777216
mixture = [ { weight = 0.8, sigma = 2e-5 }, { weight = 0.2, sigma = 8e-5 } ]
"#;

fn config(text: &str) -> BenchConfig {
    BenchConfig::from_toml(text, "bench.toml", Path::new("/nonexistent")).unwrap()
}

fn gauss(rng: &mut ChaCha8Rng) -> f64 {
    StandardNormal.sample(rng)
}

/// Per-run biases drawn once, or per sample.
#[derive(Clone, Copy, PartialEq)]
enum Bias {
    PerRun,
    PerSample,
}

/// A run of the bench from the measurement equations, `ω(t) = w0 + eps·t_true`,
/// `t_true = t/M_osc` (the true sample period is `T0/M_osc`).
struct Sim<'a> {
    cfg: &'a BenchConfig,
    w0: f64,
    eps: f64,
    alpha0: f64,
    table: Option<&'a SystematicTable>,
    /// A sinusoid on top: amplitude (rad/s), frequency (Hz), phase (rad).
    sine: (f64, f64, f64),
}

impl<'a> Sim<'a> {
    /// A constant rate `w0` from the angle `alpha0`, no systematic table, no sinusoid.
    fn constant(cfg: &'a BenchConfig, w0: f64, alpha0: f64) -> Self {
        Sim {
            cfg,
            w0,
            eps: 0.0,
            alpha0,
            table: None,
            sine: (0.0, 0.0, 0.0),
        }
    }

    fn run(&self, rng: &mut ChaCha8Rng, seconds: f64, bias: Bias) -> Vec<SampleRow> {
        let c = self.cfg;
        let t0 = 1.0 / c.sample_rate_hz;
        let osc = c.oscillator_scale;
        let n = (seconds / t0).round() as usize;
        let ch = &c.channels;
        let draw = |rng: &mut ChaCha8Rng, d: f64| rng.random_range(-1.0..=1.0) * d;
        let mut run_bias = [0.0; 3];
        for (i, m) in [&ch.gyro, &ch.tangential, &ch.centripetal]
            .iter()
            .enumerate()
        {
            if let Some(m) = m {
                run_bias[i] = draw(rng, m.bias_range);
            }
        }
        let mut rows = Vec::with_capacity(n);
        for k in 0..n {
            let t = k as f64 * t0;
            let tt = t / osc;
            let (amp, f, ph) = self.sine;
            let om = std::f64::consts::TAU * f;
            let w = self.w0 + self.eps * tt + amp * (om * tt + ph).sin();
            let eps = self.eps + amp * om * (om * tt + ph).cos();
            let mut row = SampleRow {
                t,
                omega_true: Some(w),
                ..Default::default()
            };
            let b = |i: usize, d: f64, rng: &mut ChaCha8Rng| match bias {
                Bias::PerRun => run_bias[i],
                Bias::PerSample => draw(rng, d),
            };
            if let Some(m) = &ch.gyro {
                let s = sigma(m.sigma);
                let y = m.scale * w / m.unit().to_rad_per_s()
                    + m.bias
                    + b(0, m.bias_range, rng)
                    + s * gauss(rng);
                row.gyro = Some(y);
            }
            if let Some(m) = &ch.tangential {
                let s = sigma(m.sigma);
                let a = m.scale * m.mount_factor() * eps * c.radius_m / c.g_m_s2
                    + m.bias
                    + b(1, m.bias_range, rng)
                    + s * gauss(rng);
                row.accel_tangential = Some(a);
            }
            if let Some(m) = &ch.centripetal {
                let s = sigma(m.sigma);
                let a = m.scale * m.mount_factor() * w * w * c.radius_m / c.g_m_s2
                    + m.bias
                    + b(2, m.bias_range, rng)
                    + s * gauss(rng);
                row.accel_centripetal = Some(a);
            }
            if let Some(e) = &ch.encoder {
                let alpha = self.alpha0 + self.w0 * tt + 0.5 * self.eps * tt * tt
                    - if amp != 0.0 {
                        amp / om * ((om * tt + ph).cos() - ph.cos())
                    } else {
                        0.0
                    };
                let sys = self.table.map_or(0.0, |t| t.error_at(alpha));
                let zeta = if e.mixture.is_empty() {
                    sigma(e.sigma) * gauss(rng)
                } else {
                    let mut x: f64 = rng.random();
                    let mut z = 0.0;
                    for m in &e.mixture {
                        if x < m.weight {
                            z = m.mean + m.sigma * gauss(rng);
                            break;
                        }
                        x -= m.weight;
                    }
                    z
                };
                let mut read = alpha + sys + zeta;
                if let Some(cpt) = e.counts_per_turn {
                    let q = TAU / cpt as f64;
                    read = (read / q).round() * q;
                }
                row.encoder = Some(read.rem_euclid(TAU));
            }
            rows.push(row);
        }
        rows
    }
}

fn sigma(s: Option<ratebench_core::config::Sigma>) -> f64 {
    match s {
        Some(ratebench_core::config::Sigma::Fixed(s)) => s,
        _ => panic!("tests use fixed sigmas"),
    }
}

/// The window's true (average) rate.
fn truth(rows: &[SampleRow], w: &WindowEstimate) -> f64 {
    let v: Vec<f64> = rows
        .iter()
        .filter(|r| r.t >= w.t_start - 1e-9 && r.t < w.t_end - 1e-9)
        .filter_map(|r| r.omega_true)
        .collect();
    v.iter().sum::<f64>() / v.len() as f64
}

/// RMS of (ω̃ − ω)/u over `runs` independent runs of 0.5 s (five windows each).
fn normalised_rms(
    method: Method,
    cfg: &BenchConfig,
    runs: usize,
    bias: Bias,
    seed: u64,
) -> (f64, f64) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (mut s, mut s_err, mut n) = (0.0, 0.0, 0);
    for r in 0..runs {
        let sim = Sim {
            cfg,
            w0: 1.5 + 0.5 * (r % 3) as f64,
            eps: 0.5,
            alpha0: 1.0,
            table: None,
            sine: (0.0, 0.0, 0.0),
        };
        let rows = sim.run(&mut rng, 0.5, bias);
        let mut est = build(method, cfg).unwrap();
        for w in run_windows(est.as_mut(), &rows, cfg.window_s) {
            let f = w.fused.expect("every window has an estimate");
            let e = f.omega - truth(&rows, &w);
            s += (e / f.u).powi(2);
            s_err += e * e;
            n += 1;
        }
    }
    ((s / n as f64).sqrt(), (s_err / n as f64).sqrt())
}

/// Uncertainty is honest: with a constant per-run bias, `ml`'s normalised error has an RMS in
/// [0.85, 1.15]; `ml-paper` (the bias read as i.i.d. per sample) is over-confident.
#[test]
fn ml_uncertainty_is_honest_and_ml_paper_is_over_confident() {
    let cfg = config(BENCH);
    let (ml, ml_err) = normalised_rms(Method::Ml, &cfg, 400, Bias::PerRun, 42);
    let (paper, paper_err) = normalised_rms(Method::MlPaper, &cfg, 400, Bias::PerRun, 42);
    eprintln!(
        "per-run: ml RMS(z) = {ml:.3} (RMS error {ml_err:.3e} rad/s), ml-paper RMS(z) = {paper:.3} ({paper_err:.3e})"
    );
    assert!(
        (0.85..=1.15).contains(&ml),
        "ml: RMS of normalised error {ml}"
    );
    assert!(
        paper > 2.0,
        "ml-paper: RMS of normalised error {paper}, expected well above 1"
    );
    // The other baselines state honest uncertainty too.
    for m in [Method::Ivw, Method::Mean] {
        let (z, _) = normalised_rms(m, &cfg, 150, Bias::PerRun, 7);
        assert!((0.8..=1.2).contains(&z), "{m}: RMS of normalised error {z}");
    }
}

/// Honest on a fast sinusoid too (ω'' ≈ 2.4 rad/s³, ε'' ≈ 3 rad/s⁴): the encoder's cubic fit,
/// the tangential triangle integral and the centripetal correction keep the window-average rate.
#[test]
fn ml_is_honest_on_a_sinusoid() {
    let cfg = config(BENCH);
    let mut rng = ChaCha8Rng::seed_from_u64(77);
    let (mut s, mut n) = (0.0, 0);
    for _ in 0..150 {
        let phase = rng.random_range(0.0..TAU);
        let sim = Sim {
            cfg: &cfg,
            w0: 0.2,
            eps: 0.0,
            alpha0: 1.0,
            table: None,
            sine: (1.5, 0.2, phase),
        };
        let rows = sim.run(&mut rng, 1.0, Bias::PerRun);
        let mut est = build(Method::Ml, &cfg).unwrap();
        for w in run_windows(est.as_mut(), &rows, cfg.window_s) {
            let f = w.fused.unwrap();
            s += ((f.omega - truth(&rows, &w)) / f.u).powi(2);
            n += 1;
        }
    }
    let z = (s / n as f64).sqrt();
    eprintln!("sinusoid: ml RMS(z) = {z:.3}");
    assert!((0.85..=1.15).contains(&z), "RMS of normalised error {z}");
}

/// With the `per-sample` model on data whose bias really is drawn per sample, `ml` uses the erf
/// law and adds nothing, and is honest too.
#[test]
fn per_sample_model_is_honest_on_per_sample_data() {
    let text = BENCH
        .replace("bias_range = 0.01\n", "bias_range = 0.05\n")
        .replace("bias_range", "bias_model = \"per-sample\"\nbias_range");
    let cfg = config(&text);
    let (z, _) = normalised_rms(Method::Ml, &cfg, 120, Bias::PerSample, 9);
    eprintln!("per-sample: ml RMS(z) = {z:.3}");
    assert!((0.85..=1.15).contains(&z), "RMS of normalised error {z}");
}

fn one_run(
    text: &str,
    method: Method,
    w0: f64,
    eps: f64,
    seconds: f64,
    seed: u64,
) -> (Vec<SampleRow>, Vec<WindowEstimate>) {
    let cfg = config(text);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let sim = Sim {
        cfg: &cfg,
        w0,
        eps,
        alpha0: 0.3,
        table: None,
        sine: (0.0, 0.0, 0.0),
    };
    let rows = sim.run(&mut rng, seconds, Bias::PerRun);
    let mut est = build(method, &cfg).unwrap();
    let out = run_windows(est.as_mut(), &rows, cfg.window_s);
    (rows, out)
}

fn within(w: &WindowEstimate, c: Channel, truth: f64, k: f64) {
    let r = w.channel(c).unwrap();
    assert_eq!(r.status, ChannelStatus::Used, "{c} at {}: {r:?}", w.t_start);
    assert!(
        (r.omega - truth).abs() < k * r.u,
        "{c} at {}: {} vs {truth} (u {})",
        w.t_start,
        r.omega,
        r.u
    );
}

#[test]
fn every_channel_tracks_a_ramp_with_unit_scale_and_bias_removed() {
    let (rows, out) = one_run(BENCH, Method::Ml, -2.0, 3.0, 1.2, 1);
    assert_eq!(out.len(), 12);
    // The tangential channel needs a previous fused rate.
    let first = out[0].channel(Channel::Tangential).unwrap();
    assert!(
        matches!(&first.status, ChannelStatus::Rejected(r) if r.contains("re-anchor")),
        "{first:?}"
    );
    for w in &out {
        let t = truth(&rows, w);
        within(w, Channel::Gyro, t, 4.5);
        within(w, Channel::Encoder, t, 4.5);
        if w.t_start > 0.0 {
            within(w, Channel::Tangential, t, 4.5);
        }
        let f = w.fused.unwrap();
        assert!((f.omega - t).abs() < 4.5 * f.u, "{w:?} truth {t}");
        let used: Vec<_> = w
            .channels
            .iter()
            .flatten()
            .filter(|c| c.status == ChannelStatus::Used)
            .collect();
        let total: f64 = used.iter().map(|c| c.weight).sum();
        assert!((total - 1.0).abs() < 1e-12);
        // The centripetal channel: rejected near ω = 0 (the ramp crosses zero at 0.67 s), used
        // with the right sign elsewhere.
        let c = w.channel(Channel::Centripetal).unwrap();
        if t.abs() > 1.0 {
            within(w, Channel::Centripetal, t, 4.5);
        } else if t.abs() < 0.05 {
            assert!(
                matches!(&c.status, ChannelStatus::Rejected(r) if r.contains("too low")),
                "{c:?}"
            );
        }
    }
}

#[test]
fn centripetal_below_its_bias_is_rejected_not_nan() {
    // Still platform, gyro and centripetal only: â − b0 is noise around 0, often ≤ 0.
    let text = r#"
[bench]
radius_m = 0.2
sample_rate_hz = 1000
window_s = 0.05
[channels.gyro]
sigma = 1e-4
[channels.centripetal]
sigma = 5e-5
"#;
    let (_, out) = one_run(text, Method::Ml, 0.0, 0.0, 1.0, 3);
    for w in &out {
        let c = w.channel(Channel::Centripetal).unwrap();
        assert!(matches!(c.status, ChannelStatus::Rejected(_)), "{c:?}");
        assert_eq!(c.weight, 0.0);
        assert!(c.omega.is_finite());
        assert_eq!(w.channel(Channel::Gyro).unwrap().weight, 1.0);
    }
}

#[test]
fn centripetal_takes_its_sign_from_the_other_channels() {
    let (rows, out) = one_run(BENCH, Method::Ml, -3.0, 0.0, 0.3, 4);
    for w in &out {
        within(w, Channel::Centripetal, truth(&rows, w), 4.5);
    }
    // Without another channel and without a previous window there is no sign.
    let text = r#"
[bench]
radius_m = 0.2
sample_rate_hz = 1000
window_s = 0.1
[channels.centripetal]
sigma = 5e-5
"#;
    let (_, out) = one_run(text, Method::Ml, -3.0, 0.0, 0.2, 4);
    let c = out[0].channel(Channel::Centripetal).unwrap();
    assert!(
        matches!(&c.status, ChannelStatus::Rejected(r) if r.contains("sign")),
        "{c:?}"
    );
    assert!(out[0].fused.is_none());
}

#[test]
fn encoder_removes_its_systematic_error_and_unwraps() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("sys.csv");
    let mut csv = String::from("angle,error\n");
    for i in 0..64 {
        let a = i as f64 * TAU / 64.0;
        csv.push_str(&format!(
            "{a},{}\n",
            2e-3 * (3.0 * a).sin() + 1e-3 * a.cos()
        ));
    }
    std::fs::write(&path, csv).unwrap();
    let text = format!(
        r#"
[bench]
radius_m = 0.2
sample_rate_hz = 1000
window_s = 0.1
[channels.encoder]
counts_per_turn = 65536
sigma = 2e-5
systematic_table = "{}"
"#,
        path.display()
    );
    let with = config(&text);
    let table = with.encoder_systematic.clone().unwrap();
    let without = config(&text.replace("systematic_table", "# systematic_table"));
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    // 25 rad/s: 2.5 rad per window, so most windows cross 2π.
    let sim = Sim {
        cfg: &with,
        w0: 25.0,
        eps: 0.0,
        alpha0: 5.0,
        table: Some(&table),
        sine: (0.0, 0.0, 0.0),
    };
    let rows = sim.run(&mut rng, 1.0, Bias::PerRun);
    assert!(
        rows.windows(2)
            .any(|p| p[1].encoder.unwrap() < p[0].encoder.unwrap())
    );
    let mut a = build(Method::Ml, &with).unwrap();
    let mut b = build(Method::Ml, &without).unwrap();
    let (mut worst_with, mut worst_without) = (0.0f64, 0.0f64);
    for (ea, eb) in
        run_windows(a.as_mut(), &rows, 0.1)
            .iter()
            .zip(run_windows(b.as_mut(), &rows, 0.1))
    {
        within(ea, Channel::Encoder, 25.0, 4.5);
        let r = ea.channel(Channel::Encoder).unwrap();
        worst_with = worst_with.max((r.omega - 25.0).abs() / r.u);
        let r = eb.channel(Channel::Encoder).unwrap();
        worst_without = worst_without.max((r.omega - 25.0).abs() / r.u);
    }
    assert!(worst_without > 20.0, "the table matters: {worst_without}");
    assert!(worst_with < 4.5);
}

#[test]
fn oscillator_scale_is_corrected_on_the_clock_based_channels() {
    let text = BENCH.replace("window_s = 0.1", "window_s = 0.1\noscillator_scale = 1.01");
    let (rows, out) = one_run(&text, Method::Ml, 1.0, 2.0, 0.6, 12);
    for w in out.iter().skip(1) {
        let t = truth(&rows, w);
        within(w, Channel::Encoder, t, 4.5);
        within(w, Channel::Tangential, t, 4.5);
        within(w, Channel::Gyro, t, 4.5);
    }
    // Read with the wrong clock, the encoder is off by 1 % of the rate, far outside its u.
    let (rows, out) = {
        let cfg = config(&text);
        let mut rng = ChaCha8Rng::seed_from_u64(12);
        let rows = Sim {
            cfg: &cfg,
            w0: 1.0,
            eps: 2.0,
            alpha0: 0.3,
            table: None,
            sine: (0.0, 0.0, 0.0),
        }
        .run(&mut rng, 0.6, Bias::PerRun);
        let mut est = build(Method::Ml, &config(BENCH)).unwrap();
        let out = run_windows(est.as_mut(), &rows, 0.1);
        (rows, out)
    };
    let w = &out[3];
    let r = w.channel(Channel::Encoder).unwrap();
    assert!((r.omega - truth(&rows, w)).abs() > 10.0 * r.u, "{r:?}");
}

fn gyro_encoder_rows() -> (BenchConfig, Vec<SampleRow>) {
    let text = r#"
[bench]
radius_m = 0.2
sample_rate_hz = 1000
window_s = 0.1
[channels.gyro]
sigma = 1e-3
bias_range = 1e-4
[channels.encoder]
sigma = 1e-5
"#;
    let cfg = config(text);
    let mut rng = ChaCha8Rng::seed_from_u64(21);
    let rows = Sim::constant(&cfg, 0.5, 0.0).run(&mut rng, 0.6, Bias::PerRun);
    (cfg, rows)
}

#[test]
fn dropout_renormalises_and_all_missing_is_no_estimate() {
    let (cfg, mut rows) = gyro_encoder_rows();
    for r in rows.iter_mut() {
        // Window 1: no gyro. Window 2: one gyro sample (< min_samples = 2). Window 3: nothing.
        // Window 4: every other encoder sample missing.
        let k = (r.t / 0.1 + 1e-9).floor() as usize;
        match k {
            1 => r.gyro = None,
            2 if r.t > 0.2005 => r.gyro = None,
            3 => {
                r.gyro = None;
                r.encoder = None;
            }
            4 if (r.t * 1000.0).round() as i64 % 2 == 1 => r.encoder = None,
            _ => {}
        }
    }
    for method in [
        Method::Ml,
        Method::MlPaper,
        Method::Mean,
        Method::Switching,
        Method::Ivw,
    ] {
        let mut est = build(method, &cfg).unwrap();
        let out = run_windows(est.as_mut(), &rows, cfg.window_s);
        assert_eq!(out.len(), 6, "{method}");
        let g = |w: &WindowEstimate| w.channel(Channel::Gyro).unwrap().clone();
        let e = |w: &WindowEstimate| w.channel(Channel::Encoder).unwrap().clone();
        assert_eq!(g(&out[1]).status, ChannelStatus::Missing);
        assert_eq!(g(&out[1]).n, 0);
        assert_eq!(g(&out[2]).status, ChannelStatus::Missing);
        assert_eq!(g(&out[2]).n, 1);
        for w in [&out[1], &out[2]] {
            assert_eq!(e(w).weight, 1.0, "{method}");
            let f = w.fused.unwrap();
            assert_eq!(f.omega, e(w).omega);
            assert!((f.omega - 0.5).abs() < 4.5 * f.u, "{method}: {f:?}");
        }
        assert!(
            out[3].fused.is_none(),
            "{method}: all missing gives no estimate"
        );
        assert_eq!(e(&out[3]).status, ChannelStatus::Missing);
        assert_eq!(e(&out[4]).n, 50);
        assert_eq!(e(&out[4]).status, ChannelStatus::Used);
        assert!(out[4].fused.is_some());
        for w in &out {
            if let Some(f) = w.fused {
                assert!(f.omega.is_finite() && f.u.is_finite() && f.u > 0.0);
            }
        }
    }
}

#[test]
fn estimates_csv_has_the_fixed_format() {
    let (cfg, mut rows) = gyro_encoder_rows();
    for r in rows
        .iter_mut()
        .filter(|r| r.t >= 0.1 - 1e-9 && r.t < 0.2 - 1e-9)
    {
        r.gyro = None;
    }
    for r in rows
        .iter_mut()
        .filter(|r| r.t >= 0.2 - 1e-9 && r.t < 0.3 - 1e-9)
    {
        r.gyro = None;
        r.encoder = None;
    }
    let mut est = build(Method::Ml, &cfg).unwrap();
    let out = run_windows(est.as_mut(), &rows, cfg.window_s);
    let mut w = EstimatesWriter::new(Vec::new(), &[Channel::Encoder, Channel::Gyro]).unwrap();
    for e in &out {
        w.write(e).unwrap();
    }
    let text = String::from_utf8(w.finish().unwrap()).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(
        lines[0],
        "t_start,t_end,omega,u_omega,omega_gyro,u_gyro,weight_gyro,omega_encoder,u_encoder,weight_encoder,ur_omega,us_omega,ur_gyro,us_gyro,ur_encoder,us_encoder"
    );
    assert_eq!(lines.len(), 7);
    let fields = |l: &str| l.split(',').map(str::to_string).collect::<Vec<_>>();
    let row0 = fields(lines[1]);
    assert_eq!(row0.len(), 16);
    let num = |s: &str| s.parse::<f64>().unwrap();
    assert!((num(&row0[6]) + num(&row0[9]) - 1.0).abs() < 1e-12);
    assert_eq!(num(&row0[2]), out[0].fused.unwrap().omega);
    // The split: u² = ur² + us² for the fused rate and each channel; the gyro's systematic
    // part is its per-run bias's d/√3 (unit rad/s, scale 1), the encoder has none, and the
    // fused rate's is the gyro's times its weight.
    for (u, ur, us) in [(3, 10, 11), (5, 12, 13), (8, 14, 15)] {
        let rel = (num(&row0[ur]).hypot(num(&row0[us])) - num(&row0[u])).abs() / num(&row0[u]);
        assert!(rel < 1e-12, "{row0:?}: column {u}");
    }
    assert!(
        (num(&row0[13]) / (1e-4 / 3f64.sqrt()) - 1.0).abs() < 1e-12,
        "{row0:?}"
    );
    assert_eq!(num(&row0[15]), 0.0);
    assert!((num(&row0[11]) / (num(&row0[6]) * num(&row0[13])) - 1.0).abs() < 1e-12);
    let row1 = fields(lines[2]);
    assert_eq!(&row1[4..7], ["", "", ""]);
    assert_eq!(num(&row1[9]), 1.0);
    // Without the gyro, nothing systematic is left; the gyro's split is empty with it.
    assert_eq!(&row1[12..14], ["", ""]);
    assert_eq!(num(&row1[11]), 0.0);
    assert_eq!(num(&row1[10]), num(&row1[3]));
    let row2 = fields(lines[3]);
    assert_eq!(row2[0], "0.2");
    assert!(row2[2..].iter().all(String::is_empty), "{row2:?}");
    assert_eq!(row2.len(), 16);
}

#[test]
fn windows_partition_the_rows_and_gaps_give_no_estimate() {
    struct Count(Vec<usize>);
    impl RateEstimator for Count {
        fn name(&self) -> &'static str {
            "count"
        }
        fn estimate(&mut self, t_start: f64, t_end: f64, rows: &[SampleRow]) -> WindowEstimate {
            assert!(rows.iter().all(|r| r.t >= t_start - 1e-9 && r.t < t_end));
            self.0.push(rows.len());
            WindowEstimate {
                t_start,
                t_end,
                fused: None,
                channels: Default::default(),
                split: Default::default(),
            }
        }
    }
    let mut rows: Vec<SampleRow> = (0..1000)
        .map(|k| SampleRow {
            t: 10.0 + k as f64 * 1e-3,
            ..Default::default()
        })
        .collect();
    rows.retain(|r| !(r.t > 10.3 && r.t < 10.5)); // a gap of two windows
    let mut c = Count(Vec::new());
    let out = run_windows(&mut c, &rows, 0.1);
    assert_eq!(out.len(), 10);
    assert_eq!(c.0, vec![100, 100, 100, 1, 0, 100, 100, 100, 100, 100]);
    assert!((out[4].t_start - 10.4).abs() < 1e-12);
    assert!(run_windows(&mut c, &[], 0.1).is_empty());
    assert!(run_windows(&mut c, &rows, f64::NAN).is_empty());
}

#[test]
fn switching_uses_one_channel_by_rate_range() {
    let text = format!(
        "{BENCH}\n[estimator.switching]\nranges = [ {{ channel = \"gyro\", below_rad_s = 1.0 }}, {{ channel = \"encoder\" }} ]\n"
    );
    // Ramp from 0.5 to 1.5 rad/s: gyro first, encoder once above 1 rad/s.
    let (rows, out) = one_run(&text, Method::Switching, 0.5, 1.0, 1.0, 5);
    for (i, w) in out.iter().enumerate() {
        let used: Vec<_> = w
            .channels
            .iter()
            .flatten()
            .filter(|c| c.status == ChannelStatus::Used)
            .collect();
        assert_eq!(used.len(), 1, "{w:?}");
        assert_eq!(used[0].weight, 1.0);
        let prev = if i == 0 {
            truth(&rows, w)
        } else {
            out[i - 1].fused.unwrap().omega
        };
        let want = if prev < 1.0 {
            Channel::Gyro
        } else {
            Channel::Encoder
        };
        assert_eq!(used[0].channel, want, "window {i} at {prev} rad/s");
    }
}

#[test]
fn method_names_round_trip() {
    for m in Method::ALL {
        assert_eq!(m.to_string().parse::<Method>(), Ok(m));
    }
    let e = "kalmann".parse::<Method>().unwrap_err();
    assert!(e.to_string().contains("kalmann") && e.to_string().contains("ml-paper"));
}

#[test]
fn bad_estimator_settings_name_their_key() {
    let bad = |extra: &str| {
        let cfg = config(&format!("{BENCH}\n{extra}"));
        match build(Method::Ml, &cfg) {
            Err(e) => e.to_string(),
            Ok(_) => panic!("accepted: {extra}"),
        }
    };
    let e = bad("[estimator]\nmethod = \"median\"");
    assert!(
        e.contains("bench.toml") && e.contains("[estimator]") && e.contains("median"),
        "{e}"
    );
    let e = bad("[estimator]\nmin_sample = 3");
    assert!(e.contains("min_sample"), "{e}");
    let e = bad("[estimator]\nmin_samples = 0");
    assert!(
        e.contains("estimator.min_samples") && e.contains("at least 1"),
        "{e}"
    );
    let e = bad("[estimator.ml]\ntolerance = -1.0");
    assert!(
        e.contains("estimator.ml.tolerance") && e.contains("-1"),
        "{e}"
    );
    let e = bad("[estimator]\ncentripetal_min_snr = nan");
    assert!(e.contains("estimator.centripetal_min_snr"), "{e}");
    let e = bad(
        "[estimator.switching]\nranges = [ { channel = \"gyro\", below_rad_s = 2.0 }, { channel = \"encoder\", below_rad_s = 1.0 } ]",
    );
    assert!(
        e.contains("estimator.switching.ranges[1].below_rad_s"),
        "{e}"
    );
    let e = bad(
        "[estimator.switching]\nranges = [ { channel = \"gyro\" }, { channel = \"encoder\" } ]",
    );
    assert!(
        e.contains("estimator.switching.ranges[0].below_rad_s"),
        "{e}"
    );
    let e = bad("[estimator.switching]\nranges = [ { channel = \"magnetometer\" } ]");
    assert!(e.contains("magnetometer"), "{e}");
    // The kalman table is kept raw.
    let cfg = config(&format!("{BENCH}\n[estimator.kalman]\nanything = 1\n"));
    let s = ratebench_estimator::EstimatorSettings::from_config(&cfg).unwrap();
    assert!(s.kalman.unwrap().contains_key("anything"));
}

/// A channel that disagrees with the rest is left out of `ml`: over one window the encoder
/// reads a rate 0.05 rad/s off (its angles drift by 0.05 rad/s × t, as a slipping coupling
/// or a burst of late time stamps would make them), the others agree with the truth. That
/// window fuses without the encoder, named as inconsistent, and the fused rate stays within
/// 3 u of the truth; no window of the clean run leaves a channel out.
#[test]
fn a_channel_inconsistent_with_the_others_is_left_out() {
    let cfg = config(BENCH);
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let clean = Sim::constant(&cfg, 1.0, 0.3).run(&mut rng, 1.2, Bias::PerRun);
    let inconsistent = |w: &WindowEstimate| {
        Channel::ALL.into_iter().find(|&c| {
            w.channel(c).is_some_and(|r| {
                matches!(&r.status, ChannelStatus::Rejected(why) if why.contains("inconsistent"))
            })
        })
    };
    let mut est = build(Method::Ml, &cfg).unwrap();
    let out = run_windows(est.as_mut(), &clean, cfg.window_s);
    assert!(
        out.iter().all(|w| inconsistent(w).is_none()),
        "a clean run left a channel out"
    );
    // Window 6 ([0.6, 0.7) s): the encoder's angles drift by 0.05 rad/s over it.
    let mut faulty = clean.clone();
    for row in faulty.iter_mut().filter(|r| (0.6..0.7).contains(&r.t)) {
        if let Some(a) = row.encoder.as_mut() {
            *a = (*a + 0.05 * (row.t - 0.6)).rem_euclid(TAU);
        }
    }
    let mut est = build(Method::Ml, &cfg).unwrap();
    let out = run_windows(est.as_mut(), &faulty, cfg.window_s);
    let w = &out[6];
    assert_eq!(inconsistent(w), Some(Channel::Encoder), "{w:?}");
    let f = w.fused.unwrap();
    let t = truth(&faulty, w);
    assert!(
        (f.omega - t).abs() < 3.0 * f.u,
        "{} vs {t} (u {})",
        f.omega,
        f.u
    );
    assert_eq!(w.channel(Channel::Encoder).unwrap().weight, 0.0);
    // The window after is consistent again (its fit starts at the faulty window's last angle,
    // which the drift left 5e-3 rad off: that one window may reject it too, none later).
    assert!(out[8..].iter().all(|w| inconsistent(w).is_none()));
}

/// Two channels that disagree beyond the gate are both left out and the window has no fused
/// rate (which one is wrong cannot be told); agreeing windows fuse as before.
#[test]
fn two_channels_that_disagree_give_no_fused_rate() {
    let (cfg, mut rows) = gyro_encoder_rows();
    // Window 2 ([0.2, 0.3) s): the encoder's angles drift by 0.01 rad/s over it.
    for r in rows.iter_mut().filter(|r| (0.2..0.3).contains(&r.t)) {
        if let Some(a) = r.encoder.as_mut() {
            *a = (*a + 0.01 * (r.t - 0.2)).rem_euclid(TAU);
        }
    }
    let mut est = build(Method::Ml, &cfg).unwrap();
    let out = run_windows(est.as_mut(), &rows, cfg.window_s);
    let rejected = |w: &WindowEstimate, c: Channel| matches!(&w.channel(c).unwrap().status, ChannelStatus::Rejected(why) if why.contains("inconsistent with the other channel"));
    let w = &out[2];
    assert!(w.fused.is_none(), "{w:?}");
    assert!(
        rejected(w, Channel::Gyro) && rejected(w, Channel::Encoder),
        "{w:?}"
    );
    for (i, w) in out.iter().enumerate().filter(|(i, _)| *i < 2 || *i > 3) {
        let f = w.fused.unwrap_or_else(|| panic!("window {i}: {w:?}"));
        assert!((f.omega - 0.5).abs() < 4.5 * f.u, "window {i}: {f:?}");
    }
}
