//! The analysis of a sequence's records (IEEE Std 952 / 1431 scale-factor procedure), with the
//! table's rate uncertainty carried through. `docs/sequence.md` gives the method in full.
//!
//! Per step (and run):
//! - **input rate** `x`: the weighted mean of the table's fused window rates whose windows lie
//!   inside the dwell (a whole number of turns, or the given seconds), weights
//!   `1/(σ_ω² + u_i²)` with `σ_ω` the true rate's fluctuation between windows (robust scatter),
//!   so that windows weigh alike where the fluctuation dominates and an outlier window (a huge
//!   `u`) weighs nothing. Its `u` is derived for an equicorrelated model of the window errors
//!   (correlation `ρ`, [`Sequence::reference_correlation`]; `ρ = 1`, the default, claims no
//!   averaging down): see [`input_rate`].
//! - **DUT mean** `y` of its samples in the dwell, and its `u` from the DUT's own noise: the
//!   overlapping Allan deviation (the estimator crate's) at the longest octave `τ_k <= T/4`
//!   (at least half the record in its sum), carried to `τ = T` along the curve's own slope over
//!   its last three points, bounded below by white noise's `−1/2`:
//!   `u_y = σ(τ_k)·(T/τ_k)^max(s, −1/2)`. For white noise that is `σ/√n`; for correlated
//!   samples it is larger than the sample standard deviation over `√n` would say. By default
//!   (`dut_noise = "pooled"`) the steps' `u` are pooled ([`pooled_u`]): a single step's curve
//!   has few degrees of freedom at `τ_k`, and noisy weights would move the fitted SF of a
//!   nonlinear DUT by more than its `u` says. A dwell whose noise stands out is flagged, and
//!   stays in the pool ([`pooled_u`]).
//!
//! The fit of `y = SF·x + bias` is York's errors-in-variables line (York et al. 2004, the
//! maximum-likelihood straight line with errors in both coordinates, uncorrelated here): it is
//! [`york_fit`]. Its `u` follow from the stated `u` of the points (not scaled by `χ²`: the
//! nonlinearity is a property of the DUT, not noise). The same fit with `u_x = 0` gives the `u`
//! the table's uncertainty is responsible for.
//!
//! Nonlinearity: the largest |residual| over the steps, in ppm of the full-scale output
//! `|SF|·full_scale`, with the residual's own `u`; biased up by noise, so with its noise floor
//! ([`linear_nonlinearity`]). Asymmetry: the joint fit
//! `y = bias + s·x + d·|x|` (effective-variance weights), `SF± = s ± d`,
//! `asymmetry = (SF₊ − SF₋)/s = 2d/s`, its `u` from the fit's covariance. Repeatability: the
//! standard deviation of the per-run York `SF`, ppm of their mean.

use ratebench_estimator::allan::{octave_factors, overlapping_adev_rate};
use serde::Serialize;

use crate::config::{DutNoise, Sequence};

/// One of the table's fused estimates: the mean rate over a window ending at `t`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct WindowRate {
    /// End of the window, s (the records' common time base).
    pub t: f64,
    /// Window length, s.
    pub window_s: f64,
    /// Rate, rad/s.
    pub rate: f64,
    /// Its standard uncertainty, rad/s.
    pub u: f64,
}

/// What the service records for one step of one run.
#[derive(Debug, Clone, PartialEq)]
pub struct StepRecord {
    /// Run, 0-based.
    pub run: u32,
    /// Step, 0-based (index into [`Sequence::steps`]).
    pub step: usize,
    /// Dwell start, s (time base of the samples).
    pub dwell_start_s: f64,
    /// Dwell end, s.
    pub dwell_end_s: f64,
    /// The DUT's samples `(t, output)`, output in the DUT's unit.
    pub dut: Vec<(f64, f64)>,
    /// The table's fused windows.
    pub reference: Vec<WindowRate>,
}

/// An analysis that cannot be done.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum AnalysisError {
    /// A step's data do not allow its mean.
    #[error("run {run} step {step}: {why}")]
    Step {
        /// Run, 1-based.
        run: u32,
        /// Step, 1-based.
        step: usize,
        /// What is wrong.
        why: String,
    },
    /// The fit cannot be made.
    #[error("fit: {0}")]
    Fit(String),
}

/// One point of the line fit.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct FitPoint {
    /// Input rate (sequence unit).
    pub x: f64,
    /// Its standard uncertainty.
    pub ux: f64,
    /// DUT output.
    pub y: f64,
    /// Its standard uncertainty.
    pub uy: f64,
}

/// A fitted line `y = slope·x + intercept`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct LineFit {
    /// Slope (the scale factor).
    pub slope: f64,
    /// Its standard uncertainty.
    pub slope_u: f64,
    /// Intercept (the bias).
    pub intercept: f64,
    /// Its standard uncertainty.
    pub intercept_u: f64,
    /// Covariance of slope and intercept.
    pub cov: f64,
    /// `χ² = Σ W_i (y_i − slope·x_i − intercept)²`.
    pub chi2: f64,
    /// Iterations to converge.
    pub iterations: usize,
}

impl LineFit {
    /// The weight `1/(u_y² + slope²·u_x²)` of a point.
    pub fn weight(&self, p: &FitPoint) -> f64 {
        1.0 / (p.uy * p.uy + self.slope * self.slope * p.ux * p.ux)
    }
}

