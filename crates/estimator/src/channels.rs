//! Channel models: how each sensor's raw output maps to a rate, with the variance of that rate
//! and its sensitivity to each per-run bias (method.md, "What each channel gives").
//!
//! - Gyro: `y = M_g·ω/u + b0 + b + n` ⇒ `ω = u·(ŷ − b0)/M_g`, `ŷ` the window's location fit.
//! - Tangential accelerometer: `ω̄_n = ω̃_{n−1} + g/(M_τ·K_τ·r) · ∫ (â − b0)·K dt / M_osc`. The
//!   change of the window-average rate between consecutive windows is exactly the integral of
//!   `ε` against the triangle `K` that rises over the previous window and falls over this one
//!   (unit height, area `W`); it is computed as the `K`-weighted mean of the samples of both
//!   windows times the midpoint spacing `D`. This is a linear estimate (a weighted mean, not the
//!   law's ML; with the per-sample model its per-sample variance is the erf law's plain
//!   `σ² + d²/3`). Re-anchored each window to the previous fused rate `ω̃_{n−1}`, whose noise
//!   variance and bias sensitivities it inherits, plus the covariance through the previous
//!   window's samples, which the previous integral also used; without a previous fused rate it is
//!   not used.
//! - Centripetal accelerometer: `ω = sign(ω̃)·√(g·(â − b0)/(M_c·K_c·r))`, delta-method variance
//!   `(g/(2·M_c·K_c·r·|ω|))²·var(â)`. `â − b0 ≤ 0`, or `ω²` not significantly above zero
//!   (fewer than `centripetal_min_snr` standard uncertainties, bias included), rejects the channel:
//!   there the square root is strongly non-linear, the delta method fails and the estimate is
//!   biased upwards, while the channel's information about `ω` (`∝ ω²`) vanishes anyway. The sign
//!   comes from the other channels of the same window, else from the previous fused rate.
//! - Encoder: the systematic error `Δα0` is removed by interpolating the table at the read angle
//!   (the error is far below the table's angle step, so reading it at the read rather than the true
//!   angle changes nothing), the angles are unwrapped across 2π, and the rate is the slope of an
//!   ML straight-line fit of angle against time with the random error's law (the mixture, each
//!   component widened by the quantisation variance `q²/12`, `q = 2π/counts_per_turn`, and by
//!   the time stamps' jitter read as angle, `(ω·σ_t)²`, `σ_t` = `time_jitter_s` and `ω` the
//!   window's end-to-end slope; where the rows carry each reading's own time uncertainty `u_i`
//!   (`encoder_time_u`, the reading's whole time uncertainty, in place of `σ_t`), each reading's
//!   law is widened by its own `(ω·u_i)²`, see [`RateContext::time_u`]). Angle
//!   errors are i.i.d., so fitting the angles (rather than differencing them, which makes the
//!   differences MA(1)-correlated) is efficient: Gaussian errors give `var = σ²/Σ(t−t̄)² ≈
//!   12σ²/(N·W²)`, against `2σ²/W²` for the end-to-end difference `(α_N − α_1)/W`. The slope of a
//!   least-squares line through a quadratic angle is the rate at the window's centre, which is the
//!   window-average rate for a constant acceleration. The slope is multiplied by `M_osc`.
//!   (In code the fit is a polynomial whose mean derivative is taken, of a degree set by the
//!   number of samples, see [`EncoderChannel::degree`]: a cubic on many, down to the line on two.
//!   Across contiguous windows the fusion estimator starts each window's fit at the previous
//!   window's last sample, so that a short window, such as 10 ms at a 250 Hz SYNC, still spans
//!   its whole width and has the two samples a line needs.)
//!
//! Clock: the `t` column is the device clock, `t = n·T0`, while the true sample period is
//! `T = T0/M_osc` (eq. 10–11), so true time is `t/M_osc`. A rate obtained by *integrating* over
//! device time (tangential, eq. 12) comes out `M_osc` times the true one and is divided by
//! `M_osc`; a rate obtained by *differentiating* against device time (the encoder's slope) comes
//! out `1/M_osc` times the true one and is multiplied by `M_osc`. The gyro and the centripetal
//! accelerometer do not use time.

use std::f64::consts::{PI, TAU};

use ratebench_core::config::{BiasModel, EncoderModel, SensorModel, Sigma, SystematicTable};

