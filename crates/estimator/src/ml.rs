//! Maximum-likelihood fits over one window (eq. 29–37): a location with the noise sigma fixed or
//! estimated jointly, and a straight line (the encoder's angle against time).
//!
//! Solvers:
//! - Gaussian: closed form (mean, or least squares).
//! - Location, sigma fixed: safeguarded Newton on the score. The score of a log-concave law
//!   (Gaussian, erf law) decreases, so the root is kept in a bracket and a Newton step that
//!   leaves it, or a non-negative curvature, falls back to bisection; a mixture is not
//!   log-concave, and the same scheme converges to a local maximum next to the start.
//! - Location and sigma (erf law, in `ml/joint.rs`): Newton on `(θ, ln σ)` with the law's analytic
//!   derivatives from eq. 32's start; where it does not end at an interior maximum, the profile
//!   likelihood in `ln σ` by golden-section search, the location re-solved (warm) at each `σ`;
//!   a maximum on the search's bound is reported as not converged.
//! - Line (mixture errors): Newton on `(intercept, slope)` with backtracking, falling back to
//!   Fisher scoring where the observed information is not positive definite.
//!
//! The variance of each estimate is the inverse of the observed information at the maximum
//! (for the joint fit, the location's element of the inverse 2×2 information).

// Small dense matrices (at most 4×4) read better indexed than iterated.
#![allow(clippy::needless_range_loop)]

use crate::laws::{ErrorLaw, mixture_eval};

mod each;
mod joint;

pub use each::{fit_poly_per_sample, fit_poly_widened};

use joint::fit_erf_joint;
#[cfg(test)]
use joint::{erf_joint_newton, fit_erf_joint_golden};

/// Solver settings (`[estimator.ml]`).
#[derive(Debug, Clone, Copy, PartialEq, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MlSettings {
    /// Newton / search iteration limit (>= 1).
    pub max_iterations: u32,
    /// Convergence tolerance, relative to the law's standard deviation (0 < tol < 0.1).
    pub tolerance: f64,
}

impl Default for MlSettings {
    fn default() -> Self {
        MlSettings {
            max_iterations: 60,
            tolerance: 1e-9,
        }
    }
}

/// A fitted location.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LocationFit {
    /// The location estimate (channel unit).
    pub location: f64,
    /// Variance of the estimate from the observed information (channel unit²).
    pub variance: f64,
    /// The noise sigma used (fixed) or estimated.
    pub sigma: f64,
    /// Iterations (0 for a closed form).
    pub iterations: u32,
    /// Whether the solver converged.
    pub converged: bool,
}

/// A fitted line `y = a + b·(t − t̄)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LineFit {
    /// The slope `b`.
    pub slope: f64,
    /// Variance of the slope from the observed information.
    pub slope_variance: f64,
    /// The value at `t̄`.
    pub intercept: f64,
    /// The noise sigma used or estimated (a mixture's standard deviation).
    pub sigma: f64,
    /// Iterations (0 for a closed form).
    pub iterations: u32,
    /// Whether the solver converged.
    pub converged: bool,
}

fn mean_var(y: &[f64]) -> (f64, f64) {
    let n = y.len() as f64;
    let m = y.iter().sum::<f64>() / n;
    let v = y.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / n;
    (m, v)
}

/// `(dL/dθ, d²L/dθ²)` of `Σ ln p(y_i − θ)`.
fn location_derivs(law: &ErrorLaw, y: &[f64], theta: f64) -> (f64, f64) {
    let (mut g, mut h) = (0.0, 0.0);
    for &v in y {
        let (s, c) = law.derivs(v - theta);
        g -= s;
        h += c;
    }
    (g, h)
}

/// `(L, dL/dθ, d²L/dθ²)` of `Σ ln p(y_i − θ)`.
fn location_terms(law: &ErrorLaw, y: &[f64], theta: f64) -> (f64, f64, f64) {
    let (mut l, mut g, mut h) = (0.0, 0.0, 0.0);
    for &v in y {
        let (lp, s, c) = law.eval(v - theta);
        l += lp;
        g -= s;
        h += c;
    }
    (l, g, h)
}

/// Fits the location of `law` to `y` (at least one sample). With `estimate_sigma`, the noise
/// sigma is estimated jointly (Gaussian: closed form; erf law: profile search; a mixture keeps
/// its components). The Gaussian's variance with sigma estimated uses the unbiased `n − 1`.
pub fn fit_location(
    law: &ErrorLaw,
    y: &[f64],
    estimate_sigma: bool,
    settings: &MlSettings,
) -> LocationFit {
    let n = y.len();
    if n == 0 {
        return LocationFit {
            location: 0.0,
            variance: f64::INFINITY,
            sigma: law.sigma(),
            iterations: 0,
            converged: false,
        };
    }
    let (m, v) = mean_var(y);
    match law {
        ErrorLaw::Gaussian(g) => {
            let s2 = if estimate_sigma {
                if n < 2 {
                    f64::INFINITY
                } else {
                    v * n as f64 / (n as f64 - 1.0)
                }
            } else {
                g.sigma * g.sigma
            };
            LocationFit {
                location: m,
                variance: s2 / n as f64,
                sigma: s2.sqrt(),
                iterations: 0,
                converged: s2.is_finite(),
            }
        }
        ErrorLaw::Erf(l) if estimate_sigma => fit_erf_joint(law, l.d(), y, m, v, settings),
        _ => fit_location_fixed(law, y, m - law.mean(), settings),
    }
}

