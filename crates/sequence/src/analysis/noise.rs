//! The DUT's noise model, fitted to its Allan variance, and the `u` of a dwell's mean from it
//! (IEEE Std 952 annex C / IEEE Std 1431 practice): the overlapping Allan variance of a
//! record at its octaves, with each point's equivalent degrees of freedom; the points of
//! several records pooled at each `τ`, weighted by those degrees of freedom; a fit of
//!
//! `σ²(τ) = white + Gauss-Markov + rate random walk`
//!
//! by maximum likelihood on the Allan variances (each a scaled χ²: iteratively reweighted
//! least squares with weights `ν_k/(2·σ²_model(τ_k)²)`, the three coefficients non-negative,
//! the Gauss-Markov correlation time chosen on a grid by the likelihood); and from the fitted
//! model, the variance of an `n`-sample mean, with its degrees of freedom (Satterthwaite, from
//! the fit's covariance).
//!
//! Everything is in samples: `m` samples per cluster, the white term's variance per sample,
//! the Gauss-Markov variance and its correlation time in samples (a discrete AR(1) with
//! `φ = exp(−1/c)`), the random walk's variance per step. The expressions are exact for
//! sampled data: the Allan variance of any stationary process is `2·(V_m − V_2m)`, with `V_m`
//! the variance of an `m`-sample mean.

use serde::Serialize;

/// One octave of a record's overlapping Allan variance.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct AvarPoint {
    /// Samples per cluster.
    pub m: usize,
    /// The overlapping Allan variance, output unit².
    pub avar: f64,
    /// Its equivalent degrees of freedom (white noise's, [`edf_white`]; summed when pooled).
    pub edf: f64,
}

/// The equivalent degrees of freedom of the overlapping Allan variance at `m` from `n`
/// samples of white (rate) noise, the formula of Howe, Allan and Barnes (1981), with
/// `N = n + 1` phase points: `(3(N−1)/(2m) − 2(N−2)/N)·4m²/(4m²+5)`, at least 1.
pub fn edf_white(n: usize, m: usize) -> f64 {
    let (nn, m) = ((n + 1) as f64, m as f64);
    ((3.0 * (nn - 1.0) / (2.0 * m) - 2.0 * (nn - 2.0) / nn) * 4.0 * m * m / (4.0 * m * m + 5.0))
        .max(1.0)
}

/// The variance of an `m`-sample mean of a unit-variance AR(1) with `φ = exp(−λ)`:
/// `(1/m)·[(1+φ)/(1−φ) − 2φ(1−φᵐ)/(m(1−φ)²)]` (`1 − φ` and `1 − φᵐ` by `expm1`, so a long
/// correlation time loses no digits that matter).
fn ar1_mean_var(m: f64, lambda: f64) -> f64 {
    let phi = (-lambda).exp();
    let one_minus = -(-lambda).exp_m1();
    let one_minus_m = -(-lambda * m).exp_m1();
    let v = ((1.0 + phi) / one_minus - 2.0 * phi * one_minus_m / (m * one_minus * one_minus)) / m;
    v.clamp(0.0, 1.0)
}

/// The Allan variance at `m` of the three terms, per unit coefficient: white `1/m`;
/// Gauss-Markov (correlation `c` samples) `2·(V_m − V_2m)`; random walk `(2m²+1)/(6m)`.
fn basis_avar(m: f64, c: f64) -> [f64; 3] {
    let lambda = 1.0 / c;
    [
        1.0 / m,
        (2.0 * (ar1_mean_var(m, lambda) - ar1_mean_var(2.0 * m, lambda))).max(0.0),
        (2.0 * m * m + 1.0) / (6.0 * m),
    ]
}

/// The variance of an `n`-sample mean of the three terms, per unit coefficient: white `1/n`
/// (`N²/T`); Gauss-Markov `V_n`; random walk `n/3` (`K²·T/3`).
fn basis_mean(n: f64, c: f64) -> [f64; 3] {
    [1.0 / n, ar1_mean_var(n, 1.0 / c), n / 3.0]
}