/// York's errors-in-variables straight line (uncorrelated x and y errors): iterates
/// `W_i = 1/(u_yi² + b²u_xi²)`, `β_i = W_i(U_i u_yi² + b V_i u_xi²)`, `b = ΣWβV / ΣWβU` from the
/// ordinary least-squares slope until `b` changes by less than 1e-15 relative, then
/// `u_b² = 1/Σ W (x_i − x̄)²` over the adjusted `x_i = X̄ + β_i`, `u_a² = 1/ΣW + x̄²u_b²`.
pub fn york_fit(points: &[FitPoint]) -> Result<LineFit, AnalysisError> {
    if points.len() < 2 {
        return Err(AnalysisError::Fit(format!(
            "{} point(s): a line needs at least 2",
            points.len()
        )));
    }
    for (i, p) in points.iter().enumerate() {
        let finite = [p.x, p.ux, p.y, p.uy].iter().all(|v| v.is_finite());
        if !finite || p.ux < 0.0 || p.uy < 0.0 || (p.ux == 0.0 && p.uy == 0.0) {
            return Err(AnalysisError::Fit(format!(
                "point {}: x = {} ± {}, y = {} ± {}: values must be finite, u >= 0, not both 0",
                i + 1,
                p.x,
                p.ux,
                p.y,
                p.uy
            )));
        }
    }
    let n = points.len() as f64;
    let mx = points.iter().map(|p| p.x).sum::<f64>() / n;
    let my = points.iter().map(|p| p.y).sum::<f64>() / n;
    let sxx: f64 = points.iter().map(|p| (p.x - mx).powi(2)).sum();
    if sxx <= 0.0 {
        return Err(AnalysisError::Fit(
            "every input rate is the same: the slope is not defined".into(),
        ));
    }
    let sxy: f64 = points.iter().map(|p| (p.x - mx) * (p.y - my)).sum();
    let mut b = sxy / sxx;
    let mut iterations = 0;
    let (mut xbar, mut ybar);
    loop {
        iterations += 1;
        let w: Vec<f64> = points
            .iter()
            .map(|p| 1.0 / (p.uy * p.uy + b * b * p.ux * p.ux))
            .collect();
        let sw: f64 = w.iter().sum();
        xbar = points.iter().zip(&w).map(|(p, w)| w * p.x).sum::<f64>() / sw;
        ybar = points.iter().zip(&w).map(|(p, w)| w * p.y).sum::<f64>() / sw;
        let (mut num, mut den) = (0.0, 0.0);
        for (p, w) in points.iter().zip(&w) {
            let (u, v) = (p.x - xbar, p.y - ybar);
            let beta = w * (u * p.uy * p.uy + b * v * p.ux * p.ux);
            num += w * beta * v;
            den += w * beta * u;
        }
        let nb = num / den;
        if !nb.is_finite() {
            return Err(AnalysisError::Fit("the slope iteration diverged".into()));
        }
        let done = (nb - b).abs() <= 1e-15 * nb.abs().max(f64::MIN_POSITIVE);
        b = nb;
        if done || iterations >= 200 {
            break;
        }
    }
    let a = ybar - b * xbar;
    let w: Vec<f64> = points
        .iter()
        .map(|p| 1.0 / (p.uy * p.uy + b * b * p.ux * p.ux))
        .collect();
    let sw: f64 = w.iter().sum();
    // adjusted x: X̄ + β
    let xs: Vec<f64> = points
        .iter()
        .zip(&w)
        .map(|(p, w)| {
            let (u, v) = (p.x - xbar, p.y - ybar);
            xbar + w * (u * p.uy * p.uy + b * v * p.ux * p.ux)
        })
        .collect();
    let xadj_bar = xs.iter().zip(&w).map(|(x, w)| w * x).sum::<f64>() / sw;
    let s: f64 = xs
        .iter()
        .zip(&w)
        .map(|(x, w)| w * (x - xadj_bar).powi(2))
        .sum();
    let var_b = 1.0 / s;
    let var_a = 1.0 / sw + xadj_bar * xadj_bar * var_b;
    let chi2 = points
        .iter()
        .zip(&w)
        .map(|(p, w)| w * (p.y - b * p.x - a).powi(2))
        .sum();
    Ok(LineFit {
        slope: b,
        slope_u: var_b.sqrt(),
        intercept: a,
        intercept_u: var_a.sqrt(),
        cov: -xadj_bar * var_b,
        chi2,
        iterations,
    })
}

/// The asymmetry fit `y = bias + s·x + d·|x|`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct AsymmetryFit {
    /// SF for positive rates, `s + d`.
    pub scale_factor_positive: f64,
    /// SF for negative rates, `s − d`.
    pub scale_factor_negative: f64,
    /// `(SF₊ − SF₋)/s`, ppm.
    pub asymmetry_ppm: f64,
    /// Its standard uncertainty, ppm.
    pub asymmetry_u_ppm: f64,
}

/// The asymmetry fit (effective-variance weights `1/(u_y² + (s ± d)²u_x²)`, iterated); needs
/// a step of each sign and three distinct rates.
pub fn asymmetry_fit(points: &[FitPoint]) -> Result<AsymmetryFit, AnalysisError> {
    let pos = points.iter().any(|p| p.x > 0.0);
    let neg = points.iter().any(|p| p.x < 0.0);
    if !(pos && neg) || points.len() < 3 {
        return Err(AnalysisError::Fit(
            "asymmetry needs steps of both signs and at least 3 points".into(),
        ));
    }
    let line = york_fit(points)?;
    let (mut s, mut d) = (line.slope, 0.0);
    let mut result = None;
    for _ in 0..50 {
        let mut m = [[0.0f64; 3]; 3];
        let mut r = [0.0f64; 3];
        for p in points {
            let slope = s + d * p.x.signum() * f64::from(u8::from(p.x != 0.0));
            let w = 1.0 / (p.uy * p.uy + slope * slope * p.ux * p.ux);
            let f = [1.0, p.x, p.x.abs()];
            for i in 0..3 {
                r[i] += w * f[i] * p.y;
                for j in 0..3 {
                    m[i][j] += w * f[i] * f[j];
                }
            }
        }
        let inv = invert3(&m).ok_or_else(|| {
            AnalysisError::Fit("asymmetry fit: the rates do not separate x and |x|".into())
        })?;
        let beta: Vec<f64> = (0..3)
            .map(|i| (0..3).map(|j| inv[i][j] * r[j]).sum())
            .collect();
        let done = (beta[1] - s).abs() <= 1e-14 * s.abs() && (beta[2] - d).abs() <= 1e-14 * s.abs();
        s = beta[1];
        d = beta[2];
        result = Some(inv);
        if done {
            break;
        }
    }
    let cov = result.ok_or_else(|| AnalysisError::Fit("asymmetry fit did not run".into()))?;
    let g = 2.0 * d / s;
    let (gd, gs) = (2.0 / s, -2.0 * d / (s * s));
    let var = gd * gd * cov[2][2] + gs * gs * cov[1][1] + 2.0 * gd * gs * cov[1][2];
    Ok(AsymmetryFit {
        scale_factor_positive: s + d,
        scale_factor_negative: s - d,
        asymmetry_ppm: g * 1e6,
        asymmetry_u_ppm: var.max(0.0).sqrt() * 1e6,
    })
}

fn invert3(m: &[[f64; 3]; 3]) -> Option<[[f64; 3]; 3]> {
    let c = |i: usize, j: usize| {
        let (i1, i2) = ((i + 1) % 3, (i + 2) % 3);
        let (j1, j2) = ((j + 1) % 3, (j + 2) % 3);
        m[i1][j1] * m[i2][j2] - m[i1][j2] * m[i2][j1]
    };
    let det = m[0][0] * c(0, 0) + m[0][1] * c(0, 1) + m[0][2] * c(0, 2);
    let scale = m.iter().flatten().map(|v| v.abs()).fold(0.0, f64::max);
    if !det.is_finite() || det.abs() <= 1e-13 * scale.powi(3) {
        return None;
    }
    let mut inv = [[0.0; 3]; 3];
    for (i, row) in inv.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = c(j, i) / det;
        }
    }
    Some(inv)
}

