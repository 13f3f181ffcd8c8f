//! Screening of one channel's samples in a window, before its fit: what no sample of a sound
//! sensor can hold is refused and counted, so that one bad sample cannot carry the rate.
//!
//! 1. **Range.** A value that is not finite, or whose magnitude exceeds the channel's `range`
//!    (its full scale; for the encoder, an angle no reading can have), is refused.
//! 2. **Stuck runs.** `stuck_samples` or more identical consecutive values, in a channel whose
//!    random error makes two equal readings improbable (its standard deviation at least four
//!    times its resolution) and whose value should have moved over the run (the encoder, by
//!    more than its random error at the window's rate), are a stuck output: every value of the
//!    run after its first is refused.
//! 3. **Spikes.** A sample `i` whose distance from the straight line through its neighbours,
//!    `ê_i = y_i − ŷ_i`, exceeds `outlier_sigmas` standard deviations of `ê` (`σ·√(1 + w₋² +
//!    w₊²)`, `w` the interpolation weights; σ the channel's, or, when it is estimated, from
//!    the median absolute `ê` of the window), while both neighbours' `ê` lie on the other
//!    side by at least a quarter of it, is an isolated spike and is refused. The neighbour
//!    pattern is what tells a spike (`ê = e` flanked by `−e/2`) from a step in the rate's
//!    slope, a change of acceleration at the start or end of a ramp (one `ê` alone), which
//!    the same threshold would otherwise cut from a precise gyro. A window's first and last
//!    samples have one neighbour only: there a spike and a change of acceleration at the
//!    next sample look the same. With [`Screen::edges`] a suspect edge sample is reported
//!    ([`Screened::edge_suspect`]) for the caller to leave the channel out; the fusion
//!    estimator does not set it (every change of acceleration would cost the gyro a window)
//!    and leaves edge samples to the consistency gate. The test needs [`SPIKE_MIN_SAMPLES`]
//!    samples.

/// Fewest samples for the spike test: with fewer, a window has too few neighbours to tell a
/// spike from a change of slope or from a noise model that is too narrow.
pub const SPIKE_MIN_SAMPLES: usize = 6;

/// Samples refused, per reason.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Screened {
    /// Not finite, or beyond the channel's range.
    pub out_of_range: u64,
    /// In a stuck run (after its first value).
    pub stuck: u64,
    /// Isolated spikes.
    pub spikes: u64,
    /// The normalised `ê` of an edge sample that looks like a spike, if one does.
    pub edge_suspect: Option<f64>,
}

/// How one channel's samples are screened.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Screen {
    /// Largest magnitude of a possible value, channel unit.
    pub range: f64,
    /// Standard deviation of one sample's random error (`None`: estimated from the window).
    pub sigma: Option<f64>,
    /// Spread a sample may have beyond `sigma` that is not Gaussian (the per-sample bias's
    /// `d`), added to the spike threshold twice.
    pub extra: f64,
    /// The output's resolution (0: continuous).
    pub resolution: f64,
    /// Spike threshold in standard deviations of `ê` (0: no spike test).
    pub outlier_sigmas: f64,
    /// Shortest stuck run (0: no stuck test).
    pub stuck_samples: usize,
    /// Whether a stuck run must also be one over which the value should have moved (the
    /// encoder: at rest its reading legitimately repeats).
    pub stuck_needs_motion: bool,
    /// Whether edge samples are tested (not the tangential accelerometer's: it reads ε
    /// itself, whose steps, a ramp's start and end, look like a spike at a window's edge; its
    /// edge samples are left to the range and the consistency gate).
    pub edges: bool,
}

impl Screen {
    /// Refuses non-finite values and values beyond the range, in place.
    pub fn range(&self, t: &mut Vec<f64>, y: &mut Vec<f64>, out: &mut Screened) {
        if y.iter().all(|v| v.is_finite() && v.abs() <= self.range) {
            return;
        }
        retain_pairs(
            t,
            y,
            |_, v| v.is_finite() && v.abs() <= self.range,
            &mut out.out_of_range,
        );
    }

    /// Refuses stuck runs and isolated spikes, in place (values already in range).
    pub fn outliers(&self, t: &mut Vec<f64>, y: &mut Vec<f64>, out: &mut Screened) {
        self.stuck(t, y, out);
        self.spikes(t, y, out);
    }

