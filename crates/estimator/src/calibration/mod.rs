//! Stage-1 calibration (method.md; the paper's eq. 38–41): biases from a still recording, scale
//! factors from timed constant-rate turns, refined iteratively, written to a calibration TOML that
//! [`Calibration::apply`] folds into a [`BenchConfig`].
//!
//! # Inputs
//! - the **still** recording: a samples CSV with the platform held still. Each configured sensor
//!   channel's mean is its static bias (`ξ_k0`: the gyro's mean output, `a_τ0`, `a_c0`), with
//!   the standard error `s/√n` (white noise assumed; the gyro's includes the Earth-rate component
//!   along the axis, which is a bias for this bench in this place). A still recording that
//!   moves is refused: the encoder's angles (corrected, unwrapped) and every sensor with a
//!   fixed sigma must spread about their mean by `χ²/dof = s²/σ²` of at most 4 (and within
//!   5 standard deviations of the ratio of 1), the error giving the figure;
//! - the **turns** recording (`--turns`): a samples CSV of one run holding a sequence of
//!   constant rates, with the encoder. The turns are found from the encoder alone, by this rule:
//!   1. the encoder angle is corrected (systematic table removed) and unwrapped; time is
//!      `(t − t_0)/M_osc` (the device clock's real period is `T0/M_osc`, eq. 10–11);
//!   2. it is cut into blocks of `block_s` (default: the config's `window_s`); a block's rate is
//!      its angle change over its duration;
//!   3. consecutive blocks with `|rate| ≥ min_rate_rad_s` whose rates agree with the running mean
//!      of the group within `max(rate_tolerance·|rate|, 5·σ_block)` (`σ_block` = the encoder's
//!      noise on a block rate) form a group; a group of at least 3 blocks, less its first and last
//!      block (the transitions), is a constant-rate segment;
//!   4. in a segment the turn runs from its first encoder sample `a` to the sample `b` whose
//!      angle is nearest to `α_a ± 2π·k`, `k` the largest whole number of revolutions that fits:
//!      over whole revolutions the encoder's systematic error is the same at both ends and cancels
//!      (whatever is left of the table's own error). A segment of less than one revolution is
//!      skipped (and counted in [`Calibration::skipped_segments`]); a turn whose end sample is
//!      further from `α_a ± 2π·k` than half the largest step between readings plus 5 σ of two
//!      readings is not whole and is an error;
//!   5. the turn's angle is `α_i = α_b − α_a` (measured, not `2πk`), its duration `T_i`, its rate
//!      `ω_i = α_i/T_i` with variance `2·R_enc/T_i²`.
//!
//! # Estimation
//! Per turn, the gyro's and the centripetal accelerometer's mean outputs (`ȳ`, with variance
//! `s²/n` from the turn itself); for the tangential accelerometer, whose output at a constant rate
//! is its bias alone, the integral `∫(â)dt` from the middle of each turn to the middle of the next
//! (`= M_τK_τr/g·(ω_{i+1} − ω_i) + a_τ0·Δt`, rectangle rule over the rows' forward steps; a span
//! with a missing tangential sample is skipped) and its mean in each turn. The models, in output
//! units:
//! - gyro `ȳ = M_g·ω/u + b`, centripetal `ā = M_c·K_c·r/g·ω² + b`, tangential as above.
//!
//! Start (stage 1, step 3): `b_k` = the still means, `ω_i` = the encoder's, and each `M_k` by
//! weighted least squares, `M_k = Σ w_i x_i (ȳ_ki − ξ_k0) / Σ w_i x_i²` (the paper's formula in
//! output units, `x_i` the true input of the channel: `ω_i/u`, `K r ω_i²/g`, `K r Δω/g`; with
//! `w_i = 1/var(ȳ_ki)`, which is the paper's when the variances are equal).
//!
//! Refinement (eq. 38–41): with the current `ω0_i`, `M_k`, write `y = M·x(ω0) + M·x'(ω0)·Δω +
//! ΔM·x(ω0) + Δb + ξ`, drop the second-order terms, and solve for all `(Δω_i, ΔM_k, Δb_k)` jointly
//! by Gaussian ML (weighted least squares over the encoder's turn rates, every channel's turn data
//! and the still means); update and repeat until every `|ΔM_k/M_k|` and `|Δω_i/ω_i|` is below
//! `tolerance`. Standard errors are the square roots of the diagonal of the inverse normal matrix
//! at the solution. The residual bias range is `d_res = √3·SE(b)` (the uniform law with the same
//! variance as the estimate's error).

use std::path::Path;
use std::time::{SystemTime, UNIX_EPOCH};

