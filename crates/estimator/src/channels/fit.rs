//! The encoder fit's helpers: the least-squares rate's weights, and how far the rate's error
//! law's tails reach (the consistency gate's scale) and how much a fit's misfit widens it.

use crate::laws::ErrorLaw;
use crate::ml::PolyFit;

/// Most readings [`tail_scale`] enumerates the mixture's components over (2^7 = 128 terms
/// for two components); beyond, the rate's error is taken as Gaussian (scale 1).
pub const TAIL_MAX_READINGS: usize = 7;

/// The weights `c` of the least-squares rate of a polynomial of `degree` (1 or 2) through
/// readings at `t`: the rate, the mean over `over` of the polynomial's derivative, is
/// `Σ c_i α_i`. `None` when the fit is singular (fewer distinct times than coefficients).
pub fn slope_coefficients(t: &[f64], over: &[f64], degree: usize) -> Option<Vec<f64>> {
    let n = t.len();
    let p = degree + 1;
    if !(2..=3).contains(&p) || n < p || over.is_empty() {
        return None;
    }
    let tbar = t.iter().sum::<f64>() / n as f64;
    let h = t
        .iter()
        .map(|x| (x - tbar).abs())
        .fold(0.0, f64::max)
        .max(f64::MIN_POSITIVE);
    let row = |x: f64| {
        let s = (x - tbar) / h;
        [1.0, s, s * s]
    };
    // Normal equations M a = Xᵀα; the rate is D·a with D the mean derivative's row.
    let mut m = [[0.0; 3]; 3];
    for &x in t {
        let r = row(x);
        for i in 0..p {
            for j in 0..p {
                m[i][j] += r[i] * r[j];
            }
        }
    }
    let sbar = over.iter().map(|x| (x - tbar) / h).sum::<f64>() / over.len() as f64;
    let d = [0.0, 1.0 / h, 2.0 * sbar / h];
    // x = M⁻¹ D (M is symmetric), by Gaussian elimination with partial pivoting.
    let mut a = m;
    let mut b = d;
    for col in 0..p {
        let piv = (col..p).max_by(|&i, &j| a[i][col].abs().total_cmp(&a[j][col].abs()))?;
        if a[piv][col].abs() < 1e-12 * a[0][0].abs().max(1.0) {
            return None;
        }
        a.swap(col, piv);
        b.swap(col, piv);
        let pivot = a[col];
        for r in col + 1..p {
            let f = a[r][col] / pivot[col];
            for (v, pv) in a[r].iter_mut().zip(pivot).take(p).skip(col) {
                *v -= f * pv;
            }
            b[r] -= f * b[col];
        }
    }
    let mut x = [0.0; 3];
    for i in (0..p).rev() {
        let tail: f64 = (i + 1..p).map(|k| a[i][k] * x[k]).sum();
        x[i] = (b[i] - tail) / a[i][i];
    }
    let c: Vec<f64> = t
        .iter()
        .map(|&ti| {
            let r = row(ti);
            (0..p).map(|k| r[k] * x[k]).sum()
        })
        .collect();
    c.iter().all(|v| v.is_finite()).then_some(c)
}

/// The factor by which a consistency gate `gate` (on the squared rate difference over its
/// variance) must be raised for a rate `Σ c_i e_i` whose reading errors `e_i` follow `law`, so
/// that a sound channel is refused as rarely as a Gaussian one at `gate`: `T²/(gate·v)`, with
/// `v = Var(e)·Σc²` the rate's variance and `T` the threshold that `|Σ c_i e_i|` exceeds with
/// the Gaussian's probability at `gate`, `erfc(√(gate/2))`.
///
/// A mixture's `Σ c_i e_i` is itself a mixture of Gaussians, one per choice of component for
/// each reading (weight `Π w`, variance `Σ c_i² σ²`; the components' means, shared by every
/// reading, are left out): with the example bench's encoder (85 % at 1.2 µrad, 15 % at
/// 2.6 µrad) the difference of two readings exceeds 5 of its standard deviations 8 times as
/// often as a Gaussian does, which at a 10 ms window and a 250 Hz SYNC refused a sound encoder
/// about once every 30 s at rest. 1 for a Gaussian or erf law, for more than
/// [`TAIL_MAX_READINGS`] readings, or for a `gate` that is not positive. The others' variance,
/// which makes the difference more Gaussian, is not included: the raised gate is, if anything,
/// a little wide.
pub fn tail_scale(law: &ErrorLaw, c: &[f64], gate: f64) -> f64 {
    let ErrorLaw::Mixture(m) = law else {
        return 1.0;
    };
    let comps: Vec<(f64, f64)> = m.components().iter().map(|&(w, _, s)| (w, s * s)).collect();
    let n = c.len();
    if comps.len() < 2 || n == 0 || n > TAIL_MAX_READINGS || !(gate > 0.0 && gate.is_finite()) {
        return 1.0;
    }
    let k = comps.len();
    let mut terms = Vec::with_capacity(k.pow(n as u32));
    let mut idx = vec![0usize; n];
    loop {
        let (mut w, mut v) = (1.0, 0.0);
        for (i, &j) in idx.iter().enumerate() {
            w *= comps[j].0;
            v += c[i] * c[i] * comps[j].1;
        }
        if w > 0.0 && v > 0.0 {
            terms.push((w, v));
        }
        // The next choice of components (an odometer over the readings).
        let mut i = 0;
        while i < n {
            idx[i] += 1;
            if idx[i] < k {
                break;
            }
            idx[i] = 0;
            i += 1;
        }
        if i == n {
            break;
        }
    }
    let var: f64 = m
        .components()
        .iter()
        .map(|&(w, _, s)| w * s * s)
        .sum::<f64>()
        * c.iter().map(|x| x * x).sum::<f64>();
    gaussian_equivalent_scale(&terms, var, gate)
}