    fn stuck(&self, t: &mut Vec<f64>, y: &mut Vec<f64>, out: &mut Screened) {
        let s = self.stuck_samples;
        let n = y.len();
        if s < 2 || n < s {
            return;
        }
        if let Some(sigma) = self.sigma
            && sigma < 4.0 * self.resolution
        {
            return;
        }
        // Runs [a, b) of equal values, s or longer.
        let mut drop = Vec::new();
        let mut a = 0;
        for b in 1..=n {
            if b < n && y[b] == y[a] {
                continue;
            }
            if b - a >= s && (!self.stuck_needs_motion || self.moved(t, y, a, b)) {
                drop.extend(a + 1..b);
            }
            a = b;
        }
        drop_indices(t, y, &drop, &mut out.stuck);
    }

    /// Whether the run `[a, b)` lasted long enough, at the window's end-to-end rate, for the
    /// value to move by four random errors (or one resolution step, whichever is more).
    fn moved(&self, t: &[f64], y: &[f64], a: usize, b: usize) -> bool {
        let n = y.len();
        let span = t[n - 1] - t[0];
        if span.is_nan() || span <= 0.0 {
            return false;
        }
        let rate = (y[n - 1] - y[0]) / span;
        let step = (4.0 * self.sigma.unwrap_or(0.0)).max(self.resolution);
        (rate * (t[b - 1] - t[a])).abs() > step
    }

    fn spikes(&self, t: &mut Vec<f64>, y: &mut Vec<f64>, out: &mut Screened) {
        let n = y.len();
        if self.outlier_sigmas.is_nan() || self.outlier_sigmas <= 0.0 || n < SPIKE_MIN_SAMPLES {
            return;
        }
        // ê of interior sample i, and its standard deviation in units of σ (both from the
        // samples alone, so recomputed where needed rather than stored: most samples need ê
        // once and none of the rest).
        let e = |i: usize| {
            let (h, w) = interpolation(t[i - 1], t[i], t[i + 1]);
            y[i] - (h * y[i - 1] + w * y[i + 1])
        };
        let g = |i: usize| {
            let (h, w) = interpolation(t[i - 1], t[i], t[i + 1]);
            (1.0 + h * h + w * w).sqrt()
        };
        let sigma = match self.sigma {
            Some(s) => s,
            None => {
                if n < 8 {
                    return;
                }
                let mut a: Vec<f64> = (1..n - 1).map(|i| (e(i) / g(i)).abs()).collect();
                let mid = a.len() / 2;
                let (_, m, _) = a.select_nth_unstable_by(mid, f64::total_cmp);
                // Median |N(0, 1)| is 0.6745.
                *m / 0.6745
            }
        };
        let ks = self.outlier_sigmas * sigma;
        let limit = |i: usize| ks * g(i) + 2.0 * self.extra;
        // The bound at g = 1, which no g (≥ 1) lowers when `ks ≥ 0`: a sample within it is
        // within its own bound, and its g is not needed.
        let floor = ks + 2.0 * self.extra;
        let opposite = |ei: f64, j: usize| e(j) * ei.signum() < -0.25 * ei.abs();
        let mut drop: Vec<usize> = Vec::new();
        for i in 1..n - 1 {
            // With the times in order, the line's weights lie in [0, 1], and `|ê|` is at most
            // the larger distance to a neighbour (plus the rounding of ê, far below the
            // margin): a sample within the bound so is not a spike, told without ê's division.
            let (a, b, c) = (y[i - 1], y[i], y[i + 1]);
            if ks >= 0.0 && t[i - 1] <= t[i] && t[i] <= t[i + 1] {
                let m = (b - a).abs().max((b - c).abs());
                if m + 1e-12 * (m + a.abs() + b.abs() + c.abs()) < floor {
                    continue;
                }
            }
            let ei = e(i);
            // The bound first: most samples are within it, and the flank test is then skipped.
            if ks >= 0.0 && ei.abs().partial_cmp(&floor) != Some(std::cmp::Ordering::Greater) {
                continue;
            }
            if ei.abs() > limit(i)
                && (i == 1 || opposite(ei, i - 1))
                && (i == n - 2 || opposite(ei, i + 1))
            {
                drop.push(i);
            }
        }
        // The edges: ê against the line through the two samples inside.
        let edges: &[(usize, usize, usize)] = if self.edges {
            &[(0, 1, 2), (n - 1, n - 2, n - 3)]
        } else {
            &[]
        };
        for &(i, j, k) in edges {
            if drop.contains(&j) || drop.contains(&k) {
                continue;
            }
            let (h, w) = extrapolation(t[j], t[k], t[i]);
            let ei = y[i] - (h * y[j] + w * y[k]);
            let gi = (1.0 + h * h + w * w).sqrt();
            let lim = self.outlier_sigmas * sigma * gi + 2.0 * self.extra;
            if ei.abs() > lim && e(j) * ei.signum() < -0.25 * ei.abs() {
                let z = ei / (sigma * gi);
                let worse = out.edge_suspect.is_none_or(|p| z.abs() > p.abs());
                if worse {
                    out.edge_suspect = Some(z);
                }
            }
        }
        drop_indices(t, y, &drop, &mut out.spikes);
    }
}

