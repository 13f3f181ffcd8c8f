//! The `kalman` method: a state-space filter over angle, rate, angular acceleration and the
//! sensors' biases.
//!
//! # State
//! `x = [α, ω, ε, b_g, b_τ, b_c, s]`: the unwrapped shaft angle (rad), the rate (rad/s), the
//! angular acceleration (rad/s²), the per-run biases of the gyro (its unit), the tangential and
//! the centripetal accelerometer (g), on top of each channel's nominal `bias`, and the angle
//! sum `s` of the rate over the window's rows so far (rad/s, for the window-mean rate).
//!
//! # Time
//! Row times are the device clock, whose real period is `T0/M_osc` (the paper's eq. 10–11,
//! `bench.oscillator_scale`): one step of the filter lasts `Δt = (t_n − t_{n−1})/M_osc` of real
//! time, and every kinematic quantity in the state is in real time. (A rate integrated over
//! device time, as eq. 12 does for the tangential channel, would come out `M_osc` times the true
//! one; one differenced against device time, `1/M_osc` times.)
//!
//! # Process model
//! Constant acceleration driven by white jerk of power spectral density `jerk_psd` (rad²/s⁵): the
//! usual discrete `Q = q·[Δt⁵/20, Δt⁴/8, Δt³/6; Δt⁴/8, Δt³/3, Δt²/2; Δt³/6, Δt²/2, Δt]`. The biases
//! are constant within a run (their random walk, `*_bias_walk` in unit/√s, defaults to 0).
//! With `learn_jerk` (the default) and a tangential channel, `q` is learned from the
//! tangential readings' increments at each window's start, at most `jerk_psd` (module
//! `kalman/jerk.rs`); a reading gated out under the learned `q` is tried again with the
//! kinematic covariance raised by what `jerk_psd` adds since the last tangential reading (a
//! step in the acceleration that the learned model cannot follow).
//!
//! # Measurements (one scalar update per channel sample, in the order gyro, tangential,
//! centripetal, encoder)
//! - gyro: `y = (M_g/u)·ω + b0 + b_g + n`, `u` the unit in rad/s;
//! - tangential: `â = M_τ·K_τ·r/g·ε + b0 + b_τ + n`;
//! - centripetal: `â = M_c·K_c·r/g·ω² + b0 + b_c + n`, through a second-order EKF linearisation
//!   (the prediction adds `k·P_ωω`, the innovation variance `2k²P_ωω²`). The update is skipped
//!   (not gated, not counted as a rejection) while `k·P_ωω > 0.1·σ_c`, i.e. while the neglected
//!   curvature would be more than a tenth of the noise: at the start, before the rate is known. At
//!   low rate its gain `2kω` vanishes by itself, so the channel then carries almost no weight.
//! - encoder: the reading with the systematic table removed (`α ≈ α̂ − Δα0(α̂ − Δα0(α̂))`) and the
//!   mixture's mean subtracted, compared with the predicted angle modulo 2π (the innovation is
//!   wrapped to `(−π, π]`, which unwraps the angle). Its variance is the mixture's (or `σ²`) plus
//!   the quantisation `q²/12`, plus the time stamps' jitter read as angle, `(ω̂·u)²` at the
//!   predicted rate (`u` the sample's whole time uncertainty, `SampleRow::encoder_time_u`, or
//!   `σ_t` = `time_jitter_s` when it has none): each sample's own `r`. A sample whose `u`
//!   is not finite or is negative is refused and counted like a non-finite reading. The first
//!   encoder sample sets the angle (the prior is diffuse).
//!
//! # Bias, honestly
//! With `bias_model = "per-run"` each bias state starts at 0 with variance `d_res²/3` (the
//! variance of the uniform law on `[−d_res, d_res]`; `d_res` = `residual_bias_range`, which is `d`
//! when no calibration narrowed it). With `per-sample` the bias is folded into the noise
//! (`R += d_res²/3`) and the bias state is fixed at 0.
//!
//! # Gating
//! A sample whose normalised innovation squared `ν²/S` exceeds `gate_chi2` (chi-square with one
//! degree of freedom; the default 25 is a 5 σ gate, a false rejection rate of 5.7e-7) is rejected
//! and counted. A channel whose samples in a window were mostly (more than half) gated out is
//! reported as [`ChannelStatus::Rejected`] with the counts.
//!
//! # What a window reports
//! - the fused rate is, by default (`report = "mean"`), the mean rate over the window's rows:
//!   the state carries `s = Σ ω_k` over the rows (after each row's updates, `s ← s + ω`, a linear
//!   map applied to the state and its covariance; restarted at the first row), and the window
//!   reports `s/n` with `u = sqrt(P_ss)/n`: the quantity the other methods estimate and
//!   `compare` scores against the mean of `omega_true`. With `report = "end"` it is the
//!   filter's `ω` after the last row, `u = sqrt(P_ωω)`;
//! - that `u` widened on the encoder's share by the Birge-like ratio `B ≥ 1` of the encoder's
//!   normalised innovations squared, pooled over the filter's memory (module `kalman/nis.rs`):
//!   `u² ← u²·(1 + w_enc·(B − 1))`, `w_enc` the encoder's weight below;
//! - weights are information shares: each scalar update raises the rate information `1/P_ωω` by
//!   `1/P⁺_ωω − 1/P⁻_ωω ≥ 0`; a channel's weight is the sum of its raises in the window over the
//!   sum for the used channels (so they sum to 1);
//! - each channel's own estimate, read through the filter's current bias estimate: gyro
//!   `(ȳ − b0 − b̂_g)/(M_g/u)`; tangential: the filter's rate at the previous window's last row
//!   plus the integral (trapezoid) of `(â − b0 − b̂_τ)/k_τ` from there to each of its samples,
//!   averaged over them (a window mean, like the fused rate); centripetal `sign(ω̂)·sqrt((ā − b0 − b̂_c)/k_c)` (0 with
//!   `u = sqrt(σ_ā/k_c)` when the argument is not positive); encoder: the chord rate between its
//!   last sample before the window (or its first in it) and its last in the window. Their
//!   uncertainties combine the channel's noise over the window with the variance of the bias
//!   state (correlations with the fused rate are ignored: they are for display, not fusion).

