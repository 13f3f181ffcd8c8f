//! Error laws and the per-channel ML solvers: normalisation, limits, tail accuracy, Fisher
//! information against method.md's table, and the efficiency of the ML estimate by Monte Carlo.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use ratebench_estimator::laws::ErrorLaw;
use ratebench_estimator::ml::{MlSettings, fit_line, fit_location};

const LN_SQRT_2PI: f64 = 0.918_938_533_204_672_8;

/// ln Q(x) for large x by the asymptotic series (accurate to ~1e-14 for x > 30).
fn ln_q_asymptotic(x: f64) -> f64 {
    let y = 1.0 / (x * x);
    let series = 1.0 - y + 3.0 * y * y - 15.0 * y * y * y + 105.0 * y * y * y * y;
    -0.5 * x * x - x.ln() - LN_SQRT_2PI + series.ln()
}

#[test]
fn erf_law_integrates_to_one() {
    for ratio in [0.01, 1.0, 10.0, 100.0] {
        let law = ErrorLaw::erf(ratio, 1.0).unwrap();
        let total = law.quadrature(200_000, |_, lp, _| lp.exp());
        assert!((total - 1.0).abs() < 1e-8, "d/σ = {ratio}: ∫p = {total}");
        let var = law.quadrature(200_000, |e, lp, _| e * e * lp.exp());
        assert!(
            (var / law.variance() - 1.0).abs() < 1e-7,
            "d/σ = {ratio}: variance {var} vs {}",
            law.variance()
        );
    }
}

#[test]
fn erf_law_tends_to_gaussian_and_uniform() {
    // d/σ → 0: the Gaussian's density.
    let narrow = ErrorLaw::erf(0.01, 1.0).unwrap();
    let gauss = ErrorLaw::gaussian(1.0).unwrap();
    for e in [0.0, 0.5, 1.0, 2.0, 4.0] {
        let (a, b) = (narrow.pdf(e), gauss.pdf(e));
        assert!((a / b - 1.0).abs() < 1e-3, "e = {e}: {a} vs {b}");
    }
    // d/σ → ∞: uniform on [-d, d].
    let d = 100.0;
    let wide = ErrorLaw::erf(d, 1.0).unwrap();
    for e in [0.0, 50.0, -90.0, 95.0] {
        assert!((wide.pdf(e) * 2.0 * d - 1.0).abs() < 1e-6, "e = {e}");
    }
    assert!((wide.pdf(d) * 2.0 * d - 0.5).abs() < 1e-12);
    assert!(wide.pdf(d + 10.0) * 2.0 * d < 1e-20);
}

#[test]
fn erf_law_log_density_is_finite_and_accurate_far_out() {
    for (d, e) in [
        (1.0f64, 50.0f64),
        (10.0, 50.0),
        (0.01, 50.0),
        (1.0, -50.0),
        (5.0, 300.0),
    ] {
        let law = ErrorLaw::erf(d, 1.0).unwrap();
        let a = e.abs();
        let (l, u) = (a - d, a + d);
        let lql = ln_q_asymptotic(l);
        let lqu = ln_q_asymptotic(u);
        let reference = lql + (-(lqu - lql).exp_m1()).ln() - (2.0 * d).ln();
        let got = law.ln_pdf(e);
        assert!(got.is_finite(), "d = {d}, e = {e}");
        assert!(
            (got - reference).abs() < 1e-10 * reference.abs(),
            "d = {d}, e = {e}: {got} vs {reference}"
        );
    }
    // The plain difference of erf would give ln 0 = −inf here.
    let far = ErrorLaw::erf(1.0, 1.0).unwrap().ln_pdf(50.0);
    assert!(far < -1150.0 && far > -1300.0, "{far}");
}

#[test]
fn derivatives_match_finite_differences() {
    let laws = [
        ErrorLaw::gaussian(0.7).unwrap(),
        ErrorLaw::erf(0.01, 1.0).unwrap(),
        ErrorLaw::erf(2.0, 0.5).unwrap(),
        ErrorLaw::erf(10.0, 1.0).unwrap(),
        ErrorLaw::mixture(&[(0.7, 0.0, 1.0), (0.3, 0.5, 3.0)]).unwrap(),
    ];
    for law in &laws {
        for e in [-40.0, -7.0, -1.3, 0.0, 0.2, 2.5, 11.0, 45.0] {
            let h = 1e-5;
            let (_, s, c) = law.eval(e);
            let fd_s = (law.ln_pdf(e + h) - law.ln_pdf(e - h)) / (2.0 * h);
            let fd_c = (law.score(e + h) - law.score(e - h)) / (2.0 * h);
            let tol = |x: f64| 1e-5 * (1.0 + x.abs());
            let (ds, dc) = law.derivs(e);
            assert!(
                (ds - s).abs() <= 1e-9 * (1.0 + s.abs()),
                "{law:?} e = {e}: {ds} vs {s}"
            );
            assert!(
                (dc - c).abs() <= 1e-7 * (1.0 + c.abs()),
                "{law:?} e = {e}: {dc} vs {c}"
            );
            assert!(
                (s - fd_s).abs() < tol(s),
                "{law:?} e = {e}: score {s} vs {fd_s}"
            );
            assert!(
                (c - fd_c).abs() < tol(c),
                "{law:?} e = {e}: curvature {c} vs {fd_c}"
            );
        }
    }
}

