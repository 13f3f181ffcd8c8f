//! The fused rate's efficiency (issue 14): in steady windows, `ml`'s fused rate against the
//! Cramér–Rao bound of the window's gyro, encoder and centripetal samples under a constant-rate
//! model, at gyro d/σ = 1, 5 and 10.
//!
//! Constant 10 °/s, 1 kHz, 100-sample windows, i.i.d. errors: the gyro with the per-sample
//! (erf) law, a Gaussian encoder, a Gaussian centripetal accelerometer, and the tangential
//! accelerometer (its slope is the encoder's prior, `joint.rs`). The bound is computed here,
//! independently of the estimator: the gyro's Fisher information for the location of the erf
//! density `f(x) = [Φ((x+d)/σ) − Φ((x−d)/σ)]/(2d)` by quadrature, the encoder's from the line
//! fit `σ_e·√(12/(N(N²−1)))/T`, and the centripetal's from `a = ω²r/g`:
//! `N·(2ωr/(g·σ_c))²`: the window's own information `I_w = I_g + I_e + I_c`.
//!
//! The tangential channel adds what the earlier windows knew: it is the previous window's fused
//! rate plus the integral of `ε` (variance `D = (g·σ_a/r)²·T²·Σ K²`, `K` the triangle over the
//! two windows, `Σ K² ≈ 2N/3`). In the steady state the fused variance `V` then solves
//! `1/V = I_w + 1/(V + D)`. That recursion leaves out the correlation of consecutive integrals
//! (they share a window's samples), so it is close to, not exactly, the bound; with these
//! sensors it is 4.5 % below `1/√I_w`. The test asks the fused RMS and u to lie within
//! [0.9, 1.1] of it: below 0.9 the bound would be wrong, above 1.1 the estimator inefficient.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal, Uniform};
use ratebench_core::{BenchConfig, SampleRow};
use ratebench_estimator::{Method, build, windows};

const N: usize = 100;
const WINDOWS: usize = 1500;
const G: f64 = 9.80665;
/// Gyro σ (°/s), encoder σ (rad), centripetal and tangential σ (g), radius (m).
const SG: f64 = 0.003;
const SE: f64 = 1.5e-6;
const SC: f64 = 3e-5;
const SA: f64 = 3e-5;
const R: f64 = 0.15;

/// The Fisher information of one sample of the erf law (uniform ±`d` plus Gaussian `σ`) about
/// its location, by the trapezoid rule over ±(d + 10σ).
fn erf_law_information(d: f64, sigma: f64) -> f64 {
    let phi = |x: f64| (-0.5 * x * x).exp() / (2.0 * std::f64::consts::PI).sqrt();
    let cdf = |x: f64| 0.5 * statrs::function::erf::erfc(-x / std::f64::consts::SQRT_2);
    let span = d + 10.0 * sigma;
    let steps = 200_000;
    let h = 2.0 * span / steps as f64;
    (0..=steps)
        .map(|i| {
            let x = -span + i as f64 * h;
            let f = (cdf((x + d) / sigma) - cdf((x - d) / sigma)) / (2.0 * d);
            let df = (phi((x + d) / sigma) - phi((x - d) / sigma)) / (2.0 * d * sigma);
            let w = if i == 0 || i == steps { 0.5 } else { 1.0 };
            if f > 1e-300 { w * df * df / f * h } else { 0.0 }
        })
        .sum()
}

/// The bound (rad/s) at gyro `d/σ` of the window's own samples, and with the tangential
/// channel's carried rate (see the module docs).
fn bound(d_over_sigma: f64) -> (f64, f64) {
    let w = 10f64.to_radians();
    let n = N as f64;
    let t = 1e-3;
    // The gyro reads °/s: its information about ω in rad/s is (180/π)² times that in °/s.
    let gyro =
        n * erf_law_information(d_over_sigma * SG, SG) * (180.0 / std::f64::consts::PI).powi(2);
    let enc_bound = SE * (12.0 / (n * (n * n - 1.0))).sqrt() / t;
    let centripetal = n * (2.0 * w * R / (G * SC)).powi(2);
    let own = gyro + enc_bound.powi(-2) + centripetal;
    let k2: f64 = (0..2 * N)
        .map(|i| {
            let x = (i as f64 + 0.5) / n;
            if x < 1.0 { x * x } else { (2.0 - x).powi(2) }
        })
        .sum();
    let d = (G * SA / R).powi(2) * t * t * k2;
    // 1/V = own + 1/(V + d), by fixed-point iteration from V = 1/own.
    let mut v = 1.0 / own;
    for _ in 0..200 {
        v = 1.0 / (own + 1.0 / (v + d));
    }
    (1.0 / own.sqrt(), v.sqrt())
}