use std::f64::consts::TAU;

use ratebench_core::config::{
    BiasModel, Checker, EncoderModel, SensorModel, Sigma, SystematicTable,
};
use ratebench_core::{BenchConfig, Channel, ConfigError, SampleRow};
use serde::Deserialize;

use crate::{ChannelResult, ChannelStatus, EstimatorError, Fused, RateEstimator, WindowEstimate};

mod jerk;
mod nis;
mod update;

use jerk::JerkLearner;
use nis::NisPool;

const N: usize = 7;
const A: usize = 0;
const W: usize = 1;
const E: usize = 2;
const BG: usize = 3;
const BT: usize = 4;
const BC: usize = 5;
/// `Σ ω_k` over the window's rows so far: the window-mean rate without cancellation.
const S: usize = 6;
/// The kinematic states, in the order of the transition block.
const KIN: [usize; 3] = [A, W, E];

type Mat = [[f64; N]; N];

/// The `[estimator.kalman]` table of the bench config; every key has a default.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct KalmanSettings {
    /// Gate on the normalised innovation squared (chi-square, 1 degree of freedom); default 25.
    pub gate_chi2: f64,
    /// Power spectral density of the white jerk driving the motion model, rad²/s⁵; default 100.
    /// With `learn_jerk` (the default) it is the ceiling of the figure learned from the
    /// tangential samples, and the level a maneuver is tried under.
    ///
    /// Generous on purpose: a servo-controlled table's acceleration moves with its rate loop,
    /// torque noise and ripple. Too small a value makes the filter trust its motion model over
    /// the sensors, gate good samples out and diverge (the simulator's example bench does with
    /// 1e-4); too large a value costs only a little precision. Lower it for a table known to move
    /// smoothly.
    pub jerk_psd: f64,
    /// Prior standard deviation of the rate, rad/s (the prior mean is 0); default 10.
    pub initial_rate_sigma: f64,
    /// Prior standard deviation of the angular acceleration, rad/s²; default 1.
    pub initial_accel_sigma: f64,
    /// Random walk of the gyro bias, gyro unit/√s; default 0.
    pub gyro_bias_walk: f64,
    /// Random walk of the tangential accelerometer's bias, g/√s; default 0.
    pub tangential_bias_walk: f64,
    /// Random walk of the centripetal accelerometer's bias, g/√s; default 0.
    pub centripetal_bias_walk: f64,
    /// Whether to use the centripetal accelerometer at all; default true.
    pub use_centripetal: bool,
    /// What a window's fused rate is: `"mean"` (default) or `"end"`.
    pub report: Report,
    /// When every rate-bearing channel (gyro, centripetal, encoder) giving samples has had this
    /// many of its samples in a row gated out, the filter is taken to have lost track: the rate
    /// and acceleration variances are raised again by their priors and the next encoder sample
    /// sets the angle (counted in [`KalmanEstimator::resets`]); default 50, 0 turns it off.
    pub reset_after: u32,
    /// Whether to learn the jerk's spectral density from the tangential accelerometer's
    /// increments (at most `jerk_psd`; module `kalman/jerk.rs`); default true. Without a
    /// tangential channel `jerk_psd` is used as it is.
    pub learn_jerk: bool,
}