/// The overlapping Allan variance of `y` at the octaves `m = 1, 2, 4, …` with `4m <= n` (at
/// least half the record in each cluster pair's sum), with white noise's degrees of freedom.
pub fn avar_points(y: &[f64]) -> Vec<AvarPoint> {
    let n = y.len();
    // phase (in samples: the sum of the rates), and the Allan variance from its second
    // differences
    let mut x = Vec::with_capacity(n + 1);
    let mut acc = 0.0;
    let mean = y.iter().sum::<f64>() / n.max(1) as f64;
    x.push(0.0);
    for v in y {
        acc += v - mean;
        x.push(acc);
    }
    let mut out = Vec::new();
    let mut m = 1usize;
    while 4 * m <= n {
        let terms = n + 1 - 2 * m;
        let sum: f64 = (0..terms)
            .map(|i| (x[i + 2 * m] - 2.0 * x[i + m] + x[i]).powi(2))
            .sum();
        out.push(AvarPoint {
            m,
            avar: sum / (2.0 * (m * m) as f64 * terms as f64),
            edf: edf_white(n, m),
        });
        m *= 2;
    }
    out
}

/// The records' Allan variances pooled at each `m`: `Σ ν_j σ_j² / Σ ν_j`, degrees of
/// freedom `Σ ν_j` (the same noise process in every record, the records independent).
pub fn pool(curves: &[&[AvarPoint]]) -> Vec<AvarPoint> {
    let mut out: Vec<AvarPoint> = Vec::new();
    for p in curves.iter().flat_map(|c| c.iter()) {
        match out.iter_mut().find(|q| q.m == p.m) {
            Some(q) => {
                q.avar += p.edf * p.avar;
                q.edf += p.edf;
            }
            None => out.push(AvarPoint {
                avar: p.edf * p.avar,
                ..*p
            }),
        }
    }
    for q in &mut out {
        q.avar /= q.edf;
    }
    out.sort_by_key(|q| q.m);
    out
}

/// The fitted noise model, in samples.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct NoiseModel {
    /// The white term's variance per sample, output unit² (`N² = white·τ0`).
    pub white: f64,
    /// The Gauss-Markov term's variance, output unit².
    pub gauss_markov: f64,
    /// Its correlation time, samples.
    pub correlation_samples: f64,
    /// The rate random walk's variance per sample step, output unit² (`K² = rrw/τ0`).
    pub random_walk: f64,
    /// The covariance of (`white`, `gauss_markov`, `random_walk`) at the fitted correlation
    /// time (zero rows and columns for a term fitted at zero).
    pub covariance: [[f64; 3]; 3],
    /// The Allan points fitted.
    pub points: usize,
}

impl NoiseModel {
    fn coefficients(&self) -> [f64; 3] {
        [self.white, self.gauss_markov, self.random_walk]
    }

    /// The model's Allan variance at `m` samples.
    pub fn avar(&self, m: f64) -> f64 {
        dot(
            &basis_avar(m, self.correlation_samples),
            &self.coefficients(),
        )
    }

    /// The variance of an `n`-sample mean, and its degrees of freedom
    /// `ν = 2·V²/Var(V)` (Satterthwaite; `Var(V) = gᵀ·C·g`, `g` the terms' mean variances per
    /// unit coefficient; infinite when the fit has no variance).
    pub fn mean_variance(&self, n: usize) -> (f64, f64) {
        let g = basis_mean(n as f64, self.correlation_samples);
        let v = dot(&g, &self.coefficients());
        let mut var = 0.0;
        for i in 0..3 {
            for j in 0..3 {
                var += g[i] * self.covariance[i][j] * g[j];
            }
        }
        let dof = if var > 0.0 {
            2.0 * v * v / var
        } else {
            f64::INFINITY
        };
        (v, dof)
    }
}