use crate::laws::ErrorLaw;
use crate::ml::{
    CubicPrior, LineFit, LocationFit, MlSettings, fit_location, fit_poly_per_sample,
    fit_poly_widened, fit_poly_with_prior, ls_trend,
};

mod fit;

pub(crate) use fit::birge_widening;
pub use fit::{TAIL_MAX_READINGS, slope_coefficients, tail_scale, tail_scale_each};
use fit::{misfit_factor, misfit_factor_each};

/// Which flavour of per-channel estimate a method uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Flavour {
    /// Maximum likelihood with the law the bias model implies; per-run bias added as `d_res²/3`.
    Ml,
    /// Gaussian least squares (sample mean / LS line) with the plain variance; per-run bias added.
    LeastSquares,
    /// The paper read literally: erf-law ML with the bias drawn per sample, the uncertainty the
    /// noise's `σ̂/√N`, no bias term.
    Paper,
}

/// Fewest degrees of freedom of an estimated sigma: with `ν` of them the standardised error
/// follows Student's t with `ν` degrees of freedom, whose variance `ν/(ν − 2)` is finite
/// only from 3 on.
pub const ESTIMATE_MIN_DOF: usize = 3;

/// The factor a variance computed with an estimated sigma (`ν` degrees of freedom) is widened
/// by: the variance of Student's t, `ν/(ν − 2)` (infinite below [`ESTIMATE_MIN_DOF`]).
pub fn student_t_factor(dof: usize) -> f64 {
    if dof < ESTIMATE_MIN_DOF {
        f64::INFINITY
    } else {
        dof as f64 / (dof as f64 - 2.0)
    }
}

/// Fewest samples a sensor channel with an estimated sigma needs in a window: its fit takes
/// the centre value and the slope, so `ESTIMATE_MIN_DOF + 2`.
pub const SENSOR_ESTIMATE_MIN_SAMPLES: usize = ESTIMATE_MIN_DOF + 2;

/// Fewest samples the tangential channel with an estimated sigma needs over its span: its
/// sigma comes from the residuals about a quadratic, `ESTIMATE_MIN_DOF + 3`.
pub const TANGENTIAL_ESTIMATE_MIN_SAMPLES: usize = ESTIMATE_MIN_DOF + 3;

/// Index of each per-run bias source in a sensitivity vector.
pub const BIAS_GYRO: usize = 0;
/// The tangential accelerometer's bias.
pub const BIAS_TANGENTIAL: usize = 1;
/// The centripetal accelerometer's bias.
pub const BIAS_CENTRIPETAL: usize = 2;

/// A channel's rate over a window, before fusion.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RateEst {
    /// Rate, rad/s.
    pub omega: f64,
    /// Variance from the window's random errors, (rad/s)².
    pub v_noise: f64,
    /// Rate error per unit of each per-run bias (channel unit), see [`BIAS_GYRO`].
    pub sens: [f64; 3],
    /// Samples used.
    pub n: usize,
    /// Solver iterations.
    pub iterations: u32,
    /// Whether the solver converged.
    pub converged: bool,
    /// The factor the consistency gate's threshold is multiplied by for this rate: 1 for a
    /// Gaussian error; above 1 where the rate's error has heavier tails than a Gaussian of its
    /// variance (the encoder's few-sample rates, whose error is a mixture of Gaussians), so that
    /// the gate refuses a sound channel no more often than it would a Gaussian one, see
    /// [`tail_scale`].
    pub gate_scale: f64,
}

impl RateEst {
    /// Total variance with per-run bias variances `bias_var` (channel unit²).
    pub fn total_variance(&self, bias_var: &[f64; 3]) -> f64 {
        self.v_noise
            + self
                .sens
                .iter()
                .zip(bias_var)
                .map(|(s, v)| s * s * v)
                .sum::<f64>()
    }
}

/// A gyro or accelerometer's error model, ready to fit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SensorChannel {
    /// Scale factor `M`.
    pub scale: f64,
    /// Nominal bias `b0`.
    pub bias: f64,
    /// `d_res`.
    pub d_res: f64,
    /// Bias model.
    pub bias_model: BiasModel,
    /// Sigma, or `None` to estimate it.
    pub sigma: Option<f64>,
}