/// What the fits say about a set of points.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FitSummary {
    /// The York fit with the table's `u`.
    pub fit: LineFit,
    /// The same points with `u_x = 0` (the table taken as exact).
    pub fit_without_table_u: LineFit,
    /// Residual of each point, output unit.
    pub residuals: Vec<f64>,
    /// Standard uncertainty of each residual, output unit.
    pub residuals_u: Vec<f64>,
    /// Largest |residual|, ppm of full-scale output.
    pub nonlinearity_ppm: f64,
    /// Its standard uncertainty (the residual's), ppm of full-scale output.
    pub nonlinearity_u_ppm: f64,
    /// Index of the point with the largest |residual|.
    pub nonlinearity_point: usize,
    /// What a perfectly linear DUT would show with the same points' `u`
    /// ([`linear_nonlinearity`]), ppm of full-scale output.
    pub nonlinearity_noise_ppm: f64,
    /// The asymmetry fit, when there are steps of both signs.
    pub asymmetry: Option<AsymmetryFit>,
}

/// The fits of a set of points; `full_scale` is the full-scale input (same unit as `x`).
pub fn fit_summary(points: &[FitPoint], full_scale: f64) -> Result<FitSummary, AnalysisError> {
    let fit = york_fit(points)?;
    let bare: Vec<FitPoint> = points
        .iter()
        .map(|p| FitPoint {
            ux: 0.0,
            uy: if p.uy > 0.0 {
                p.uy
            } else {
                f64::MIN_POSITIVE.sqrt()
            },
            ..*p
        })
        .collect();
    let fit_without_table_u = york_fit(&bare)?;
    let mut residuals = Vec::with_capacity(points.len());
    let mut residuals_u = Vec::with_capacity(points.len());
    for p in points {
        let r = p.y - fit.slope * p.x - fit.intercept;
        let var_fit =
            fit.intercept_u.powi(2) + p.x * p.x * fit.slope_u.powi(2) + 2.0 * p.x * fit.cov;
        let var = 1.0 / fit.weight(p) - var_fit;
        residuals.push(r);
        // never below a tenth of the point's own u: the subtraction may cancel
        residuals_u.push(var.max(0.01 / fit.weight(p)).sqrt());
    }
    let fs_out = fit.slope.abs() * full_scale;
    let (k, _) = residuals
        .iter()
        .enumerate()
        .fold((0, -1.0), |(bk, bv), (i, r)| {
            if r.abs() > bv { (i, r.abs()) } else { (bk, bv) }
        });
    let asymmetry = asymmetry_fit(points).ok();
    let noise = linear_nonlinearity(points, &fit, NOISE_DRAWS);
    Ok(FitSummary {
        nonlinearity_noise_ppm: noise / fs_out * 1e6,
        nonlinearity_ppm: residuals[k].abs() / fs_out * 1e6,
        nonlinearity_u_ppm: residuals_u[k] / fs_out * 1e6,
        nonlinearity_point: k,
        fit,
        fit_without_table_u,
        residuals,
        residuals_u,
        asymmetry,
    })
}

/// Draws of [`linear_nonlinearity`] in [`fit_summary`].
pub const NOISE_DRAWS: usize = 1000;

/// The mean largest |residual| (output unit) a perfectly linear DUT would show with these
/// points' `u`: over `draws` draws of independent errors `e_i ~ N(0, 1/W_i)` (the fit's
/// weights), the line refitted with the same weights and the largest |residual| taken.
/// Deterministic (a fixed-seed generator). The nonlinearity figure, a largest |residual|, is
/// biased up by the noise: by about this much when the DUT is linear, by up to ~0.6 of the
/// residual's `u` when a few steps share the largest true residual, and by nearly nothing
/// when one step's residual stands out.
pub fn linear_nonlinearity(points: &[FitPoint], fit: &LineFit, draws: usize) -> f64 {
    let w: Vec<f64> = points.iter().map(|p| fit.weight(p)).collect();
    let sw: f64 = w.iter().sum();
    let xbar = points.iter().zip(&w).map(|(p, w)| w * p.x).sum::<f64>() / sw;
    let sxx: f64 = points
        .iter()
        .zip(&w)
        .map(|(p, w)| w * (p.x - xbar).powi(2))
        .sum();
    if draws == 0 || !(sw.is_finite() && sxx.is_finite() && sxx > 0.0) {
        return 0.0;
    }
    let mut g = Gauss::new(0x5EED_5EED);
    let mut e = vec![0.0; points.len()];
    let mut total = 0.0;
    for _ in 0..draws {
        for (ei, wi) in e.iter_mut().zip(&w) {
            *ei = g.next() / wi.sqrt();
        }
        let ebar = e.iter().zip(&w).map(|(e, w)| w * e).sum::<f64>() / sw;
        let b = points
            .iter()
            .zip(&e)
            .zip(&w)
            .map(|((p, e), w)| w * (p.x - xbar) * (e - ebar))
            .sum::<f64>()
            / sxx;
        total += points
            .iter()
            .zip(&e)
            .map(|(p, e)| (e - ebar - b * (p.x - xbar)).abs())
            .fold(0.0, f64::max);
    }
    total / draws as f64
}

/// Standard normal draws: splitmix64 and the Box-Muller transform (no dependency, fixed seed).
struct Gauss {
    state: u64,
    spare: Option<f64>,
}

impl Gauss {
    fn new(seed: u64) -> Self {
        Gauss {
            state: seed,
            spare: None,
        }
    }

    fn uniform(&mut self) -> f64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        // (0, 1]: never 0, so the logarithm is finite
        ((z >> 11) as f64 + 1.0) / (1u64 << 53) as f64
    }

    fn next(&mut self) -> f64 {
        if let Some(v) = self.spare.take() {
            return v;
        }
        let (u1, u2) = (self.uniform(), self.uniform());
        let r = (-2.0 * u1.ln()).sqrt();
        let a = std::f64::consts::TAU * u2;
        self.spare = Some(r * a.sin());
        r * a.cos()
    }
}