/// `(RMS error of the fused rate, its median u, RMS(z))` at gyro `d/σ`.
fn run(d_over_sigma: f64) -> (f64, f64, f64) {
    let text = format!(
        "[bench]\nradius_m = {R}\nsample_rate_hz = 1000\nwindow_s = 0.1\ng_m_s2 = {G}\n\
         [channels.gyro]\nunit = \"deg/s\"\nbias_model = \"per-sample\"\n\
         bias_range = {}\nsigma = {SG}\n\
         [channels.encoder]\nsigma = {SE}\n\
         [channels.tangential]\nsigma = {SA}\n\
         [channels.centripetal]\nsigma = {SC}\n",
        d_over_sigma * SG
    );
    let cfg = BenchConfig::from_toml(&text, "bench.toml", std::path::Path::new(".")).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(100 + d_over_sigma as u64);
    let w = 10f64.to_radians();
    let bias = Uniform::new_inclusive(-d_over_sigma * SG, d_over_sigma * SG).unwrap();
    let rows: Vec<SampleRow> = (0..N * WINDOWS)
        .map(|i| {
            let t = i as f64 * 1e-3;
            let mut z = || -> f64 { StandardNormal.sample(&mut rng) };
            let (zg, ze, za, zc) = (z(), z(), z(), z());
            SampleRow {
                t,
                gyro: Some(w.to_degrees() + SG * zg + bias.sample(&mut rng)),
                accel_tangential: Some(SA * za),
                accel_centripetal: Some(w * w * R / G + SC * zc),
                encoder: Some((w * t + SE * ze).rem_euclid(std::f64::consts::TAU)),
                ..SampleRow::default()
            }
        })
        .collect();
    let mut est = build(Method::Ml, &cfg).unwrap();
    let (mut e2, mut z2, mut us, mut k) = (0.0, 0.0, Vec::new(), 0usize);
    for win in windows(&rows, cfg.window_s) {
        let e = est.estimate(win.t_start, win.t_end, &rows[win.rows]);
        let f = e.fused.expect("a fused rate in every steady window");
        e2 += (f.omega - w).powi(2);
        z2 += ((f.omega - w) / f.u).powi(2);
        us.push(f.u);
        k += 1;
    }
    us.sort_by(f64::total_cmp);
    let k = k as f64;
    ((e2 / k).sqrt(), us[us.len() / 2], (z2 / k).sqrt())
}

#[test]
fn the_fused_rate_comes_within_1_1_of_the_cramer_rao_bound() {
    let mut report = Vec::new();
    let mut failed = false;
    for d in [1.0, 5.0, 10.0] {
        let (own, b) = bound(d);
        let (rms, u, z) = run(d);
        report.push(format!(
            "d/σ = {d:>4}: bound {b:.3e} rad/s (window alone {own:.3e}), fused RMS {rms:.3e} \
             ({:.3}×), median u {u:.3e} ({:.3}×), RMS(z) {z:.3}",
            rms / b,
            u / b
        ));
        // 1500 windows: the RMS's own relative sd is about 1/√3000 ≈ 1.8 %.
        let within = |r: f64| (0.9..=1.1).contains(&r);
        failed |= !within(rms / b) || !within(u / b) || !(0.8..=1.2).contains(&z);
    }
    println!("{}", report.join("\n"));
    assert!(!failed, "{}", report.join("\n"));
}

#[test]
fn the_erf_law_information_has_its_known_limits() {
    // d → 0: a Gaussian, information 1/σ².
    let gauss = erf_law_information(1e-6, 1.0);
    assert!((gauss - 1.0).abs() < 1e-3, "{gauss}");
    // Any other density has more information than the Gaussian of its variance (σ² + d²/3),
    // by the Cramér–Rao inequality; with d ≫ σ the uniform's sharp edges carry much more.
    let wide = erf_law_information(10.0, 1.0);
    assert!(wide > 1.0 / (1.0 + 100.0 / 3.0), "{wide}");
}