impl SensorChannel {
    /// From the config's model.
    pub fn from_model(m: &SensorModel) -> Self {
        SensorChannel {
            scale: m.scale,
            bias: m.bias,
            d_res: m.residual_bias_range(),
            bias_model: m.bias_model,
            sigma: match m.sigma {
                Some(Sigma::Fixed(s)) => Some(s),
                _ => None,
            },
        }
    }

    /// The variance of the per-run bias the flavour adds (channel unit²).
    pub fn bias_variance(&self, flavour: Flavour) -> f64 {
        match (flavour, self.bias_model) {
            (Flavour::Paper, _) | (_, BiasModel::PerSample) => 0.0,
            (_, BiasModel::PerRun) => self.d_res * self.d_res / 3.0,
        }
    }

    /// Fits the value at the centre time `t̄` of `y` against `t`, less the nominal bias (channel
    /// unit). The samples are first detrended by their least-squares slope, so that a rate or
    /// acceleration that changes within the window does not distort the law's fit (for a
    /// symmetric sample layout the slope is orthogonal to the centre value, so this costs no
    /// efficiency); the centre value is the window average for a linear trend. `scratch` is
    /// reused between calls.
    pub fn fit(
        &self,
        t: &[f64],
        y: &[f64],
        flavour: Flavour,
        ml: &MlSettings,
        scratch: &mut Vec<f64>,
    ) -> TrendFit {
        let est = self.sigma.is_none();
        let n = y.len() as f64;
        let (tbar, m2, slope, _) = ls_trend(t, y, false);
        scratch.clear();
        scratch.extend(t.iter().zip(y).map(|(t, y)| y - slope * (t - tbar)));
        let y = &scratch[..];
        // With sigma estimated, the start law's sigma is a placeholder the solver replaces.
        let s = self.sigma.unwrap_or(1.0);
        let per_sample = self.bias_model == BiasModel::PerSample;
        let gaussian = ErrorLaw::gaussian(s);
        let erf = ErrorLaw::erf(self.d_res, s);
        let mut fit = match flavour {
            Flavour::Ml if per_sample => {
                fit_location(&erf.or(gaussian).unwrap_or(PLACEHOLDER), y, est, ml)
            }
            Flavour::Ml => fit_location(&gaussian.unwrap_or(PLACEHOLDER), y, est, ml),
            Flavour::LeastSquares => {
                let mut f = fit_location(&gaussian.unwrap_or(PLACEHOLDER), y, est, ml);
                if per_sample && !est {
                    // The plain variance of the erf law: σ² + d²/3 per sample.
                    f.variance = (s * s + self.d_res * self.d_res / 3.0) / n;
                }
                f
            }
            Flavour::Paper => {
                let mut f = fit_location(&erf.or(gaussian).unwrap_or(PLACEHOLDER), y, est, ml);
                f.variance = f.sigma * f.sigma / n;
                f
            }
        };
        if est && n > 2.0 {
            // One more degree of freedom went into the slope; and the standardised error of a
            // mean with an estimated sigma is Student's t with n − 2 degrees of freedom.
            fit.variance *= (n - 1.0) / (n - 2.0) * student_t_factor(y.len() - 2);
        }
        fit.location -= self.bias;
        TrendFit {
            fit,
            slope,
            mean_tau2: m2,
            tbar,
        }
    }
}

impl SensorChannel {
    /// The variance of one sample's error for a linear (weighted-mean) estimate: `σ²`, plus
    /// `d_res²/3` with the per-sample model (not in the paper's flavour, which states the noise's
    /// only); with sigma estimated, the residual variance about a least-squares quadratic in time
    /// (`n − 3` degrees of freedom; infinite with fewer than four samples).
    pub fn sample_variance(&self, t: &[f64], y: &[f64], flavour: Flavour) -> f64 {
        let extra = match (flavour, self.bias_model) {
            (Flavour::Paper, _) | (_, BiasModel::PerRun) => 0.0,
            (_, BiasModel::PerSample) => self.d_res * self.d_res / 3.0,
        };
        match self.sigma {
            Some(s) => s * s + extra,
            None => {
                let n = y.len();
                if n < 4 {
                    return f64::INFINITY;
                }
                let (tbar, m2, slope, curv) = ls_trend(t, y, true);
                let ybar = y.iter().sum::<f64>() / n as f64;
                let rss: f64 = t
                    .iter()
                    .zip(y)
                    .map(|(t, y)| {
                        let tau = t - tbar;
                        let r = y - ybar - slope * tau - curv * (tau * tau - m2);
                        r * r
                    })
                    .sum();
                rss / (n as f64 - 3.0) * student_t_factor(n - 3)
            }
        }
    }
}