fn dot(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// The weighted least squares of `avar ≈ A·θ` restricted to the terms in `set` (a bit mask),
/// `None` when singular or a coefficient comes out negative.
fn solve_subset(rows: &[[f64; 3]], avar: &[f64], w: &[f64], set: u8) -> Option<([f64; 3], f64)> {
    let idx: Vec<usize> = (0..3).filter(|i| set & (1 << i) != 0).collect();
    let k = idx.len();
    let mut f = [[0.0f64; 3]; 3];
    let mut r = [0.0f64; 3];
    for ((row, a), w) in rows.iter().zip(avar).zip(w) {
        for (p, &i) in idx.iter().enumerate() {
            r[p] += w * row[i] * a;
            for (q, &j) in idx.iter().enumerate() {
                f[p][q] += w * row[i] * row[j];
            }
        }
    }
    let sol = solve_small(&f, &r, k)?;
    let mut theta = [0.0; 3];
    for (p, &i) in idx.iter().enumerate() {
        if !(sol[p].is_finite() && sol[p] >= 0.0) {
            return None;
        }
        theta[i] = sol[p];
    }
    let sse = rows
        .iter()
        .zip(avar)
        .zip(w)
        .map(|((row, a), w)| w * (a - dot(row, &theta)).powi(2))
        .sum();
    Some((theta, sse))
}

/// Solves the `k`×`k` system `f·x = r` (Gaussian elimination with partial pivoting); `None`
/// when singular to rounding.
fn solve_small(f: &[[f64; 3]; 3], r: &[f64; 3], k: usize) -> Option<[f64; 3]> {
    let mut a = *f;
    let mut b = *r;
    let scale = (0..k).map(|i| a[i][i].abs()).fold(0.0, f64::max);
    if !(scale > 0.0 && scale.is_finite()) {
        return None;
    }
    for col in 0..k {
        let piv = (col..k).max_by(|&i, &j| a[i][col].abs().total_cmp(&a[j][col].abs()))?;
        if a[piv][col].abs() <= 1e-13 * scale {
            return None;
        }
        a.swap(col, piv);
        b.swap(col, piv);
        for row in col + 1..k {
            let q = a[row][col] / a[col][col];
            let pivot_row = a[col];
            for (c, v) in a[row].iter_mut().enumerate().take(k).skip(col) {
                *v -= q * pivot_row[c];
            }
            b[row] -= q * b[col];
        }
    }
    let mut x = [0.0; 3];
    for i in (0..k).rev() {
        let s: f64 = (i + 1..k).map(|j| a[i][j] * x[j]).sum();
        x[i] = (b[i] - s) / a[i][i];
    }
    Some(x)
}

/// The inverse of the `k`×`k` leading block of `f` (by columns of the identity).
fn invert_small(f: &[[f64; 3]; 3], k: usize) -> Option<[[f64; 3]; 3]> {
    let mut inv = [[0.0; 3]; 3];
    for c in 0..k {
        let mut e = [0.0; 3];
        e[c] = 1.0;
        let x = solve_small(f, &e, k)?;
        for r in 0..k {
            inv[r][c] = x[r];
        }
    }
    Some(inv)
}

/// The non-negative weighted least squares of the terms in `allowed` (a bit mask; every face
/// of the positive octant tried: the objective is convex, so the best feasible face solution
/// is the minimum).
fn nnls(rows: &[[f64; 3]], avar: &[f64], w: &[f64], allowed: u8) -> Option<[f64; 3]> {
    (1u8..8)
        .filter(|set| set & !allowed == 0)
        .filter_map(|set| solve_subset(rows, avar, w, set))
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .map(|s| s.0)
}

/// The points a fit is made on.
struct Data {
    m: Vec<f64>,
    avar: Vec<f64>,
    edf: Vec<f64>,
    floor: f64,
    white0: f64,
}

/// The maximum-likelihood coefficients of the terms in `allowed` at correlation time `c`
/// (samples), with their log-likelihood.
fn fit_at(d: &Data, c: f64, allowed: u8) -> (f64, NoiseModel) {
    let rows: Vec<[f64; 3]> = d.m.iter().map(|&m| basis_avar(m, c)).collect();
    let mut theta = [d.white0, 0.0, 0.0];
    if allowed & 1 == 0 {
        theta = [0.0, 0.0, 0.0];
        theta[allowed.trailing_zeros() as usize] = 1.0;
    }
    for _ in 0..10 {
        let w: Vec<f64> = rows
            .iter()
            .zip(&d.edf)
            .map(|(r, e)| e / dot(r, &theta).max(d.floor).powi(2))
            .collect();
        match nnls(&rows, &d.avar, &w, allowed) {
            Some(t) => {
                let moved =
                    (0..3).any(|i| (t[i] - theta[i]).abs() > 1e-7 * (t[i].abs() + theta[i].abs()));
                theta = t;
                if !moved {
                    break;
                }
            }
            None => break,
        }
    }
    let model: Vec<f64> = rows.iter().map(|r| dot(r, &theta).max(d.floor)).collect();
    let loglik: f64 = -d
        .avar
        .iter()
        .zip(&model)
        .zip(&d.edf)
        .map(|((a, m), e)| 0.5 * e * (a / m + m.ln()))
        .sum::<f64>();
    // the information over the terms above zero
    let idx: Vec<usize> = (0..3).filter(|&i| theta[i] > 0.0).collect();
    let mut f = [[0.0f64; 3]; 3];
    for ((r, m), e) in rows.iter().zip(&model).zip(&d.edf) {
        let w = e / (2.0 * m * m);
        for (p, &i) in idx.iter().enumerate() {
            for (q, &j) in idx.iter().enumerate() {
                f[p][q] += w * r[i] * r[j];
            }
        }
    }
    let mut covariance = [[0.0; 3]; 3];
    if let Some(inv) = invert_small(&f, idx.len()) {
        for (p, &i) in idx.iter().enumerate() {
            for (q, &j) in idx.iter().enumerate() {
                covariance[i][j] = inv[p][q];
            }
        }
    }
    (
        loglik,
        NoiseModel {
            white: theta[0],
            gauss_markov: theta[1],
            correlation_samples: c,
            random_walk: theta[2],
            covariance,
            points: d.m.len(),
        },
    )
}

/// The best correlation time for the terms in `allowed`: a grid a factor √2 apart from half a
/// sample to `top` samples, then a golden-section search on `ln c` around the best point
/// (within the grid's ends).
fn fit_terms(d: &Data, top: f64, allowed: u8) -> (f64, NoiseModel) {
    if allowed & 2 == 0 {
        return fit_at(d, 1.0, allowed);
    }
    let mut best: Option<(f64, NoiseModel)> = None;
    let mut c = 0.5f64;
    while c <= top * 1.0001 {
        let f = fit_at(d, c, allowed);
        if best.as_ref().is_none_or(|b| f.0 > b.0) {
            best = Some(f);
        }
        c *= std::f64::consts::SQRT_2;
    }
    let Some(mut best) = best else {
        return fit_at(d, 1.0, allowed);
    };
    let centre = best.1.correlation_samples.ln();
    let half = 0.5 * std::f64::consts::LN_2;
    let (mut a, mut b) = (
        (centre - half).max(0.5f64.ln()),
        (centre + half).min(top.ln()).max(centre),
    );
    let g = 0.5 * (5f64.sqrt() - 1.0);
    for _ in 0..12 {
        let (x1, x2) = (b - g * (b - a), a + g * (b - a));
        let (f1, f2) = (fit_at(d, x1.exp(), allowed), fit_at(d, x2.exp(), allowed));
        if f1.0 >= f2.0 {
            b = x2;
            if f1.0 > best.0 {
                best = f1;
            }
        } else {
            a = x1;
            if f2.0 > best.0 {
                best = f2;
            }
        }
    }
    best
}

/// Fits the noise model to Allan points (at least one with a positive variance); `None`
/// when there is none, or when every point's variance is zero (no noise: a zero model).
///
/// The coefficients maximise the χ² likelihood of the points: iteratively reweighted
/// non-negative least squares, weights `ν_k/σ²_model(τ_k)²` (the Fisher scoring of a Gamma
/// likelihood), from the white-only model. The Gauss-Markov correlation time is chosen by the
/// likelihood, from half a sample to the longest `m` of the points (a grid, refined): a
/// longer correlation does not turn over inside the curve, so the curve cannot tell it from
/// a random walk, which is the term for it. The terms kept are chosen by the likelihood less
/// a penalty per parameter: Akaike's 1 for the white and Gauss-Markov terms (the Gauss-Markov
/// counting 2), Schwarz's `ln(Σν)/2` for the random walk, whose variance of a mean grows as
/// `T` and is carried from `T/4` to `T` by the model alone: a random walk fitted to the
/// scatter of a white curve would make the `u` several times too large. The covariance of
/// the coefficients is the inverse of the information `Σ ν_k/(2σ²_k²)·a_k a_kᵀ` over the
/// terms fitted above zero.
pub fn fit_noise(points: &[AvarPoint]) -> Option<NoiseModel> {
    let pts: Vec<&AvarPoint> = points
        .iter()
        .filter(|p| p.avar.is_finite() && p.avar >= 0.0 && p.edf > 0.0 && p.m > 0)
        .collect();
    if pts.is_empty() || pts.iter().all(|p| p.avar == 0.0) {
        return None;
    }
    let edf: Vec<f64> = pts.iter().map(|p| p.edf).collect();
    let d = Data {
        m: pts.iter().map(|p| p.m as f64).collect(),
        avar: pts.iter().map(|p| p.avar).collect(),
        // the white-only start: the ν-weighted mean of m·σ²(m)
        white0: pts.iter().map(|p| p.edf * p.m as f64 * p.avar).sum::<f64>()
            / edf.iter().sum::<f64>(),
        floor: 1e-12 * pts.iter().map(|p| p.avar).fold(0.0, f64::max),
        edf,
    };
    let top = (0.5 * d.m.iter().copied().fold(1.0, f64::max)).max(0.5);
    let penalty = [1.0, 2.0, 0.5 * d.edf.iter().sum::<f64>().max(1.0).ln()];
    // the masks with the Gauss-Markov term and without the white one (or the walk) are faces
    // the non-negative fits of 0b011 and 0b111 already try
    [0b001u8, 0b011, 0b101, 0b111]
        .into_iter()
        .map(|mask| {
            let (l, m) = fit_terms(&d, top, mask);
            // a term fitted at zero costs nothing
            let cost: f64 = [m.white, m.gauss_markov, m.random_walk]
                .iter()
                .zip(penalty)
                .enumerate()
                .filter(|(i, (v, _))| mask & (1 << i) != 0 && **v > 0.0)
                .map(|(_, (_, p))| p)
                .sum();
            (l - cost, m)
        })
        .max_by(|a, b| a.0.total_cmp(&b.0))
        .map(|b| b.1)
}

/// The factor that widens a standard uncertainty of `dof` degrees of freedom so that ±2 of it
/// covers what ±2σ covers for a normal error (95.45 %): `t_ν(0.97725)/2`, 1 from 10⁶ degrees
/// of freedom, never below 1.
pub fn coverage_factor(dof: f64) -> f64 {
    use statrs::distribution::{ContinuousCDF, StudentsT};
    if dof.is_nan() || dof >= 1e6 {
        return 1.0;
    }
    let nu = dof.max(1.0);
    match StudentsT::new(0.0, 1.0, nu) {
        Ok(t) => (t.inverse_cdf(0.977_249_868_051_820_8) / 2.0).max(1.0),
        Err(_) => 1.0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};

    /// The AR(1) mean's variance against the direct double sum, over correlation times from
    /// a tenth of a sample to a million.
    #[test]
    fn the_ar1_mean_variance_is_the_double_sum() {
        for c in [0.1, 1.0, 5.0, 37.0, 1e3, 1e6] {
            let phi = (-1.0f64 / c).exp();
            for m in [1usize, 2, 7, 150, 1000] {
                let mut s = 0.0;
                for i in 0..m {
                    for j in 0..m {
                        s += phi.powi((i as i32 - j as i32).abs());
                    }
                }
                let direct = s / (m * m) as f64;
                let closed = ar1_mean_var(m as f64, 1.0 / c);
                assert!(
                    (closed - direct).abs() <= 1e-9 * direct.max(1e-12),
                    "c {c} m {m}: {closed} vs {direct}"
                );
            }
        }
    }

    /// The Allan variance of each term against its sample value over a long record: white
    /// `σ²/m`, AR(1) `2(V_m − V_2m)`, random walk `(2m²+1)/(6m)·s²`.
    #[test]
    fn each_terms_allan_variance_is_its_samples() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        let z = Normal::new(0.0, 1.0).unwrap();
        let n = 1 << 18;
        let phi = (-1.0f64 / 8.0).exp();
        let (mut g, mut rw) = (0.0, 0.0);
        let mut white = Vec::with_capacity(n);
        let mut ar = Vec::with_capacity(n);
        let mut walk = Vec::with_capacity(n);
        for _ in 0..n {
            white.push(2.0 * z.sample(&mut rng));
            g = phi * g + (1.0 - phi * phi).sqrt() * z.sample(&mut rng);
            ar.push(g);
            rw += 0.01 * z.sample(&mut rng);
            walk.push(rw);
        }
        for (name, y, k, scale) in [
            ("white", &white, 0usize, 4.0),
            ("AR(1)", &ar, 1, 1.0),
            ("walk", &walk, 2, 1e-4),
        ] {
            for p in avar_points(y).iter().filter(|p| p.m <= 64) {
                let want = basis_avar(p.m as f64, 8.0)[k] * scale;
                // 2^18 samples: a few per cent at m = 64 (the walk's far fewer degrees of
                // freedom: 15 %)
                let tol = if k == 2 { 0.15 } else { 0.05 };
                assert!(
                    (p.avar / want - 1.0).abs() < tol,
                    "{name} m {}: {} vs {want}",
                    p.m,
                    p.avar
                );
            }
        }
    }

    /// The model fitted to the exact Allan variance of white + Gauss-Markov noise returns
    /// its coefficients and correlation time (on the grid), and the mean's variance.
    #[test]
    fn the_fit_recovers_an_exact_curve() {
        let c = 0.5 * 2f64.powi(5); // 16 samples, on the grid
        let truth = [2.5e-5, 2.5e-7 * 40.0, 0.0];
        let pts: Vec<AvarPoint> = (0..9)
            .map(|k| {
                let m = 1usize << k;
                AvarPoint {
                    m,
                    avar: dot(&basis_avar(m as f64, c), &truth),
                    edf: 200.0,
                }
            })
            .collect();
        let f = fit_noise(&pts).unwrap();
        assert!((f.white / truth[0] - 1.0).abs() < 1e-6, "{f:?}");
        assert!((f.gauss_markov / truth[1] - 1.0).abs() < 1e-6, "{f:?}");
        assert!((f.correlation_samples / c - 1.0).abs() < 1e-9, "{f:?}");
        assert!(f.random_walk < 1e-6 * truth[0], "{f:?}");
        let (v, dof) = f.mean_variance(1000);
        let want = truth[0] / 1000.0 + truth[1] * ar1_mean_var(1000.0, 1.0 / c);
        assert!((v / want - 1.0).abs() < 1e-6, "{v} vs {want}");
        assert!(dof > 10.0 && dof.is_finite(), "{dof}");
        // no noise at all: no model
        let zero: Vec<AvarPoint> = pts.iter().map(|p| AvarPoint { avar: 0.0, ..*p }).collect();
        assert!(fit_noise(&zero).is_none());
    }

    /// Student-t: the factor for ν = 1, 5, 30 against the t table (t_{0.97725}: 13.97, 2.649,
    /// 2.087), 1 for very many.
    #[test]
    fn the_coverage_factor_is_students() {
        for (nu, t) in [(1.0, 13.968), (5.0, 2.649), (30.0, 2.087)] {
            let k = coverage_factor(nu);
            assert!((2.0 * k - t).abs() < 2e-3 * t, "ν {nu}: {}", 2.0 * k);
        }
        assert_eq!(coverage_factor(f64::INFINITY), 1.0);
        assert!((coverage_factor(1e5) - 1.0).abs() < 1e-4);
    }
}
