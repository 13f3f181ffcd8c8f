//! Overlapping Allan deviation (IEEE Std 952-1997, annex C) of one channel, with the angle random
//! walk and the bias instability read off the curve.
//!
//! For rate data `y[0..M)` sampled every `τ0`, the phase (angle) is `x[0] = 0`,
//! `x[i+1] = x[i] + y[i]·τ0` (`N = M + 1` points). For `τ = m·τ0`,
//!
//! `σ²(τ) = Σ_{i=0}^{N−2m−1} (x[i+2m] − 2x[i+m] + x[i])² / (2·τ²·(N − 2m))`.
//!
//! Octave spacing: `m = 1, 2, 4, …` while `N − 2m ≥ 1`. This is the estimator `allantools.oadev`
//! computes (its `data_type = "freq"` makes the same phase).
//!
//! Read-offs (state which, since conventions differ):
//! - **angle random walk** `N`: the value at `τ = 1 s` of the line of slope −1/2 fitted (in log-log,
//!   slope fixed) to the points before the minimum whose local slope to the next point lies in
//!   `[−0.75, −0.25]`; `N = exp(Σ w_i (ln σ_i + ½ ln τ_i) / Σ w_i)` with `w_i = terms_i/m_i` (about
//!   the number of independent averages, so the scattered long-τ points weigh little), in the
//!   channel's unit·√s (for a gyro in °/h, divide by 60 for °/√h). With no such point, the first
//!   point is used.
//! - **bias instability** `B = min σ / 0.664`, the flicker floor's factor `sqrt(2 ln 2 / π)`.
//!
//! For the encoder the angle itself is the phase: [`overlapping_adev_phase`] on the unwrapped
//! angle gives the Allan deviation of the rate it implies.

use std::f64::consts::TAU;

use ratebench_core::{BenchConfig, Channel, SampleRow};

use crate::EstimatorError;

/// The flicker floor's factor: bias instability = min ADEV / 0.664.
pub const BIAS_INSTABILITY_FACTOR: f64 = 0.664;

/// One point of an Allan deviation curve.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdevPoint {
    /// Averaging factor `m`.
    pub m: usize,
    /// `τ = m·τ0`, s.
    pub tau: f64,
    /// Overlapping Allan deviation, channel unit.
    pub adev: f64,
    /// Number of terms in the sum, `N − 2m`.
    pub terms: usize,
}

/// An Allan deviation curve and what is read off it.
#[derive(Debug, Clone, PartialEq)]
pub struct AllanResult {
    /// Sample period, s.
    pub tau0: f64,
    /// The points, by increasing `τ`.
    pub points: Vec<AdevPoint>,
    /// Angle random walk `N`: the −1/2 line's value at `τ = 1 s`, channel unit·√s.
    pub angle_random_walk: f64,
    /// Bias instability, `min σ / 0.664`, channel unit.
    pub bias_instability: f64,
    /// `τ` at the minimum, s.
    pub tau_at_min: f64,
}

/// Octave-spaced averaging factors for `n_phase` phase points: `1, 2, 4, …` while `2m < n_phase`.
pub fn octave_factors(n_phase: usize) -> Vec<usize> {
    let mut out = Vec::new();
    let mut m = 1usize;
    while n_phase > 2 * m {
        out.push(m);
        m *= 2;
    }
    out
}

/// From this many phase points, [`overlapping_adev_phase`] shares the factors between two
/// threads where the machine has two cores.
const PARALLEL_MIN_POINTS: usize = 1 << 16;

/// Overlapping Allan deviation from phase data `x` (angle) sampled every `tau0`, at the factors
/// `ms` (factors with no term are left out).
///
/// Each factor's sum is computed in one pass in index order, so the result does not depend on
/// the threads: from 2^16 points, on two cores, every other factor is
/// computed on a second thread (each costs about one pass over `x`).
pub fn overlapping_adev_phase(x: &[f64], tau0: f64, ms: &[usize]) -> Vec<AdevPoint> {
    let two_cores = std::thread::available_parallelism().is_ok_and(|n| n.get() >= 2);
    if !two_cores || x.len() < PARALLEL_MIN_POINTS || ms.len() < 2 {
        return adev_points(x, tau0, ms);
    }
    let tagged: Vec<(usize, usize)> = ms.iter().copied().enumerate().collect();
    let (even, odd): (Vec<_>, Vec<_>) = tagged.into_iter().partition(|(k, _)| k % 2 == 0);
    let (pa, pb) = std::thread::scope(|s| {
        let other = s.spawn(|| tagged_points(x, tau0, &odd));
        let here = tagged_points(x, tau0, &even);
        (here, other.join())
    });
    let pb = pb.unwrap_or_else(|_| tagged_points(x, tau0, &odd));
    // Back in the order of `ms`.
    let mut out: Vec<(usize, AdevPoint)> = pa.into_iter().chain(pb).collect();
    out.sort_by_key(|p| p.0);
    out.into_iter().map(|p| p.1).collect()
}