/// A sensor channel's window fit: the centre value and the trend removed before it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrendFit {
    /// The law's fit of the detrended samples; `location` is the centre value less `b0`.
    pub fit: LocationFit,
    /// The least-squares slope removed, channel unit per s.
    pub slope: f64,
    /// Mean of `(t − t̄)²` over the samples, s².
    pub mean_tau2: f64,
    /// `t̄`, the samples' mean time, s: the time `location` is the value at.
    pub tbar: f64,
}

/// What the window adds to the encoder's own samples in [`EncoderChannel::rate_over`].
#[derive(Debug, Clone, Copy, Default)]
pub struct RateContext<'a> {
    /// The times to average the derivative over (the window's rows, when some lack an
    /// encoder reading; `None`: the readings' own).
    pub over: Option<&'a [f64]>,
    /// The joint model's prior on the cubic's third derivative (the tangential channel's).
    pub prior: Option<CubicPrior>,
    /// Each reading's whole standard time uncertainty, s (`SampleRow::encoder_time_u`, in place
    /// of `time_jitter_s`; `time_jitter_s` where the row has none), aligned with the readings;
    /// every value finite and `>= 0` (the caller refuses the others). `None`: `time_jitter_s`
    /// for every reading, the fit exactly as without per-sample uncertainties. See
    /// [`EncoderChannel::rate_over`].
    pub time_u: Option<&'a [f64]>,
}

/// Fewest encoder samples (sigma known) for which the rate comes from a cubic, see
/// [`EncoderChannel::degree`].
pub const CUBIC_MIN_SAMPLES: usize = 8;

const PLACEHOLDER: ErrorLaw = ErrorLaw::Gaussian(crate::laws::Gaussian { sigma: 1.0 });

/// The encoder's error model, ready to fit.
#[derive(Debug, Clone, PartialEq)]
pub struct EncoderChannel {
    law: ErrorLaw,
    estimate_sigma: bool,
    table: Option<SystematicTable>,
    time_jitter_s: f64,
    /// The consistency gate's threshold the few-sample rates' [`RateEst::gate_scale`] is
    /// computed for (0: no gate, scale 1).
    gate_chi2: f64,
}

impl EncoderChannel {
    /// The same channel, its few-sample rates' gate scale computed for the consistency gate
    /// `gate_chi2` (the fusion's `consistency_gate_chi2`; 0: none).
    pub fn with_gate(mut self, gate_chi2: f64) -> Self {
        self.gate_chi2 = gate_chi2;
        self
    }

    /// From the config's model and systematic table.
    pub fn from_model(m: &EncoderModel, table: Option<&SystematicTable>) -> Option<Self> {
        let q2 = m
            .counts_per_turn
            .map(|c| {
                let q = TAU / c as f64;
                q * q / 12.0
            })
            .unwrap_or(0.0);
        let (law, estimate_sigma) = if !m.mixture.is_empty() {
            let comps: Vec<_> = m
                .mixture
                .iter()
                .map(|c| (c.weight, c.mean, (c.sigma * c.sigma + q2).sqrt()))
                .collect();
            (ErrorLaw::mixture(&comps)?, false)
        } else {
            match m.sigma? {
                Sigma::Fixed(s) => (ErrorLaw::gaussian((s * s + q2).sqrt())?, false),
                Sigma::Estimate => (PLACEHOLDER, true),
            }
        };
        Some(EncoderChannel {
            law,
            estimate_sigma,
            table: table.cloned(),
            time_jitter_s: m.time_jitter_s,
            gate_chi2: 0.0,
        })
    }

    /// Fewest samples a rate needs: two for a straight line ([`ESTIMATE_MIN_DOF`] more with
    /// sigma estimated).
    pub fn min_samples(&self) -> usize {
        2 + self.extra()
    }

    /// The samples a fit needs beyond its coefficients: the estimated sigma's degrees of
    /// freedom.
    fn extra(&self) -> usize {
        if self.estimate_sigma {
            ESTIMATE_MIN_DOF
        } else {
            0
        }
    }