use ratebench_core::config::Checker;
/// Seconds since the Unix epoch as `YYYY-MM-DDTHH:MM:SSZ` (UTC), as calibration files carry it.
pub use ratebench_core::utc::format_utc;
use ratebench_core::{BenchConfig, Channel, ConfigError, SampleRow};
use serde::{Deserialize, Serialize};

use crate::EstimatorError;

mod problem;
mod turns;

use problem::{
    Layout, Refined, check_settings, check_still, observations, refine, sensors_of, start_values,
    still_statistics,
};
use turns::{detect_turns, encoder_variance};

/// How turns are found and when the refinement stops.
#[derive(Debug, Clone, PartialEq)]
pub struct CalibrationSettings {
    /// Stop when every relative change of a scale factor and a turn rate is below this.
    pub tolerance: f64,
    /// Give up after this many refinement iterations.
    pub max_iterations: u32,
    /// A block slower than this (rad/s) is "not turning".
    pub min_rate_rad_s: f64,
    /// Block length for turn detection, s (default: the config's `window_s`).
    pub block_s: Option<f64>,
    /// Relative agreement of block rates within one turn.
    pub rate_tolerance: f64,
}

impl Default for CalibrationSettings {
    fn default() -> Self {
        CalibrationSettings {
            tolerance: 1e-10,
            max_iterations: 50,
            min_rate_rad_s: 1e-3,
            block_s: None,
            rate_tolerance: 1e-3,
        }
    }
}

/// One sensor channel's calibration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ChannelCalibration {
    /// Scale factor `M` (gyro: output unit per unit of rate; accelerometers: dimensionless).
    pub scale: f64,
    /// Standard error of `scale`.
    pub scale_se: f64,
    /// Bias, channel unit (the total: nominal plus this run's).
    pub bias: f64,
    /// Standard error of `bias`, channel unit.
    pub bias_se: f64,
    /// `d_res = √3·bias_se`, channel unit.
    pub residual_bias_range: f64,
    /// Noise standard deviation seen in the still recording, channel unit.
    pub still_sigma: f64,
}

/// The calibrated channels.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CalibratedChannels {
    /// The gyro.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gyro: Option<ChannelCalibration>,
    /// The tangential accelerometer.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tangential: Option<ChannelCalibration>,
    /// The centripetal accelerometer.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub centripetal: Option<ChannelCalibration>,
}

impl CalibratedChannels {
    /// The calibration of `channel`, if it has one.
    pub fn get(&self, channel: Channel) -> Option<&ChannelCalibration> {
        match channel {
            Channel::Gyro => self.gyro.as_ref(),
            Channel::Tangential => self.tangential.as_ref(),
            Channel::Centripetal => self.centripetal.as_ref(),
            Channel::Encoder => None,
        }
    }

    fn slot(&mut self, channel: Channel) -> Option<&mut Option<ChannelCalibration>> {
        match channel {
            Channel::Gyro => Some(&mut self.gyro),
            Channel::Tangential => Some(&mut self.tangential),
            Channel::Centripetal => Some(&mut self.centripetal),
            Channel::Encoder => None,
        }
    }
}

/// The still recording used.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StillRecord {
    /// First row's time, s.
    pub t_start: f64,
    /// Last row's time, s.
    pub t_end: f64,
    /// Rows.
    pub rows: usize,
}

/// One timed turn, as detected and as used.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TurnRecord {
    /// Start (device clock), s.
    pub t_start: f64,
    /// End (device clock), s.
    pub t_end: f64,
    /// Whole revolutions.
    pub revolutions: u32,
    /// Measured angle `α_i`, rad (signed).
    pub angle_rad: f64,
    /// Duration `T_i` in real time, s.
    pub duration_s: f64,
    /// `ω_i = α_i/T_i` from the encoder, rad/s.
    pub rate_rad_s: f64,
    /// The turn rate after refinement, rad/s.
    pub refined_rate_rad_s: f64,
    /// Standard error of the refined rate, rad/s.
    pub refined_rate_se: f64,
}

/// A calibration file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Calibration {
    /// When it was computed, UTC (`YYYY-MM-DDTHH:MM:SSZ`).
    pub computed_at: String,
    /// The bench config it was computed with.
    pub config: String,
    /// The still recording.
    pub still_file: String,
    /// The turns recording.
    pub turns_file: String,
    /// Refinement tolerance.
    pub tolerance: f64,
    /// Refinement iterations done.
    pub iterations: u32,
    /// Weighted residual sum of squares over its degrees of freedom (≈ 1 when the model fits).
    pub chi2_per_dof: f64,
    /// Constant-rate segments skipped for holding less than one revolution.
    pub skipped_segments: u32,
    /// The still recording.
    pub still: StillRecord,
    /// Per channel scale, bias and their standard errors.
    pub channels: CalibratedChannels,
    /// The turns.
    pub turns: Vec<TurnRecord>,
}

