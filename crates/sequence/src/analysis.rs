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
//! - **DUT mean** `y` of its samples in the dwell, and its `u` from the DUT's own noise, on its
//!   residual against the table's reference: the overlapping Allan variance at every octave
//!   `τ <= T/4` with its degrees of freedom, a white + Gauss-Markov + rate-random-walk model
//!   fitted to it by maximum likelihood, and the variance of a `T`-second mean from the model
//!   ([`fit_noise`], [`NoiseModel::mean_variance`]): for white noise `σ/√n`; for correlated
//!   samples larger than the sample standard deviation over `√n` would say. By default
//!   (`dut_noise = "pooled"`) the steps' Allan variances are pooled at each `τ`, weighted by
//!   their degrees of freedom, and one model serves every step ([`pooled_u`]): a single short
//!   dwell has few degrees of freedom, and noisy weights would move the fitted SF of a
//!   nonlinear DUT by more than its `u` says. The `u` is widened by Student's t for the fit's
//!   degrees of freedom ([`coverage_factor`]). A dwell whose noise stands out is flagged, and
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
//!
//! The per-dwell statistics (the input rate, the DUT mean and the pooling of its `u`) are in a
//! private submodule, `analysis/dwell.rs`, and re-exported here; this module holds the records,
//! the fits and [`analyse`].

use serde::Serialize;

use crate::config::{DutNoise, Sequence};

mod dwell;
mod linearity;
mod noise;

pub use dwell::{
    DISTURBED_K, DISTURBED_PAD, DUT_NOISE_OUTLIER, DutMean, InputRate, PooledU, RESIDUAL_MAX_U,
    dut_mean, input_rate, input_rate_over, pooled_u, reference_gaps, reference_residuals,
    steady_windows,
};
pub use linearity::linear_nonlinearity;
pub use noise::{AvarPoint, NoiseModel, avar_points, coverage_factor, edf_white, fit_noise, pool};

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
    /// The fraction of the dwell the table's windows cover ([`InputRate::coverage`]).
    pub reference_coverage: f64,
    /// The longest stretch of the dwell without a table window, s.
    pub reference_longest_gap_s: f64,
    /// The step's own sampling `u` of the uncovered part ([`InputRate::gap_u`]): in
    /// `input_rate_u` as such with `dut_noise = "per-step"`; by default `input_rate_u` holds
    /// instead the steps' pooled gap term (the mean of their squares), as the DUT's noise is
    /// pooled, so a step short of more windows than the others can show this above its
    /// `input_rate_u` (`docs/sequence.md`, "Outputs").
    pub input_rate_gap_u: f64,
    /// The part of `input_rate_u` independent between windows ([`InputRate::independent_u`]),
    /// taken out of the DUT's `u` (it is in the residual the DUT's noise is measured on).
    pub input_rate_independent_u: f64,
    /// The windows cover less than [`MIN_COVERAGE`] of the dwell: windows were missed (the
    /// service dropped them, or had no fused rate); `input_rate_u` includes the sampling
    /// error, and the step is worth repeating.
    pub reference_incomplete: bool,
    /// DUT mean, output unit.
    pub dut_mean: f64,
    /// Its standard uncertainty: from the DUT's noise model fitted to the Allan variance
    /// (pooled over the steps unless `dut_noise = "per-step"`), less the table's noise the
    /// residual holds, times `dut_mean_u_coverage_factor`.
    pub dut_mean_u: f64,
    /// The degrees of freedom of `dut_mean_u` before widening (Satterthwaite, from the noise
    /// model fit's covariance; infinite for a noise-free record).
    pub dut_mean_u_dof: f64,
    /// The Student-t factor `t_ν(0.97725)/2` already in `dut_mean_u` (1 for many degrees of
    /// freedom), so that ±2 `dut_mean_u` covers 95.45 % as for a normal error.
    pub dut_mean_u_coverage_factor: f64,
    /// The `u` from the noise model fitted to this step's own Allan variance alone (of the
    /// residual against the reference; not widened).
    pub dut_mean_u_own: f64,
    /// The `u` the raw DUT samples' own noise model would give: with the table's rate
    /// fluctuation (its ripple) counted as DUT noise. For comparison only.
    pub dut_mean_u_raw: f64,
    /// The step's own noise was an outlier among the steps' (a disturbed dwell, worth
    /// repeating; see [`pooled_u`]).
    pub dut_noise_outlier: bool,
    /// DUT samples averaged.
    pub dut_samples: usize,
    /// The dwell's DUT samples left out of its mean: those in the long gaps of the table's
    /// reference ([`reference_gaps`]), which have no reference to be compared with.
    pub dut_samples_in_reference_gaps: usize,
    /// The dwell's windows left out because the table was off its steady rate there, and
    /// those next to them ([`steady_windows`]); the DUT's samples over them are left out too
    /// (in `dut_samples_in_reference_gaps`).
    pub reference_disturbed_windows: usize,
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
    /// The overlapping Allan deviation `(τ s, σ output unit)` over the dwell of the DUT's
    /// residual against the table's reference (the DUT's own noise).
    pub allan: Vec<(f64, f64)>,
}

