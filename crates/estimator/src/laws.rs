//! Error laws: the Gaussian, the erf law (uniform bias plus Gaussian noise, eq. 3) and the
//! poly-Gaussian mixture (eq. 19–22).
//!
//! Each law gives a numerically stable log-density, its first and second derivatives in the
//! error `e` (the derivative in the location `θ` of `y − θ` is minus the first), a sampler, its
//! variance and its Fisher information for location (by quadrature).
//!
//! The erf law's density is `p(e) = [Φ((e+d)/σ) − Φ((e−d)/σ)] / (2d)`, the same as the paper's
//! `[erf((e+d)/(√2σ)) − erf((e−d)/(√2σ))] / (4d)`. The difference of the two `Φ` is evaluated as a
//! difference of upper tails `Q(l) − Q(u) = Q(l)·(1 − Q(u)/Q(l))` with `l = (|e|−d)/σ`, and
//! `ln Q` comes from `erfc` or, past 30 σ, from the continued fraction of the scaled `erfcx`, so
//! the log-density stays finite and accurate far into the tails (1000 σ and beyond).

use rand::Rng;
use rand_distr::{Distribution, StandardNormal};
use statrs::function::erf::erfc;

const LN_SQRT_2PI: f64 = 0.918_938_533_204_672_8;
const SQRT_2_OVER_PI: f64 = 0.797_884_560_802_865_4;
const INV_SQRT_PI: f64 = 0.564_189_583_547_756_3;

/// Below this `d/σ` the erf law is evaluated as the Gaussian (the difference is below 1e-9).
const ERF_GAUSSIAN_LIMIT: f64 = 1e-5;

/// `erfcx(z) = exp(z²)·erfc(z)` for `z ≥ 5`, by the backward evaluation of its continued fraction
/// `1/(√π·(z + (1/2)/(z + 1/(z + (3/2)/(z + …)))))`; 40 terms give full precision there.
fn erfcx_large(z: f64) -> f64 {
    let mut t = z;
    for k in (1..=40).rev() {
        t = z + (k as f64 * 0.5) / t;
    }
    INV_SQRT_PI / t
}

/// `(ln Q(x), φ(x)/Q(x))` for the standard normal's upper tail `Q(x) = 1 − Φ(x)`.
fn tail(x: f64) -> (f64, f64) {
    if x <= 30.0 {
        let q = 0.5 * erfc(x * std::f64::consts::FRAC_1_SQRT_2);
        let phi = (-0.5 * x * x - LN_SQRT_2PI).exp();
        (q.ln(), phi / q)
    } else {
        let ex = erfcx_large(x * std::f64::consts::FRAC_1_SQRT_2);
        (-0.5 * x * x + (0.5 * ex).ln(), SQRT_2_OVER_PI / ex)
    }
}

/// The erf law: a bias uniform on `[-d, d]` plus Gaussian noise `N(0, σ²)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ErfLaw {
    d: f64,
    sigma: f64,
    ln_2d: f64,
}

impl ErfLaw {
    /// The law with half-range `d ≥ 0` and noise `σ > 0` (both finite); `None` otherwise.
    pub fn new(d: f64, sigma: f64) -> Option<Self> {
        (d.is_finite() && d >= 0.0 && sigma.is_finite() && sigma > 0.0).then(|| ErfLaw {
            d,
            sigma,
            ln_2d: (2.0 * d).ln(),
        })
    }

    /// The bias half-range `d`.
    pub fn d(&self) -> f64 {
        self.d
    }

    /// The noise sigma `σ`.
    pub fn sigma(&self) -> f64 {
        self.sigma
    }

    fn is_gaussian(&self) -> bool {
        self.d < ERF_GAUSSIAN_LIMIT * self.sigma
    }

    /// `(ln p, d ln p/de, d² ln p/de²)` at `e`.
    fn eval(&self, e: f64) -> (f64, f64, f64) {
        if self.is_gaussian() {
            return Gaussian { sigma: self.sigma }.eval(e);
        }
        // Symmetric: evaluate at |e|, flip the odd derivative.
        let (a, sign) = if e < 0.0 { (-e, -1.0) } else { (e, 1.0) };
        let s = self.sigma;
        let l = (a - self.d) / s;
        let u = (a + self.d) / s;
        let (lql, hl) = tail(l);
        let (lqu, hu) = tail(u);
        let lr = lqu - lql; // ln(Q(u)/Q(l)) < 0
        let rho = lr.exp();
        let one_minus_rho = -lr.exp_m1();
        let ln_p = lql + one_minus_rho.ln() - self.ln_2d;
        let score = (hu * rho - hl) / (s * one_minus_rho);
        let curv = (l * hl - u * hu * rho) / (s * s * one_minus_rho) - score * score;
        (ln_p, sign * score, curv)
    }
}