/// What a window's fused rate is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Report {
    /// The mean of the rate over the window's rows, `s/n` with `u = sqrt(P_ss)/n` (`s` = `Σ ω_k`
    /// over the rows, a state restarted at the first row): the quantity the other methods
    /// estimate and `compare` checks against the mean of `omega_true` over the rows.
    #[default]
    Mean,
    /// The rate at the window's last row, `u = sqrt(P_ωω)`.
    End,
}

impl Default for KalmanSettings {
    fn default() -> Self {
        KalmanSettings {
            gate_chi2: 25.0,
            jerk_psd: 100.0,
            initial_rate_sigma: 10.0,
            initial_accel_sigma: 1.0,
            gyro_bias_walk: 0.0,
            tangential_bias_walk: 0.0,
            centripetal_bias_walk: 0.0,
            use_centripetal: true,
            report: Report::Mean,
            reset_after: 50,
            learn_jerk: true,
        }
    }
}

impl KalmanSettings {
    /// Reads `[estimator.kalman]` from `config` (defaults when absent) and checks its values.
    pub fn from_config(config: &BenchConfig) -> Result<Self, EstimatorError> {
        let table = config.estimator.as_ref().and_then(|t| t.get("kalman"));
        let settings = match table {
            None => KalmanSettings::default(),
            Some(v) => KalmanSettings::deserialize(v.clone()).map_err(|e| ConfigError::Parse {
                file: config.file.clone(),
                message: format!("in [estimator.kalman]: {}", e.to_string().trim_end()),
            })?,
        };
        settings.validate(&config.file)?;
        Ok(settings)
    }

    fn validate(&self, file: &str) -> Result<(), ConfigError> {
        let c = Checker::new(file, "estimator.kalman");
        c.positive("gate_chi2", self.gate_chi2)?;
        c.non_negative("jerk_psd", self.jerk_psd)?;
        c.positive("initial_rate_sigma", self.initial_rate_sigma)?;
        c.positive("initial_accel_sigma", self.initial_accel_sigma)?;
        c.non_negative("gyro_bias_walk", self.gyro_bias_walk)?;
        c.non_negative("tangential_bias_walk", self.tangential_bias_walk)?;
        c.non_negative("centripetal_bias_walk", self.centripetal_bias_walk)?;
        Ok(())
    }
}

/// Builds the `kalman` method from a bench config (the entry point `methods.rs` uses).
pub fn build(config: &BenchConfig) -> Result<Box<dyn RateEstimator>, EstimatorError> {
    Ok(Box::new(KalmanEstimator::new(config)?))
}

/// One sensor channel's constants, as the filter uses them.
#[derive(Debug, Clone, Copy)]
struct SensorConst {
    /// Output per unit of the state variable it sees (ω for the gyro, ε for tangential, ω² for
    /// centripetal).
    gain: f64,
    /// Nominal bias b0.
    bias0: f64,
    /// Measurement noise variance (plus `d_res²/3` for a per-sample bias).
    r: f64,
    /// Noise sigma, for the centripetal linearisation test.
    sigma: f64,
    /// Prior variance of the bias state.
    bias_var: f64,
    /// Random-walk variance rate of the bias state, per s.
    bias_walk: f64,
}

#[derive(Debug, Clone)]
struct EncoderConst {
    mean: f64,
    r: f64,
    /// `time_jitter_s²`: the time stamps' variance, read as angle through the rate.
    jitter_var: f64,
    table: Option<SystematicTable>,
}

#[derive(Debug, Clone, Copy, Default)]
struct WindowStats {
    seen: usize,
    used: usize,
    gated: usize,
    skipped: usize,
    info: f64,
    /// Gyro: Σ y; centripetal: Σ â; tangential: Σ â·Δt (over used samples).
    sum: f64,
    /// Tangential: Σ Δt² (for the noise of the integral).
    sum_dt2: f64,
    /// Tangential: the integration span, s.
    span: f64,
    /// Tangential: Σ over its samples of the integral up to that sample (for the window mean).
    run_sum: f64,
    /// Tangential: Σ over its samples of the span up to that sample.
    run_span: f64,
}