    /// The degree of the polynomial fitted to `n` samples: the cubic from [`CUBIC_MIN_SAMPLES`]
    /// on, else the quadratic from three, else the straight line (each one more with sigma
    /// estimated); `None` below [`min_samples`](Self::min_samples).
    ///
    /// Why not the cubic on fewer: its mean derivative's variance is 5 to 9 times the
    /// quadratic's on 4 to 6 equally spaced samples (the cubic's is 1/I through the law either
    /// way, so it would be honest, only poor), while the quadratic's mean derivative is already
    /// exact for a constant acceleration, and the cubic's correction, `ω''·W²/24`, is far below
    /// the noise on so short a span. On three samples the quadratic's mean derivative is the
    /// line's slope (same variance), on two the line is the end-to-end difference.
    pub fn degree(&self, n: usize) -> Option<usize> {
        let extra = self.extra();
        if n >= CUBIC_MIN_SAMPLES + extra {
            Some(3)
        } else if n >= 3 + extra {
            Some(2)
        } else if n >= 2 + extra {
            Some(1)
        } else {
            None
        }
    }

    /// The standard deviation of one reading's random error (quantisation included), rad;
    /// `None` when it is estimated.
    pub fn random_sigma(&self) -> Option<f64> {
        (!self.estimate_sigma).then(|| self.law.variance().sqrt())
    }

    /// The time stamps' jitter, s.
    pub fn time_jitter_s(&self) -> f64 {
        self.time_jitter_s
    }

    /// The random error's law (quantisation included).
    pub fn law(&self) -> &ErrorLaw {
        &self.law
    }

    /// The law of the angle errors of a window turning at `omega` (rad/s): the random error's
    /// law widened by the time stamps' jitter read as angle, `(ω·σ_t)²`. `None` when there is
    /// no jitter to add (or sigma is estimated, which takes it in).
    pub fn law_at(&self, omega: f64) -> Option<ErrorLaw> {
        let extra = (omega * self.time_jitter_s).powi(2);
        if self.estimate_sigma || extra.is_nan() || extra <= 0.0 {
            return None;
        }
        self.law.widened(extra)
    }

    /// The angle-error variance a reading whose whole time uncertainty is `u` (s; it stands in
    /// place of `time_jitter_s`, which its source folded in where it applies) adds at the rate
    /// `omega` (rad/s): `(ω·u)²`, formed so that at rest an unbounded `u` adds nothing (not
    /// `0·∞`). Infinite when it overflows.
    pub fn time_variance(&self, omega: f64, u: f64) -> f64 {
        (omega * u).powi(2)
    }

    /// The law of the errors of one reading with its own time uncertainty `u` (s) in a window
    /// turning at `omega`: every component of the random error's law widened by
    /// [`time_variance`](Self::time_variance), the exact law of the sum of the angle's random
    /// error and an independent Gaussian time-stamp error read as angle. `None` when that
    /// variance is not finite (the reading carries no information about the rate).
    pub fn law_with_time_u(&self, omega: f64, u: f64) -> Option<ErrorLaw> {
        let extra = self.time_variance(omega, u);
        if extra.is_nan() || extra.is_infinite() {
            return None;
        }
        if extra <= 0.0 {
            return Some(self.law.clone());
        }
        self.law.widened(extra)
    }

    /// Removes the systematic error and unwraps `angles` (rad, as read) in place.
    pub fn correct(&self, angles: &mut [f64]) {
        let mut prev: Option<(f64, f64)> = None; // (raw, unwrapped)
        for a in angles.iter_mut() {
            let raw = *a;
            let unwrapped = match prev {
                Some((pr, pu)) => pu + ((raw - pr) + PI).rem_euclid(TAU) - PI,
                None => raw,
            };
            prev = Some((raw, unwrapped));
            let sys = self.table.as_ref().map_or(0.0, |t| t.error_at(raw));
            *a = unwrapped - sys;
        }
    }