/// The factor the encoder's rate variance is widened by when the polynomial does not fit the
/// window's angles (a change of acceleration inside the window, which no cubic follows): the
/// residuals' `χ²/dof` against the law (the Birge ratio), when it exceeds what noise gives
/// (`1 + 3·√(2/dof)`, three standard deviations of the ratio); else 1. Needs 3 degrees of
/// freedom.
pub(super) fn misfit_factor(f: &PolyFit, law: &ErrorLaw, t: &[f64], alpha: &[f64]) -> f64 {
    let n = t.len().min(alpha.len());
    let dof = n.saturating_sub(f.p);
    if dof < 3 || !f.converged {
        return 1.0;
    }
    let (mean, var) = (law.mean(), law.variance());
    let chi2: f64 = (0..n)
        .map(|i| {
            let s = (t[i] - f.tbar) / f.h;
            let x = [1.0, s, s * s, s * s * s];
            let p: f64 = (0..f.p).map(|j| x[j] * f.coef[j]).sum();
            let r = alpha[i] - p - mean;
            r * r / var
        })
        .sum();
    birge_widening(chi2, dof)
}

/// [`tail_scale`] for readings whose errors follow their own laws, `laws[i]` that of the
/// reading `c[i]` weighs (each reading's law widened by its own time uncertainty): the rate's
/// error is then a mixture with one component per choice of component for each reading, of
/// weight `Π w` and variance `Σ c_i² σ²_{i,j}`, and its variance `Σ c_i²·Var(e_i)`. 1 unless
/// every law is a mixture, as [`tail_scale`].
pub fn tail_scale_each(laws: &[ErrorLaw], c: &[f64], gate: f64) -> f64 {
    let n = c.len();
    if n == 0 || n > TAIL_MAX_READINGS || laws.len() < n || !(gate > 0.0 && gate.is_finite()) {
        return 1.0;
    }
    let mut comps: Vec<Vec<(f64, f64)>> = Vec::with_capacity(n);
    for law in &laws[..n] {
        let ErrorLaw::Mixture(m) = law else {
            return 1.0;
        };
        comps.push(m.components().iter().map(|&(w, _, s)| (w, s * s)).collect());
    }
    if comps.iter().all(|k| k.len() < 2) {
        return 1.0;
    }
    let mut terms = Vec::new();
    let mut idx = vec![0usize; n];
    loop {
        let (mut w, mut v) = (1.0, 0.0);
        for (i, &j) in idx.iter().enumerate() {
            w *= comps[i][j].0;
            v += c[i] * c[i] * comps[i][j].1;
        }
        if w > 0.0 && v > 0.0 {
            terms.push((w, v));
        }
        let mut i = 0;
        while i < n {
            idx[i] += 1;
            if idx[i] < comps[i].len() {
                break;
            }
            idx[i] = 0;
            i += 1;
        }
        if i == n {
            break;
        }
    }
    let var: f64 = (0..n).map(|i| c[i] * c[i] * laws[i].variance()).sum();
    gaussian_equivalent_scale(&terms, var, gate)
}

/// The scale of [`tail_scale`] from the rate error's mixture `terms` `(weight, variance)` and
/// its variance `var`: `T²/(gate·var)` with `T` where the mixture's two-sided tail equals the
/// Gaussian's at `gate` (1 where it cannot be bracketed).
pub(super) fn gaussian_equivalent_scale(terms: &[(f64, f64)], var: f64, gate: f64) -> f64 {
    let p = statrs::function::erf::erfc((gate / 2.0).sqrt());
    let tail = |t: f64| -> f64 {
        terms
            .iter()
            .map(|&(w, v)| w * statrs::function::erf::erfc(t / (2.0 * v).sqrt()))
            .sum()
    };
    if !(var > 0.0 && var.is_finite() && p > 0.0) {
        return 1.0;
    }
    let t0 = (gate * var).sqrt();
    let (mut lo, mut hi) = (t0 / 4.0, t0 * 16.0);
    if tail(hi) > p || tail(lo) < p {
        return 1.0;
    }
    for _ in 0..60 {
        let mid = (lo * hi).sqrt();
        if tail(mid) > p {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    let t = (lo * hi).sqrt();
    t * t / (gate * var)
}

/// [`misfit_factor`] with each reading's own law, `moments(i)` the `(mean, variance)` of reading
/// `i`'s: the residuals' `χ² = Σ (r_i − μ_i)²/σ_i²`.
pub(super) fn misfit_factor_each(
    f: &PolyFit,
    t: &[f64],
    alpha: &[f64],
    moments: impl Fn(usize) -> (f64, f64),
) -> f64 {
    let n = t.len().min(alpha.len());
    let dof = n.saturating_sub(f.p);
    if dof < 3 || !f.converged {
        return 1.0;
    }
    let chi2: f64 = (0..n)
        .map(|i| {
            let s = (t[i] - f.tbar) / f.h;
            let x = [1.0, s, s * s, s * s * s];
            let p: f64 = (0..f.p).map(|j| x[j] * f.coef[j]).sum();
            let (mean, var) = moments(i);
            let r = alpha[i] - p - mean;
            r * r / var
        })
        .sum();
    birge_widening(chi2, dof)
}

/// The Birge ratio `χ²/dof` when it exceeds `1 + 3·√(2/dof)`, else 1.
pub(crate) fn birge_widening(chi2: f64, dof: usize) -> f64 {
    let ratio = chi2 / dof as f64;
    let limit = 1.0 + 3.0 * (2.0 / dof as f64).sqrt();
    if ratio.is_finite() && ratio > limit {
        ratio
    } else {
        1.0
    }
}