/// The table's input rate over one dwell, from its fused windows (rad/s).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct InputRate {
    /// The weighted mean of the window rates, rad/s.
    pub rate: f64,
    /// Its standard uncertainty, rad/s (see [`input_rate`]).
    pub u: f64,
    /// Windows inside the dwell.
    pub windows: usize,
    /// `1/Σ w̃_i²`: the number of equal windows the weights are worth (`windows` when every
    /// window weighs the same; less when some are down-weighted).
    pub effective_windows: f64,
    /// `σ_ω`, rad/s: the true rate's fluctuation between windows, from the robust scatter of
    /// the window rates less the typical window `u` (`sqrt(max(0, (1.4826·MAD)² − m²))`).
    pub fluctuation: f64,
    /// `m`, rad/s: the median window `u`.
    pub median_window_u: f64,
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// The table's input rate over a dwell, from the fused windows lying inside it; `None` when
/// there is none.
///
/// Each window's rate is the dwell's mean true rate, plus the true rate's fluctuation over that
/// window (the DUT sees it too: not an error, but a spread of variance `σ_ω²`), plus the
/// window's estimation error (its stated `u_i`). The windows are weighted as in a
/// random-effects mean, `w_i = 1/(σ_ω² + u_i²)`, `w̃ = w/Σw`: where the fluctuation dominates
/// (the usual case with the gyro) every window weighs the same, so the mean stays the time
/// average the DUT's mean is compared with, and a window whose `u` is far above the others
/// (a window without a gyro sample) weighs little instead of dominating. `σ_ω` comes from the
/// median absolute deviation of the rates, so an outlier rate does not inflate it.
///
/// The estimation errors follow an equicorrelated model with correlation `ρ` (`rho`): a part
/// common to the dwell's windows, of standard deviation `√ρ·a_i`, `a_i = min(u_i, m)` with `m`
/// the median window `u` (a window with a larger `u` has the excess as its own noise), and an
/// independent rest, shared by windows that overlap. The `u` of the weighted mean is then
///
/// `u² = ρ·(Σ w̃_i a_i)² + (n/n_eff)·Σ w̃_i²·(u_i² − ρ·a_i²)`, `n_eff = min(n, T/w)`,
///
/// for `n` windows of mean length `w` spanning `T` (`n/n_eff` counts the windows sharing
/// their noise). With equal `u_i = u` it is `ρ·u² + (1 − ρ)·u²/n_eff`.
pub fn input_rate(
    reference: &[WindowRate],
    dwell_start_s: f64,
    dwell_end_s: f64,
    rho: f64,
) -> Option<InputRate> {
    let eps = 1e-9 * dwell_end_s.abs().max(1.0);
    let inside: Vec<&WindowRate> = reference
        .iter()
        .filter(|w| {
            w.t - w.window_s >= dwell_start_s - eps
                && w.t <= dwell_end_s + eps
                && w.rate.is_finite()
                && w.u.is_finite()
                && w.u >= 0.0
                && w.window_s > 0.0
        })
        .collect();
    let n = inside.len();
    if n == 0 {
        return None;
    }
    let nf = n as f64;
    let m = median(&mut inside.iter().map(|w| w.u).collect::<Vec<_>>());
    let mid = median(&mut inside.iter().map(|w| w.rate).collect::<Vec<_>>());
    let mad = median(
        &mut inside
            .iter()
            .map(|w| (w.rate - mid).abs())
            .collect::<Vec<_>>(),
    );
    let fluct2 = ((1.4826 * mad).powi(2) - m * m).max(0.0);
    // never a zero variance: a floor far below the typical one keeps the weights finite
    let floor = 1e-12 * (fluct2 + m * m);
    let raw: Vec<f64> = inside
        .iter()
        .map(|w| {
            let v = fluct2 + w.u * w.u;
            if floor > 0.0 { 1.0 / v.max(floor) } else { 1.0 }
        })
        .collect();
    let sw: f64 = raw.iter().sum();
    let wt: Vec<f64> = raw.iter().map(|w| w / sw).collect();
    let rate = inside.iter().zip(&wt).map(|(w, k)| k * w.rate).sum::<f64>();
    let first = inside
        .iter()
        .map(|w| w.t - w.window_s)
        .fold(f64::INFINITY, f64::min);
    let last = inside.iter().map(|w| w.t).fold(f64::NEG_INFINITY, f64::max);
    let wmean = inside.iter().map(|w| w.window_s).sum::<f64>() / nf;
    let n_eff = nf.min(((last - first) / wmean).max(1.0));
    let common: f64 = inside.iter().zip(&wt).map(|(w, k)| k * w.u.min(m)).sum();
    let own: f64 = inside
        .iter()
        .zip(&wt)
        .map(|(w, k)| {
            let a = w.u.min(m);
            k * k * (w.u * w.u - rho * a * a)
        })
        .sum();
    let var = rho * common * common + nf / n_eff * own;
    Some(InputRate {
        rate,
        u: var.max(0.0).sqrt(),
        windows: n,
        effective_windows: 1.0 / wt.iter().map(|k| k * k).sum::<f64>(),
        fluctuation: fluct2.sqrt(),
        median_window_u: m,
    })
}

/// The DUT's mean over a dwell, its Allan-based `u` and the curve it came from.
#[derive(Debug, Clone, PartialEq)]
pub struct DutMean {
    /// Mean output.
    pub mean: f64,
    /// Its standard uncertainty: `σ(τ_k)·(T/τ_k)^s`.
    pub u: f64,
    /// The overlapping Allan deviation `(τ s, σ)` at octave `τ`.
    pub allan: Vec<(f64, f64)>,
    /// `τ_k`, s: the longest octave with at least half the record in its sum.
    pub tau_k: f64,
    /// `s`: the slope used from `τ_k` to `T` (the curve's, within `[−1/2, 1/2]`).
    pub slope: f64,
    /// `T = n·τ0`, s.
    pub span_s: f64,
    /// `σ(τ_k)`.
    pub adev_k: f64,
    /// The curve's slope over its last three points, before the bounds.
    pub raw_slope: f64,
}

/// The DUT's mean over a dwell and its Allan-based `u` (see the module docs); the error names
/// what is wrong with the samples.
pub fn dut_mean(samples: &[(f64, f64)]) -> Result<DutMean, String> {
    let n = samples.len();
    if n < 8 {
        return Err(format!(
            "{n} DUT samples in the dwell: at least 8 are needed"
        ));
    }
    if samples
        .iter()
        .any(|(t, y)| !t.is_finite() || !y.is_finite())
    {
        return Err("a DUT sample is not finite".into());
    }
    let span = samples[n - 1].0 - samples[0].0;
    if span <= 0.0 || samples.windows(2).any(|w| w[1].0 <= w[0].0) {
        return Err("DUT sample times do not increase".into());
    }
    let tau0 = span / (n - 1) as f64;
    let y: Vec<f64> = samples.iter().map(|s| s.1).collect();
    let mean = y.iter().sum::<f64>() / n as f64;
    let pts = overlapping_adev_rate(&y, tau0, &octave_factors(n + 1));
    let curve: Vec<(f64, f64)> = pts.iter().map(|p| (p.tau, p.adev)).collect();
    let usable: Vec<_> = pts.iter().filter(|p| 4 * p.m <= n).collect();
    let Some(last) = usable.last() else {
        return Err(format!("{n} DUT samples: too few for an Allan deviation"));
    };
    let t_total = n as f64 * tau0;
    if last.adev == 0.0 {
        return Ok(DutMean {
            mean,
            u: 0.0,
            allan: curve,
            tau_k: last.tau,
            slope: -0.5,
            span_s: t_total,
            adev_k: 0.0,
            raw_slope: -0.5,
        });
    }
    let tail: Vec<_> = usable
        .iter()
        .rev()
        .take(3)
        .filter(|p| p.adev > 0.0)
        .collect();
    let slope = if tail.len() >= 2 {
        let lx: Vec<f64> = tail.iter().map(|p| p.tau.ln()).collect();
        let ly: Vec<f64> = tail.iter().map(|p| p.adev.ln()).collect();
        let (mx, my) = (
            lx.iter().sum::<f64>() / lx.len() as f64,
            ly.iter().sum::<f64>() / ly.len() as f64,
        );
        let sxx: f64 = lx.iter().map(|x| (x - mx).powi(2)).sum();
        let sxy: f64 = lx.iter().zip(&ly).map(|(x, y)| (x - mx) * (y - my)).sum();
        sxy / sxx
    } else {
        -0.5
    };
    let s = slope.clamp(-0.5, 0.5);
    Ok(DutMean {
        mean,
        u: last.adev * (t_total / last.tau).powf(s),
        allan: curve,
        tau_k: last.tau,
        slope: s,
        span_s: t_total,
        adev_k: last.adev,
        raw_slope: slope,
    })
}