fn input(msg: String) -> EstimatorError {
    EstimatorError::Input(msg)
}

fn mean_var(v: &[f64]) -> (f64, f64) {
    let n = v.len() as f64;
    let mean = v.iter().sum::<f64>() / n;
    let var = if v.len() > 1 {
        v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0)
    } else {
        0.0
    };
    (mean, var)
}

/// Computes a calibration from a still and a turns recording (module docs for the method).
/// `files` names `(config, still, turns)` in the result and in error messages.
pub fn calibrate(
    config: &BenchConfig,
    still: &[SampleRow],
    turns_rows: &[SampleRow],
    settings: &CalibrationSettings,
    files: (&str, &str, &str),
) -> Result<Calibration, EstimatorError> {
    let (config_file, still_file, turns_file) = files;
    check_settings(settings)?;
    let sensors = sensors_of(config, config_file)?;
    let still_stats = still_statistics(still, &sensors, still_file)?;
    // Step 2: the turns.
    let enc_var = encoder_variance(config)?;
    check_still(config, still, Some(enc_var), still_file)?;
    let (turns, skipped) = detect_turns(config, turns_rows, settings, enc_var, turns_file)?;
    if turns.is_empty() {
        return Err(input(format!(
            "{turns_file}: no turn of at least one whole revolution at a constant rate found \
             ({skipped} constant-rate segments were shorter than a revolution)"
        )));
    }
    let layout = Layout {
        m: turns.len(),
        sensors: sensors.len(),
    };
    let enc_rates: Vec<f64> = turns.iter().map(|t| t.angle / t.duration).collect();
    let enc_rate_var: Vec<f64> = turns
        .iter()
        .map(|t| 2.0 * enc_var / (t.duration * t.duration))
        .collect();
    let obs = observations(
        config,
        &sensors,
        &still_stats,
        &turns,
        turns_rows,
        (&enc_rates, &enc_rate_var),
    );
    let theta = start_values(layout, &sensors, &still_stats, &obs, &enc_rates, turns_file)?;
    let Refined {
        theta,
        cov,
        chi2,
        iterations,
    } = refine(layout, &sensors, &obs, theta, settings, turns_file)?;
    let dof = obs.len().saturating_sub(layout.len()).max(1);
    let mut channels = CalibratedChannels::default();
    for (k, s) in sensors.iter().enumerate() {
        let (mi, bi) = (layout.mi(k), layout.bi(k));
        let bias_se = cov[(bi, bi)].max(0.0).sqrt();
        let cal = ChannelCalibration {
            scale: theta[mi],
            scale_se: cov[(mi, mi)].max(0.0).sqrt(),
            bias: theta[bi],
            bias_se,
            residual_bias_range: 3f64.sqrt() * bias_se,
            still_sigma: still_stats[k].1.sqrt(),
        };
        if let Some(slot) = channels.slot(s.channel) {
            *slot = Some(cal);
        }
    }
    let turns_out = turns
        .iter()
        .enumerate()
        .map(|(i, t)| TurnRecord {
            t_start: turns_rows[t.row_a].t,
            t_end: turns_rows[t.row_b].t,
            revolutions: t.revolutions,
            angle_rad: t.angle,
            duration_s: t.duration,
            rate_rad_s: enc_rates[i],
            refined_rate_rad_s: theta[i],
            refined_rate_se: cov[(i, i)].max(0.0).sqrt(),
        })
        .collect();
    let secs = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0);
    Ok(Calibration {
        computed_at: format_utc(secs),
        config: config_file.into(),
        still_file: still_file.into(),
        turns_file: turns_file.into(),
        tolerance: settings.tolerance,
        iterations,
        chi2_per_dof: chi2 / dof as f64,
        skipped_segments: skipped,
        still: StillRecord {
            t_start: still[0].t,
            t_end: still[still.len() - 1].t,
            rows: still.len(),
        },
        channels,
        turns: turns_out,
    })
}

impl Calibration {
    /// The calibration as TOML text.
    pub fn to_toml(&self) -> Result<String, EstimatorError> {
        toml::to_string(self).map_err(|e| input(format!("cannot write the calibration: {e}")))
    }