impl ErfLaw {
    /// `(d ln p/de, d² ln p/de²)` at `e`, without the logarithms where the tails are
    /// representable (within 30 σ), else through [`ErfLaw::eval`].
    fn derivs(&self, e: f64) -> (f64, f64) {
        if self.is_gaussian() {
            let s2 = self.sigma * self.sigma;
            return (-e / s2, -1.0 / s2);
        }
        let (a, sign) = if e < 0.0 { (-e, -1.0) } else { (e, 1.0) };
        let s = self.sigma;
        let l = (a - self.d) / s;
        let u = (a + self.d) / s;
        if u > 30.0 {
            let (_, sc, c) = self.eval(e);
            return (sc, c);
        }
        let ql = 0.5 * erfc(l * std::f64::consts::FRAC_1_SQRT_2);
        let qu = 0.5 * erfc(u * std::f64::consts::FRAC_1_SQRT_2);
        let pl = (-0.5 * l * l - LN_SQRT_2PI).exp();
        let pu = (-0.5 * u * u - LN_SQRT_2PI).exp();
        let dq = ql - qu;
        let score = (pu - pl) / (s * dq);
        let curv = (l * pl - u * pu) / (s * s * dq) - score * score;
        (sign * score, curv)
    }
}

/// The log-density of the erf law and its first and second derivatives in the error `e` and in
/// `τ = ln σ`, at one `e`: what a Newton step on `(θ, ln σ)` needs (see [`ErfLaw::joint_terms`]).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct JointTerms {
    /// `ln p`.
    pub ln_p: f64,
    /// `∂ ln p/∂e`.
    pub d_e: f64,
    /// `∂² ln p/∂e²`.
    pub d_ee: f64,
    /// `∂ ln p/∂τ`, `τ = ln σ`.
    pub d_t: f64,
    /// `∂² ln p/∂e∂τ`.
    pub d_et: f64,
    /// `∂² ln p/∂τ²`.
    pub d_tt: f64,
}

impl ErfLaw {
    /// `ln p` and its derivatives in `e` and `τ = ln σ` at `e` (analytic; within 30 σ from
    /// the tails themselves, as [`ErrorLaw::derivs`], beyond from the same tail ratios as
    /// [`ErrorLaw::eval`], so as stable far into the tails).
    ///
    /// With `a = |e|`, `l = (a − d)/σ`, `u = (a + d)/σ`, `D = Q(l) − Q(u)` (so `p = D/2d`, and
    /// `σ` is not in the normaliser), `P = φ(l)/D`, `R = φ(u)/D`:
    /// `D_a/D = (R − P)/σ`, `D_τ/D = lP − uR`, `D_aa/D = (lP − uR)/σ²`,
    /// `D_aτ/D = ((u² − 1)R − (l² − 1)P)/σ`, `D_ττ/D = (l³ − l)P − (u³ − u)R`, and
    /// `(ln D)_xy = D_xy/D − (D_x/D)(D_y/D)`. Below `d/σ = 1e-5` the law is the Gaussian's.
    pub fn joint_terms(&self, e: f64) -> JointTerms {
        let s = self.sigma;
        if self.is_gaussian() {
            let z = e / s;
            return JointTerms {
                ln_p: -0.5 * z * z - s.ln() - LN_SQRT_2PI,
                d_e: -e / (s * s),
                d_ee: -1.0 / (s * s),
                d_t: z * z - 1.0,
                d_et: 2.0 * e / (s * s),
                d_tt: -2.0 * z * z,
            };
        }
        let (a, sign) = if e < 0.0 { (-e, -1.0) } else { (e, 1.0) };
        let l = (a - self.d) / s;
        let u = (a + self.d) / s;
        let (ln_p, p, r) = if u <= 30.0 {
            // The tails are representable: D, φ(l) and φ(u) directly (as `derivs`).
            let ql = 0.5 * erfc(l * std::f64::consts::FRAC_1_SQRT_2);
            let qu = 0.5 * erfc(u * std::f64::consts::FRAC_1_SQRT_2);
            let pl = (-0.5 * l * l - LN_SQRT_2PI).exp();
            let pu = (-0.5 * u * u - LN_SQRT_2PI).exp();
            let dq = ql - qu;
            (dq.ln() - self.ln_2d, pl / dq, pu / dq)
        } else {
            let (lql, hl) = tail(l);
            let (lqu, hu) = tail(u);
            let lr = lqu - lql; // ln(Q(u)/Q(l)) < 0
            let rho = lr.exp();
            let one_minus_rho = -lr.exp_m1();
            // φ(l)/D = (φ(l)/Q(l))/(1 − ρ), φ(u)/D = (φ(u)/Q(u))·ρ/(1 − ρ).
            (
                lql + one_minus_rho.ln() - self.ln_2d,
                hl / one_minus_rho,
                hu * rho / one_minus_rho,
            )
        };
        let da = (r - p) / s;
        let dt = l * p - u * r;
        let daa = dt / (s * s);
        let dat = ((u * u - 1.0) * r - (l * l - 1.0) * p) / s;
        let dtt = (l * l * l - l) * p - (u * u * u - u) * r;
        JointTerms {
            ln_p,
            d_e: sign * da,
            d_ee: daa - da * da,
            d_t: dt,
            d_et: sign * (dat - da * dt),
            d_tt: dtt - dt * dt,
        }
    }
}