/// [`overlapping_adev_phase`] on this thread.
fn adev_points(x: &[f64], tau0: f64, ms: &[usize]) -> Vec<AdevPoint> {
    let tagged: Vec<(usize, usize)> = ms.iter().copied().enumerate().collect();
    tagged_points(x, tau0, &tagged)
        .into_iter()
        .map(|p| p.1)
        .collect()
}

/// The points of the factors `(tag, m)`, each with its tag.
fn tagged_points(x: &[f64], tau0: f64, ms: &[(usize, usize)]) -> Vec<(usize, AdevPoint)> {
    let n = x.len();
    let mut out = Vec::with_capacity(ms.len());
    for &(tag, m) in ms {
        if m == 0 || n <= 2 * m {
            continue;
        }
        let terms = n - 2 * m;
        let mut sum = 0.0;
        for i in 0..terms {
            let d = x[i + 2 * m] - 2.0 * x[i + m] + x[i];
            sum += d * d;
        }
        let tau = m as f64 * tau0;
        out.push((
            tag,
            AdevPoint {
                m,
                tau,
                adev: (sum / (2.0 * tau * tau * terms as f64)).sqrt(),
                terms,
            },
        ));
    }
    out
}

/// Overlapping Allan deviation from rate data `y` sampled every `tau0` (integrated to phase).
pub fn overlapping_adev_rate(y: &[f64], tau0: f64, ms: &[usize]) -> Vec<AdevPoint> {
    overlapping_adev_phase(&rate_to_phase(y, tau0), tau0, ms)
}

fn rate_to_phase(y: &[f64], tau0: f64) -> Vec<f64> {
    let mut x = Vec::with_capacity(y.len() + 1);
    let mut acc = 0.0;
    x.push(0.0);
    for v in y {
        acc += v * tau0;
        x.push(acc);
    }
    x
}

/// Reads the angle random walk and the bias instability off a curve (see the module docs).
pub fn read_off(tau0: f64, points: Vec<AdevPoint>) -> Result<AllanResult, EstimatorError> {
    let usable: Vec<&AdevPoint> = points
        .iter()
        .filter(|p| p.adev > 0.0 && p.adev.is_finite())
        .collect();
    let Some(min) = usable
        .iter()
        .min_by(|a, b| a.adev.total_cmp(&b.adev))
        .copied()
    else {
        return Err(EstimatorError::Input(
            "Allan deviation: no point with a positive deviation (constant data or too few samples)"
                .into(),
        ));
    };
    // (ln N_i, weight): the weight is the point's number of independent averages, about
    // terms/m, so the few-sample long-τ points do not drag the fit.
    let mut logs: Vec<(f64, f64)> = Vec::new();
    for w in usable.windows(2) {
        let (a, b) = (w[0], w[1]);
        if a.tau >= min.tau {
            break;
        }
        let slope = (b.adev.ln() - a.adev.ln()) / (b.tau.ln() - a.tau.ln());
        if (-0.75..=-0.25).contains(&slope) {
            logs.push((a.adev.ln() + 0.5 * a.tau.ln(), a.terms as f64 / a.m as f64));
        }
    }
    if logs.is_empty() {
        let a = usable[0];
        logs.push((a.adev.ln() + 0.5 * a.tau.ln(), 1.0));
    }
    let wsum: f64 = logs.iter().map(|l| l.1).sum();
    let arw = (logs.iter().map(|l| l.0 * l.1).sum::<f64>() / wsum).exp();
    Ok(AllanResult {
        tau0,
        angle_random_walk: arw,
        bias_instability: min.adev / BIAS_INSTABILITY_FACTOR,
        tau_at_min: min.tau,
        points,
    })
}

/// The Allan deviation of `channel` in a samples recording, over octave-spaced `τ`.
///
/// The channel's samples must be evenly spaced: every step within 1 % of the median step (a
/// missing sample or a gap is an error naming the row's time). `τ0` is the mean step, divided by
/// `bench.oscillator_scale` when a config is given. Gyro and accelerometers are rate data in the
/// channel's unit; the encoder's angle (unwrapped, systematic table removed when a config gives
/// one) is phase data in rad, so its deviation is in rad/s.
pub fn channel_adev(
    rows: &[SampleRow],
    channel: Channel,
    config: Option<&BenchConfig>,
) -> Result<AllanResult, EstimatorError> {
    let t: Vec<f64> = rows.iter().map(|r| r.t).collect();
    let values: Vec<f64> = rows
        .iter()
        .map(|r| r.get(channel).unwrap_or(f64::NAN))
        .collect();
    channel_adev_columns(&t, &values, channel, config)
}