/// A dwell whose table windows cover less than this fraction is flagged
/// ([`StepResult::reference_incomplete`]).
pub const MIN_COVERAGE: f64 = 0.95;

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
    /// The DUT's noise model fitted to the steps' pooled Allan variances (`dut_noise =
    /// "pooled"`; absent per step, or for a noise-free DUT), in physical units.
    pub dut_noise_model: Option<DutNoiseModel>,
    /// Per step and run.
    pub steps: Vec<StepResult>,
}

/// The DUT's noise model in the output unit and seconds ([`NoiseModel`] in samples).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct DutNoiseModel {
    /// The sample interval the model is in, s (mean over the steps).
    pub sample_interval_s: f64,
    /// White noise per sample, output unit (the angle random walk `N = this·√τ0`).
    pub white_per_sample: f64,
    /// Angle random walk `N`, output unit·√s.
    pub angle_random_walk: f64,
    /// The Gauss-Markov term's standard deviation, output unit.
    pub gauss_markov: f64,
    /// Its correlation time, s.
    pub gauss_markov_correlation_s: f64,
    /// Rate random walk `K`, output unit/√s.
    pub rate_random_walk: f64,
    /// Allan points (octaves) fitted.
    pub points: usize,
}

impl DutNoiseModel {
    fn new(m: &NoiseModel, tau0: f64) -> Self {
        DutNoiseModel {
            sample_interval_s: tau0,
            white_per_sample: m.white.sqrt(),
            angle_random_walk: (m.white * tau0).sqrt(),
            gauss_markov: m.gauss_markov.sqrt(),
            gauss_markov_correlation_s: m.correlation_samples * tau0,
            rate_random_walk: (m.random_walk / tau0).sqrt(),
            points: m.points,
        }
    }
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
    // The table's windows where it is at its steady rate ([`steady_windows`]), and the DUT's
    // samples of the dwell less those in the long gaps they leave: compared with the table
    // over the same stretches ([`input_rate_over`]).
    let (reference, disturbed) = steady_windows(&r.reference, r.dwell_start_s, r.dwell_end_s);
    let holes = reference_gaps(&reference, r.dwell_start_s, r.dwell_end_s);
    let in_hole = |t: f64| holes.iter().any(|&(a, b)| t > a && t < b);
    let all = r
        .dut
        .iter()
        .filter(|(t, _)| *t >= r.dwell_start_s && *t <= r.dwell_end_s)
        .count();
    let dwell: Vec<(f64, f64)> = r
        .dut
        .iter()
        .copied()
        .filter(|(t, _)| *t >= r.dwell_start_s && *t <= r.dwell_end_s && !in_hole(*t))
        .collect();
    let ir = input_rate_over(
        &reference,
        r.dwell_start_s,
        r.dwell_end_s,
        seq.reference_correlation,
        !holes.is_empty(),
    )
    .ok_or_else(|| err("no table window lies inside the dwell".into()))?;
    let (x, ux) = (ir.rate, ir.u);
    // The DUT's noise on its residual against the reference; its mean on the raw samples.
    let residual = reference_residuals(
        &dwell,
        &reference,
        (r.dwell_start_s, r.dwell_end_s),
        seq.dut.scale_factor / k,
    )
    .ok_or_else(|| err("no table window to take the DUT's residual against".into()))?;
    let dm = dut_mean(&residual).map_err(err)?;
    let raw = dut_mean(&dwell).map_err(err)?;
    let (y, uy) = (raw.mean, dm.u);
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
        reference_coverage: ir.coverage,
        reference_longest_gap_s: ir.longest_gap_s,
        input_rate_gap_u: ir.gap_u / k,
        input_rate_independent_u: ir.independent_u / k,
        reference_incomplete: ir.coverage < MIN_COVERAGE,
        dut_mean: y,
        dut_mean_u: uy,
        dut_mean_u_dof: dm.dof,
        dut_mean_u_coverage_factor: 1.0,
        dut_mean_u_own: uy,
        dut_mean_u_raw: raw.u,
        dut_noise_outlier: false,
        dut_samples: dwell.len(),
        dut_samples_in_reference_gaps: all - dwell.len(),
        reference_disturbed_windows: disturbed,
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
    let mut dut_noise_model = None;
    if seq.dut_noise == DutNoise::Pooled {
        let (pooled, model) = pooled_u(&means);
        let tau0 = means.iter().map(|m| m.tau0).sum::<f64>() / means.len().max(1) as f64;
        dut_noise_model = model.map(|m| DutNoiseModel::new(&m, tau0));
        for (i, p) in pooled.into_iter().enumerate() {
            points[i].uy = p.u;
            steps[i].dut_mean_u = p.u;
            steps[i].dut_mean_u_dof = p.dof;
            steps[i].dut_noise_outlier = p.outlier;
        }
        // A step whose DUT samples in the reference's long gaps were left out has a mean of
        // fewer samples, and a larger u: its variance is spread over the steps, as the gap
        // variance is below, so that the steps keep their weights (a nonlinear DUT's weighted
        // line otherwise leaves the designed one: seed 101 of the honesty test, one step of
        // 111 samples against 150, weighed 0.74 of the others, moved the noise-free DUT's SF
        // by 2.3 of its u). The step is flagged (`reference_incomplete`) when the gaps are
        // more than 5 % of it.
        if steps.iter().any(|s| s.dut_samples_in_reference_gaps > 0) {
            let n = points.len().max(1) as f64;
            let mean2 = points.iter().map(|p| p.uy * p.uy).sum::<f64>() / n;
            for (p, st) in points.iter_mut().zip(steps.iter_mut()) {
                p.uy = mean2.sqrt();
                st.dut_mean_u = p.uy;
            }
        }
        // The sampling error of missing windows, pooled likewise: a step short of windows
        // would otherwise weigh less, and for a nonlinear DUT the weighted line then leaves
        // the designed one (docs/sequence.md). Its variance is spread over the steps, the
        // step is flagged.
        let n = steps.len().max(1) as f64;
        let gap2 = steps
            .iter()
            .map(|s| s.input_rate_gap_u.powi(2))
            .sum::<f64>()
            / n;
        for (p, st) in points.iter_mut().zip(steps.iter_mut()) {
            let rest = (p.ux * p.ux - st.input_rate_gap_u.powi(2)).max(0.0);
            p.ux = (rest + gap2).sqrt();
            st.input_rate_u = p.ux;
        }
    }
    // The residual's noise holds the table's noise independent between windows, which
    // `u_x` holds already: out of `u_y`, once (docs/sequence.md). The degrees of freedom of
    // what is left: `ν·((V − c)/V)²` (the subtracted part is not estimated). Then widened by
    // Student's t for those degrees of freedom, so that ±2u covers what it says.
    let sf = seq.dut.scale_factor;
    for (p, st) in points.iter_mut().zip(steps.iter_mut()) {
        let table = sf * st.input_rate_independent_u;
        let v = p.uy * p.uy;
        let rest = (v - table * table).max(0.0);
        if v > 0.0 && st.dut_mean_u_dof.is_finite() {
            st.dut_mean_u_dof *= (rest / v).powi(2);
        }
        let k = if rest > 0.0 {
            coverage_factor(st.dut_mean_u_dof)
        } else {
            1.0
        };
        p.uy = k * rest.sqrt();
        st.dut_mean_u = p.uy;
        st.dut_mean_u_coverage_factor = k;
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
    let (run_scale_factors, repeatability_ppm) = repeatability(seq.runs, records, &points)?;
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
        dut_noise_model,
        steps,
    })
}