/// The Gaussian law `N(0, σ²)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Gaussian {
    /// Sigma, > 0.
    pub sigma: f64,
}

impl Gaussian {
    fn eval(&self, e: f64) -> (f64, f64, f64) {
        let s2 = self.sigma * self.sigma;
        let z = e / self.sigma;
        (
            -0.5 * z * z - self.sigma.ln() - LN_SQRT_2PI,
            -e / s2,
            -1.0 / s2,
        )
    }
}

/// A poly-Gaussian law: a convex mixture of Gaussians `Σ w_j·N(μ_j, σ_j²)`.
#[derive(Debug, Clone, PartialEq)]
pub struct Mixture {
    /// `(ln w_j − ln σ_j − ln √(2π), μ_j, 1/σ_j²)` per component.
    parts: Vec<(f64, f64, f64)>,
    weights: Vec<(f64, f64, f64)>,
}

impl Mixture {
    /// A mixture of `(weight, mean, sigma)` components: weights > 0 (they are normalised to sum
    /// to 1), sigmas > 0, all finite; `None` when empty or invalid.
    pub fn new(components: &[(f64, f64, f64)]) -> Option<Self> {
        if components.is_empty()
            || components.iter().any(|&(w, m, s)| {
                !(w.is_finite() && w > 0.0 && m.is_finite() && s.is_finite() && s > 0.0)
            })
        {
            return None;
        }
        let total: f64 = components.iter().map(|c| c.0).sum();
        let weights: Vec<_> = components
            .iter()
            .map(|&(w, m, s)| (w / total, m, s))
            .collect();
        let parts = weights
            .iter()
            .map(|&(w, m, s)| (w.ln() - s.ln() - LN_SQRT_2PI, m, 1.0 / (s * s)))
            .collect();
        Some(Mixture { parts, weights })
    }

    /// The components `(weight, mean, sigma)`, weights normalised.
    pub fn components(&self) -> &[(f64, f64, f64)] {
        &self.weights
    }

    fn eval(&self, e: f64) -> (f64, f64, f64) {
        mixture_eval(&self.parts, e)
    }

    /// Appends the components of this mixture with every component's variance raised by
    /// `extra` (> 0 and finite; 0 appends them unchanged) to `out`, in the form
    /// [`mixture_eval`] reads, and returns that widened law's `(mean, variance)`: the same
    /// numbers, to the bit, as `ErrorLaw::Mixture(self).widened(extra)` gives, without
    /// building it.
    pub(crate) fn push_widened(&self, extra: f64, out: &mut Vec<(f64, f64, f64)>) -> (f64, f64) {
        if extra == 0.0 {
            out.extend_from_slice(&self.parts);
            return mean_variance(self.weights.iter().copied());
        }
        // As `Mixture::new` on the widened components (it normalises the weights again).
        let w = |s: f64| (s * s + extra).sqrt();
        let total: f64 = self.weights.iter().map(|c| c.0).sum();
        let widened = self.weights.iter().map(|&(wt, m, s)| (wt / total, m, w(s)));
        for (wt, m, s) in widened.clone() {
            out.push((wt.ln() - s.ln() - LN_SQRT_2PI, m, 1.0 / (s * s)));
        }
        mean_variance(widened)
    }
}