/// The Kalman filter estimator. See the module docs for the model.
#[derive(Debug, Clone)]
pub struct KalmanEstimator {
    settings: KalmanSettings,
    osc: f64,
    sensors: [Option<SensorConst>; 3],
    encoder: Option<EncoderConst>,
    x: [f64; N],
    p: Mat,
    t_prev: Option<f64>,
    encoder_started: bool,
    /// The last corrected, unwrapped encoder reading and its time (for the chord rate).
    encoder_last: Option<(f64, f64)>,
    /// The first encoder reading and its time.
    encoder_first: Option<(f64, f64)>,
    /// Fused rate and its variance at the end of the previous window (tangential anchor).
    anchor: Option<(f64, f64)>,
    rejected: [u64; 4],
    /// The last accepted tangential sample `(t, â)`, for the trapezoid.
    tangential_prev: Option<(f64, f64)>,
    /// Per channel, samples gated out in a row.
    all_gated: [u32; 4],
    resets: u64,
    /// The jerk's spectral density in force (learned, or `jerk_psd`), rad²/s⁵.
    q: f64,
    jerk: JerkLearner,
    /// Real time since the last tangential reading, s: the span a maneuver may have started in.
    since_tangential: f64,
    /// The encoder's normalised innovations squared, pooled over the filter's memory.
    enc_nis: NisPool,
    /// The last update's `(ν²/S, hᵀP⁻h, S)`.
    last_nis: (f64, f64, f64),
}

fn fixed_sigma(config: &BenchConfig, name: &str, sigma: Option<Sigma>) -> Result<f64, ConfigError> {
    match sigma {
        Some(Sigma::Fixed(s)) => Ok(s),
        other => Err(ConfigError::Invalid {
            file: config.file.clone(),
            key: format!("channels.{name}.sigma"),
            value: match other {
                Some(Sigma::Estimate) => "\"estimate\"".into(),
                _ => "(absent)".into(),
            },
            allowed: "a fixed sigma > 0: the kalman method needs the noise level".into(),
        }),
    }
}

fn sensor_const(
    config: &BenchConfig,
    channel: Channel,
    m: &SensorModel,
    walk: f64,
) -> Result<SensorConst, ConfigError> {
    let sigma = fixed_sigma(config, channel.name(), m.sigma)?;
    let gain = match channel {
        Channel::Gyro => m.scale / m.unit().to_rad_per_s(),
        _ => m.scale * m.mount_factor() * config.radius_m / config.g_m_s2,
    };
    let d = m.residual_bias_range();
    let (r, bias_var) = match m.bias_model {
        BiasModel::PerRun => (sigma * sigma, d * d / 3.0),
        BiasModel::PerSample => (sigma * sigma + d * d / 3.0, 0.0),
    };
    Ok(SensorConst {
        gain,
        bias0: m.bias,
        r,
        sigma: r.sqrt(),
        bias_var,
        bias_walk: walk * walk,
    })
}

fn encoder_const(config: &BenchConfig, e: &EncoderModel) -> Result<EncoderConst, ConfigError> {
    let (mean, var) = if e.mixture.is_empty() {
        let s = fixed_sigma(config, "encoder", e.sigma)?;
        (0.0, s * s)
    } else {
        let mean: f64 = e.mixture.iter().map(|c| c.weight * c.mean).sum();
        let second: f64 = e
            .mixture
            .iter()
            .map(|c| c.weight * (c.sigma * c.sigma + c.mean * c.mean))
            .sum();
        (mean, (second - mean * mean).max(0.0))
    };
    let quant = e
        .counts_per_turn
        .map(|n| {
            let q = TAU / n as f64;
            q * q / 12.0
        })
        .unwrap_or(0.0);
    let r = var + quant;
    if r <= 0.0 || !r.is_finite() {
        return Err(ConfigError::Invalid {
            file: config.file.clone(),
            key: "channels.encoder.mixture".into(),
            value: format!("a variance of {r}"),
            allowed: "a random error with a variance > 0".into(),
        });
    }
    Ok(EncoderConst {
        mean,
        r,
        jitter_var: e.time_jitter_s * e.time_jitter_s,
        table: config.encoder_systematic.clone(),
    })
}

impl EncoderConst {
    /// The reading with the systematic error and the mixture mean removed.
    fn correct(&self, raw: f64) -> f64 {
        let a = match &self.table {
            None => raw,
            Some(t) => raw - t.error_at(raw - t.error_at(raw)),
        };
        a - self.mean
    }
}