#[test]
fn fisher_information_matches_method_table() {
    // method.md: 1/J in units of σ² for d/σ = 1, 2, 3, 5, 10.
    for (ratio, inv_j) in [
        (1.0, 1.332),
        (2.0, 2.228),
        (3.0, 3.32),
        (5.0, 5.54),
        (10.0, 11.07),
    ] {
        let law = ErrorLaw::erf(ratio, 1.0).unwrap();
        let j = law.fisher_information(100_000);
        let got = 1.0 / j;
        assert!(
            (got / inv_j - 1.0).abs() < 0.01,
            "d/σ = {ratio}: 1/J = {got}, table {inv_j}"
        );
        // The bounds of method.md: 1/(σ² + d²/3) ≤ J ≤ 1/σ².
        assert!(j <= 1.0 + 1e-9 && j >= 1.0 / law.variance() - 1e-9);
    }
    // Large d/σ: 1/J ≈ 1.107·d·σ.
    let j = ErrorLaw::erf(100.0, 1.0)
        .unwrap()
        .fisher_information(400_000);
    assert!(((1.0 / j) / 110.7 - 1.0).abs() < 0.02, "{}", 1.0 / j);
}

#[test]
fn mixture_is_normalised_and_samples_its_moments() {
    let law = ErrorLaw::mixture(&[(0.6, -1.0, 0.5), (0.4, 2.0, 2.0)]).unwrap();
    let total = law.quadrature(100_000, |_, lp, _| lp.exp());
    assert!((total - 1.0).abs() < 1e-9, "{total}");
    assert!((law.mean() - 0.2).abs() < 1e-12);
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let n = 200_000;
    let xs: Vec<f64> = (0..n).map(|_| law.sample(&mut rng)).collect();
    let m = xs.iter().sum::<f64>() / n as f64;
    let v = xs.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / n as f64;
    let sd_m = (law.variance() / n as f64).sqrt();
    assert!((m - law.mean()).abs() < 4.0 * sd_m, "{m}");
    assert!(
        (v / law.variance() - 1.0).abs() < 0.02,
        "{v} vs {}",
        law.variance()
    );
    // Far out it stays finite (log-sum-exp).
    assert!(law.ln_pdf(1e4).is_finite());
    // Invalid mixtures are refused.
    assert!(ErrorLaw::mixture(&[]).is_none());
    assert!(ErrorLaw::mixture(&[(1.0, 0.0, -1.0)]).is_none());
    assert!(ErrorLaw::erf(-1.0, 1.0).is_none());
}

/// ≥ 2000 windows of N = 100 i.i.d. erf-law samples at d/σ = 5: the ML estimate's variance is
/// within 10 % of the Cramér–Rao bound 1/(N·J) and below the sample mean's by about the ratio
/// (σ² + d²/3)·J.
#[test]
fn ml_is_efficient_at_d_over_sigma_5() {
    let (d, sigma, n, windows) = (5.0, 1.0, 100, 2000);
    let law = ErrorLaw::erf(d, sigma).unwrap();
    let j = law.fisher_information(100_000);
    let mut rng = ChaCha8Rng::seed_from_u64(2019);
    let settings = MlSettings::default();
    let truth = 0.3;
    let (mut s_ml, mut s_mean, mut s_norm) = (0.0, 0.0, 0.0);
    let mut y = vec![0.0; n];
    for _ in 0..windows {
        for v in y.iter_mut() {
            *v = truth + law.sample(&mut rng);
        }
        let fit = fit_location(&law, &y, false, &settings);
        assert!(fit.converged, "{fit:?}");
        let mean = y.iter().sum::<f64>() / n as f64;
        s_ml += (fit.location - truth).powi(2);
        s_mean += (mean - truth).powi(2);
        s_norm += (fit.location - truth).powi(2) / fit.variance;
    }
    let var_ml = s_ml / windows as f64;
    let var_mean = s_mean / windows as f64;
    let crb = 1.0 / (n as f64 * j);
    assert!(
        (var_ml / crb - 1.0).abs() < 0.10,
        "var(ML) = {var_ml}, 1/(NJ) = {crb}"
    );
    let ratio = var_mean / var_ml;
    let expected = law.variance() * j; // 9.33/5.54 = 1.68
    assert!(
        (ratio / expected - 1.0).abs() < 0.15,
        "var(mean)/var(ML) = {ratio}, table ratio {expected}"
    );
    // The observed information gives honest per-window variances.
    let rms = (s_norm / windows as f64).sqrt();
    assert!((0.9..1.1).contains(&rms), "RMS normalised error {rms}");
}