/// `(mean, variance)` of normalised `(weight, mean, sigma)` components, as
/// [`ErrorLaw::mean`] and [`ErrorLaw::variance`] compute them.
fn mean_variance(c: impl Iterator<Item = (f64, f64, f64)> + Clone) -> (f64, f64) {
    let mean: f64 = c.clone().map(|(w, mu, _)| w * mu).sum();
    let var = c
        .map(|(w, mu, s)| w * (s * s + (mu - mean) * (mu - mean)))
        .sum();
    (mean, var)
}

/// `(ln p, d ln p/de, d² ln p/de²)` at `e` of the mixture whose components are `parts`, each
/// `(ln w_j − ln σ_j − ln √(2π), μ_j, 1/σ_j²)`.
pub(crate) fn mixture_eval(parts: &[(f64, f64, f64)], e: f64) -> (f64, f64, f64) {
    // Log-sum-exp over components, with responsibilities r_j.
    let mut max = f64::NEG_INFINITY;
    for &(c, m, p) in parts {
        let z = e - m;
        max = max.max(c - 0.5 * z * z * p);
    }
    let (mut sum, mut s1, mut s2) = (0.0, 0.0, 0.0);
    for &(c, m, p) in parts {
        let z = e - m;
        let w = (c - 0.5 * z * z * p - max).exp();
        let a = -z * p;
        sum += w;
        s1 += w * a;
        s2 += w * (a * a - p);
    }
    let score = s1 / sum;
    (max + sum.ln(), score, s2 / sum - score * score)
}

/// One of the error laws.
#[derive(Debug, Clone, PartialEq)]
pub enum ErrorLaw {
    /// Gaussian.
    Gaussian(Gaussian),
    /// The erf law (eq. 3).
    Erf(ErfLaw),
    /// The poly-Gaussian mixture (eq. 19–22).
    Mixture(Mixture),
}

impl ErrorLaw {
    /// `N(0, σ²)`; `None` unless `σ` is finite and > 0.
    pub fn gaussian(sigma: f64) -> Option<Self> {
        (sigma.is_finite() && sigma > 0.0).then_some(ErrorLaw::Gaussian(Gaussian { sigma }))
    }

    /// The erf law with half-range `d` and noise `σ`; see [`ErfLaw::new`].
    pub fn erf(d: f64, sigma: f64) -> Option<Self> {
        ErfLaw::new(d, sigma).map(ErrorLaw::Erf)
    }

    /// The mixture of `(weight, mean, sigma)` components; see [`Mixture::new`].
    pub fn mixture(components: &[(f64, f64, f64)]) -> Option<Self> {
        Mixture::new(components).map(ErrorLaw::Mixture)
    }

    /// `(ln p(e), d ln p/de, d² ln p/de²)`, in one pass.
    pub fn eval(&self, e: f64) -> (f64, f64, f64) {
        match self {
            ErrorLaw::Gaussian(g) => g.eval(e),
            ErrorLaw::Erf(l) => l.eval(e),
            ErrorLaw::Mixture(m) => m.eval(e),
        }
    }

    /// `(d ln p/de, d² ln p/de²)` at `e`: what a Newton step needs, cheaper than [`Self::eval`].
    pub fn derivs(&self, e: f64) -> (f64, f64) {
        match self {
            ErrorLaw::Gaussian(g) => {
                let s2 = g.sigma * g.sigma;
                (-e / s2, -1.0 / s2)
            }
            ErrorLaw::Erf(l) => l.derivs(e),
            ErrorLaw::Mixture(m) => {
                let (_, s, c) = m.eval(e);
                (s, c)
            }
        }
    }

    /// The log-density at `e`.
    pub fn ln_pdf(&self, e: f64) -> f64 {
        self.eval(e).0
    }

    /// The density at `e`.
    pub fn pdf(&self, e: f64) -> f64 {
        self.ln_pdf(e).exp()
    }

    /// `d ln p/de` at `e` (the score in the location is its negative).
    pub fn score(&self, e: f64) -> f64 {
        self.eval(e).1
    }

    /// The mean of the law (0 except for a mixture with non-zero means).
    pub fn mean(&self) -> f64 {
        match self {
            ErrorLaw::Mixture(m) => m.weights.iter().map(|&(w, mu, _)| w * mu).sum(),
            _ => 0.0,
        }
    }