/// Adds white jerk of spectral density `q` over `dt` to the kinematic block of `p`.
fn add_jerk(p: &mut Mat, q: f64, dt: f64) {
    let (d2, d3, d4, d5) = (dt * dt, dt.powi(3), dt.powi(4), dt.powi(5));
    let qk = [
        [d5 / 20.0, d4 / 8.0, d3 / 6.0],
        [d4 / 8.0, d3 / 3.0, d2 / 2.0],
        [d3 / 6.0, d2 / 2.0, dt],
    ];
    for (a, &i) in KIN.iter().enumerate() {
        for (b, &j) in KIN.iter().enumerate() {
            p[i][j] += q * qk[a][b];
        }
    }
}

impl KalmanEstimator {
    /// Builds the filter from a bench config: its channel models and `[estimator.kalman]`.
    pub fn new(config: &BenchConfig) -> Result<Self, EstimatorError> {
        let settings = KalmanSettings::from_config(config)?;
        let ch = &config.channels;
        let gyro = ch
            .gyro
            .as_ref()
            .map(|m| sensor_const(config, Channel::Gyro, m, settings.gyro_bias_walk))
            .transpose()?;
        let tangential = ch
            .tangential
            .as_ref()
            .map(|m| {
                sensor_const(
                    config,
                    Channel::Tangential,
                    m,
                    settings.tangential_bias_walk,
                )
            })
            .transpose()?;
        let centripetal = if settings.use_centripetal {
            ch.centripetal
                .as_ref()
                .map(|m| {
                    sensor_const(
                        config,
                        Channel::Centripetal,
                        m,
                        settings.centripetal_bias_walk,
                    )
                })
                .transpose()?
        } else {
            None
        };
        let encoder = ch
            .encoder
            .as_ref()
            .map(|e| encoder_const(config, e))
            .transpose()?;
        let sensors = [gyro, tangential, centripetal];
        let mut p = [[0.0; N]; N];
        p[A][A] = 1.0;
        p[W][W] = settings.initial_rate_sigma.powi(2);
        p[E][E] = settings.initial_accel_sigma.powi(2);
        for (i, s) in sensors.iter().enumerate() {
            if let Some(s) = s {
                p[BG + i][BG + i] = s.bias_var;
            }
        }
        Ok(KalmanEstimator {
            osc: config.oscillator_scale,
            sensors,
            encoder,
            x: [0.0; N],
            p,
            t_prev: None,
            encoder_started: false,
            encoder_last: None,
            encoder_first: None,
            anchor: None,
            rejected: [0; 4],
            all_gated: [0; 4],
            resets: 0,
            tangential_prev: None,
            q: settings.jerk_psd,
            jerk: JerkLearner::new(),
            since_tangential: 0.0,
            enc_nis: NisPool::default(),
            last_nis: (f64::NAN, 0.0, 0.0),
            settings,
        })
    }

    /// Samples gated out so far, per channel (indexed by [`Channel::index`]).
    pub fn rejected(&self) -> [u64; 4] {
        self.rejected
    }

    /// Times the filter lost track and re-opened its rate and angle (see `reset_after`).
    pub fn resets(&self) -> u64 {
        self.resets
    }

    /// The current state `[α, ω, ε, b_g, b_τ, b_c]` (units in the module docs).
    pub fn state(&self) -> [f64; 6] {
        std::array::from_fn(|i| self.x[i])
    }

    /// The current rate and its standard uncertainty, rad/s.
    pub fn rate(&self) -> Fused {
        Fused {
            omega: self.x[W],
            u: self.p[W][W].max(0.0).sqrt(),
        }
    }

    fn predict(&mut self, dt: f64) {
        let x = &mut self.x;
        let h = 0.5 * dt * dt;
        x[A] += x[W] * dt + h * x[E];
        x[W] += x[E] * dt;
        // P ← F P Fᵀ with F the constant-acceleration block on (α, ω, ε).
        let f = [[1.0, dt, h], [0.0, 1.0, dt], [0.0, 0.0, 1.0]];
        let p = &mut self.p;
        // Rows: FP.
        let mut fp = *p;
        for (a, &i) in KIN.iter().enumerate() {
            for j in 0..N {
                fp[i][j] = (0..3).map(|k| f[a][k] * p[KIN[k]][j]).sum();
            }
        }
        // Columns: (FP)Fᵀ.
        let mut out = fp;
        for row in out.iter_mut().zip(fp.iter()) {
            let (o, r) = row;
            for (b, &j) in KIN.iter().enumerate() {
                o[j] = (0..3).map(|k| r[KIN[k]] * f[b][k]).sum();
            }
        }
        add_jerk(&mut out, self.q, dt);
        for (i, s) in self.sensors.iter().enumerate() {
            if let Some(s) = s {
                out[BG + i][BG + i] += s.bias_walk * dt;
            }
        }
        *p = out;
        self.since_tangential += dt;
    }