    /// Parses calibration TOML; `file` names it in errors. Values are checked: scales finite and
    /// non-zero, biases finite, standard errors and ranges finite and ≥ 0.
    pub fn from_toml(text: &str, file: &str) -> Result<Self, EstimatorError> {
        let cal: Calibration = toml::from_str(text).map_err(|e| ConfigError::Parse {
            file: file.into(),
            message: e.to_string(),
        })?;
        for ch in [Channel::Gyro, Channel::Tangential, Channel::Centripetal] {
            if let Some(c) = cal.channels.get(ch) {
                let k = Checker::new(file, &format!("channels.{}", ch.name()));
                k.check(
                    c.scale.is_finite() && c.scale != 0.0,
                    "scale",
                    c.scale,
                    "a finite, non-zero scale factor",
                )?;
                k.finite("bias", c.bias)?;
                k.non_negative("scale_se", c.scale_se)?;
                k.non_negative("bias_se", c.bias_se)?;
                k.non_negative("residual_bias_range", c.residual_bias_range)?;
                k.non_negative("still_sigma", c.still_sigma)?;
            }
        }
        Ok(cal)
    }

    /// Reads a calibration file.
    pub fn load(path: &Path) -> Result<Self, EstimatorError> {
        let file = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|e| EstimatorError::Io {
            file: file.clone(),
            message: e.to_string(),
        })?;
        Self::from_toml(&text, &file)
    }

    /// Writes the calibration file.
    pub fn save(&self, path: &Path) -> Result<(), EstimatorError> {
        std::fs::write(path, self.to_toml()?).map_err(|e| EstimatorError::Io {
            file: path.display().to_string(),
            message: e.to_string(),
        })
    }

    /// Sets `scale`, `bias` and `residual_bias_range` of every configured channel this
    /// calibration covers (channels it does not cover, or that the config lacks, are left alone).
    pub fn apply(&self, config: &mut BenchConfig) {
        for ch in [Channel::Gyro, Channel::Tangential, Channel::Centripetal] {
            let model = match ch {
                Channel::Gyro => config.channels.gyro.as_mut(),
                Channel::Tangential => config.channels.tangential.as_mut(),
                _ => config.channels.centripetal.as_mut(),
            };
            if let (Some(m), Some(c)) = (model, self.channels.get(ch)) {
                m.scale = c.scale;
                m.bias = c.bias;
                m.residual_bias_range = Some(c.residual_bias_range);
            }
        }
    }

    /// Applies the calibration files the config names (`channels.<ch>.calibration`): each file
    /// must cover its channel.
    pub fn apply_configured(config: &mut BenchConfig) -> Result<(), EstimatorError> {
        for ch in [Channel::Gyro, Channel::Tangential, Channel::Centripetal] {
            let Some(path) = config
                .channels
                .sensor(ch)
                .and_then(|m| m.calibration.clone())
            else {
                continue;
            };
            let cal = Calibration::load(&path)?;
            let Some(c) = cal.channels.get(ch).cloned() else {
                return Err(input(format!(
                    "{}: `channels.{}.calibration` names {}, which has no [channels.{}]",
                    config.file,
                    ch.name(),
                    path.display(),
                    ch.name()
                )));
            };
            let only = Calibration {
                channels: CalibratedChannels::default(),
                ..cal
            };
            let mut one = only;
            if let Some(slot) = one.channels.slot(ch) {
                *slot = Some(c);
            }
            one.apply(config);
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bad_settings_are_named_as_settings_not_as_keys_of_the_config_file() {
        let config = BenchConfig::from_toml(
            "[bench]\nradius_m = 0.2\nsample_rate_hz = 100\nwindow_s = 0.1\n\
             [channels.gyro]\nsigma = 0.01\n",
            "bench.toml",
            Path::new("."),
        )
        .unwrap();
        let settings = CalibrationSettings {
            min_rate_rad_s: -1.0,
            ..CalibrationSettings::default()
        };
        let e = calibrate(
            &config,
            &[],
            &[],
            &settings,
            ("bench.toml", "s.csv", "t.csv"),
        )
        .unwrap_err()
        .to_string();
        assert!(!e.contains("bench.toml"), "{e}");
        for want in ["calibration settings", "`min_rate_rad_s`", "-1", "> 0"] {
            assert!(e.contains(want), "`{want}` missing from {e}");
        }
    }

    #[test]
    fn utc_formatting() {
        assert_eq!(format_utc(0), "1970-01-01T00:00:00Z");
        assert_eq!(format_utc(951_782_400), "2000-02-29T00:00:00Z");
        assert_eq!(format_utc(1_796_950_861), "2026-12-11T01:01:01Z");
    }
}