    /// The variance: `σ²`, `σ² + d²/3`, or the mixture's.
    pub fn variance(&self) -> f64 {
        match self {
            ErrorLaw::Gaussian(g) => g.sigma * g.sigma,
            ErrorLaw::Erf(l) => l.sigma * l.sigma + l.d * l.d / 3.0,
            ErrorLaw::Mixture(m) => {
                let mean = self.mean();
                m.weights
                    .iter()
                    .map(|&(w, mu, s)| w * (s * s + (mu - mean) * (mu - mean)))
                    .sum()
            }
        }
    }

    /// A half-width outside which the density is negligible (below ~1e-30 relative).
    pub fn support_half_width(&self) -> f64 {
        match self {
            ErrorLaw::Gaussian(g) => 12.0 * g.sigma,
            ErrorLaw::Erf(l) => l.d + 12.0 * l.sigma,
            ErrorLaw::Mixture(m) => m
                .weights
                .iter()
                .map(|&(_, mu, s)| mu.abs() + 12.0 * s)
                .fold(0.0, f64::max),
        }
    }

    /// Fisher information for location per sample, `J = ∫ (d ln p/de)² p de`, by Simpson's rule
    /// over the support (`points` intervals, rounded up to even). `1/(N·J)` is the
    /// Cramér–Rao bound of a location estimate from `N` i.i.d. samples.
    pub fn fisher_information(&self, points: usize) -> f64 {
        self.quadrature(points, |_, ln_p, s| ln_p.exp() * s * s)
    }

    /// `∫ f(e, ln p(e), d ln p/de) de` over the support by Simpson's rule.
    pub fn quadrature(&self, points: usize, f: impl Fn(f64, f64, f64) -> f64) -> f64 {
        let n = points.max(2).next_multiple_of(2);
        let w = self.support_half_width();
        let c = self.mean();
        let h = 2.0 * w / n as f64;
        let mut sum = 0.0;
        for i in 0..=n {
            let e = c - w + i as f64 * h;
            let (lp, s, _) = self.eval(e);
            let k = if i == 0 || i == n {
                1.0
            } else if i % 2 == 1 {
                4.0
            } else {
                2.0
            };
            sum += k * f(e, lp, s);
        }
        sum * h / 3.0
    }

    /// Draws one error.
    pub fn sample<R: Rng + ?Sized>(&self, rng: &mut R) -> f64 {
        let z: f64 = StandardNormal.sample(rng);
        match self {
            ErrorLaw::Gaussian(g) => g.sigma * z,
            ErrorLaw::Erf(l) => rng.random_range(-1.0..=1.0) * l.d + l.sigma * z,
            ErrorLaw::Mixture(m) => {
                let mut x: f64 = rng.random();
                for &(w, mu, s) in &m.weights {
                    if x < w {
                        return mu + s * z;
                    }
                    x -= w;
                }
                let &(_, mu, s) = m.weights.last().unwrap_or(&(1.0, 0.0, 1.0));
                mu + s * z
            }
        }
    }

    /// The same law with its noise sigma replaced (the Gaussian's `σ`, the erf law's `σ`); a
    /// mixture has no single sigma and is returned unchanged.
    pub fn with_sigma(&self, sigma: f64) -> Option<Self> {
        match self {
            ErrorLaw::Gaussian(_) => ErrorLaw::gaussian(sigma),
            ErrorLaw::Erf(l) => ErrorLaw::erf(l.d, sigma),
            ErrorLaw::Mixture(_) => Some(self.clone()),
        }
    }

    /// The law of the error plus an independent Gaussian error of variance `extra` (≥ 0): the
    /// Gaussian's and the erf law's `σ²`, and every mixture component's, grow by `extra`
    /// (exact for each; the erf law's uniform part is unchanged). `None` for a negative or
    /// non-finite `extra`.
    pub fn widened(&self, extra: f64) -> Option<Self> {
        if !(extra.is_finite() && extra >= 0.0) {
            return None;
        }
        let w = |s: f64| (s * s + extra).sqrt();
        match self {
            ErrorLaw::Gaussian(g) => ErrorLaw::gaussian(w(g.sigma)),
            ErrorLaw::Erf(l) => ErrorLaw::erf(l.d, w(l.sigma)),
            ErrorLaw::Mixture(m) => ErrorLaw::mixture(
                &m.components()
                    .iter()
                    .map(|&(weight, mean, s)| (weight, mean, w(s)))
                    .collect::<Vec<_>>(),
            ),
        }
    }