#[test]
fn joint_sigma_is_recovered_for_the_erf_law() {
    let law = ErrorLaw::erf(2.0, 0.5).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let y: Vec<f64> = (0..4000).map(|_| -1.0 + law.sample(&mut rng)).collect();
    // Start from a wrong sigma: the solver estimates it.
    let start = ErrorLaw::erf(2.0, 3.0).unwrap();
    let fit = fit_location(&start, &y, true, &MlSettings::default());
    assert!(fit.converged, "{fit:?}");
    assert!((fit.sigma / 0.5 - 1.0).abs() < 0.1, "{fit:?}");
    assert!(
        (fit.location + 1.0).abs() < 4.0 * fit.variance.sqrt(),
        "{fit:?}"
    );
    // Gaussian closed form with sigma estimated.
    let g = ErrorLaw::gaussian(1.0).unwrap();
    let fit = fit_location(&g, &[1.0, 2.0, 3.0], true, &MlSettings::default());
    assert_eq!(fit.location, 2.0);
    assert!((fit.variance - 1.0 / 3.0).abs() < 1e-12);
    assert!(!fit_location(&g, &[], false, &MlSettings::default()).converged);
}

#[test]
fn line_fit_with_mixture_errors_is_unbiased_and_honest() {
    let law = ErrorLaw::mixture(&[(0.8, 0.0, 1.0), (0.2, 0.0, 5.0)]).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let t: Vec<f64> = (0..100).map(|i| i as f64 * 1e-3).collect();
    let settings = MlSettings::default();
    let (mut s_norm, mut s_err, mut s_ls) = (0.0, 0.0, 0.0);
    let windows = 400;
    let gauss = ErrorLaw::gaussian(law.variance().sqrt()).unwrap();
    for _ in 0..windows {
        let y: Vec<f64> = t
            .iter()
            .map(|t| 3.0 + 250.0 * t + law.sample(&mut rng))
            .collect();
        let f = fit_line(&law, &t, &y, false, &settings);
        assert!(f.converged, "{f:?}");
        s_norm += (f.slope - 250.0).powi(2) / f.slope_variance;
        s_err += (f.slope - 250.0).powi(2);
        let ls = fit_line(&gauss, &t, &y, false, &settings);
        s_ls += (ls.slope - 250.0).powi(2);
    }
    let rms = (s_norm / windows as f64).sqrt();
    assert!(
        (0.88..1.12).contains(&rms),
        "RMS normalised slope error {rms}"
    );
    // ML beats least squares on heavy-tailed errors.
    assert!(s_err < 0.8 * s_ls, "ML {s_err} vs LS {s_ls}");
}

/// What the line fit returns is the maximum to its tolerance: the full Newton step from it,
/// computed here from the law's own derivatives, is within `tolerance·σ` in the intercept and
/// in the slope times the largest `|t − t̄|`. Encoder-like windows (a mixture of 2e-5 and
/// 8e-5 rad, 100 and 1000 readings): near the maximum a Newton step changes the
/// log-likelihood by less than its rounding, and a line search that halves such a step on
/// noise, then takes the halved step below the tolerance for convergence, stops up to hundreds
/// of tolerances short.
#[test]
fn the_line_fit_ends_within_its_tolerance_of_the_maximum() {
    use rand::Rng;
    let law = ErrorLaw::mixture(&[(0.8, 0.0, 2e-5), (0.2, 1e-6, 8e-5)]).unwrap();
    let settings = MlSettings::default();
    let scale = law.variance().sqrt();
    let (mut worst, mut fits) = (0.0f64, 0usize);
    for n in [100usize, 1000] {
        let mut rng = ChaCha8Rng::seed_from_u64(n as u64);
        let t: Vec<f64> = (0..n).map(|i| 3.0 + i as f64 * 1e-3).collect();
        for _ in 0..100 {
            let rate: f64 = rng.random_range(0.1..2.0);
            let y: Vec<f64> = t
                .iter()
                .map(|t| 0.2 + rate * (t - 3.0) + law.sample(&mut rng))
                .collect();
            let f = fit_line(&law, &t, &y, false, &settings);
            assert!(f.converged, "n {n}: {f:?}");
            // The gradient and −Hessian at the result, and the full Newton step from it.
            let tbar = t.iter().sum::<f64>() / n as f64;
            let (mut ga, mut gb, mut haa, mut hab, mut hbb) = (0.0, 0.0, 0.0, 0.0, 0.0);
            for (&ti, &yi) in t.iter().zip(&y) {
                let tau = ti - tbar;
                let (_, s, c) = law.eval(yi - f.intercept - f.slope * tau);
                ga -= s;
                gb -= s * tau;
                haa -= c;
                hab -= c * tau;
                hbb -= c * tau * tau;
            }
            let det = haa * hbb - hab * hab;
            assert!(haa > 0.0 && det > 0.0, "n {n}: not at a maximum: {f:?}");
            let da = (hbb * ga - hab * gb) / det;
            let db = (haa * gb - hab * ga) / det;
            let tmax = t.iter().map(|&ti| (ti - tbar).abs()).fold(0.0, f64::max);
            let r = da.abs().max(db.abs() * tmax) / (settings.tolerance * scale);
            worst = worst.max(r);
            fits += 1;
            assert!(r <= 1.0, "n {n}: full Newton step {r:.1} tolerances: {f:?}");
        }
    }
    println!("{fits} line fits: largest full Newton step at the result {worst:.2e} tolerances");
}