fn fit_location_fixed(law: &ErrorLaw, y: &[f64], start: f64, settings: &MlSettings) -> LocationFit {
    let scale = law.variance().sqrt();
    let tol = settings.tolerance * scale;
    let (ymin, ymax) = y
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &x| {
            (a.min(x), b.max(x))
        });
    let mean = law.mean();
    let spread = law.support_half_width();
    let mut lo = ymin - mean - spread;
    let mut hi = ymax - mean + spread;
    let mut theta = start.clamp(lo, hi);
    let mut iterations = 0;
    let mut converged = false;
    let (mut g, mut h) = location_derivs(law, y, theta);
    while iterations < settings.max_iterations {
        iterations += 1;
        if g > 0.0 {
            lo = theta;
        } else {
            hi = theta;
        }
        let newton = if h < 0.0 { theta - g / h } else { f64::NAN };
        let next = if newton.is_finite() && newton > lo && newton < hi {
            newton
        } else {
            0.5 * (lo + hi)
        };
        let step = next - theta;
        theta = next;
        (g, h) = location_derivs(law, y, theta);
        if step.abs() <= tol || hi - lo <= tol || g == 0.0 {
            converged = true;
            break;
        }
    }
    let info = -h;
    let ok = info.is_finite() && info > 0.0;
    LocationFit {
        location: theta,
        variance: if ok { 1.0 / info } else { f64::INFINITY },
        sigma: law.sigma(),
        iterations,
        converged: converged && ok,
    }
}

/// Fits `y_i = a + b·(t_i − t̄) + e_i`, `e_i ~ law`, to at least two points with distinct `t`.
/// With `estimate_sigma` and a Gaussian law, sigma is the residual RMS with `n − 2` degrees of
/// freedom (at least three points are needed).
pub fn fit_line(
    law: &ErrorLaw,
    t: &[f64],
    y: &[f64],
    estimate_sigma: bool,
    settings: &MlSettings,
) -> LineFit {
    let n = t.len().min(y.len());
    let bad = LineFit {
        slope: 0.0,
        slope_variance: f64::INFINITY,
        intercept: 0.0,
        sigma: law.sigma(),
        iterations: 0,
        converged: false,
    };
    if n < 2 {
        return bad;
    }
    let nf = n as f64;
    let tbar = t[..n].iter().sum::<f64>() / nf;
    let ybar = y[..n].iter().sum::<f64>() / nf;
    let (mut stt, mut sty) = (0.0, 0.0);
    for i in 0..n {
        let tau = t[i] - tbar;
        stt += tau * tau;
        sty += tau * (y[i] - ybar);
    }
    if stt.is_nan() || stt <= 0.0 {
        return bad;
    }
    let b_ls = sty / stt;
    if let ErrorLaw::Gaussian(g) = law {
        let s2 = if estimate_sigma {
            if n < 3 {
                return bad;
            }
            let rss: f64 = (0..n)
                .map(|i| {
                    let r = y[i] - ybar - b_ls * (t[i] - tbar);
                    r * r
                })
                .sum();
            rss / (nf - 2.0)
        } else {
            g.sigma * g.sigma
        };
        return LineFit {
            slope: b_ls,
            slope_variance: s2 / stt,
            intercept: ybar,
            sigma: s2.sqrt(),
            iterations: 0,
            converged: s2.is_finite(),
        };
    }
    newton_line(law, &t[..n], &y[..n], (tbar, ybar, stt, b_ls), settings)
}

/// The ML iterations of [`fit_line`] for a non-Gaussian law: Newton on `(a, b)` from the
/// least-squares start, `(t̄, ȳ, Σττ, b_ls)` the centred design's figures (`n = t.len()`).
fn newton_line(
    law: &ErrorLaw,
    t: &[f64],
    y: &[f64],
    (tbar, ybar, stt, b_ls): (f64, f64, f64, f64),
    settings: &MlSettings,
) -> LineFit {
    let n = t.len();
    let nf = n as f64;
    // (L, gradient, −Hessian) at (a, b).
    let terms = |a: f64, b: f64| {
        let (mut l, mut ga, mut gb, mut haa, mut hab, mut hbb) = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
        for i in 0..n {
            let tau = t[i] - tbar;
            let (lp, s, c) = law.eval(y[i] - a - b * tau);
            l += lp;
            ga -= s;
            gb -= s * tau;
            haa -= c;
            hab -= c * tau;
            hbb -= c * tau * tau;
        }
        (l, [ga, gb], [haa, hab, hbb])
    };
    let scale = law.variance().sqrt();
    let tmax = (0..n).map(|i| (t[i] - tbar).abs()).fold(0.0, f64::max);
    let fisher = 1.0 / law.variance();
    let (mut a, mut b) = (ybar - law.mean(), b_ls);
    let (mut l, mut g, mut info) = terms(a, b);
    let mut iterations = 0;
    let mut converged = false;
    while iterations < settings.max_iterations {
        iterations += 1;
        let [haa, hab, hbb] = info;
        let det = haa * hbb - hab * hab;
        let (da, db) = if haa > 0.0 && det > 0.0 {
            (
                (hbb * g[0] - hab * g[1]) / det,
                (haa * g[1] - hab * g[0]) / det,
            )
        } else {
            // Fisher scoring: expected information J·[[n, 0], [0, Σττ]] (τ is centred).
            (g[0] / (fisher * nf), g[1] / (fisher * stt))
        };
        let gain = 0.5 * (g[0] * da + g[1] * db);
        let search = |k: f64| {
            let (na, nb) = (a + k * da, b + k * db);
            let (nl, ng, ni) = terms(na, nb);
            (nl, (na, nb, ng, ni))
        };
        let taken = ascend(l, gain, nf, search);
        match taken {
            Some((k, nl, (na, nb, ng, ni))) => {
                converged = (k * da).abs() <= settings.tolerance * scale
                    && (k * db).abs() * tmax <= settings.tolerance * scale;
                (a, b, l, g, info) = (na, nb, nl, ng, ni);
            }
            // No ascent along the step: at the maximum to rounding.
            None => converged = true,
        }
        if converged {
            break;
        }
    }
    let [haa, hab, hbb] = info;
    let det = haa * hbb - hab * hab;
    let ok = haa > 0.0 && det > 0.0 && det.is_finite();
    LineFit {
        slope: b,
        slope_variance: if ok { haa / det } else { f64::INFINITY },
        intercept: a,
        sigma: scale,
        iterations,
        converged: converged && ok,
    }
}