/// Each run's own scale factor (a York fit of its points, for runs of two points or more)
/// and the repeatability: their sample standard deviation in ppm of their mean, with two runs
/// or more (`runs` > 1).
fn repeatability(
    runs: u32,
    records: &[StepRecord],
    points: &[FitPoint],
) -> Result<(Vec<f64>, Option<f64>), AnalysisError> {
    let mut run_scale_factors = Vec::new();
    if runs > 1 {
        for run in 0..runs {
            let pts: Vec<FitPoint> = records
                .iter()
                .zip(points)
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
    Ok((run_scale_factors, repeatability_ppm))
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

    /// A sequence of steps at `rates` (°/s), each held `dwell_s`, reached at `accel` °/s² and
    /// settled `settle_s`, with a unit-SF DUT.
    fn sequence(accel: f64, settle_s: f64, rates: &[f64], dwell_s: f64) -> Sequence {
        let mut text = format!(
            "unit = \"deg/s\"\naccel = {accel:?}\nsettle_s = {settle_s:?}\n[dut]\n\
             scale_factor = 1.0\nfull_scale = 100.0\n\
             link = {{ kind = \"ascii\", path = \"/dev/null\", columns = \"rate\" }}\n"
        );
        for r in rates {
            text.push_str(&format!("[[step]]\nrate = {r:?}\ndwell_s = {dwell_s:?}\n"));
        }
        Sequence::from_toml(&text, "seq.toml").unwrap()
    }

    /// The records of `seq`'s steps, step `k` from `t0 = 10·k` s, its dwell `n` × 10 ms: `n`
    /// table windows of 10 ms ending at `t0 + (i + 1)·0.01` (u 1e-5 °/s), bar those for which
    /// `gap(k, i)`, each at `window(k, rate, b)` °/s (`rate` the step's, `b` the window's end);
    /// and `n` DUT samples 10 ms apart from `t0 + dut_offset_s`, each `dut(k, rate, t)`.
    fn records(
        seq: &Sequence,
        n: usize,
        gap: impl Fn(usize, usize) -> bool,
        window: impl Fn(usize, f64, f64) -> f64,
        dut_offset_s: f64,
        mut dut: impl FnMut(usize, f64, f64) -> f64,
    ) -> Vec<StepRecord> {
        let d2r = std::f64::consts::PI / 180.0;
        seq.steps
            .iter()
            .enumerate()
            .map(|(k, st)| {
                let t0 = 10.0 * k as f64;
                let reference = (0..n)
                    .filter(|&i| !gap(k, i))
                    .map(|i| {
                        let b = t0 + (i + 1) as f64 * 0.01;
                        WindowRate {
                            t: b,
                            window_s: 0.01,
                            rate: window(k, st.rate, b) * d2r,
                            u: 1e-5 * d2r,
                        }
                    })
                    .collect();
                let dut = (0..n)
                    .map(|i| {
                        let t = t0 + dut_offset_s + i as f64 * 0.01;
                        (t, dut(k, st.rate, t))
                    })
                    .collect();
                StepRecord {
                    run: 0,
                    step: k,
                    dwell_start_s: t0,
                    dwell_end_s: t0 + n as f64 * 0.01,
                    dut,
                    reference,
                }
            })
            .collect()
    }

    /// The mean of `f` over the 10 ms window ending at `b`, from its value at the middles of
    /// 100 equal parts.
    fn window_mean(f: impl Fn(f64) -> f64, b: f64) -> f64 {
        (0..100)
            .map(|j| f(b - 0.01 + (j as f64 + 0.5) * 1e-4))
            .sum::<f64>()
            / 100.0
    }

    /// Four steps, the table's rate rippling; one dwell lacks a fifth of its windows: it is
    /// flagged, its sampling error is pooled over the steps (every step's `u_x` alike, the
    /// weights equal), and the DUT's u is that of its own noise, not of the ripple.
    #[test]
    fn a_dwell_short_of_windows_is_flagged_and_its_sampling_error_pooled() {
        let seq = sequence(20.0, 1.0, &[10.0, -10.0, 50.0, -50.0], 4.0);
        let mut g = linearity::Gauss::new(7);
        let ripple = |t: f64| 0.02 * (std::f64::consts::TAU * 1.3 * t).sin();
        let records = records(
            &seq,
            400,
            |k, i| k == 2 && (100..180).contains(&i),
            |_, rate, b| rate + ripple(b - 0.005),
            0.005,
            |_, rate, t| rate + ripple(t) + 0.01 * g.next(),
        );
        let r = analyse(&seq, &records).unwrap();
        let flags: Vec<bool> = r.steps.iter().map(|s| s.reference_incomplete).collect();
        assert_eq!(flags, [false, false, true, false]);
        assert!((r.steps[2].reference_coverage - 0.795).abs() < 0.01);
        // The DUT's 80 samples in the 0.8 s gap are left out: DUT and table compared over the
        // same 3.2 s, so the gap's ripple is in neither mean.
        let kept: Vec<(usize, usize)> = r
            .steps
            .iter()
            .map(|s| (s.dut_samples, s.dut_samples_in_reference_gaps))
            .collect();
        assert_eq!(kept, [(400, 0), (400, 0), (320, 80), (400, 0)]);
        let s2 = &r.steps[2];
        let u = s2.dut_mean_u.hypot(s2.input_rate_u);
        assert!((s2.dut_mean - s2.input_rate).abs() < 2.0 * u, "{s2:?}");
        let ux: Vec<f64> = r.steps.iter().map(|s| s.input_rate_u).collect();
        for u in &ux {
            assert!((u / ux[0] - 1.0).abs() < 1e-3, "{ux:?}");
        }
        // the short step's larger DUT variance spread over the steps: the weights stay equal
        // (to the coverage factors of the steps' degrees of freedom)
        let uy: Vec<f64> = r.steps.iter().map(|s| s.dut_mean_u).collect();
        for u in &uy {
            assert!((u / uy[0] - 1.0).abs() < 2e-3, "{uy:?}");
        }
        // the DUT's own u in every dwell: its white noise (0.01 over 400 samples: 5e-4; over
        // 320, 5.6e-4), not the ripple's (the residual has no stretch across the gap)
        for s in &r.steps {
            let own = s.dut_mean_u_own;
            assert!(own > 2.5e-4 && own < 1e-3, "{own}");
            assert!(s.dut_mean_u_raw > 2.0 * own, "{} {own}", s.dut_mean_u_raw);
        }
    }

    /// The table disturbed while its reference has a gap (a stall on a starved machine: the
    /// estimator skips windows and the control loop is late): +0.01 °/s for 80 ms in a 1.5 s
    /// dwell, as seen on the virtual bench, the rate's fluctuation elsewhere 1e-3 °/s. A
    /// noise-free DUT sees the disturbance, the table's windows do not: the dwell's point
    /// compares the two over the stretches the windows cover, so it is the truth there to
    /// rounding; the whole dwell's DUT mean would be 0.01·0.08/1.5 = 5.3e-4 °/s off, ten
    /// times the gap term a `σ_ω`-sized gap would have been given.
    #[test]
    fn a_disturbance_in_a_reference_gap_is_left_out_of_both_means() {
        let seq = sequence(200.0, 0.5, &[20.0, -20.0], 1.5);
        let bump = |k: usize, t: f64| {
            if k == 1 && (0.17..0.25).contains(&(t - 10.0 * k as f64)) {
                0.01
            } else {
                0.0
            }
        };
        let ripple = |k: usize, t: f64| 1e-3 * (std::f64::consts::TAU * 3.0 * t).sin() + bump(k, t);
        // each window's rate its mean of the ripple, to 1e-6 (the bump is window-aligned)
        let records = records(
            &seq,
            150,
            |k, i| k == 1 && (17..25).contains(&i),
            |k, rate, b| rate + window_mean(|t| ripple(k, t), b),
            0.005,
            |k, rate, t| rate + ripple(k, t),
        );
        let gaps = reference_gaps(&records[1].reference, 10.0, 11.5);
        assert_eq!(gaps.len(), 1, "{gaps:?}");
        assert!((gaps[0].0 - 10.17).abs() < 1e-9 && (gaps[0].1 - 10.25).abs() < 1e-9);
        assert!(reference_gaps(&records[0].reference, 0.0, 1.5).is_empty());
        let r = analyse(&seq, &records).unwrap();
        let s = &r.steps[1];
        assert_eq!((s.dut_samples, s.dut_samples_in_reference_gaps), (142, 8));
        assert!(
            (s.dut_mean - s.input_rate).abs() < 5e-5,
            "y − x = {:e}",
            s.dut_mean - s.input_rate
        );
        let all_mean = records[1].dut.iter().map(|p| p.1).sum::<f64>() / 150.0;
        assert!(
            (all_mean - s.input_rate - 0.01 * 8.0 / 150.0).abs() < 5e-5,
            "{all_mean} {}",
            s.input_rate
        );
    }

    /// A transient in a dwell (a stall of the control loop: the table 12 °/s off for 0.15 s
    /// of a 1.5 s dwell at −90 °/s, a fast half-sine): the windows over it and next to it are
    /// left out, and the DUT's samples over them; the point is the table at its steady rate,
    /// and a noise-free DUT's mean agrees with it. Averaged whole, the DUT's point samples and
    /// the table's 10 ms windows see the transient differently (the windows' mean of the
    /// half-sine against its samples at 100 Hz), and the steady rate is off by 0.76 °/s in
    /// both.
    #[test]
    fn a_transient_in_a_dwell_is_left_out_of_both_means() {
        let seq = sequence(200.0, 0.5, &[90.0, -90.0], 1.5);
        let d2r = std::f64::consts::PI / 180.0;
        let rate = |k: usize, x: f64, t: f64| {
            let s = t - 10.0 * k as f64 - 0.4;
            let kick = if k == 1 && (0.0..0.15).contains(&s) {
                -12.0 * (std::f64::consts::PI * s / 0.15).sin()
            } else {
                0.0
            };
            x + 1e-3 * (std::f64::consts::TAU * 3.0 * t).sin() + kick
        };
        let records = records(
            &seq,
            150,
            |_, _| false,
            |k, x, b| window_mean(|t| rate(k, x, t), b),
            0.0037,
            rate,
        );
        let (kept, removed) = steady_windows(&records[0].reference, 0.0, 1.5);
        assert_eq!(
            (kept.len(), removed),
            (150, 0),
            "a quiet dwell keeps every window"
        );
        let r = analyse(&seq, &records).unwrap();
        let s = &r.steps[1];
        // the half-sine's windows (15, bar its first and last, which stay under 8 scatters:
        // the ripple's 1e-3) and five windows either side
        assert!((23..=27).contains(&s.reference_disturbed_windows), "{s:?}");
        assert_eq!(s.dut_samples + s.dut_samples_in_reference_gaps, 150);
        assert!(
            (23..=27).contains(&s.dut_samples_in_reference_gaps),
            "{s:?}"
        );
        assert!((s.input_rate + 90.0).abs() < 2e-4, "{s:?}");
        assert!(
            (s.dut_mean - s.input_rate).abs() < 2e-4,
            "y − x = {:e}",
            s.dut_mean - s.input_rate
        );
        // whole, the two means are off the steady rate by the transient's mean over the dwell,
        // 12·(2/π)·0.15/1.5 = 0.76 °/s, and off each other by far more than the u
        let whole_y = records[1].dut.iter().map(|p| p.1).sum::<f64>() / 150.0;
        let whole_x = records[1]
            .reference
            .iter()
            .map(|w| w.rate / d2r)
            .sum::<f64>()
            / 150.0;
        let kick = 12.0 * std::f64::consts::FRAC_2_PI * 0.1;
        assert!((whole_x + 90.0 + kick).abs() < 0.01, "{whole_x}");
        assert!((whole_y - whole_x).abs() > 1e-3, "{whole_y} {whole_x}");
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
}
