//! The windowing driver: cuts a time-ordered sample sequence into consecutive windows and runs
//! an estimator on each.

use ratebench_core::SampleRow;

use crate::{RateEstimator, WindowEstimate};

/// Runs `est` over consecutive windows `[t0 + k·W, t0 + (k+1)·W)` of `rows` (sorted by `t`, as
/// the samples reader guarantees), `t0` the first row's time and `W = window_s`. Every window up
/// to the last row's gets an estimate, an empty one included (its result is an explicit "no
/// estimate"), so a gap in the data shows as such. A row is placed by
/// `k = ⌊(t − t0)/W + 1e-9⌋`, so that ticks on a nominal boundary are not split by rounding.
/// A `window_s` that is not finite and > 0 gives no windows.
pub fn run_windows(
    est: &mut dyn RateEstimator,
    rows: &[SampleRow],
    window_s: f64,
) -> Vec<WindowEstimate> {
    windows(rows, window_s)
        .into_iter()
        .map(|w| est.estimate(w.t_start, w.t_end, &rows[w.rows]))
        .collect()
}

/// One window of [`windows`]: its bounds and the range of rows in it.
#[derive(Debug, Clone, PartialEq)]
pub struct Window {
    /// Start, s.
    pub t_start: f64,
    /// End (exclusive), s.
    pub t_end: f64,
    /// The rows in the window, as indices into the slice given.
    pub rows: std::ops::Range<usize>,
}

/// The windows [`run_windows`] uses, for callers that need the rows of each (e.g. to average a
/// reference rate over the same window).
pub fn windows(rows: &[SampleRow], window_s: f64) -> Vec<Window> {
    let mut out = Vec::new();
    let Some(first) = rows.first() else {
        return out;
    };
    if !(window_s.is_finite() && window_s > 0.0) {
        return out;
    }
    let t0 = first.t;
    let index = |t: f64| ((t - t0) / window_s + 1e-9).floor() as u64;
    let mut k = 0u64;
    let mut start = 0usize;
    while start < rows.len() {
        let end = start + rows[start..].partition_point(|r| index(r.t) <= k);
        let t_start = t0 + k as f64 * window_s;
        out.push(Window {
            t_start,
            t_end: t_start + window_s,
            rows: start..end,
        });
        start = end;
        k += 1;
    }
    out
}