/// Least-squares polynomial trend of `y` against `t` about `t̄` (centred time `τ = t − t̄`):
/// returns `(t̄, mean τ², slope, curvature)` of `y ≈ a + slope·τ + curvature·(τ² − mean τ²)`,
/// `curvature` only when `quadratic` (else 0). Fewer points than parameters give zeros.
pub fn ls_trend(t: &[f64], y: &[f64], quadratic: bool) -> (f64, f64, f64, f64) {
    let n = t.len().min(y.len());
    if n == 0 {
        return (0.0, 0.0, 0.0, 0.0);
    }
    let nf = n as f64;
    let tbar = t[..n].iter().sum::<f64>() / nf;
    let ybar = y[..n].iter().sum::<f64>() / nf;
    let (mut s2, mut s3, mut s4, mut sy1, mut sy2) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for i in 0..n {
        let tau = t[i] - tbar;
        let t2 = tau * tau;
        let dy = y[i] - ybar;
        s2 += t2;
        s3 += t2 * tau;
        s4 += t2 * t2;
        sy1 += dy * tau;
        sy2 += dy * t2;
    }
    let m2 = s2 / nf;
    if n < 2 || s2.is_nan() || s2 <= 0.0 {
        return (tbar, m2, 0.0, 0.0);
    }
    if !quadratic || n < 3 {
        return (tbar, m2, sy1 / s2, 0.0);
    }
    // Normal equations in (slope, curvature) with the regressor τ² centred: u = τ² − m2.
    let suu = s4 - nf * m2 * m2;
    let stu = s3;
    let syu = sy2; // Σ dy·(τ² − m2) = Σ dy·τ² since Σ dy = 0
    let det = s2 * suu - stu * stu;
    if det.is_nan() || det <= 0.0 {
        return (tbar, m2, sy1 / s2, 0.0);
    }
    let slope = (suu * sy1 - stu * syu) / det;
    let curv = (s2 * syu - stu * sy1) / det;
    (tbar, m2, slope, curv)
}

/// A polynomial fit `y ≈ Σ_j β_j·τs^j`, `τs = (t − t̄)/h`, `h = max |t − t̄|`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PolyFit {
    /// Coefficients `β_0..β_degree` in scaled time (unused entries 0).
    pub coef: [f64; 4],
    /// Their covariance, the inverse observed information.
    pub cov: [[f64; 4]; 4],
    /// Number of coefficients, `degree + 1`.
    pub p: usize,
    /// `t̄`.
    pub tbar: f64,
    /// `h`.
    pub h: f64,
    /// Mean of `τs²` over the samples.
    pub mean_tau2: f64,
    /// Iterations (1 for a Gaussian law).
    pub iterations: u32,
    /// Whether the solver converged.
    pub converged: bool,
}

impl PolyFit {
    /// A fit of `p` coefficients not made (yet): zero coefficients, infinite covariance, not
    /// converged.
    pub(crate) fn unfitted(p: usize) -> Self {
        PolyFit {
            coef: [0.0; 4],
            cov: [[f64::INFINITY; 4]; 4],
            p,
            tbar: 0.0,
            h: 1.0,
            mean_tau2: 0.0,
            iterations: 0,
            converged: false,
        }
    }

    /// The mean over the samples' times of `dy/dt`, with its variance: the window-average rate
    /// when `y` is an angle.
    pub fn mean_derivative(&self) -> (f64, f64) {
        let mut g = [0.0; 4];
        if self.p > 1 {
            g[1] = 1.0 / self.h;
        }
        if self.p > 3 {
            g[3] = 3.0 * self.mean_tau2 / self.h;
        }
        // (The τs term averages to zero: τ is centred.)
        self.derivative_with(&g)
    }

    /// The mean over the times `ts` of `dy/dt`, with its variance (empty `ts`: as
    /// [`mean_derivative`](Self::mean_derivative)).
    pub fn mean_derivative_over(&self, ts: &[f64]) -> (f64, f64) {
        if ts.is_empty() {
            return self.mean_derivative();
        }
        let n = ts.len() as f64;
        let (mut m1, mut m2) = (0.0, 0.0);
        for &t in ts {
            let s = (t - self.tbar) / self.h;
            m1 += s;
            m2 += s * s;
        }
        let (m1, m2) = (m1 / n, m2 / n);
        let mut g = [0.0; 4];
        if self.p > 1 {
            g[1] = 1.0 / self.h;
        }
        if self.p > 2 {
            g[2] = 2.0 * m1 / self.h;
        }
        if self.p > 3 {
            g[3] = 3.0 * m2 / self.h;
        }
        self.derivative_with(&g)
    }

