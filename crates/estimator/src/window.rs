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
    windows_by(rows, |r| r.t, window_s)
}

/// The windows of [`windows`] cut from any time-ordered items, `time` giving each one's time
/// (s): window `k` holds the items with `⌊(t − t₀)/w + 1e-9⌋ = k`, every window up to the last
/// item's, an empty one too. For a reader that has the times as a column, not as rows.
pub fn windows_by<T>(items: &[T], time: impl Fn(&T) -> f64, window_s: f64) -> Vec<Window> {
    let mut out = Vec::new();
    let Some(first) = items.first() else {
        return out;
    };
    if !(window_s.is_finite() && window_s > 0.0) {
        return out;
    }
    let t0 = time(first);
    let index = |t: f64| ((t - t0) / window_s + 1e-9).floor() as u64;
    let mut k = 0u64;
    let mut start = 0usize;
    while start < items.len() {
        let end = start + items[start..].partition_point(|r| index(time(r)) <= k);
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

#[cfg(test)]
mod tests {
    use super::*;

    /// The windows cut from a time column are those of [`windows`] on rows with those times:
    /// gaps, jittered stamps, window edges, and a window that is not finite or not positive.
    #[test]
    fn windows_of_a_time_column_are_the_windows_of_rows() {
        let mut t = Vec::new();
        let mut x = 0.013;
        for k in 0..5000u64 {
            x += if k % 997 == 0 {
                1.234
            } else {
                0.001 + 1e-7 * ((k * 7919) % 13) as f64
            };
            t.push(x);
        }
        t.extend([t[4999] + 0.1, t[4999] + 0.2 - 1e-12, t[4999] + 0.3]);
        let rows: Vec<SampleRow> = t
            .iter()
            .map(|&t| SampleRow {
                t,
                ..Default::default()
            })
            .collect();
        for w in [0.1, 0.01, 0.0137, 1.0, 1e3, 0.0, f64::NAN] {
            let ours = windows_by(&t, |&t| t, w);
            assert_eq!(ours, windows(&rows, w), "window {w}");
            assert_eq!(ours.is_empty(), w.is_nan() || w <= 0.0, "window {w}");
            if let Some(last) = ours.last() {
                assert_eq!(last.rows.end, t.len(), "window {w}: every time in a window");
            }
        }
        assert!(windows_by(&[] as &[f64], |&t| t, 0.1).is_empty());
    }
}