    /// The rate from corrected, unwrapped angles `alpha` at device times `t`: a polynomial in
    /// time of [`degree`](Self::degree) (a cubic when there are enough samples) fitted by ML
    /// with the error law, and the mean over the samples of its derivative (the window-average
    /// rate, exact for a rate that changes quadratically within the window with the cubic,
    /// linearly with the quadratic; a straight line's slope is the rate at the centre, which
    /// differs from the average by `ω''·W²/24`). Its variance is the law's `1/I` at every
    /// degree. Fewer samples than [`min_samples`](Self::min_samples): not converged, infinite
    /// variance. `alpha` is not modified.
    pub fn rate(
        &self,
        t: &[f64],
        alpha: &mut [f64],
        flavour: Flavour,
        ml: &MlSettings,
        osc: f64,
    ) -> RateEst {
        self.rate_over(t, alpha, flavour, ml, osc, RateContext::default())
    }

    /// [`rate`](Self::rate), with the window's [`RateContext`]: the derivative averaged over
    /// its rows' times, and the tangential channel's prior on the cubic term.
    pub fn rate_over(
        &self,
        t: &[f64],
        alpha: &mut [f64],
        flavour: Flavour,
        ml: &MlSettings,
        osc: f64,
        context: RateContext<'_>,
    ) -> RateEst {
        let RateContext {
            over,
            prior,
            time_u,
        } = context;
        // The rate the jitter is scaled by: the end-to-end slope (its own error, of order the
        // jitter over the window, changes the widening by that fraction only).
        let n = t.len().min(alpha.len());
        let end_to_end = (n >= 2)
            .then(|| (alpha[n - 1] - alpha[0]) / (t[n - 1] - t[0]))
            .filter(|w| w.is_finite());
        if let (Some(u), Some(w), false) = (time_u, end_to_end, self.estimate_sigma)
            && w != 0.0
            && u.len() >= n
        {
            return self.rate_each(&t[..n], &alpha[..n], flavour, ml, osc, over, prior, w, u);
        }
        let jittered = end_to_end.and_then(|w| self.law_at(w));
        let base = jittered.as_ref().unwrap_or(&self.law);
        let g;
        let law = match flavour {
            Flavour::LeastSquares => {
                g = if self.estimate_sigma {
                    PLACEHOLDER
                } else {
                    ErrorLaw::gaussian(base.variance().sqrt()).unwrap_or(PLACEHOLDER)
                };
                &g
            }
            _ => base,
        };
        // The degree is set by the distinct times: readings that share a time stamp (frames
        // that one read of a link delivered together) pin the polynomial at one instant only.
        let distinct = 1 + t[..n].windows(2).filter(|w| w[1] != w[0]).count();
        let Some(degree) = self.degree(distinct.min(n)) else {
            return RateEst {
                omega: 0.0,
                v_noise: f64::INFINITY,
                sens: [0.0; 3],
                n: t.len(),
                iterations: 0,
                converged: false,
                gate_scale: 1.0,
            };
        };
        // Below the cubic (a line or a quadratic through 2 to 7 readings) the fit is least
        // squares with the law's variance: the ML's 1/I is an asymptotic bound, which so few
        // readings of a mixture do not reach (their slope is a fixed linear combination of the
        // readings, whatever the law: its variance is the law's variance times Σc², about 1.17
        // times 1/I with the example bench's mixture), and least squares loses nothing there.
        let few = degree < 3 && !self.estimate_sigma;
        let g_few;
        let law = if few {
            g_few = ErrorLaw::gaussian(law.variance().sqrt()).unwrap_or(PLACEHOLDER);
            &g_few
        } else {
            law
        };
        let f = fit_poly_with_prior(law, t, alpha, degree, self.estimate_sigma, ml, prior);
        let (rate, var) = match over {
            Some(ts) => f.mean_derivative_over(ts),
            None => f.mean_derivative(),
        };
        let mut widen = if self.estimate_sigma {
            1.0
        } else {
            misfit_factor(&f, law, t, alpha)
        };
        let f = LineFit {
            slope: rate,
            slope_variance: var,
            intercept: f.coef[0],
            sigma: law.sigma(),
            iterations: f.iterations,
            converged: f.converged && var.is_finite(),
        };
        if self.estimate_sigma {
            widen *= student_t_factor(n.saturating_sub(degree + 1));
        }
        let gate_scale = if few && self.gate_chi2 > 0.0 {
            let ts = over.unwrap_or(&t[..n]);
            slope_coefficients(&t[..n], ts, degree)
                .map_or(1.0, |c| tail_scale(base, &c, self.gate_chi2))
        } else {
            1.0
        };
        RateEst {
            omega: f.slope * osc,
            v_noise: f.slope_variance * widen * osc * osc,
            sens: [0.0; 3],
            n: t.len(),
            iterations: f.iterations,
            converged: f.converged,
            gate_scale,
        }
    }