    /// One scalar update ([`Self::update_once`]); a reading gated out while the learned jerk
    /// is below `jerk_psd` is tried again with the kinematic covariance raised by the process
    /// noise that `jerk_psd` adds over the span since the last tangential reading, the span in
    /// which a step in the acceleration (a ramp's start or end) has gone unseen. Gated out
    /// again, it is refused with the covariance as it was.
    fn update(&mut self, h: &[f64; N], innovation: f64, r: f64) -> Option<f64> {
        if let Some(g) = self.update_once(h, innovation, r) {
            return Some(g);
        }
        let extra = self.settings.jerk_psd - self.q;
        if !(innovation.is_finite() && extra > 0.0 && self.since_tangential > 0.0) {
            return None;
        }
        let before = self.p;
        add_jerk(&mut self.p, extra, self.since_tangential);
        let res = self.update_once(h, innovation, r);
        if res.is_none() {
            self.p = before;
        }
        res
    }

    /// One scalar update. Returns the rate information gain, or `None` when gated out.
    fn update_once(&mut self, h: &[f64; N], innovation: f64, r: f64) -> Option<f64> {
        let p = &self.p;
        let mut ph = [0.0; N];
        for i in 0..N {
            ph[i] = (0..N).map(|j| p[i][j] * h[j]).sum();
        }
        let s: f64 = (0..N).map(|i| h[i] * ph[i]).sum::<f64>() + r;
        if s.is_nan() || s <= 0.0 || s.is_infinite() {
            return None;
        }
        // A non-finite reading (rows built in code can hold NaN) is rejected like a gated one.
        let nis = innovation * innovation / s;
        if !innovation.is_finite() || nis > self.settings.gate_chi2 {
            return None;
        }
        self.last_nis = (nis, s - r, s);
        let prior_ww = p[W][W];
        let k: [f64; N] = std::array::from_fn(|i| ph[i] / s);
        for (xi, ki) in self.x.iter_mut().zip(k) {
            *xi += ki * innovation;
        }
        // Joseph form, P ← (I − k hᵀ) P (I − k hᵀ)ᵀ + k r kᵀ, evaluated as that product in
        // O(N²) through its rank-one factors: T = P − k (Ph)ᵀ (P is symmetric, so hᵀP = (Ph)ᵀ),
        // then T (I − k hᵀ)ᵀ = T − (T h) kᵀ.
        let mut t = *p;
        for (ti, ki) in t.iter_mut().zip(k) {
            for (tij, phj) in ti.iter_mut().zip(ph) {
                *tij -= ki * phj;
            }
        }
        let th: [f64; N] = std::array::from_fn(|i| (0..N).map(|m| t[i][m] * h[m]).sum());
        let mut out = [[0.0; N]; N];
        for i in 0..N {
            for j in i..N {
                let a = t[i][j] - th[i] * k[j] + k[i] * r * k[j];
                let b = t[j][i] - th[j] * k[i] + k[j] * r * k[i];
                let v = 0.5 * (a + b);
                out[i][j] = v;
                out[j][i] = v;
            }
        }
        self.p = out;
        let post_ww = self.p[W][W];
        let gain = if post_ww > 0.0 && prior_ww > 0.0 {
            (1.0 / post_ww - 1.0 / prior_ww).max(0.0)
        } else {
            0.0
        };
        Some(gain)
    }