    /// `g·coef` and `gᵀ·cov·g`.
    fn derivative_with(&self, g: &[f64; 4]) -> (f64, f64) {
        let value = (0..self.p).map(|j| g[j] * self.coef[j]).sum();
        let mut var = 0.0;
        for i in 0..self.p {
            for j in 0..self.p {
                var += g[i] * self.cov[i][j] * g[j];
            }
        }
        (value, var)
    }
}

/// The step of both solvers from the log-likelihood `l` over `n` samples, `gain` the quadratic
/// model's (½·gᵀ·step), `eval(k)` the log-likelihood at `k` times the step: where the gain is
/// below the log-likelihood's rounding (64 ε·(|l| + n)), the ascent test cannot judge the
/// step (it would halve it on noise, up to 40 evaluations, and take a halved step below the
/// tolerance for convergence), so the whole step is taken where its log-likelihood is finite;
/// otherwise [`backtrack`].
fn ascend<T>(
    l: f64,
    gain: f64,
    n: f64,
    mut eval: impl FnMut(f64) -> (f64, T),
) -> Option<(f64, f64, T)> {
    let noise = 64.0 * f64::EPSILON * (l.abs() + n);
    if gain.abs() <= noise {
        let (nl, rest) = eval(1.0);
        nl.is_finite().then_some((1.0, nl, rest))
    } else {
        backtrack(l, eval)
    }
}

/// The backtracking line search of both solvers: tries the step fractions `k = 1, 1/2, 1/4, …`
/// (40 of them) until `eval(k)` gives a log-likelihood no lower than `l`; returns that `k`, its
/// log-likelihood and the rest of its evaluation, or `None` when no fraction ascends (the
/// maximum, to rounding).
fn backtrack<T>(l: f64, mut eval: impl FnMut(f64) -> (f64, T)) -> Option<(f64, f64, T)> {
    let mut k = 1.0;
    for _ in 0..40 {
        let (nl, rest) = eval(k);
        if nl >= l {
            return Some((k, nl, rest));
        }
        k *= 0.5;
    }
    None
}

/// Cholesky solve of the symmetric `p×p` system `a·x = b`; `None` unless `a` is positive definite.
fn chol_solve(a: &[[f64; 4]; 4], p: usize, b: &[f64; 4]) -> Option<[f64; 4]> {
    let mut l = [[0.0; 4]; 4];
    for i in 0..p {
        for j in 0..=i {
            let mut s = a[i][j];
            for k in 0..j {
                s -= l[i][k] * l[j][k];
            }
            if i == j {
                if s.is_nan() || s <= 0.0 {
                    return None;
                }
                l[i][i] = s.sqrt();
            } else {
                l[i][j] = s / l[j][j];
            }
        }
    }
    let mut z = [0.0; 4];
    for i in 0..p {
        let mut s = b[i];
        for k in 0..i {
            s -= l[i][k] * z[k];
        }
        z[i] = s / l[i][i];
    }
    let mut x = [0.0; 4];
    for i in (0..p).rev() {
        let mut s = z[i];
        for k in i + 1..p {
            s -= l[k][i] * x[k];
        }
        x[i] = s / l[i][i];
    }
    Some(x)
}

fn chol_inverse(a: &[[f64; 4]; 4], p: usize) -> Option<[[f64; 4]; 4]> {
    let mut inv = [[0.0; 4]; 4];
    for j in 0..p {
        let mut e = [0.0; 4];
        e[j] = 1.0;
        let col = chol_solve(a, p, &e)?;
        for i in 0..p {
            inv[i][j] = col[i];
        }
    }
    Some(inv)
}

/// A Gaussian prior on a cubic's third derivative `d³y/dt³` (the joint window model: the
/// tangential accelerometer's slope of `ε` constrains the encoder's cubic term).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CubicPrior {
    /// Prior mean of `d³y/dt³`.
    pub third_derivative: f64,
    /// Its variance.
    pub variance: f64,
}

/// The error laws of a polynomial fit's samples: one for all, one each, or one mixture each
/// as a flat table of `k` components a sample (see [`fit_poly_widened`]).
#[derive(Clone, Copy)]
enum Laws<'a> {
    One(&'a ErrorLaw),
    Each(&'a [ErrorLaw]),
    Flat {
        parts: &'a [(f64, f64, f64)],
        k: usize,
    },
}

impl Laws<'_> {
    /// `(ln p, d ln p/de, d² ln p/de²)` of sample `i`'s law at `e`.
    fn eval(&self, i: usize, e: f64) -> (f64, f64, f64) {
        match self {
            Laws::One(l) => l.eval(e),
            Laws::Each(ls) => ls[i].eval(e),
            Laws::Flat { parts, k } => mixture_eval(&parts[i * k..(i + 1) * k], e),
        }
    }
}

/// The samples of a polynomial fit in scaled time `τs = (t − t̄)/h`, `p` coefficients.
struct PolyDesign<'a> {
    t: &'a [f64],
    y: &'a [f64],
    n: usize,
    p: usize,
    tbar: f64,
    h: f64,
    /// The prior on the cubic coefficient `β_3`: `(mean, 1/variance)`.
    prior: Option<(f64, f64)>,
    /// The samples' error laws.
    laws: Laws<'a>,
}