    /// [`rate_over`](Self::rate_over) with each reading's own time uncertainty `u[i]`: the
    /// fit's likelihood is `Σ ln p_i(α_i − P(t_i))` with `p_i` the reading's own law,
    /// [`law_with_time_u`](Self::law_with_time_u) at the end-to-end slope `w`. Why widen each
    /// component rather than scale the reading's law: the time error is independent of the
    /// angle's, so the reading's error is their sum and its density the convolution, which
    /// for a Gaussian time error and a mixture angle error is the mixture with each
    /// component's variance raised by `(ω·σ_t,i)²`; scaling the whole law by a factor would
    /// stretch the mixture's narrow core and wide tail alike, and be wrong for the reading
    /// whose time error dominates (it is then Gaussian, not a scaled mixture). The flavours
    /// and the few-reading fits that use a Gaussian of the law's variance use each reading's
    /// own variance (weighted least squares). A reading whose added variance is not finite
    /// carries no information and is left out of the fit (the limit of its weight, 0); the
    /// derivative is still averaged over every reading's time.
    #[allow(clippy::too_many_arguments)]
    fn rate_each(
        &self,
        t: &[f64],
        alpha: &[f64],
        flavour: Flavour,
        ml: &MlSettings,
        osc: f64,
        over: Option<&[f64]>,
        prior: Option<CubicPrior>,
        w: f64,
        u: &[f64],
    ) -> RateEst {
        let n = t.len();
        let base_var = self.law.variance();
        let (mut ts, mut al, mut extra) = (
            Vec::with_capacity(n),
            Vec::with_capacity(n),
            Vec::with_capacity(n),
        );
        for i in 0..n {
            let x = self.time_variance(w, u[i]);
            if (base_var + x).is_finite() {
                ts.push(t[i]);
                al.push(alpha[i]);
                extra.push(x.max(0.0));
            }
        }
        let over = over.or((ts.len() < n).then_some(t));
        let failed = |iterations| RateEst {
            omega: 0.0,
            v_noise: f64::INFINITY,
            sens: [0.0; 3],
            n,
            iterations,
            converged: false,
            gate_scale: 1.0,
        };
        let m = ts.len();
        let distinct = if m == 0 {
            0
        } else {
            1 + ts.windows(2).filter(|w| w[1] != w[0]).count()
        };
        let Some(degree) = self.degree(distinct.min(m)) else {
            return failed(0);
        };
        let few = degree < 3;
        // A Gaussian of each reading's variance (the law's plus its time variance: widening
        // every component of a mixture by `x` raises its variance by `x`), without building
        // the widened mixtures; else each reading's widened law.
        let gaussian = |x: f64| ErrorLaw::gaussian((base_var + x).sqrt()).unwrap_or(PLACEHOLDER);
        let widened = |x: f64| {
            if x > 0.0 {
                self.law.widened(x).unwrap_or_else(|| gaussian(x))
            } else {
                self.law.clone()
            }
        };
        // The ML fit takes the widened laws without building them (`fit_poly_widened`); each
        // reading's law then has the base law's mean and its variance plus the time variance.
        let (f, widen) = if few || flavour == Flavour::LeastSquares {
            let fit_laws: Vec<ErrorLaw> = extra.iter().map(|&x| gaussian(x)).collect();
            let f = fit_poly_per_sample(&fit_laws, &ts, &al, degree, ml, prior);
            let widen = misfit_factor_each(&f, &ts, &al, |i| {
                (fit_laws[i].mean(), fit_laws[i].variance())
            });
            (f, widen)
        } else {
            let f = fit_poly_widened(&self.law, &extra, &ts, &al, degree, ml, prior);
            let mean = self.law.mean();
            let widen = misfit_factor_each(&f, &ts, &al, |i| (mean, base_var + extra[i]));
            (f, widen)
        };
        let (rate, var) = match over {
            Some(o) => f.mean_derivative_over(o),
            None => f.mean_derivative(),
        };
        let gate_scale = if few && self.gate_chi2 > 0.0 {
            slope_coefficients(&ts, over.unwrap_or(&ts), degree).map_or(1.0, |c| {
                let laws: Vec<ErrorLaw> = extra.iter().map(|&x| widened(x)).collect();
                tail_scale_each(&laws, &c, self.gate_chi2)
            })
        } else {
            1.0
        };
        RateEst {
            omega: rate * osc,
            v_noise: var * widen * osc * osc,
            sens: [0.0; 3],
            n,
            iterations: f.iterations,
            converged: f.converged && var.is_finite(),
            gate_scale,
        }
    }
}