    /// The noise sigma (the Gaussian's or the erf law's `σ`; a mixture's standard deviation).
    pub fn sigma(&self) -> f64 {
        match self {
            ErrorLaw::Gaussian(g) => g.sigma,
            ErrorLaw::Erf(l) => l.sigma,
            ErrorLaw::Mixture(_) => self.variance().sqrt(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tail_matches_erfc_where_both_work_and_stays_finite_beyond() {
        for x in [-5.0, 0.0, 3.0, 10.0, 29.0] {
            let (lq, h) = tail(x);
            let q = 0.5 * erfc(x / 2f64.sqrt());
            assert!((lq - q.ln()).abs() < 1e-12 * (1.0 + q.ln().abs()), "{x}");
            assert!(h.is_finite() && h > 0.0);
        }
        // Continuity across the switch at 30.
        let (a, ha) = tail(30.0 - 1e-9);
        let (b, hb) = tail(30.0 + 1e-9);
        assert!(
            (a - b).abs() < 1e-6 && (ha - hb).abs() < 1e-6,
            "{a} {b} {ha} {hb}"
        );
        // Asymptotic ln Q(x) ≈ −x²/2 − ln(x√(2π)) − 1/x² for x = 1000.
        let (lq, h) = tail(1000.0);
        let asym = -0.5e6 - (1000.0f64).ln() - LN_SQRT_2PI - 1e-6;
        assert!((lq - asym).abs() < 1e-9, "{lq} {asym}");
        assert!((h - 1000.001).abs() < 1e-6, "{h}");
    }

    #[test]
    fn joint_terms_match_finite_differences_of_ln_p() {
        // Central differences of ln p in e and in τ = ln σ, at the body, the flanks and far
        // into the tails, for d/σ from the Gaussian limit to a wide uniform part.
        let h = 1e-4;
        for (d, sigma) in [(1e-9, 1.0), (0.5, 1.0), (2.0, 0.7), (10.0, 1.0)] {
            let law = |t: f64| ErfLaw::new(d, t.exp()).unwrap();
            let tau = f64::ln(sigma);
            for e in [0.0, 0.3, -1.1, 2.5, -7.0, 14.0, 40.0] {
                let j = law(tau).joint_terms(e);
                let lp = |e: f64, t: f64| law(t).eval(e).0;
                let (lp0, sc, cv) = law(tau).eval(e);
                assert!((j.ln_p - lp0).abs() <= 1e-12 * (1.0 + lp0.abs()), "{d} {e}");
                assert!((j.d_e - sc).abs() <= 1e-9 * (1.0 + sc.abs()), "{d} {e}");
                assert!((j.d_ee - cv).abs() <= 1e-9 * (1.0 + cv.abs()), "{d} {e}");
                let fd_t = (lp(e, tau + h) - lp(e, tau - h)) / (2.0 * h);
                let fd_tt = (lp(e, tau + h) - 2.0 * lp0 + lp(e, tau - h)) / (h * h);
                let de = |t: f64| law(t).eval(e).1;
                let fd_et = (de(tau + h) - de(tau - h)) / (2.0 * h);
                let tol = |x: f64| 1e-5 * (1.0 + x.abs());
                assert!(
                    (j.d_t - fd_t).abs() < tol(fd_t),
                    "{d} {e}: {} {fd_t}",
                    j.d_t
                );
                assert!(
                    (j.d_tt - fd_tt).abs() < 1e-3 * (1.0 + fd_tt.abs()),
                    "{d} {e}: {} {fd_tt}",
                    j.d_tt
                );
                assert!(
                    (j.d_et - fd_et).abs() < tol(fd_et),
                    "{d} {e}: {} {fd_et}",
                    j.d_et
                );
            }
        }
    }

    #[test]
    fn a_widened_law_adds_the_variance_to_every_part() {
        let g = ErrorLaw::gaussian(3.0).unwrap().widened(16.0).unwrap();
        assert_eq!(g.sigma(), 5.0);
        let e = ErrorLaw::erf(2.0, 3.0).unwrap();
        let ew = e.widened(16.0).unwrap();
        assert!((ew.variance() - (e.variance() + 16.0)).abs() < 1e-9);
        let m = ErrorLaw::mixture(&[(0.8, 0.0, 1.0), (0.2, 0.5, 2.0)]).unwrap();
        let mw = m.widened(0.25).unwrap();
        assert!((mw.variance() - (m.variance() + 0.25)).abs() < 1e-12);
        assert!((mw.mean() - m.mean()).abs() < 1e-15);
        assert_eq!(m.widened(0.0), Some(m.clone()));
        assert_eq!(m.widened(-1.0), None);
        assert_eq!(m.widened(f64::NAN), None);
    }
}