impl<'a> PolyDesign<'a> {
    /// The start of a polynomial fit of `degree` (clamped to 1..=3) to the first `n` samples
    /// under `laws`: the design in their scaled time, the prior on the cubic (degree 3 only)
    /// scaled to it; and the fit not made yet, with that time scale and the samples' mean
    /// `τs²`. No design (the fit as it is, not made) where `enough(p)` says `n` samples of
    /// these laws cannot give `p` coefficients, or where the samples span no time.
    fn start(
        t: &'a [f64],
        y: &'a [f64],
        n: usize,
        degree: usize,
        enough: impl FnOnce(usize) -> bool,
        prior: Option<CubicPrior>,
        laws: Laws<'a>,
    ) -> (PolyFit, Option<Self>) {
        let p = degree.clamp(1, 3) + 1;
        let mut fit = PolyFit::unfitted(p);
        if !enough(p) {
            return (fit, None);
        }
        let Some((tbar, h)) = poly_time_scale(t, n) else {
            return (fit, None);
        };
        fit.tbar = tbar;
        fit.h = h;
        let d = PolyDesign {
            t,
            y,
            n,
            p,
            tbar,
            h,
            prior: scaled_cubic_prior(prior.filter(|_| p == 4), h),
            laws,
        };
        fit.mean_tau2 = (0..n).map(|i| d.row(i)[2]).sum::<f64>() / n as f64;
        (fit, Some(d))
    }

    /// The powers of sample `i`'s scaled time.
    fn row(&self, i: usize) -> [f64; 4] {
        let s = (self.t[i] - self.tbar) / self.h;
        [1.0, s, s * s, s * s * s]
    }

    /// Sample `i`'s residual at `beta`.
    fn residual(&self, i: usize, beta: &[f64; 4]) -> f64 {
        let x = self.row(i);
        self.y[i] - (0..self.p).map(|j| x[j] * beta[j]).sum::<f64>()
    }

    /// Log-likelihood, gradient and observed information at `beta` under the samples' laws.
    fn terms(&self, beta: &[f64; 4]) -> (f64, [f64; 4], [[f64; 4]; 4]) {
        let p = self.p;
        let (mut l, mut g, mut info) = (0.0, [0.0; 4], [[0.0; 4]; 4]);
        for i in 0..self.n {
            let x = self.row(i);
            let r = self.residual(i, beta);
            let (lp, s, c) = self.laws.eval(i, r);
            l += lp;
            for a in 0..p {
                g[a] -= s * x[a];
                let cx = c * x[a];
                for b in a..p {
                    info[a][b] -= cx * x[b];
                }
            }
        }
        for a in 0..p {
            for b in 0..a {
                info[a][b] = info[b][a];
            }
        }
        if let Some((mean, precision)) = self.prior {
            let r = beta[3] - mean;
            l -= 0.5 * r * r * precision;
            g[3] -= r * precision;
            info[3][3] += precision;
        }
        (l, g, info)
    }
}

/// Fits a polynomial of `degree` (1 to 3) in time to `y` by ML with `law` errors (at least
/// `degree + 1` points; with `estimate_sigma`, a Gaussian law, and `degree + 2`): Newton with
/// backtracking from the least-squares start, Fisher scoring where the observed information is
/// not positive definite. With a Gaussian law this is least squares (one step); with sigma
/// estimated the residual variance has `n − degree − 1` degrees of freedom.
pub fn fit_poly(
    law: &ErrorLaw,
    t: &[f64],
    y: &[f64],
    degree: usize,
    estimate_sigma: bool,
    settings: &MlSettings,
) -> PolyFit {
    fit_poly_with_prior(law, t, y, degree, estimate_sigma, settings, None)
}

/// [`fit_poly`] with a Gaussian prior on the cubic's third derivative (used with degree 3 and
/// a known sigma only; otherwise ignored): its log-density is added to the likelihood, so the
/// cubic term costs the rate no more variance than the prior leaves it.
pub fn fit_poly_with_prior(
    law: &ErrorLaw,
    t: &[f64],
    y: &[f64],
    degree: usize,
    estimate_sigma: bool,
    settings: &MlSettings,
    prior: Option<CubicPrior>,
) -> PolyFit {
    let n = t.len().min(y.len());
    let gaussian_est = estimate_sigma && matches!(law, ErrorLaw::Gaussian(_));
    let enough = |p: usize| n >= p + usize::from(gaussian_est);
    let prior = prior.filter(|_| !estimate_sigma);
    let (mut fit, d) = PolyDesign::start(t, y, n, degree, enough, prior, Laws::One(law));
    let Some(d) = d else {
        return fit;
    };
    let (p, nf, prior) = (d.p, n as f64, d.prior);
    // X'X and the least-squares start.
    let (mut xtx, mut xty) = ([[0.0; 4]; 4], [0.0; 4]);
    for i in 0..n {
        let x = d.row(i);
        for a in 0..p {
            xty[a] += x[a] * y[i];
            for b in 0..p {
                xtx[a][b] += x[a] * x[b];
            }
        }
    }
    if let Some((mean, precision)) = prior {
        // The prior as one more observation of the cubic coefficient, in the units of X'X
        // (the law's variance).
        let w = precision * law.variance();
        xtx[3][3] += w;
        xty[3] += w * mean;
    }
    let Some(mut beta) = chol_solve(&xtx, p, &xty) else {
        return fit;
    };
    beta[0] -= law.mean();
    if let ErrorLaw::Gaussian(gl) = law {
        let s2 = if estimate_sigma {
            let rss: f64 = (0..n)
                .map(|i| {
                    let r = d.residual(i, &beta);
                    r * r
                })
                .sum();
            rss / (nf - p as f64)
        } else {
            gl.sigma * gl.sigma
        };
        if let Some(inv) = chol_inverse(&xtx, p) {
            for a in 0..p {
                for b in 0..p {
                    fit.cov[a][b] = s2 * inv[a][b];
                }
            }
            fit.converged = s2.is_finite();
        }
        fit.coef = beta;
        fit.iterations = 1;
        return fit;
    }
    let scale = law.variance().sqrt();
    newton_poly(&d, &xtx, 1.0 / law.variance(), scale, beta, settings, fit)
}