#[cfg(test)]
mod tests {
    use rand::SeedableRng;

    use super::*;

    #[test]
    fn slope_coefficients_give_the_fits_mean_derivative() {
        // A line through two readings: the end-to-end difference.
        let c = slope_coefficients(&[1.0, 1.004], &[1.0, 1.004], 1).unwrap();
        assert!(
            (c[0] + 250.0).abs() < 1e-9 && (c[1] - 250.0).abs() < 1e-9,
            "{c:?}"
        );
        // A quadratic through three readings, its derivative averaged over other times: exact
        // for any quadratic angle.
        let t = [0.0, 0.004, 0.009];
        let over = [0.001, 0.002, 0.003, 0.008];
        let c = slope_coefficients(&t, &over, 2).unwrap();
        let (a0, a1, a2) = (0.3, 1.7, -40.0);
        let rate: f64 = t
            .iter()
            .zip(&c)
            .map(|(t, c)| c * (a0 + a1 * t + a2 * t * t))
            .sum();
        let want = over.iter().map(|x| a1 + 2.0 * a2 * x).sum::<f64>() / over.len() as f64;
        assert!((rate - want).abs() < 1e-9, "{rate} against {want}");
        // Two readings at one time cannot give a slope.
        assert_eq!(slope_coefficients(&[1.0, 1.0], &[1.0], 1), None);
    }

    /// The raised gate refuses a sound few-reading encoder rate as often as the plain gate
    /// refuses a Gaussian one: checked by drawing the readings' errors from the law, at a gate
    /// of 9 (probability 0.27 %, which a million draws measure to 2 %).
    #[test]
    fn the_raised_gate_refuses_a_mixture_as_rarely_as_a_gaussian() {
        let gauss = ErrorLaw::gaussian(1.5e-6).unwrap();
        assert_eq!(tail_scale(&gauss, &[-250.0, 250.0], 25.0), 1.0);
        let same = ErrorLaw::mixture(&[(0.5, 0.0, 1.5e-6), (0.5, 0.0, 1.5e-6)]).unwrap();
        assert!((tail_scale(&same, &[-250.0, 250.0], 25.0) - 1.0).abs() < 1e-6);

        let law = ErrorLaw::mixture(&[(0.85, 0.0, 1.2e-6), (0.15, 0.0, 2.6e-6)]).unwrap();
        let gate = 9.0;
        let p = statrs::function::erf::erfc((gate / 2.0_f64).sqrt());
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        for t in [&[0.0, 0.004][..], &[0.0, 0.004, 0.008]] {
            let c = slope_coefficients(t, t, t.len() - 1).unwrap();
            let scale = tail_scale(&law, &c, gate);
            let var = law.variance() * c.iter().map(|x| x * x).sum::<f64>();
            let draws = 1_000_000;
            let (mut plain, mut raised) = (0u32, 0u32);
            for _ in 0..draws {
                let e: f64 = c.iter().map(|c| c * law.sample(&mut rng)).sum();
                let z2 = e * e / var;
                plain += u32::from(z2 > gate);
                raised += u32::from(z2 > gate * scale);
            }
            let (plain, raised) = (plain as f64 / draws as f64, raised as f64 / draws as f64);
            assert!(scale > 1.05, "{} readings: scale {scale}", t.len());
            assert!(plain > 1.2 * p, "the plain gate: {plain} against {p}");
            assert!(
                (raised / p - 1.0).abs() < 0.1,
                "{} readings: {raised} against {p}",
                t.len()
            );
        }
        // At the service's gate of 25, two readings of the bench's mixture: the gate is raised
        // about 2.1 times (|z| from 5 to about 7.3).
        let s25 = tail_scale(&law, &[-250.0, 250.0], 25.0);
        assert!((1.8..2.6).contains(&s25), "{s25}");
    }
}
