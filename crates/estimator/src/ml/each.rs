//! The polynomial fit with each sample's own error law (`fit_poly_per_sample`), and with one
//! law widened per sample from a flat table of components (`fit_poly_widened`).

// Small dense matrices (at most 4×4) read better indexed than iterated.
#![allow(clippy::needless_range_loop)]

use std::cell::RefCell;

use super::{
    CubicPrior, Laws, MlSettings, PolyDesign, PolyFit, chol_inverse, chol_solve, newton_poly,
};
use crate::laws::ErrorLaw;

/// [`fit_poly_with_prior`](super::fit_poly_with_prior) with each sample's own error law, `laws[i]` that of `y[i]` (sigma
/// known; at least `degree + 1` points and as many laws): the ML fit with the likelihood
/// `Σ ln p_i(y_i − P(t_i))`. Where every law is Gaussian this is weighted least squares
/// (weights `1/σ_i²`, one step); otherwise Newton from the weighted least-squares start (the
/// weights the laws' `1/variance`), Fisher scoring with those weights where the observed
/// information is not positive definite. A law whose variance is not finite and positive
/// makes the fit fail (not converged).
pub fn fit_poly_per_sample(
    laws: &[ErrorLaw],
    t: &[f64],
    y: &[f64],
    degree: usize,
    settings: &MlSettings,
    prior: Option<CubicPrior>,
) -> PolyFit {
    let n = t.len().min(y.len()).min(laws.len());
    let moments: Vec<(f64, f64)> = laws[..n].iter().map(|l| (l.mean(), l.variance())).collect();
    let gaussian = laws[..n].iter().all(|l| matches!(l, ErrorLaw::Gaussian(_)));
    let laws = Laws::Each(&laws[..n]);
    fit_poly_each(laws, &moments, gaussian, t, y, degree, settings, prior)
}

/// A flat table of mixture components, `(ln w − ln σ − ln √(2π), μ, 1/σ²)` each, and the
/// samples' `(mean, variance)`.
type WidenedTable = (Vec<(f64, f64, f64)>, Vec<(f64, f64)>);

thread_local! {
    /// The flat component table and the moments of [`fit_poly_widened`], kept across calls
    /// (windows) so that a fit allocates nothing once they have grown.
    static WIDENED: RefCell<WidenedTable> =
        const { RefCell::new((Vec::new(), Vec::new())) };
}

/// [`fit_poly_per_sample`] with sample `i`'s law `law` widened by `extra[i]`
/// ([`ErrorLaw::widened`]; 0 leaves it as it is): the same fit, without building a law per
/// sample. A mixture's widened components go into one flat table reused across calls; other
/// laws are widened one by one. An `extra` that is negative or not finite makes the fit
/// fail (not converged), as a law of no finite variance does in [`fit_poly_per_sample`].
pub fn fit_poly_widened(
    law: &ErrorLaw,
    extra: &[f64],
    t: &[f64],
    y: &[f64],
    degree: usize,
    settings: &MlSettings,
    prior: Option<CubicPrior>,
) -> PolyFit {
    let n = t.len().min(y.len()).min(extra.len());
    let bad = extra[..n].iter().any(|&x| !(x.is_finite() && x >= 0.0));
    let ErrorLaw::Mixture(m) = law else {
        let laws: Option<Vec<ErrorLaw>> = extra[..n]
            .iter()
            .map(|&x| {
                if x == 0.0 {
                    Some(law.clone())
                } else {
                    law.widened(x)
                }
            })
            .collect();
        return match laws {
            Some(laws) => fit_poly_per_sample(&laws, t, y, degree, settings, prior),
            None => fit_poly_per_sample(&[], t, y, degree, settings, prior),
        };
    };
    if bad {
        return fit_poly_per_sample(&[], t, y, degree, settings, prior);
    }
    let k = m.components().len();
    WIDENED.with_borrow_mut(|(parts, moments)| {
        parts.clear();
        moments.clear();
        for &x in &extra[..n] {
            moments.push(m.push_widened(x, parts));
        }
        let laws = Laws::Flat { parts, k };
        fit_poly_each(laws, moments, false, t, y, degree, settings, prior)
    })
}

/// The fit of [`fit_poly_per_sample`] with the samples' laws `laws` (as many as `moments`),
/// `moments[i]` the `(mean, variance)` of sample `i`'s law, `gaussian` whether every law is
/// Gaussian.
#[allow(clippy::too_many_arguments)]
fn fit_poly_each(
    laws: Laws<'_>,
    moments: &[(f64, f64)],
    gaussian: bool,
    t: &[f64],
    y: &[f64],
    degree: usize,
    settings: &MlSettings,
    prior: Option<CubicPrior>,
) -> PolyFit {
    let n = t.len().min(y.len()).min(moments.len());
    let weights_ok = moments[..n].iter().all(|&(_, v)| v.is_finite() && v > 0.0);
    let enough = |p: usize| n >= p && weights_ok;
    let (mut fit, d) = PolyDesign::start(t, y, n, degree, enough, prior, laws);
    let Some(d) = d else {
        return fit;
    };
    let (p, prior) = (d.p, d.prior);
    // X'WX and the weighted least-squares start, each sample less its law's mean.
    let (mut xtx, mut xty) = ([[0.0; 4]; 4], [0.0; 4]);
    for i in 0..n {
        let x = d.row(i);
        let (mean, var) = moments[i];
        let w = 1.0 / var;
        let yi = y[i] - mean;
        for a in 0..p {
            xty[a] += w * x[a] * yi;
            for b in 0..p {
                xtx[a][b] += w * x[a] * x[b];
            }
        }
    }
    if let Some((mean, precision)) = prior {
        xtx[3][3] += precision;
        xty[3] += precision * mean;
    }
    let Some(beta) = chol_solve(&xtx, p, &xty) else {
        return fit;
    };
    if gaussian {
        if let Some(inv) = chol_inverse(&xtx, p) {
            fit.cov = inv;
            fit.converged = true;
        }
        fit.coef = beta;
        fit.iterations = 1;
        return fit;
    }
    // The tolerance is relative to the most precise sample's spread.
    let scale = moments[..n]
        .iter()
        .map(|&(_, v)| v.sqrt())
        .fold(f64::INFINITY, f64::min);
    newton_poly(&d, &xtx, 1.0, scale, beta, settings, fit)
}