/// Weights `(h, w)` of the straight line through `(a, ·)` and `(c, ·)` at `b`: `ŷ_b = h·y_a +
/// w·y_c` (the midpoint when the times are not increasing).
fn interpolation(a: f64, b: f64, c: f64) -> (f64, f64) {
    let d = c - a;
    if d > 0.0 {
        let w = (b - a) / d;
        (1.0 - w, w)
    } else {
        (0.5, 0.5)
    }
}

/// Weights `(h, w)` of the straight line through `(j, ·)` and `(k, ·)` at `i` (outside them).
fn extrapolation(j: f64, k: f64, i: f64) -> (f64, f64) {
    let d = k - j;
    if d != 0.0 {
        let w = (i - j) / d;
        (1.0 - w, w)
    } else {
        (2.0, -1.0)
    }
}

/// Removes the samples at the ascending indices `drop` from `t` and `y`, counting them in
/// `counter`.
fn drop_indices(t: &mut Vec<f64>, y: &mut Vec<f64>, drop: &[usize], counter: &mut u64) {
    if drop.is_empty() {
        return;
    }
    let mut k = 0;
    let mut i = 0;
    retain_pairs(
        t,
        y,
        |_, _| {
            let keep = drop.get(k) != Some(&i);
            if !keep {
                k += 1;
            }
            i += 1;
            keep
        },
        counter,
    );
}

/// Keeps the pairs `keep` accepts, counting the others into `refused`.
fn retain_pairs(
    t: &mut Vec<f64>,
    y: &mut Vec<f64>,
    mut keep: impl FnMut(f64, f64) -> bool,
    refused: &mut u64,
) {
    let mut w = 0;
    for r in 0..y.len() {
        if keep(t[r], y[r]) {
            t[w] = t[r];
            y[w] = y[r];
            w += 1;
        } else {
            *refused += 1;
        }
    }
    t.truncate(w);
    y.truncate(w);
}

#[cfg(test)]
mod tests {
    use super::*;

    fn screen(sigma: Option<f64>) -> Screen {
        Screen {
            range: 100.0,
            sigma,
            extra: 0.0,
            resolution: 0.0,
            outlier_sigmas: 8.0,
            stuck_samples: 5,
            stuck_needs_motion: false,
            edges: true,
        }
    }

    /// Deterministic noise in [-1, 1]·s.
    fn wiggle(i: usize, s: f64) -> f64 {
        s * (((i * 7919) % 1000) as f64 / 500.0 - 1.0)
    }

    #[test]
    fn a_spike_goes_and_a_change_of_acceleration_stays() {
        // A rate that ramps from sample 50 on at 1 per sample (1000 σ per sample), and a
        // spike of 20 σ at sample 20.
        let n = 100;
        let mut t: Vec<f64> = (0..n).map(|i| i as f64 * 1e-3).collect();
        let mut y: Vec<f64> = (0..n)
            .map(|i: usize| (i.saturating_sub(50)) as f64 + wiggle(i, 1e-3))
            .collect();
        y[20] += 0.02;
        let mut out = Screened::default();
        screen(Some(1e-3)).outliers(&mut t, &mut y, &mut out);
        assert_eq!((out.spikes, out.stuck, out.edge_suspect), (1, 0, None));
        assert_eq!(y.len(), n - 1);
        assert!(!t.contains(&0.020));
    }

