//! The joint window model (issue 14): the tangential accelerometer's slope of `ε` is a prior on
//! the encoder cubic's third derivative, so that in a steady window the encoder's rate is as
//! good as a straight line's (the constant-rate bound) instead of paying for a free cubic.
//!
//! Constant 10 °/s, 1 kHz, 100-sample windows, a Gaussian encoder (σ = 1.5e-6 rad), the
//! tangential accelerometer at 3e-5 g, the gyro (°/s) at d/σ = 1, 5 and 10 with the
//! per-sample (erf) law. The bound for the encoder alone is the line fit's,
//! `σ·√(12/(N(N²−1)))/T`.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal, Uniform};
use ratebench_core::{BenchConfig, Channel, SampleRow};
use ratebench_estimator::{Method, build, windows};

const N: usize = 100;
const WINDOWS: usize = 1500;

/// `(RMS error of the encoder, its median u, RMS(z) of the encoder, RMS(z) fused)`.
fn run(d_over_sigma: f64, tangential: bool) -> (f64, f64, f64, f64) {
    let (sg, se, sa, r) = (0.02, 1.5e-6, 3e-5, 0.15);
    let mut text = format!(
        "[bench]\nradius_m = {r}\nsample_rate_hz = 1000\nwindow_s = 0.1\n\
         [channels.gyro]\nunit = \"deg/s\"\nbias_model = \"per-sample\"\n\
         bias_range = {}\nsigma = {sg}\n\
         [channels.encoder]\nsigma = {se}\n",
        d_over_sigma * sg
    );
    if tangential {
        text.push_str(&format!("[channels.tangential]\nsigma = {sa}\n"));
    }
    let cfg = BenchConfig::from_toml(&text, "bench.toml", std::path::Path::new(".")).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(d_over_sigma as u64);
    let w = 10f64.to_radians();
    let bias = Uniform::new_inclusive(-d_over_sigma * sg, d_over_sigma * sg).unwrap();
    let rows: Vec<SampleRow> = (0..N * WINDOWS)
        .map(|i| {
            let t = i as f64 * 1e-3;
            let mut z = || -> f64 { StandardNormal.sample(&mut rng) };
            let (zg, ze, za) = (z(), z(), z());
            SampleRow {
                t,
                gyro: Some(w.to_degrees() + sg * zg + bias.sample(&mut rng)),
                accel_tangential: tangential.then_some(sa * za),
                encoder: Some((w * t + se * ze).rem_euclid(std::f64::consts::TAU)),
                ..SampleRow::default()
            }
        })
        .collect();
    let mut est = build(Method::Ml, &cfg).unwrap();
    let (mut e2, mut ez2, mut fz2, mut us, mut k) = (0.0, 0.0, 0.0, Vec::new(), 0usize);
    for win in windows(&rows, cfg.window_s) {
        let e = est.estimate(win.t_start, win.t_end, &rows[win.rows]);
        let r = e.channel(Channel::Encoder).unwrap();
        let f = e.fused.unwrap();
        e2 += (r.omega - w).powi(2);
        ez2 += ((r.omega - w) / r.u).powi(2);
        fz2 += ((f.omega - w) / f.u).powi(2);
        us.push(r.u);
        k += 1;
    }
    us.sort_by(f64::total_cmp);
    let k = k as f64;
    (
        (e2 / k).sqrt(),
        us[us.len() / 2],
        (ez2 / k).sqrt(),
        (fz2 / k).sqrt(),
    )
}

#[test]
fn the_encoder_reaches_the_constant_rate_bound_with_the_tangential_prior() {
    let n = N as f64;
    let bound = 1.5e-6 * (12.0 / (n * (n * n - 1.0))).sqrt() / 1e-3;
    let mut report = Vec::new();
    for d in [1.0, 5.0, 10.0] {
        let (rms, u, ez, fz) = run(d, true);
        report.push(format!(
            "d/σ = {d}: encoder RMS {:.3}× the bound ({rms:.3e}), u {:.3}× ({u:.3e}), \
             RMS(z) encoder {ez:.3}, fused {fz:.3}",
            rms / bound,
            u / bound
        ));
        assert!(
            rms / bound < 1.1 && u / bound < 1.1,
            "{}",
            report.join("\n")
        );
        assert!((0.8..=1.2).contains(&ez), "{}", report.join("\n"));
        assert!((0.8..=1.2).contains(&fz), "{}", report.join("\n"));
    }
    // Without the tangential channel the cubic is free: √(variance ratio) about 1.8.
    let (rms, u, _, _) = run(5.0, false);
    report.push(format!(
        "no tangential: encoder RMS {:.3}×, u {:.3}× the bound",
        rms / bound,
        u / bound
    ));
    println!("bound {bound:.3e} rad/s\n{}", report.join("\n"));
    assert!(u / bound > 1.5, "{}", report.join("\n"));
}