/// The ML iterations of [`fit_poly`] for a non-Gaussian law, from the start `beta`: `xtx·fisher`
/// is the expected information Fisher scoring falls back on, `scale` the spread the
/// tolerance is relative to.
fn newton_poly(
    d: &PolyDesign<'_>,
    xtx: &[[f64; 4]; 4],
    fisher: f64,
    scale: f64,
    mut beta: [f64; 4],
    settings: &MlSettings,
    mut fit: PolyFit,
) -> PolyFit {
    let p = d.p;
    let (mut l, mut g, mut info) = d.terms(&beta);
    let mut converged = false;
    let mut iterations = 0;
    while iterations < settings.max_iterations {
        iterations += 1;
        let step = chol_solve(&info, p, &g).or_else(|| {
            let mut f = *xtx;
            for r in f.iter_mut() {
                for v in r.iter_mut() {
                    *v *= fisher;
                }
            }
            chol_solve(&f, p, &g)
        });
        let Some(step) = step else { break };
        let gain = 0.5 * (0..p).map(|j| g[j] * step[j]).sum::<f64>();
        let search = |k: f64| {
            let mut next = beta;
            for j in 0..p {
                next[j] += k * step[j];
            }
            let (nl, ng, ni) = d.terms(&next);
            (nl, (next, ng, ni))
        };
        let taken = ascend(l, gain, d.n as f64, search);
        match taken {
            Some((k, nl, (next, ng, ni))) => {
                converged = (0..p).all(|j| (k * step[j]).abs() <= settings.tolerance * scale);
                (beta, l, g, info) = (next, nl, ng, ni);
            }
            None => converged = true,
        }
        if converged {
            break;
        }
    }
    fit.coef = beta;
    fit.iterations = iterations;
    if let Some(inv) = chol_inverse(&info, p) {
        fit.cov = inv;
        fit.converged = converged;
    }
    fit
}

/// The centre `t̄` and half-width `h` (the largest `|t − t̄|`) of the first `n` times, that a
/// polynomial fit works in (scaled time `(t − t̄)/h`); `None` when they span no time.
pub(crate) fn poly_time_scale(t: &[f64], n: usize) -> Option<(f64, f64)> {
    let tbar = t[..n].iter().sum::<f64>() / n as f64;
    let h = (0..n).map(|i| (t[i] - tbar).abs()).fold(0.0, f64::max);
    (h > 0.0).then_some((tbar, h))
}