/// [`channel_adev`] on column vectors: the rows' times `t` and the channel's `values`, NaN
/// where the row has no sample (as [`ratebench_core::samples::SampleColumns`] holds them).
///
/// Where every row has a sample the columns are used as they are; the median step is found
/// by selection (`select_nth_unstable_by`) in one scratch buffer, which then holds the phase,
/// so the memory beyond the columns is one value a sample.
pub fn channel_adev_columns(
    t: &[f64],
    values: &[f64],
    channel: Channel,
    config: Option<&BenchConfig>,
) -> Result<AllanResult, EstimatorError> {
    if t.len() != values.len() {
        return Err(EstimatorError::Input(format!(
            "Allan deviation of {channel}: {} times for {} values",
            t.len(),
            values.len()
        )));
    }
    // The channel's samples: the columns themselves when none is missing.
    let compact: (Vec<f64>, Vec<f64>);
    let (t, values) = if values.iter().any(|v| v.is_nan()) {
        compact = t
            .iter()
            .zip(values)
            .filter(|(_, v)| !v.is_nan())
            .map(|(t, v)| (*t, *v))
            .unzip();
        (&compact.0[..], &compact.1[..])
    } else {
        (t, values)
    };
    let n = t.len();
    if n < 3 {
        return Err(EstimatorError::Input(format!(
            "Allan deviation of {channel}: {n} samples, need at least 3"
        )));
    }
    // One scratch buffer: the steps (for the median), then the phase.
    let mut scratch: Vec<f64> = Vec::with_capacity(n + 1);
    scratch.extend(t.windows(2).map(|w| w[1] - w[0]));
    let mid = scratch.len() / 2;
    let (_, median, _) = scratch.select_nth_unstable_by(mid, f64::total_cmp);
    let median = *median;
    for (i, w) in t.windows(2).enumerate() {
        let s = w[1] - w[0];
        if (s - median).abs() > 0.01 * median {
            return Err(EstimatorError::Input(format!(
                "Allan deviation of {channel}: the step from t = {} s to t = {} s is {s} s, the \
                 median step is {median} s: the samples must be evenly spaced (no gaps, no \
                 missing samples)",
                t[i],
                t[i + 1],
            )));
        }
    }
    // τ0 from the whole span: the median of differences of decimal time stamps is off in the
    // last digits.
    let mean_step = (t[n - 1] - t[0]) / (n - 1) as f64;
    let tau0 = mean_step / config.map(|c| c.oscillator_scale).unwrap_or(1.0);
    scratch.clear();
    let points = if channel == Channel::Encoder {
        let table = config.and_then(|c| c.encoder_systematic.as_ref());
        let mut prev: Option<f64> = None;
        for &v in values {
            let a = match table {
                Some(t) => v - t.error_at(v - t.error_at(v)),
                None => v,
            };
            let u = match prev {
                Some(p) => {
                    let d = a - p;
                    p + d - TAU * (d / TAU).round()
                }
                None => a,
            };
            scratch.push(u);
            prev = Some(u);
        }
        overlapping_adev_phase(&scratch, tau0, &octave_factors(scratch.len()))
    } else {
        let mut acc = 0.0;
        scratch.push(0.0);
        for v in values {
            acc += v * tau0;
            scratch.push(acc);
        }
        overlapping_adev_phase(&scratch, tau0, &octave_factors(values.len() + 1))
    };
    read_off(tau0, points)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn white_noise_has_slope_minus_half() {
        // Deterministic pseudo-noise: a linear congruential sequence mapped to ±1.
        let mut s: u64 = 12345;
        let y: Vec<f64> = (0..1 << 14)
            .map(|_| {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                if (s >> 33) & 1 == 1 { 1.0 } else { -1.0 }
            })
            .collect();
        let pts = overlapping_adev_rate(&y, 0.01, &octave_factors(y.len() + 1));
        // σ(τ0) of unit white noise is 1; σ(τ) ∝ τ^{−1/2}.
        assert!((pts[0].adev - 1.0).abs() < 0.05, "{}", pts[0].adev);
        let r = pts[6].adev / pts[0].adev;
        assert!((r - 0.125).abs() < 0.02, "{r}");
        let res = read_off(0.01, pts).unwrap();
        // N = σ(τ0)·sqrt(τ0) = 0.1.
        assert!(
            (res.angle_random_walk - 0.1).abs() < 0.01,
            "{}",
            res.angle_random_walk
        );
    }

    /// On two threads (enough points) the curve is that of one thread, bit for bit, in the
    /// order of the factors asked for.
    #[test]
    fn the_curve_on_two_threads_is_that_of_one() {
        let mut s: u64 = 99;
        let x: Vec<f64> = (0..PARALLEL_MIN_POINTS + 5)
            .scan(0.0, |acc, _| {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                *acc += (s >> 11) as f64 / (1u64 << 53) as f64 - 0.5;
                Some(*acc)
            })
            .collect();
        let mut ms = octave_factors(x.len());
        ms.extend([3, 0, 1 << 20, 5, 1]);
        let one = adev_points(&x, 0.01, &ms);
        let two = overlapping_adev_phase(&x, 0.01, &ms);
        assert_eq!(
            one.len(),
            ms.len() - 2,
            "no point for m = 0 or beyond the data"
        );
        assert_eq!(one, two);
        assert_eq!(two[two.len() - 3].m, 3);
        assert_eq!(two[two.len() - 1].m, 1);
    }

    #[test]
    fn constant_data_is_an_error() {
        let pts = overlapping_adev_rate(&[1.0; 100], 1.0, &octave_factors(101));
        assert!(pts.iter().all(|p| p.adev.abs() < 1e-12));
        assert!(read_off(1.0, pts).is_err());
    }
}