    fn step(&mut self, row: &SampleRow, stats: &mut [WindowStats; 4]) {
        let dt = match self.t_prev {
            Some(t0) => (row.t - t0) / self.osc,
            None => 0.0,
        };
        if dt > 0.0 {
            self.predict(dt);
        }
        self.t_prev = Some(row.t);
        let before: [(usize, usize); 4] = std::array::from_fn(|i| (stats[i].gated, stats[i].used));
        self.update_row(row, dt, stats);
        // Lost track: every rate-bearing channel (gyro, centripetal, encoder; not the tangential,
        // which sees only the acceleration) that gave a sample in this row has been gated out for
        // `reset_after` samples in a row.
        let mut lost = None;
        for i in [0, 2, 3] {
            let (gated, used) = before[i];
            if stats[i].used > used {
                self.all_gated[i] = 0;
            } else if stats[i].gated > gated {
                self.all_gated[i] += 1;
            }
            if stats[i].used > used || stats[i].gated > gated {
                let this =
                    self.settings.reset_after > 0 && self.all_gated[i] >= self.settings.reset_after;
                lost = Some(lost.unwrap_or(true) && this);
            }
        }
        if lost == Some(true) {
            self.p[W][W] += self.settings.initial_rate_sigma.powi(2);
            self.p[E][E] += self.settings.initial_accel_sigma.powi(2);
            self.encoder_started = false;
            self.all_gated = [0; 4];
            self.resets += 1;
        }
    }
}

impl KalmanEstimator {
    /// Runs the filter over the window's rows, accumulating `s`, the sum of the rates after
    /// each row: `s ← ω` at the first row, `s ← s + ω` after (the linear map `x ← T x` with
    /// `T = I + e_s e_ωᵀ`, and `P ← T P Tᵀ`, applied after the row's updates).
    fn run_rows(&mut self, rows: &[SampleRow], stats: &mut [WindowStats; 4]) {
        for (k, row) in rows.iter().enumerate() {
            self.step(row, stats);
            if k == 0 {
                self.x[S] = 0.0;
                for i in 0..N {
                    self.p[S][i] = 0.0;
                    self.p[i][S] = 0.0;
                }
            }
            self.x[S] += self.x[W];
            let pww = self.p[W][W];
            let psw = self.p[S][W];
            for i in 0..N {
                self.p[S][i] += self.p[W][i];
            }
            for i in 0..N {
                self.p[i][S] = self.p[S][i];
            }
            self.p[S][S] = self.p[S][S] + psw + pww;
        }
    }

    /// Each configured channel's status in the window (`None`: not configured).
    fn statuses(&self, stats: &[WindowStats; 4]) -> [Option<ChannelStatus>; 4] {
        let configured = [
            self.sensors[0].is_some(),
            self.sensors[1].is_some(),
            self.sensors[2].is_some(),
            self.encoder.is_some(),
        ];
        let status_of = |st: &WindowStats| -> ChannelStatus {
            if st.seen == 0 {
                ChannelStatus::Missing
            } else if st.used == 0 && st.skipped > 0 && st.gated == 0 {
                ChannelStatus::Rejected(format!(
                    "{} samples skipped: rate not yet known well enough for the centripetal \
                     linearisation",
                    st.skipped
                ))
            } else if 2 * st.gated > st.seen {
                ChannelStatus::Rejected(format!(
                    "{} of {} samples gated out (innovation chi-square > {})",
                    st.gated, st.seen, self.settings.gate_chi2
                ))
            } else {
                ChannelStatus::Used
            }
        };
        let mut statuses: [Option<ChannelStatus>; 4] = Default::default();
        for c in Channel::ALL {
            let i = c.index();
            statuses[i] = configured[i].then(|| status_of(&stats[i]));
        }
        statuses
    }