/// A step whose Allan deviation at its `τ_k`, scaled to a common `τ` as white noise
/// (`σ(τ_k)·√τ_k`), exceeds this many times the steps' median is flagged as an outlier dwell
/// ([`pooled_u`]).
pub const DUT_NOISE_OUTLIER: f64 = 3.0;

/// The DUT-mean `u` of each step from all steps' curves, and whether the step is an outlier
/// dwell: one whose Allan deviation at `τ_k` (scaled to a common `τ`, `σ_j(τ_kj)·√τ_kj`) is
/// more than [`DUT_NOISE_OUTLIER`] times the steps' median (a transient of the table's rate, a
/// starved link: noise that is not the DUT's usual). The flag is for the reader, who may
/// repeat the run; the outlier stays in the pool. Pooled, its noise raises every step's `u`
/// (conservative), and the steps keep equal weights; giving it its own, larger `u` would make
/// the weights unequal, and for a nonlinear DUT the weighted line then leaves the designed
/// one by more than its `u` (`docs/sequence.md`).
///
/// The slope is pooled first, `s̄ = clamp(mean_j s_j, −1/2, 1/2)` over the steps' unbounded
/// slopes (bounding each noisy slope before averaging would bias `u` up), then each step's
/// `σ_j(τ_k)` is carried to step `i`'s span and the variances averaged:
/// `u_i² = mean_j σ_j(τ_kj)²·(T_i/τ_kj)^(2s̄)`.
pub fn pooled_u(means: &[DutMean]) -> Vec<(f64, bool)> {
    if means.is_empty() {
        return Vec::new();
    }
    let density: Vec<f64> = means.iter().map(|m| m.adev_k * m.tau_k.sqrt()).collect();
    let typical = median(&mut density.clone());
    let n = means.len() as f64;
    let s = (means.iter().map(|m| m.raw_slope).sum::<f64>() / n).clamp(-0.5, 0.5);
    means
        .iter()
        .zip(&density)
        .map(|(mi, d)| {
            let v = means
                .iter()
                .map(|mj| mj.adev_k * mj.adev_k * (mi.span_s / mj.tau_k).powf(2.0 * s))
                .sum::<f64>()
                / n;
            (v.sqrt(), typical > 0.0 && *d > DUT_NOISE_OUTLIER * typical)
        })
        .collect()
}

/// One step's results.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StepResult {
    /// Run, 1-based.
    pub run: u32,
    /// Step, 1-based.
    pub step: usize,
    /// Nominal rate, sequence unit.
    pub nominal_rate: f64,
    /// Input rate from the table, sequence unit.
    pub input_rate: f64,
    /// Its standard uncertainty.
    pub input_rate_u: f64,
    /// Table windows averaged.
    pub windows: usize,
    /// What the windows' weights are worth in equal windows ([`InputRate::effective_windows`]).
    pub effective_windows: f64,
    /// The true rate's fluctuation between windows, sequence unit ([`InputRate::fluctuation`]).
    pub input_rate_fluctuation: f64,
    /// DUT mean, output unit.
    pub dut_mean: f64,
    /// Its standard uncertainty (Allan-based; pooled over the steps unless `dut_noise =
    /// "per-step"`).
    pub dut_mean_u: f64,
    /// The `u` from this step's own Allan curve.
    pub dut_mean_u_own: f64,
    /// The step's own noise was an outlier among the steps' (a disturbed dwell, worth
    /// repeating; see [`pooled_u`]).
    pub dut_noise_outlier: bool,
    /// DUT samples averaged.
    pub dut_samples: usize,
    /// Dwell, s.
    pub dwell_s: f64,
    /// Residual from the fit, output unit.
    pub residual: f64,
    /// Its standard uncertainty.
    pub residual_u: f64,
    /// Residual, ppm of full-scale output.
    pub residual_ppm: f64,
    /// Its standard uncertainty, ppm.
    pub residual_u_ppm: f64,
    /// The DUT's overlapping Allan deviation `(τ s, σ output unit)` over the dwell.
    pub allan: Vec<(f64, f64)>,
}

/// Everything `results.json` holds.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Results {
    /// The DUT's name.
    pub dut: String,
    /// Unit of the input rates.
    pub input_unit: String,
    /// Unit of the DUT's output.
    pub output_unit: String,
    /// Nominal scale factor.
    pub nominal_scale_factor: f64,
    /// Full-scale input.
    pub full_scale: f64,
    /// Fitted scale factor, output unit per input unit.
    pub scale_factor: f64,
    /// Its standard uncertainty.
    pub scale_factor_u: f64,
    /// The scale factor's `u` with the table taken as exact (`u_x = 0`).
    pub scale_factor_u_without_table: f64,
    /// `(SF − nominal)/nominal`, ppm.
    pub scale_factor_error_ppm: f64,
    /// Fitted bias, output unit.
    pub bias: f64,
    /// Its standard uncertainty.
    pub bias_u: f64,
    /// The York fit's `χ²` and degrees of freedom (n − 2).
    pub chi2: f64,
    /// Degrees of freedom.
    pub dof: usize,
    /// Largest |residual|, ppm of full-scale output.
    pub nonlinearity_ppm: f64,
    /// Its standard uncertainty.
    pub nonlinearity_u_ppm: f64,
    /// Step (1-based) of the largest residual.
    pub nonlinearity_step: usize,
    /// The nonlinearity a perfectly linear DUT would show with the same `u`, ppm of
    /// full-scale output: the noise floor of `nonlinearity_ppm`, which is biased up by noise
    /// ([`linear_nonlinearity`]).
    pub nonlinearity_noise_ppm: f64,
    /// `(SF₊ − SF₋)/SF`, ppm (absent without steps of both signs).
    pub asymmetry_ppm: Option<f64>,
    /// Its standard uncertainty.
    pub asymmetry_u_ppm: Option<f64>,
    /// SF for positive rates.
    pub scale_factor_positive: Option<f64>,
    /// SF for negative rates.
    pub scale_factor_negative: Option<f64>,
    /// Per-run York scale factors (when runs > 1).
    pub run_scale_factors: Vec<f64>,
    /// Standard deviation of the per-run SF, ppm of their mean (runs > 1).
    pub repeatability_ppm: Option<f64>,
    /// Per step and run.
    pub steps: Vec<StepResult>,
}

