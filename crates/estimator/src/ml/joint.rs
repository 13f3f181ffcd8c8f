//! The joint `(θ, σ)` fit of the erf law: Newton on `(θ, ln σ)` with the law's analytic
//! derivatives, stopped when its step is a small fraction of each estimate's statistical
//! standard deviation, and the golden-section profile search in `ln σ` where Newton does not
//! end at an interior maximum.

use super::{LocationFit, MlSettings, fit_location_fixed, location_terms};
use crate::laws::ErrorLaw;

/// The joint `(θ, σ)` fit of the erf law: Newton on `(θ, ln σ)` ([`erf_joint_newton`]), and
/// the golden-section profile search ([`fit_erf_joint_golden`]) where Newton does not end at an
/// interior maximum.
pub(super) fn fit_erf_joint(
    law: &ErrorLaw,
    d: f64,
    y: &[f64],
    mean: f64,
    var: f64,
    settings: &MlSettings,
) -> LocationFit {
    let sd = var.sqrt();
    if y.len() >= 2
        && sd.is_finite()
        && sd > 0.0
        && let Some(fit) = erf_joint_newton(d, y, mean, var, settings)
    {
        return fit;
    }
    fit_erf_joint_golden(law, d, y, mean, var, settings)
}

/// Where the samples span less than `2d`, the likelihood has no maximum: the joint fit
/// refused, at once.
///
/// The erf law's density is at most `1/(2d)` (the uniform part's, reached only as `σ → 0`),
/// so `L(θ, σ) < −N·ln(2d)` everywhere, and where every sample lies within `d` of some `θ`
/// (span `< 2d`) the likelihood tends to that bound as `σ → 0`: the ML estimate of `σ` is 0,
/// on the boundary, and `θ` is any point of `[max − d, min + d]`, so no information, no
/// variance. (At `d/σ = 5` and N = 100 it is one window in about 200.) The window is refused
/// for the channel: not converged, infinite variance, `σ = 0` (the ML value), the location
/// at the centre of those maxima (the midrange), no iteration. With a span `≥ 2d`, a sample
/// leaves the support as `σ → 0` and `L → −∞`, so the maximum is interior.
fn sigma_collapses(d: f64, y: &[f64]) -> Option<LocationFit> {
    let (lo, hi) = y
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &x| {
            (a.min(x), b.max(x))
        });
    (y.len() >= 2 && hi - lo < 2.0 * d).then_some(LocationFit {
        location: 0.5 * (lo + hi),
        variance: f64::INFINITY,
        sigma: 0.0,
        iterations: 0,
        converged: false,
    })
}

/// The start of the joint fit and its search range in `ln σ`: eq. 32's `σ` (the sample
/// variance less the bias part `d²/3` of the erf law, at least a hundredth of it), and
/// `[ln(σ0/30), ln(3·sd)]`.
fn erf_joint_start(d: f64, var: f64) -> (f64, f64, f64) {
    let s0 = (var - d * d / 3.0).max(0.01 * var).sqrt();
    (s0.ln(), (s0 / 30.0).ln(), (3.0 * var.sqrt()).ln())
}

/// `(L, ∇L, ∇²L)` of `L(θ, τ) = Σ ln p(y_i − θ; σ = e^τ)` for the erf law of half-range `d`
/// (`∂/∂θ = −∂/∂e`); `None` where the law is not defined (`σ` not finite and > 0).
fn erf_joint_terms(d: f64, y: &[f64], theta: f64, tau: f64) -> Option<(f64, [f64; 2], [f64; 3])> {
    let law = crate::laws::ErfLaw::new(d, tau.exp())?;
    let (mut l, mut g_t, mut g_s, mut h_tt, mut h_ts, mut h_ss) = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
    for &v in y {
        let j = law.joint_terms(v - theta);
        l += j.ln_p;
        g_t -= j.d_e;
        g_s += j.d_t;
        h_tt += j.d_ee;
        h_ts -= j.d_et;
        h_ss += j.d_tt;
    }
    Some((l, [g_t, g_s], [h_tt, h_ts, h_ss]))
}

