//! The motion model's jerk, learned from the tangential accelerometer's own samples.
//!
//! The filter's process is constant acceleration driven by white jerk of spectral density
//! `q`. A `q` above the plant's makes the filter forget the past too soon, and much of its
//! rate variance is then process noise the plant does not have: its `u` is wide by a factor
//! that does not shrink with `q` until `q` nears the plant's (the filter's memory shortens
//! with its `P`). A `q` below the plant's makes it over-confident, and lose track at a ramp's
//! start. The tangential accelerometer measures `ε` itself, so the data tell the plant's `q`:
//! for a random-walk `ε`, two consecutive readings `h` apart differ by
//! `gain·(ε_k − ε_{k−1}) + n_k − n_{k−1}`, of variance `gain²·q·h + 2r`. So each increment
//! gives `y = d²/h` (`d` the increment in rad/s²), of expectation `q + 2r/(gain²·h)`.
//!
//! The figure is the median of the latest [`MEMORY`] values of `y` over the median of a
//! Gaussian's square (a step in the acceleration, a ramp's start, is one increment among
//! hundreds and moves the median by one place), raised by the median's standard error
//! (`2.33/√n` of its value, for the median of `n` χ²₁ values), less the mean noise part; at
//! least that standard error times the noise part. Where the plant's jerk is below what the
//! noise lets one see, `q` is then about the smallest value the increments could tell from
//! 0, not 0. The configured `jerk_psd` is the ceiling
//! (and the value until [`MIN_INCREMENTS`] increments are in); a reading that the learned
//! model gates out is tried again under the ceiling's process noise since its channel's
//! previous reading (a maneuver: see `KalmanEstimator::update_or_maneuver`).

/// Increments the figure is the median of (the latest; 2 s of a 250 Hz channel).
const MEMORY: usize = 512;
/// Increments needed before the learned figure replaces the ceiling.
pub(super) const MIN_INCREMENTS: usize = 64;
/// The median of `x²` for a Gaussian `x` of unit variance.
const MEDIAN_CHI2_1: f64 = 0.454_936_423_119_572_8;
/// The standard error of the median of `n` χ²₁ values, times `√n`, over that median:
/// `1/(2·f(m)·√n)/m` with `f` the χ²₁ density at its median `m`.
const MEDIAN_SE: f64 = 2.33;

/// The latest increments of the tangential readings and their noise's part.
#[derive(Debug, Clone)]
pub(super) struct JerkLearner {
    y: Vec<f64>,
    noise: Vec<f64>,
    next: usize,
    /// The previous reading `(t, â)`, device time.
    prev: Option<(f64, f64)>,
    /// Scratch for the median.
    sorted: Vec<f64>,
}

impl JerkLearner {
    pub(super) fn new() -> Self {
        JerkLearner {
            y: Vec::with_capacity(MEMORY),
            noise: Vec::with_capacity(MEMORY),
            next: 0,
            prev: None,
            sorted: Vec::with_capacity(MEMORY),
        }
    }

    /// Takes tangential reading `a` (g) at device time `t`; `gain` (g per rad/s²), `r` its
    /// noise variance (g²), `osc` the oscillator scale. Non-finite readings are skipped.
    pub(super) fn push(&mut self, t: f64, a: f64, gain: f64, r: f64, osc: f64) {
        if !a.is_finite() {
            return;
        }
        if let Some((t0, a0)) = self.prev {
            let h = (t - t0) / osc;
            let d = (a - a0) / gain;
            let y = d * d / h;
            let noise = 2.0 * r / (gain * gain * h);
            if h > 0.0 && y.is_finite() && noise.is_finite() {
                if self.y.len() < MEMORY {
                    self.y.push(y);
                    self.noise.push(noise);
                } else {
                    self.y[self.next] = y;
                    self.noise[self.next] = noise;
                }
                self.next = (self.next + 1) % MEMORY;
            }
        }
        self.prev = Some((t, a));
    }

    /// The learned jerk spectral density, rad²/s⁵, at most `ceiling`; `ceiling` until
    /// [`MIN_INCREMENTS`] increments are in.
    pub(super) fn q(&mut self, ceiling: f64) -> f64 {
        let n = self.y.len();
        if n < MIN_INCREMENTS {
            return ceiling;
        }
        self.sorted.clear();
        self.sorted.extend_from_slice(&self.y);
        let (_, median, _) = self.sorted.select_nth_unstable_by(n / 2, f64::total_cmp);
        let total = *median / MEDIAN_CHI2_1 * (1.0 + MEDIAN_SE / (n as f64).sqrt());
        let noise = self.noise.iter().sum::<f64>() / n as f64;
        let q = (total - noise).max(0.0);
        // At least the noise part's standard error: about what the increments can tell from 0.
        let floor = noise * MEDIAN_SE / (n as f64).sqrt();
        q.max(floor).min(ceiling)
    }
}
