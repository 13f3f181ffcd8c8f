//! Finding the timed turns in the turns recording (step 2 of the module docs).

use std::f64::consts::TAU;

use ratebench_core::{BenchConfig, ConfigError, SampleRow};

use super::{CalibrationSettings, input};
use crate::EstimatorError;

/// The encoder's random-error variance per reading (mixture or sigma, plus quantisation), rad².
pub(super) fn encoder_variance(config: &BenchConfig) -> Result<f64, EstimatorError> {
    let e = config.channels.encoder.as_ref().ok_or_else(|| {
        input(format!(
            "{}: calibration needs the encoder ([channels.encoder]) to time the turns",
            config.file
        ))
    })?;
    let var = if e.mixture.is_empty() {
        match e.sigma {
            Some(ratebench_core::config::Sigma::Fixed(s)) => s * s,
            _ => {
                return Err(ConfigError::Invalid {
                    file: config.file.clone(),
                    key: "channels.encoder.sigma".into(),
                    value: "\"estimate\"".into(),
                    allowed: "a fixed sigma or a mixture for calibration".into(),
                }
                .into());
            }
        }
    } else {
        let mean: f64 = e.mixture.iter().map(|c| c.weight * c.mean).sum();
        e.mixture
            .iter()
            .map(|c| c.weight * (c.sigma * c.sigma + c.mean * c.mean))
            .sum::<f64>()
            - mean * mean
    };
    let q = e.counts_per_turn.map(|n| TAU / n as f64).unwrap_or(0.0);
    Ok(var + q * q / 12.0)
}

pub(super) struct DetectedTurn {
    pub(super) row_a: usize,
    pub(super) row_b: usize,
    pub(super) revolutions: u32,
    pub(super) angle: f64,
    pub(super) duration: f64,
}

pub(super) fn detect_turns(
    config: &BenchConfig,
    rows: &[SampleRow],
    settings: &CalibrationSettings,
    enc_var: f64,
    file: &str,
) -> Result<(Vec<DetectedTurn>, u32), EstimatorError> {
    let osc = config.oscillator_scale;
    let table = config.encoder_systematic.as_ref();
    // (row index, t, unwrapped corrected angle)
    let mut enc: Vec<(usize, f64, f64)> = Vec::new();
    for (i, r) in rows.iter().enumerate() {
        if let Some(raw) = r.encoder {
            let a = match table {
                Some(t) => raw - t.error_at(raw - t.error_at(raw)),
                None => raw,
            };
            let u = match enc.last() {
                Some(&(_, _, p)) => {
                    let d = a - p;
                    p + d - TAU * (d / TAU).round()
                }
                None => a,
            };
            enc.push((i, r.t, u));
        }
    }
    if enc.len() < 10 {
        return Err(input(format!(
            "{file}: {} encoder samples: the turns recording needs the encoder to find the turns",
            enc.len()
        )));
    }
    let block_s = settings.block_s.unwrap_or(config.window_s);
    let span = enc[enc.len() - 1].1 - enc[0].1;
    let per_block = ((block_s / span * (enc.len() - 1) as f64).round() as usize).max(2);
    // Blocks: [start, end] indices into enc (sharing the boundary sample).
    let mut blocks = Vec::new();
    let mut s = 0;
    while s + per_block < enc.len() {
        let e = s + per_block;
        let dt = (enc[e].1 - enc[s].1) / osc;
        let rate = (enc[e].2 - enc[s].2) / dt;
        let noise = (2.0 * enc_var).sqrt() / dt;
        blocks.push((s, e, rate, noise));
        s = e;
    }
    let mut groups: Vec<Vec<(usize, usize, f64, f64)>> = Vec::new();
    let mut current: Vec<(usize, usize, f64, f64)> = Vec::new();
    for b in blocks {
        let moving = b.2.abs() >= settings.min_rate_rad_s;
        let fits = !current.is_empty() && {
            let mean = current.iter().map(|c| c.2).sum::<f64>() / current.len() as f64;
            (b.2 - mean).abs() <= (settings.rate_tolerance * mean.abs()).max(5.0 * b.3)
        };
        if moving && (current.is_empty() || fits) {
            current.push(b);
        } else {
            if current.len() >= 3 {
                groups.push(std::mem::take(&mut current));
            }
            current.clear();
            if moving {
                current.push(b);
            }
        }
    }
    if current.len() >= 3 {
        groups.push(current);
    }
    let mut turns = Vec::new();
    let mut skipped = 0;
    for g in groups {
        let a = g[1].0;
        let end = g[g.len() - 2].1;
        let total = enc[end].2 - enc[a].2;
        let k = (total.abs() / TAU).floor();
        if k < 1.0 {
            skipped += 1;
            continue;
        }
        let target = enc[a].2 + total.signum() * TAU * k;
        let b = (a..=end)
            .min_by(|&x, &y| {
                (enc[x].2 - target)
                    .abs()
                    .total_cmp(&(enc[y].2 - target).abs())
            })
            .unwrap_or(end);
        // Whole: the end sample within half the largest step between readings (plus the
        // noise of two readings) of α_a ± 2πk, else the systematic error does not cancel.
        let step = (a..end)
            .map(|i| (enc[i + 1].2 - enc[i].2).abs())
            .fold(0.0, f64::max);
        let off = enc[b].2 - target;
        let allowed = 0.5 * step + 5.0 * (2.0 * enc_var).sqrt();
        if off.abs() > allowed {
            return Err(input(format!(
                "{file}: the turn from t = {} s to {} s is not whole: its angle is {:.9} rad, \
                 {off:.3e} rad from {k} revolutions, where at most {allowed:.3e} rad (half the \
                 largest step between readings and 5 σ of two readings) was expected",
                rows[enc[a].0].t,
                rows[enc[b].0].t,
                enc[b].2 - enc[a].2,
            )));
        }
        let duration = (enc[b].1 - enc[a].1) / osc;
        turns.push(DetectedTurn {
            row_a: enc[a].0,
            row_b: enc[b].0,
            revolutions: k as u32,
            angle: enc[b].2 - enc[a].2,
            duration,
        });
    }
    Ok((turns, skipped))
}