/// Newton on `(θ, τ = ln σ)` with the analytic derivatives of [`ErfLaw::joint_terms`], from
/// the sample mean and eq. 32's `σ`, with a backtracking line search (the step halved until
/// the likelihood rises by Armijo's rule, `ln σ` moving at most 1 a step). Where the observed
/// information is not positive definite (far from the maximum, when `d ≫ σ`), the step is
/// the location's Newton step and `±1/2` in `ln σ`, uphill.
///
/// It stops when the Newton step is below `1e-4` of each estimate's own statistical standard
/// deviation (the square roots of the diagonal of the inverse observed information; for `θ`
/// at most `1e-4 σ`, for `ln σ` at most 1e-4), and takes that step; as Newton converges
/// quadratically, what is left of the error after it is far smaller still. Where the samples
/// span less than `2d`, the refusal of [`sigma_collapses`], at once. `None` (the caller falls
/// back to the golden-section search) when the information is
/// not finite, the line search fails, the iterations run out, or the
/// maximum is within `1e-3` of the golden-section search's range in `ln σ` (which reports that
/// as not converged).
///
/// [`ErfLaw::joint_terms`]: crate::laws::ErfLaw::joint_terms
pub(super) fn erf_joint_newton(
    d: f64,
    y: &[f64],
    mean: f64,
    var: f64,
    settings: &MlSettings,
) -> Option<LocationFit> {
    const STEP_OF_SD: f64 = 1e-4;
    if let Some(refused) = sigma_collapses(d, y) {
        return Some(refused);
    }
    let (tau0, lo, hi) = erf_joint_start(d, var);
    let (mut theta, mut tau) = (mean, tau0);
    let (mut l, mut g, mut h) = erf_joint_terms(d, y, theta, tau)?;
    let mut passes = 1u32;
    for _ in 0..settings.max_iterations {
        let [h_tt, h_ts, h_ss] = h;
        let det = h_tt * h_ss - h_ts * h_ts;
        if !(h_tt < 0.0 && h_tt.is_finite() && g[0].is_finite() && g[1].is_finite()) {
            return None;
        }
        let concave = det > 0.0 && det.is_finite();
        // Newton direction −H⁻¹g, and the standard deviations from −H⁻¹. Where L is not
        // concave (σ well below the width of the uniform part, d ≫ σ), the location's own
        // Newton step (the erf law is log-concave in θ) and a step of 1/2 in ln σ uphill.
        let (mut d_theta, mut d_tau, sd_theta, sd_tau) = if concave {
            (
                -(h_ss * g[0] - h_ts * g[1]) / det,
                -(h_tt * g[1] - h_ts * g[0]) / det,
                (-h_ss / det).sqrt(),
                (-h_tt / det).sqrt(),
            )
        } else {
            (-g[0] / h_tt, 0.5 * g[1].signum(), 0.0, 0.0)
        };
        if concave
            && d_theta.abs() <= STEP_OF_SD * sd_theta.min(tau.exp())
            && d_tau.abs() <= STEP_OF_SD * sd_tau.min(1.0)
        {
            // Converged: the step is taken, the information not evaluated again (it moves by
            // about the step over the estimate's standard deviation, 1e-4 of itself).
            return finish(theta + d_theta, tau + d_tau, h, passes, lo, hi);
        }
        if d_tau.abs() > 1.0 {
            let k = 1.0 / d_tau.abs();
            d_theta *= k;
            d_tau *= k;
        }
        let slope = g[0] * d_theta + g[1] * d_tau;
        let mut t = 1.0;
        let accepted = loop {
            let (th, ta) = (theta + t * d_theta, tau + t * d_tau);
            passes += 1;
            if let Some(next) = erf_joint_terms(d, y, th, ta)
                && next.0.is_finite()
                && next.0 >= l + 1e-4 * t * slope
            {
                break Some((th, ta, next));
            }
            t *= 0.5;
            if t < 1e-10 {
                break None;
            }
        };
        let (th, ta, next) = accepted?;
        (theta, tau) = (th, ta);
        (l, g, h) = next;
    }
    None
}

/// The joint fit at `(θ, ln σ)` with the observed information `h`, if `ln σ` is inside the
/// golden-section search's range by at least 1e-3 (else `None`: the fallback reports it).
fn finish(theta: f64, tau: f64, h: [f64; 3], passes: u32, lo: f64, hi: f64) -> Option<LocationFit> {
    if !(theta.is_finite() && tau - lo >= 1e-3 && hi - tau >= 1e-3) {
        return None;
    }
    // The location's element of the inverse observed information; at the maximum it is the
    // same in (θ, σ) as in (θ, ln σ).
    let [h_tt, h_ts, h_ss] = h;
    let (a, c) = (-h_tt, -h_ss);
    let info = if c > 0.0 { a - h_ts * h_ts / c } else { a };
    let ok = info.is_finite() && info > 0.0;
    Some(LocationFit {
        location: theta,
        variance: if ok { 1.0 / info } else { f64::INFINITY },
        sigma: tau.exp(),
        iterations: passes,
        converged: ok,
    })
}