/// One record's input rate, DUT mean and their u (before pooling and the fit).
fn reduce_step(
    seq: &Sequence,
    r: &StepRecord,
) -> Result<(FitPoint, StepResult, DutMean), AnalysisError> {
    let k = seq.unit.to_rad_s();
    let err = |why: String| AnalysisError::Step {
        run: r.run + 1,
        step: r.step + 1,
        why,
    };
    let step = seq.steps.get(r.step).ok_or_else(|| {
        err(format!(
            "no such step (the sequence has {})",
            seq.steps.len()
        ))
    })?;
    let dwell: Vec<(f64, f64)> = r
        .dut
        .iter()
        .copied()
        .filter(|(t, _)| *t >= r.dwell_start_s && *t <= r.dwell_end_s)
        .collect();
    let ir = input_rate(
        &r.reference,
        r.dwell_start_s,
        r.dwell_end_s,
        seq.reference_correlation,
    )
    .ok_or_else(|| err("no table window lies inside the dwell".into()))?;
    let (x, ux) = (ir.rate, ir.u);
    let dm = dut_mean(&dwell).map_err(err)?;
    let (y, uy) = (dm.mean, dm.u);
    let point = FitPoint {
        x: x / k,
        ux: ux / k,
        y,
        uy,
    };
    let result = StepResult {
        run: r.run + 1,
        step: r.step + 1,
        nominal_rate: step.rate,
        input_rate: x / k,
        input_rate_u: ux / k,
        windows: ir.windows,
        effective_windows: ir.effective_windows,
        input_rate_fluctuation: ir.fluctuation / k,
        dut_mean: y,
        dut_mean_u: uy,
        dut_mean_u_own: uy,
        dut_noise_outlier: false,
        dut_samples: dwell.len(),
        dwell_s: r.dwell_end_s - r.dwell_start_s,
        residual: 0.0,
        residual_u: 0.0,
        residual_ppm: 0.0,
        residual_u_ppm: 0.0,
        allan: dm.allan.clone(),
    };
    Ok((point, result, dm))
}