    /// The spike rule stated plainly (every interior ê and its bound, the flanks), against the
    /// screen's, which skips samples close to both neighbours: the same samples refused, on
    /// noise with spikes of 6 to 10 σ (either side of the 8 σ bound), uneven times included.
    #[test]
    fn the_screen_refuses_the_spikes_the_plain_rule_does() {
        let plain = |t: &[f64], y: &[f64], s: f64| -> Vec<f64> {
            let n = y.len();
            let e: Vec<f64> = (0..n)
                .map(|i| {
                    if i == 0 || i == n - 1 {
                        return 0.0;
                    }
                    let w = (t[i] - t[i - 1]) / (t[i + 1] - t[i - 1]);
                    y[i] - ((1.0 - w) * y[i - 1] + w * y[i + 1])
                })
                .collect();
            let opposite = |i: usize, j: usize| e[j] * e[i].signum() < -0.25 * e[i].abs();
            (1..n - 1)
                .filter(|&i| {
                    let w = (t[i] - t[i - 1]) / (t[i + 1] - t[i - 1]);
                    let g = (1.0 + (1.0 - w) * (1.0 - w) + w * w).sqrt();
                    e[i].abs() > 8.0 * s * g
                        && (i == 1 || opposite(i, i - 1))
                        && (i == n - 2 || opposite(i, i + 1))
                })
                .map(|i| t[i])
                .collect()
        };
        let s = 1e-3;
        let mut refused = 0;
        for k in 0..200usize {
            let n = 100;
            let t: Vec<f64> = (0..n)
                .map(|i| i as f64 * 1e-3 + if k % 2 == 1 { wiggle(i + k, 3e-4) } else { 0.0 })
                .collect();
            let mut y: Vec<f64> = (0..n)
                .map(|i| 5.0 + 0.3 * t[i] + wiggle(i * 31 + k, s))
                .collect();
            for j in 0..3 {
                let i = 5 + (k * 37 + j * 29) % 90;
                y[i] +=
                    (6.0 + 4.0 * ((k + j) % 9) as f64 / 8.0) * s * if j == 1 { -1.0 } else { 1.0 };
            }
            let want = plain(&t, &y, s);
            let (mut tt, mut yy) = (t.clone(), y.clone());
            let mut out = Screened::default();
            let mut sc = screen(Some(s));
            sc.edges = false;
            sc.stuck_samples = 0;
            sc.outliers(&mut tt, &mut yy, &mut out);
            let gone: Vec<f64> = t.iter().copied().filter(|x| !tt.contains(x)).collect();
            assert_eq!(gone, want, "draw {k}");
            refused += gone.len();
        }
        // Some spikes over the bound, some under it.
        assert!((100..500).contains(&refused), "{refused} refused");
    }

    #[test]
    fn range_stuck_and_edges() {
        let n = 60;
        let mk = || -> (Vec<f64>, Vec<f64>) {
            (
                (0..n).map(|i| i as f64).collect(),
                (0..n).map(|i| 0.5 * i as f64 + wiggle(i, 0.01)).collect(),
            )
        };
        let (mut t, mut y) = mk();
        y[3] = f64::NAN;
        y[9] = 1e308;
        y[10] = -f64::INFINITY;
        let mut out = Screened::default();
        screen(Some(0.01)).range(&mut t, &mut y, &mut out);
        assert_eq!((out.out_of_range, y.len()), (3, n - 3));
        // A stuck run of 8: 7 refused.
        let (mut t, mut y) = mk();
        for v in &mut y[30..38] {
            *v = 15.0;
        }
        let mut out = Screened::default();
        screen(Some(0.01)).outliers(&mut t, &mut y, &mut out);
        assert_eq!(out.stuck, 7, "{out:?}");
        // A spike on the last sample: suspect, not refused.
        let (mut t, mut y) = mk();
        y[n - 1] += 1.0;
        let mut out = Screened::default();
        screen(Some(0.01)).outliers(&mut t, &mut y, &mut out);
        assert_eq!(out.spikes, 0);
        assert!(out.edge_suspect.is_some_and(|z| z > 8.0), "{out:?}");
        // Sigma estimated from the window finds the same spike.
        let (mut t, mut y) = mk();
        y[40] -= 1.0;
        let mut out = Screened::default();
        screen(None).outliers(&mut t, &mut y, &mut out);
        assert_eq!(out.spikes, 1, "{out:?}");
    }
}