/// The golden-section profile search over `ln σ` to 1e-7, the location re-solved (warm) at
/// each `σ`: the joint fit's fallback. Where the samples span less than `2d`, the refusal of
/// [`sigma_collapses`], at once.
pub(super) fn fit_erf_joint_golden(
    law: &ErrorLaw,
    d: f64,
    y: &[f64],
    mean: f64,
    var: f64,
    settings: &MlSettings,
) -> LocationFit {
    let sd = var.sqrt();
    let not_converged = |loc: f64, sigma: f64, iterations| LocationFit {
        location: loc,
        variance: f64::INFINITY,
        sigma,
        iterations,
        converged: false,
    };
    if y.len() < 2 || sd.is_nan() || sd <= 0.0 {
        return not_converged(mean, law.sigma(), 0);
    }
    if let Some(refused) = sigma_collapses(d, y) {
        return refused;
    }
    // Eq. 32: start from the sample variance, less the bias part d²/3 of the erf law.
    let s0 = (var - d * d / 3.0).max(0.01 * var).sqrt();
    let (mut a, mut b) = ((s0 / 30.0).ln(), (3.0 * sd).ln());
    let mut theta = mean;
    let mut iterations = 0u32;
    let profile = |ln_s: f64, theta: &mut f64, it: &mut u32| -> f64 {
        let Some(l) = law.with_sigma(ln_s.exp()) else {
            return f64::NEG_INFINITY;
        };
        let f = fit_location_fixed(&l, y, *theta, settings);
        *it += f.iterations;
        *theta = f.location;
        location_terms(&l, y, f.location).0
    };
    const INV_PHI: f64 = 0.618_033_988_749_894_9;
    let (lo0, hi0) = (a, b);
    let mut c = b - INV_PHI * (b - a);
    let mut e = a + INV_PHI * (b - a);
    let mut fc = profile(c, &mut theta, &mut iterations);
    let mut fe = profile(e, &mut theta, &mut iterations);
    let mut outer = 0;
    let tol = 1e-7;
    while b - a > tol && outer < 4 * settings.max_iterations {
        outer += 1;
        if fc > fe {
            b = e;
            e = c;
            fe = fc;
            c = b - INV_PHI * (b - a);
            fc = profile(c, &mut theta, &mut iterations);
        } else {
            a = c;
            c = e;
            fc = fe;
            e = a + INV_PHI * (b - a);
            fe = profile(e, &mut theta, &mut iterations);
        }
    }
    let ln_s = 0.5 * (a + b);
    let sigma = ln_s.exp();
    let Some(l) = law.with_sigma(sigma) else {
        return not_converged(theta, sigma, iterations);
    };
    let fit = fit_location_fixed(&l, y, theta, settings);
    iterations += fit.iterations;
    let at_bound = ln_s - lo0 < 1e-3 || hi0 - ln_s < 1e-3;
    if at_bound || !fit.converged || b - a > tol {
        return not_converged(fit.location, sigma, iterations);
    }
    // The location's element of the inverse observed information in (θ, σ), with the
    // cross terms by central differences of the analytic θ-derivative and of L.
    let hs = 1e-4 * sigma;
    let term = |s: f64, th: f64| {
        law.with_sigma(s)
            .map(|l| location_terms(&l, y, th))
            .unwrap_or((f64::NAN, f64::NAN, f64::NAN))
    };
    let (l0, _, h_tt) = term(sigma, fit.location);
    let (lp, gp, _) = term(sigma + hs, fit.location);
    let (lm, gm, _) = term(sigma - hs, fit.location);
    let h_ts = (gp - gm) / (2.0 * hs);
    let h_ss = (lp - 2.0 * l0 + lm) / (hs * hs);
    let a_ = -h_tt;
    let c_ = -h_ss;
    let info = if c_ > 0.0 { a_ - h_ts * h_ts / c_ } else { a_ };
    let ok = info.is_finite() && info > 0.0;
    LocationFit {
        location: fit.location,
        variance: if ok { 1.0 / info } else { f64::INFINITY },
        sigma,
        iterations,
        converged: ok,
    }
}