    /// Channel `c`'s own rate and uncertainty over the window, from its samples' statistics
    /// `st` (for display and weights; the fused rate is the filter's). `anchor` is the rate and
    /// its variance at the previous window's end, `enc_before` the encoder's last accepted
    /// reading before this window, `w_hat` the filter's rate now.
    fn channel_rate(
        &self,
        c: Channel,
        st: &WindowStats,
        anchor: (f64, f64),
        enc_before: Option<(f64, f64)>,
        w_hat: f64,
    ) -> (f64, f64) {
        if st.used == 0 {
            return (0.0, 0.0);
        }
        match c {
            Channel::Gyro => {
                let s = self.sensors[0].as_ref().copied();
                s.map(|s| {
                    let mean = st.sum / st.used as f64;
                    let om = (mean - s.bias0 - self.x[BG]) / s.gain;
                    let var = s.r / st.used as f64 + self.p[BG][BG];
                    (om, var.sqrt() / s.gain.abs())
                })
                .unwrap_or((0.0, 0.0))
            }
            Channel::Tangential => {
                let s = self.sensors[1].as_ref().copied();
                s.map(|s| {
                    // The mean over the window's samples of the rate integrated from the
                    // previous window's end, to match the fused window mean.
                    let n = st.used as f64;
                    let integral = (st.run_sum - (s.bias0 + self.x[BT]) * st.run_span) / n;
                    let om = anchor.0 + integral / s.gain;
                    let mean_span = st.run_span / n;
                    let var = anchor.1
                        + (s.r * st.sum_dt2 / 3.0 + self.p[BT][BT] * mean_span * mean_span)
                            / (s.gain * s.gain);
                    (om, var.max(0.0).sqrt())
                })
                .unwrap_or((0.0, 0.0))
            }
            Channel::Centripetal => {
                let s = self.sensors[2].as_ref().copied();
                s.map(|s| {
                    let m = st.sum / st.used as f64 - s.bias0 - self.x[BC];
                    let sd = (s.r / st.used as f64 + self.p[BC][BC]).sqrt();
                    if m > 0.0 && s.gain > 0.0 {
                        let om = (m / s.gain).sqrt();
                        (om.copysign(w_hat), sd / (2.0 * s.gain * om))
                    } else {
                        (0.0, (sd / s.gain.abs()).sqrt())
                    }
                })
                .unwrap_or((0.0, 0.0))
            }
            Channel::Encoder => {
                let r = self.encoder.as_ref().map(|e| e.r).unwrap_or(0.0);
                let from = enc_before.or(self.encoder_first);
                match (from, self.encoder_last) {
                    (Some((t0, a0)), Some((t1, a1))) if t1 > t0 => {
                        let dt = (t1 - t0) / self.osc;
                        ((a1 - a0) / dt, (2.0 * r).sqrt() / dt)
                    }
                    _ => (w_hat, self.p[W][W].max(0.0).sqrt()),
                }
            }
        }
    }
}

impl RateEstimator for KalmanEstimator {
    fn name(&self) -> &'static str {
        "kalman"
    }

    fn estimate(&mut self, t_start: f64, t_end: f64, rows: &[SampleRow]) -> WindowEstimate {
        let mut stats = [WindowStats::default(); 4];
        if self.settings.learn_jerk && self.sensors[1].is_some() {
            self.q = self.jerk.q(self.settings.jerk_psd);
        }
        let enc_before = self.encoder_last;
        let anchor = self.anchor.unwrap_or((self.x[W], self.p[W][W]));
        self.run_rows(rows, &mut stats);
        let statuses = self.statuses(&stats);
        let total_info: f64 = (0..4)
            .filter(|&i| statuses[i] == Some(ChannelStatus::Used))
            .map(|i| stats[i].info)
            .sum();
        let n_used = statuses
            .iter()
            .filter(|s| **s == Some(ChannelStatus::Used))
            .count();
        let weight_of = |i: usize| -> f64 {
            if statuses[i] != Some(ChannelStatus::Used) {
                0.0
            } else if total_info > 0.0 {
                stats[i].info / total_info
            } else {
                1.0 / n_used as f64
            }
        };
        let w_hat = self.x[W];
        let mut channels: [Option<ChannelResult>; 4] = Default::default();
        for c in Channel::ALL {
            let i = c.index();
            let Some(status) = statuses[i].clone() else {
                continue;
            };
            let st = &stats[i];
            let (omega, u) = self.channel_rate(c, st, anchor, enc_before, w_hat);
            let (omega, u) = if omega.is_finite() && u.is_finite() {
                (omega, u)
            } else {
                (0.0, 0.0)
            };
            channels[i] = Some(ChannelResult {
                channel: c,
                omega,
                u,
                weight: weight_of(i),
                n: st.used,
                iterations: 0,
                converged: true,
                status,
            });
        }
        let n_rows = rows.len() as f64;
        let fused = (n_used > 0).then(|| match self.settings.report {
            Report::Mean => Fused {
                omega: self.x[S] / n_rows,
                u: self.p[S][S].max(0.0).sqrt() / n_rows,
            },
            Report::End => self.rate(),
        });
        // The encoder innovations' Birge-like ratio widens the encoder's share of the fused
        // variance (module `kalman/nis.rs`); never below the model.
        let birge = self.enc_nis.widening();
        let fused = fused.map(|f| Fused {
            u: f.u * (1.0 + weight_of(3) * (birge - 1.0)).sqrt(),
            ..f
        });
        if let Some(c) = channels[3].as_mut() {
            c.u *= birge.sqrt();
        }
        self.anchor = Some((self.x[W], self.p[W][W]));
        WindowEstimate {
            t_start,
            t_end,
            fused,
            channels,
            // Not split: the filter estimates the bias states with the rate, and its
            // covariance mixes the two parts.
            split: Default::default(),
        }
    }
}