/// Analyses a sequence's records (one per step and run, any order).
pub fn analyse(seq: &Sequence, records: &[StepRecord]) -> Result<Results, AnalysisError> {
    let mut points = Vec::with_capacity(records.len());
    let mut means = Vec::with_capacity(records.len());
    let mut steps = Vec::with_capacity(records.len());
    for r in records {
        let (p, st, dm) = reduce_step(seq, r)?;
        points.push(p);
        steps.push(st);
        means.push(dm);
    }
    if seq.dut_noise == DutNoise::Pooled {
        for (i, (u, outlier)) in pooled_u(&means).into_iter().enumerate() {
            points[i].uy = u;
            steps[i].dut_mean_u = u;
            steps[i].dut_noise_outlier = outlier;
        }
    }
    let full_scale = seq.dut.full_scale;
    let summary = fit_summary(&points, full_scale)?;
    let fs_out = summary.fit.slope.abs() * full_scale;
    for (i, s) in steps.iter_mut().enumerate() {
        s.residual = summary.residuals[i];
        s.residual_u = summary.residuals_u[i];
        s.residual_ppm = s.residual / fs_out * 1e6;
        s.residual_u_ppm = s.residual_u / fs_out * 1e6;
    }
    let mut run_scale_factors = Vec::new();
    if seq.runs > 1 {
        for run in 0..seq.runs {
            let pts: Vec<FitPoint> = records
                .iter()
                .zip(&points)
                .filter(|(r, _)| r.run == run)
                .map(|(_, p)| *p)
                .collect();
            if pts.len() >= 2 {
                run_scale_factors.push(york_fit(&pts)?.slope);
            }
        }
    }
    let repeatability_ppm = (run_scale_factors.len() >= 2).then(|| {
        let n = run_scale_factors.len() as f64;
        let m = run_scale_factors.iter().sum::<f64>() / n;
        let var = run_scale_factors
            .iter()
            .map(|v| (v - m).powi(2))
            .sum::<f64>()
            / (n - 1.0);
        var.sqrt() / m.abs() * 1e6
    });
    let fit = summary.fit;
    let nominal = seq.dut.scale_factor;
    Ok(Results {
        dut: seq.dut.name.clone(),
        input_unit: seq.unit.name().to_string(),
        output_unit: seq.dut.output_unit.clone(),
        nominal_scale_factor: nominal,
        full_scale,
        scale_factor: fit.slope,
        scale_factor_u: fit.slope_u,
        scale_factor_u_without_table: summary.fit_without_table_u.slope_u,
        scale_factor_error_ppm: (fit.slope - nominal) / nominal * 1e6,
        bias: fit.intercept,
        bias_u: fit.intercept_u,
        chi2: fit.chi2,
        dof: points.len().saturating_sub(2),
        nonlinearity_ppm: summary.nonlinearity_ppm,
        nonlinearity_u_ppm: summary.nonlinearity_u_ppm,
        nonlinearity_step: steps[summary.nonlinearity_point].step,
        nonlinearity_noise_ppm: summary.nonlinearity_noise_ppm,
        asymmetry_ppm: summary.asymmetry.map(|a| a.asymmetry_ppm),
        asymmetry_u_ppm: summary.asymmetry.map(|a| a.asymmetry_u_ppm),
        scale_factor_positive: summary.asymmetry.map(|a| a.scale_factor_positive),
        scale_factor_negative: summary.asymmetry.map(|a| a.scale_factor_negative),
        run_scale_factors,
        repeatability_ppm,
        steps,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn york_reduces_to_weighted_least_squares_without_x_errors() {
        let pts: Vec<FitPoint> = [
            (-2.0, -3.9),
            (-1.0, -2.1),
            (0.0, 0.2),
            (1.0, 1.9),
            (2.0, 4.1),
        ]
        .iter()
        .map(|&(x, y)| FitPoint {
            x,
            ux: 0.0,
            y,
            uy: 0.1,
        })
        .collect();
        let f = york_fit(&pts).unwrap();
        // OLS by hand: x̄ = 0, Σxy = 7.8+2.1+1.9+8.2 = 20, Σx² = 10
        assert!((f.slope - 2.0).abs() < 1e-12, "{}", f.slope);
        assert!((f.intercept - 0.04).abs() < 1e-12);
        assert!((f.slope_u - 0.1 / 10f64.sqrt()).abs() < 1e-12);
        assert!((f.intercept_u - 0.1 / 5f64.sqrt()).abs() < 1e-12);
    }

    #[test]
    fn york_is_the_exact_minimum_on_pearson_york_data() {
        // Pearson's data with York's weights (York 1966; York et al. 2004: b = −0.4805,
        // a = 5.4799). The 16 digits are the minimum of S(b, a) = Σ (y − a − bx)²/(u_y² + b²u_x²)
        // found by mpmath's findroot on its gradient at 40 digits.
        let x = [0.0, 0.9, 1.8, 2.6, 3.3, 4.4, 5.2, 6.1, 6.5, 7.4];
        let wx = [
            1000.0, 1000.0, 500.0, 800.0, 200.0, 80.0, 60.0, 20.0, 1.8, 1.0,
        ];
        let y = [5.9, 5.4, 4.4, 4.6, 3.5, 3.7, 2.8, 2.8, 2.4, 1.5];
        let wy = [1.0, 1.8, 4.0, 8.0, 20.0, 20.0, 70.0, 70.0, 100.0, 500.0];
        let pts: Vec<FitPoint> = (0..10)
            .map(|i| FitPoint {
                x: x[i],
                ux: 1.0 / f64::sqrt(wx[i]),
                y: y[i],
                uy: 1.0 / f64::sqrt(wy[i]),
            })
            .collect();
        let f = york_fit(&pts).unwrap();
        assert!((f.slope + 0.480_533_407).abs() < 1e-6, "{}", f.slope);
        assert!(
            (f.intercept - 5.479_910_224).abs() < 1e-6,
            "{}",
            f.intercept
        );
        // u from the stated u (not scaled by χ²); the reference values are scipy.odr's
        // `sqrt(diag(cov_beta))` on the same data (scipy 1.17, sstol = partol = 1e-15)
        assert!((f.slope_u - 0.057_985_01).abs() < 1e-7, "{}", f.slope_u);
        assert!(
            (f.intercept_u - 0.294_970_73).abs() < 1e-7,
            "{}",
            f.intercept_u
        );
    }

    #[test]
    fn bad_points_are_refused_with_the_point() {
        let p = FitPoint {
            x: 1.0,
            ux: 0.0,
            y: 1.0,
            uy: 0.0,
        };
        let q = FitPoint {
            x: 2.0,
            ux: 0.1,
            y: f64::NAN,
            uy: 0.1,
        };
        let e = york_fit(&[q, p]).unwrap_err().to_string();
        assert!(e.contains("point 1"), "{e}");
        let e = york_fit(&[p]).unwrap_err().to_string();
        assert!(e.contains("at least 2"), "{e}");
    }

    #[test]
    fn input_rate_u_follows_the_correlation_model() {
        let w: Vec<WindowRate> = (1..=100)
            .map(|i| WindowRate {
                t: i as f64 * 0.1,
                window_s: 0.1,
                rate: 1.0,
                u: 0.01,
            })
            .collect();
        let r = input_rate(&w, 0.0, 10.0, 0.0).unwrap();
        let (m, u, n) = (r.rate, r.u, r.windows);
        assert_eq!(n, 100);
        assert!((r.effective_windows - 100.0).abs() < 1e-9);
        assert!((m - 1.0).abs() < 1e-12);
        assert!((u - 0.001).abs() < 1e-12, "{u}");
        let u = input_rate(&w, 0.0, 10.0, 1.0).unwrap().u;
        assert!((u - 0.01).abs() < 1e-12);
        // windows of 1 s every 0.1 s overlap: only ~10 independent
        let w: Vec<WindowRate> = (10..=100)
            .map(|i| WindowRate {
                t: i as f64 * 0.1,
                window_s: 1.0,
                rate: 1.0,
                u: 0.01,
            })
            .collect();
        let u = input_rate(&w, 0.0, 10.0, 0.0).unwrap().u;
        assert!((u - 0.01 / 10f64.sqrt()).abs() < 1e-9, "{u}");
        assert!(input_rate(&w, 20.0, 30.0, 0.0).is_none());
    }

    /// Windows of unequal `u` (a quarter of them 3 times the others), errors drawn from the
    /// model (a common part `√ρ·a_i`, an independent rest), over 4000 dwells: the scatter of
    /// the weighted mean is the stated `u`, for `ρ` = 0, 0.5 and 1.
    #[test]
    fn input_rate_u_is_the_scatter_of_the_weighted_mean_under_its_model() {
        use rand::SeedableRng;
        use rand_distr::{Distribution, Normal};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let z = Normal::new(0.0, 1.0).unwrap();
        let us: Vec<f64> = (0..40)
            .map(|i| if i % 4 == 0 { 3e-3 } else { 1e-3 })
            .collect();
        for rho in [0.0, 0.5, 1.0] {
            let (mut errs, mut stated) = (Vec::new(), 0.0);
            for _ in 0..4000 {
                let c = z.sample(&mut rng);
                let w: Vec<WindowRate> = us
                    .iter()
                    .enumerate()
                    .map(|(i, &u)| {
                        let a = u.min(1e-3);
                        let own = (u * u - rho * a * a).sqrt();
                        WindowRate {
                            t: (i + 1) as f64 * 0.1,
                            window_s: 0.1,
                            rate: 2.0 + rho.sqrt() * a * c + own * z.sample(&mut rng),
                            u,
                        }
                    })
                    .collect();
                let r = input_rate(&w, 0.0, 4.0, rho).unwrap();
                errs.push(r.rate - 2.0);
                stated = r.u;
            }
            let sd = (errs.iter().map(|e| e * e).sum::<f64>() / errs.len() as f64).sqrt();
            // 4000 draws: the sample sd is within ±4.5 % of the truth at 4 sigma
            assert!(
                (sd / stated - 1.0).abs() < 0.045,
                "rho {rho}: scatter {sd:.4e} against stated u {stated:.4e}"
            );
        }
    }

    /// A few windows with a u 1000 times the others' and a rate off by that u (no gyro sample
    /// in the window) neither move the dwell's rate nor its u; the plain mean of u would have
    /// made the step's u 30 times larger.
    #[test]
    fn outlier_windows_do_not_dominate_the_dwell() {
        let w: Vec<WindowRate> = (0..100)
            .map(|i| {
                let bad = i % 33 == 5;
                // the true rate fluctuates (a ripple) by much more than a window's u
                let ripple = 1e-2 * (i as f64 * 0.9).sin();
                WindowRate {
                    t: (i + 1) as f64 * 0.05,
                    window_s: 0.01,
                    rate: 1.0 + ripple + if bad { 1e-3 * 1000.0 } else { 0.0 },
                    u: if bad { 1e-3 * 1000.0 } else { 1e-3 },
                }
            })
            .collect();
        let clean: Vec<WindowRate> = w.iter().copied().filter(|w| w.u < 1.0).collect();
        let r = input_rate(&w, 0.0, 5.0, 1.0).unwrap();
        let c = input_rate(&clean, 0.0, 5.0, 1.0).unwrap();
        assert_eq!(r.windows, 100);
        assert_eq!(c.windows, 97);
        assert!((r.u / c.u - 1.0).abs() < 1e-3, "{} vs {}", r.u, c.u);
        assert!((c.u - 1e-3).abs() < 1e-12, "{}", c.u);
        assert!(
            (r.rate - c.rate).abs() < 0.01 * c.u,
            "{} vs {}",
            r.rate,
            c.rate
        );
        // the clean windows weigh alike (the fluctuation dominates their u): the plain mean
        let plain = clean.iter().map(|w| w.rate).sum::<f64>() / clean.len() as f64;
        assert!((c.rate - plain).abs() < 1e-12);
        assert!(
            (r.effective_windows - 97.0).abs() < 0.01,
            "{}",
            r.effective_windows
        );
        // 1.4826·MAD of a sinusoid is 1.05 times its amplitude (its sd is 0.71 times)
        assert!(
            r.fluctuation > 5e-3 && r.fluctuation < 1.2e-2,
            "{}",
            r.fluctuation
        );
        let plain_u = w.iter().map(|w| w.u).sum::<f64>() / 100.0;
        assert!(plain_u > 30.0 * r.u);
    }

    /// The noise floor of the nonlinearity against an independent draw (rand's ChaCha, an
    /// unweighted refit, 20000 draws) for six equal-u points: the two agree within their
    /// Monte Carlo scatter, and the floor scales with u.
    #[test]
    fn the_linear_duts_nonlinearity_is_the_mean_largest_residual_of_noise() {
        use rand::SeedableRng;
        use rand_distr::{Distribution, Normal};
        let xs = [-90.0, -50.0, -20.0, 20.0, 50.0, 90.0];
        let pts: Vec<FitPoint> = xs
            .iter()
            .map(|&x| FitPoint {
                x,
                ux: 0.0,
                y: 1.0005 * x,
                uy: 1e-3,
            })
            .collect();
        let fit = york_fit(&pts).unwrap();
        let floor = linear_nonlinearity(&pts, &fit, 20000);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let z = Normal::new(0.0, 1e-3).unwrap();
        let (n, mut total) = (20000, 0.0);
        for _ in 0..n {
            let e: Vec<f64> = xs.iter().map(|_| z.sample(&mut rng)).collect();
            let m = e.iter().sum::<f64>() / 6.0;
            let b = xs.iter().zip(&e).map(|(x, e)| x * e).sum::<f64>()
                / xs.iter().map(|x| x * x).sum::<f64>();
            total += xs
                .iter()
                .zip(&e)
                .map(|(x, e)| (e - m - b * x).abs())
                .fold(0.0, f64::max);
        }
        let reference = total / n as f64;
        // each mean has a relative scatter of about 0.4/sqrt(20000) = 0.3 %
        assert!(
            (floor / reference - 1.0).abs() < 0.015,
            "{floor:.4e} vs {reference:.4e}"
        );
        // about 1.3 u for six points: well above one u, below the largest of six |N(0, u)|
        assert!(floor > 1.0e-3 && floor < 1.6e-3, "{floor}");
        let doubled: Vec<FitPoint> = pts.iter().map(|p| FitPoint { uy: 2e-3, ..*p }).collect();
        let f2 = york_fit(&doubled).unwrap();
        let floor2 = linear_nonlinearity(&doubled, &f2, 20000);
        assert!((floor2 / floor - 2.0).abs() < 1e-9, "{floor2} vs {floor}");
    }

    /// Six dwells of white noise, one of them with ten times the noise (a transient): that
    /// step is flagged, and its noise, pooled, raises every step's u alike (the weights stay
    /// equal). Over 300 sets of clean dwells at most 2 of 1800 are flagged.
    #[test]
    fn an_outlier_dwell_is_flagged_and_pooled() {
        use rand::SeedableRng;
        use rand_distr::{Distribution, Normal};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(21);
        let z = Normal::new(0.0, 1.0).unwrap();
        let mut dwell = |sigma: f64| {
            let samples: Vec<(f64, f64)> = (0..300)
                .map(|i| (i as f64 * 0.01, sigma * z.sample(&mut rng)))
                .collect();
            dut_mean(&samples).unwrap()
        };
        let mut flagged = 0;
        for _ in 0..300 {
            let clean: Vec<DutMean> = (0..6).map(|_| dwell(0.005)).collect();
            flagged += pooled_u(&clean).iter().filter(|(_, o)| *o).count();
        }
        println!("{flagged} of 1800 clean dwells flagged");
        assert!(flagged <= 2, "{flagged} clean dwells of 1800 flagged");
        let mut means: Vec<DutMean> = (0..5).map(|_| dwell(0.005)).collect();
        means.insert(2, dwell(0.05));
        let pooled = pooled_u(&means);
        let flags: Vec<bool> = pooled.iter().map(|p| p.1).collect();
        assert_eq!(flags, [false, false, true, false, false, false]);
        // equal dwells: one u for all, about sqrt((5 + 100)/6) = 4.2 times the clean one
        let clean = 0.005 / 300f64.sqrt();
        for (u, _) in &pooled {
            assert!((u - pooled[0].0).abs() < 1e-12 * u);
            assert!(u / clean > 2.5 && u / clean < 7.0, "{u} vs {clean}");
        }
    }

    #[test]
    fn dut_mean_u_is_sigma_over_sqrt_n_for_white_noise_and_larger_when_correlated() {
        use rand::SeedableRng;
        use rand_distr::{Distribution, Normal};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let nd = Normal::new(0.0, 1.0).unwrap();
        let n = 4096;
        let white: Vec<(f64, f64)> = (0..n)
            .map(|i| (i as f64 * 0.01, nd.sample(&mut rng)))
            .collect();
        let u = dut_mean(&white).unwrap().u;
        let expect = 1.0 / (n as f64).sqrt();
        assert!(u > 0.6 * expect && u < 1.8 * expect, "{u} vs {expect}");
        // AR(1) with φ = 0.95: the mean's std is σ·sqrt((1+φ)/(1−φ))/√n, ~6× the naive one
        let phi: f64 = 0.95;
        let mut v = 0.0;
        let ar: Vec<(f64, f64)> = (0..n)
            .map(|i| {
                v = phi * v + (1.0 - phi * phi).sqrt() * nd.sample(&mut rng);
                (i as f64 * 0.01, v)
            })
            .collect();
        let u = dut_mean(&ar).unwrap().u;
        let truth = ((1.0 + phi) / (1.0 - phi)).sqrt() / (n as f64).sqrt();
        assert!(u > 0.6 * truth && u < 1.8 * truth, "{u} vs {truth}");
        assert!(dut_mean(&white[..5]).unwrap_err().contains("at least 8"));
    }
}