/// A prior on the cubic's third derivative in scaled time of half-width `h`: the prior mean
/// of the cubic coefficient and its weight (the coefficient is the third derivative times
/// `h³/6`); `None` without a prior of positive variance, or where they are not finite.
pub(crate) fn scaled_cubic_prior(prior: Option<CubicPrior>, h: f64) -> Option<(f64, f64)> {
    let c3 = h * h * h / 6.0;
    prior
        .filter(|q| q.variance > 0.0)
        .map(|q| (q.third_derivative * c3, 1.0 / (q.variance * c3 * c3)))
        .filter(|(m, w)| m.is_finite() && w.is_finite())
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::Distribution;

    /// Newton on (θ, ln σ) against the golden-section profile search it replaces, on many
    /// seeded windows of N = 100 (and some of 10 and 1000) at d/σ from 0.2 to 10: the same θ
    /// and σ within 1e-6 σ, the same variance within 1e-4 of itself; where Newton gives up
    /// (a window whose σ collapses), the golden-section result exactly.
    #[test]
    fn newton_matches_the_golden_section_search() {
        let settings = MlSettings::default();
        let (mut cases, mut fallbacks, mut collapsed) = (0, [0usize; 6], [0usize; 6]);
        for (k, (d_over_s, n)) in [
            (0.2, 100),
            (1.0, 100),
            (3.0, 100),
            (10.0, 100),
            (1.0, 10),
            (5.0, 1000),
        ]
        .into_iter()
        .enumerate()
        {
            let sigma = 0.02;
            let law = ErrorLaw::erf(d_over_s * sigma, sigma).unwrap();
            let seeds = if n == 1000 { 10 } else { 100 };
            for seed in 0..seeds {
                let mut rng = ChaCha8Rng::seed_from_u64(1000 * k as u64 + seed);
                let truth = 0.17 + 0.01 * seed as f64;
                let y: Vec<f64> = (0..n).map(|_| truth + law.sample(&mut rng)).collect();
                let (m, v) = mean_var(&y);
                let d = d_over_s * sigma;
                let golden = fit_erf_joint_golden(&law, d, &y, m, v, &settings);
                let (lo, hi) = y
                    .iter()
                    .fold((f64::MAX, f64::MIN), |(a, b), &x| (a.min(x), b.max(x)));
                if hi - lo < 2.0 * d {
                    // σ collapses (span < 2d): both refuse at once, at the midrange.
                    let newton = erf_joint_newton(d, &y, m, v, &settings);
                    assert_eq!(newton, Some(golden), "{d_over_s} {n} {seed}");
                    assert_eq!(fit_location(&law, &y, true, &settings), golden);
                    assert!(!golden.converged && golden.iterations == 0 && golden.sigma == 0.0);
                    assert_eq!(golden.location, 0.5 * (lo + hi));
                    collapsed[k] += 1;
                    continue;
                }
                let Some(newton) = erf_joint_newton(d, &y, m, v, &settings) else {
                    // The fallback: the golden-section result itself, and only where σ has
                    // collapsed (the likelihood flat across the uniform part).
                    assert_eq!(fit_location(&law, &y, true, &settings), golden);
                    assert!(
                        golden.sigma < 0.1 * sigma,
                        "{d_over_s} {n} {seed}: {golden:?}"
                    );
                    fallbacks[k] += 1;
                    continue;
                };
                assert!(
                    newton.converged && golden.converged,
                    "{d_over_s} {n} {seed}"
                );
                let s = golden.sigma;
                assert!(
                    (newton.location - golden.location).abs() <= 1e-6 * s,
                    "θ: {} vs {} (d/σ {d_over_s}, N {n}, seed {seed})",
                    newton.location,
                    golden.location
                );
                assert!(
                    (newton.sigma - golden.sigma).abs() <= 1e-6 * s,
                    "σ: {} vs {} (d/σ {d_over_s}, N {n}, seed {seed})",
                    newton.sigma,
                    golden.sigma
                );
                assert!(
                    (newton.variance / golden.variance - 1.0).abs() < 1e-4,
                    "variance: {} vs {} (d/σ {d_over_s}, N {n}, seed {seed})",
                    newton.variance,
                    golden.variance
                );
                // And what callers get is Newton's.
                assert_eq!(fit_location(&law, &y, true, &settings), newton);
                cases += 1;
            }
        }
        let total = cases + fallbacks.iter().sum::<usize>() + collapsed.iter().sum::<usize>();
        assert_eq!(total, 5 * 100 + 10);
        // Newton on nearly every window of 100; the windows whose σ collapses are refused,
        // about 5 of 100 at d/σ = 10 and none below.
        assert_eq!(&collapsed[..3], &[0, 0, 0], "{collapsed:?}");
        assert!(
            (1..=8).contains(&collapsed[3]) && collapsed[5] == 0,
            "{collapsed:?}"
        );
        assert!(
            fallbacks.iter().sum::<usize>() <= 2,
            "{fallbacks:?} {collapsed:?}"
        );
    }

    /// Samples spanning less than 2d: the likelihood rises toward its bound −N·ln(2d) as σ
    /// shrinks (no maximum), and both solvers refuse the window at once; a span just over 2d
    /// has an interior maximum, and is fitted.
    #[test]
    fn a_window_whose_sigma_collapses_is_refused_at_once() {
        let settings = MlSettings::default();
        let (d, n) = (5.0f64, 100usize);
        let y: Vec<f64> = (0..n)
            .map(|i| 2.0 + 4.9 * ((i * 37 % n) as f64 / (n - 1) as f64 * 2.0 - 1.0))
            .collect();
        let (m, v) = mean_var(&y);
        let bound = -(n as f64) * (2.0 * d).ln();
        let mut previous = f64::NEG_INFINITY;
        let at = |sigma: f64| location_terms(&ErrorLaw::erf(d, sigma).unwrap(), &y, 2.0).0;
        for sigma in [1.0, 0.5, 0.3, 0.2, 0.1] {
            let l = at(sigma);
            assert!(l > previous && l <= bound, "σ {sigma}: L {l}");
            previous = l;
        }
        assert!(at(0.01) >= previous && bound - at(0.01) < 1e-6);
        let law = ErrorLaw::erf(d, 1.0).unwrap();
        let fit = fit_location(&law, &y, true, &settings);
        let refused = LocationFit {
            location: 2.0,
            variance: f64::INFINITY,
            sigma: 0.0,
            iterations: 0,
            converged: false,
        };
        assert!((fit.location - 2.0).abs() < 1e-12, "{fit:?}");
        assert_eq!(
            LocationFit {
                location: 2.0,
                ..fit
            },
            refused
        );
        assert_eq!(fit_erf_joint_golden(&law, d, &y, m, v, &settings), fit);
        assert_eq!(erf_joint_newton(d, &y, m, v, &settings), Some(fit));
        // Stretched to a span of 2.02 d: fitted, σ small but positive.
        let wide: Vec<f64> = y.iter().map(|x| 2.0 + (x - 2.0) * 10.1 / 9.8).collect();
        let fit = fit_location(&law, &wide, true, &settings);
        assert!(
            fit.converged && fit.sigma > 0.0 && fit.variance.is_finite(),
            "{fit:?}"
        );
    }

    /// A window of 100 encoder-like readings of a cubic with the bench's mixture errors, and
    /// each reading's time variance at 1 rad/s (80 % 50 µs, 15 % 200 µs, 5 % 1 ms, some 0).
    fn widened_window(seed: u64) -> (ErrorLaw, Vec<f64>, Vec<f64>, Vec<f64>) {
        use rand::Rng;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let law = ErrorLaw::mixture(&[(0.8, 0.0, 2e-5), (0.2, 1e-6, 8e-5)]).unwrap();
        let t: Vec<f64> = (0..100).map(|i| 3.0 + i as f64 * 1e-3).collect();
        let extra: Vec<f64> = (0..100)
            .map(|i| {
                let p: f64 = rng.random();
                let u: f64 = if i % 17 == 0 {
                    0.0
                } else if p < 0.8 {
                    50e-6
                } else if p < 0.95 {
                    200e-6
                } else {
                    1e-3
                };
                u * u
            })
            .collect();
        let y: Vec<f64> = t
            .iter()
            .zip(&extra)
            .map(|(&t, &x)| {
                let z: f64 = rand_distr::StandardNormal.sample(&mut rng);
                let tt = t - 3.05;
                0.2 + tt + 0.3 * tt * tt + 0.1 * tt * tt * tt + law.sample(&mut rng) + x.sqrt() * z
            })
            .collect();
        (law, t, y, extra)
    }

    /// The flat table gives the fit of the laws it stands for, to the bit: a mixture widened
    /// per reading (with and without a cubic prior), and the other laws through the same
    /// per-reading path; a negative or non-finite variance fails the fit.
    #[test]
    fn fit_poly_widened_is_the_fit_of_the_widened_laws() {
        let settings = MlSettings::default();
        let prior = Some(CubicPrior {
            third_derivative: 0.5,
            variance: 4.0,
        });
        for seed in 0..20 {
            let (law, t, y, extra) = widened_window(seed);
            let built = |law: &ErrorLaw| -> Vec<ErrorLaw> {
                extra
                    .iter()
                    .map(|&x| {
                        if x == 0.0 {
                            law.clone()
                        } else {
                            law.widened(x).unwrap()
                        }
                    })
                    .collect()
            };
            let gauss = ErrorLaw::gaussian(3e-5).unwrap();
            let erf = ErrorLaw::erf(2e-5, 1e-5).unwrap();
            for base in [&law, &gauss, &erf] {
                for q in [None, prior] {
                    let flat = fit_poly_widened(base, &extra, &t, &y, 3, &settings, q);
                    let each = fit_poly_per_sample(&built(base), &t, &y, 3, &settings, q);
                    assert_eq!(flat, each, "seed {seed} {base:?} {q:?}");
                    assert!(flat.converged && flat.iterations >= 1, "{flat:?}");
                }
            }
        }
        let (law, t, y, mut extra) = widened_window(99);
        for bad in [-1e-12, f64::NAN, f64::INFINITY] {
            extra[40] = bad;
            let f = fit_poly_widened(&law, &extra, &t, &y, 3, &settings, None);
            assert!(!f.converged && f.cov[1][1].is_infinite(), "{bad}: {f:?}");
        }
    }

    /// What the solver returns is the maximum to its tolerance: the full Newton step from it
    /// is within the tolerance, for the shared law and for each reading's own. (The line
    /// search used to halve steps on the log-likelihood's rounding and take a halved step
    /// below the tolerance for convergence, its full step up to hundreds of tolerances.)
    #[test]
    fn the_poly_fit_ends_within_its_tolerance_of_the_maximum() {
        let settings = MlSettings::default();
        let mut worst = 0.0f64;
        for seed in 0..200 {
            let (law, t, y, extra) = widened_window(1000 + seed);
            let laws: Vec<ErrorLaw> = extra.iter().map(|&x| law.widened(x).unwrap()).collect();
            let shared = law.widened(extra.iter().sum::<f64>() / 100.0).unwrap();
            for own in [true, false] {
                let f = if own {
                    fit_poly_per_sample(&laws, &t, &y, 3, &settings, None)
                } else {
                    fit_poly(&shared, &t, &y, 3, false, &settings)
                };
                assert!(f.converged, "seed {seed} {own}: {f:?}");
                let d = PolyDesign {
                    t: &t,
                    y: &y,
                    n: t.len(),
                    p: 4,
                    tbar: f.tbar,
                    h: f.h,
                    prior: None,
                    laws: if own {
                        Laws::Each(&laws)
                    } else {
                        Laws::One(&shared)
                    },
                };
                let scale = if own {
                    laws.iter()
                        .map(|l| l.variance().sqrt())
                        .fold(f64::INFINITY, f64::min)
                } else {
                    shared.variance().sqrt()
                };
                let (_, g, info) = d.terms(&f.coef);
                let step = chol_solve(&info, 4, &g).unwrap();
                let r =
                    step.iter().map(|s| s.abs()).fold(0.0, f64::max) / (settings.tolerance * scale);
                worst = worst.max(r);
                assert!(r <= 1.0, "seed {seed} own {own}: full step {r} tolerances");
            }
        }
        println!("largest full Newton step at the result: {worst:.2e} tolerances");
    }

    #[test]
    fn a_maximum_at_the_search_range_falls_back_to_the_golden_section_result() {
        // Every sample equal but one: the likelihood grows without bound as σ shrinks, so
        // the maximum is at the range's lower end, which is reported as not converged.
        let settings = MlSettings::default();
        let law = ErrorLaw::erf(0.001, 0.02).unwrap();
        let mut y = vec![0.5; 50];
        y[7] = 0.5 + 1e-9;
        let fit = fit_location(&law, &y, true, &settings);
        let (m, v) = mean_var(&y);
        assert_eq!(fit, fit_erf_joint_golden(&law, 0.001, &y, m, v, &settings));
        assert!(!fit.converged);
    }
}
