//! The virtual bench's truth in the service (`run --virtual` only): `/status` shows it as
//! `virtual_truth`, and a recording gets `truth.csv`, the table's true rate as a mean over each
//! estimate's window, so the live estimates can be checked against what the table truly did.
//!
//! The truth comes from a [`TruthFn`], the bench's answer to "where was the table, and how fast,
//! at this host instant" (the virtual bench keeps every physics step of the last seconds). The
//! mean rate over a window `[t0, t1)` is `(θ(t1) − θ(t0)) / (t1 − t0)`: exact, whatever the
//! rate did inside the window. A window is resolved [`TRUTH_DELAY`] after its end, when the
//! physics has surely stepped past it, so a late physics thread never makes the truth an
//! extrapolation.
//!
//! `truth.csv` has the header `t_start,t_end,rate_rad_s`; its times are written exactly as
//! `estimates.csv` writes them (the same `f64`s, shortest round trip), so the two join on
//! `(t_start, t_end)`. A window whose truth is unknown (the bench's history does not reach it)
//! has an empty `rate_rad_s`. Replay ignores the file.

use std::collections::VecDeque;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, Instant};

use serde::Serialize;

use crate::error::ServiceError;

/// The truth at one host instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TruthPoint {
    /// True unwrapped angle, rad.
    pub angle_rad: f64,
    /// True rate, rad/s.
    pub rate_rad_s: f64,
}

/// Where the table truly was at a host instant (`None`: not known for that instant).
pub type TruthFn = Arc<dyn Fn(Instant) -> Option<TruthPoint> + Send + Sync>;

/// How long after a window's end its truth is resolved.
pub const TRUTH_DELAY: Duration = Duration::from_millis(300);

/// The file name in a recording.
pub const TRUTH_FILE: &str = "truth.csv";

/// `virtual_truth` in `/status`: the truth at the end of the newest estimated window.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct VirtualTruth {
    /// True rate at `t`, rad/s.
    pub rate_rad_s: f64,
    /// True unwrapped angle at `t`, rad.
    pub angle_rad: f64,
    /// The instant, s since the run's epoch (the end of the window of `rate_rad_s` in
    /// `/status`).
    pub t: f64,
    /// The true mean rate over that window, rad/s (what the fused rate estimates).
    pub window_mean_rad_s: Option<f64>,
}

/// The true mean rate over `[t0, t1)`.
pub fn window_mean(truth: &TruthFn, t0: Instant, t1: Instant) -> Option<f64> {
    let len = t1.checked_duration_since(t0)?.as_secs_f64();
    if len <= 0.0 {
        return None;
    }
    let (a, b) = (truth(t0)?, truth(t1)?);
    Some((b.angle_rad - a.angle_rad) / len)
}

/// The truth of the estimator's windows: `/status`'s view now, `truth.csv` once resolved.
pub(crate) struct TruthTrack {
    truth: TruthFn,
    /// Windows waiting for their truth: (µs bounds, their host instants).
    pending: VecDeque<((u64, u64), (Instant, Instant))>,
    out: Option<(BufWriter<File>, String)>,
    failed: bool,
}

impl TruthTrack {
    /// A track of `truth`, writing `truth.csv` into the recording folder `dir` if given.
    pub(crate) fn new(truth: TruthFn, dir: Option<&Path>) -> Result<TruthTrack, ServiceError> {
        let out = match dir {
            Some(d) => {
                let p = d.join(TRUTH_FILE);
                let err = |e: std::io::Error| ServiceError::Record {
                    path: p.display().to_string(),
                    source: e.into(),
                };
                let mut w = BufWriter::new(File::create(&p).map_err(err)?);
                writeln!(w, "t_start,t_end,rate_rad_s").map_err(err)?;
                Some((w, p.display().to_string()))
            }
            None => None,
        };
        Ok(TruthTrack {
            truth,
            pending: VecDeque::new(),
            out,
            failed: false,
        })
    }

    /// The window `[t_start, t_end)` (µs; host instants `at`) was estimated: its view for
    /// `/status` now (`t_end_s`: its end in s), and it is queued for `truth.csv`.
    pub(crate) fn window(
        &mut self,
        us: (u64, u64),
        at: (Instant, Instant),
        t_end_s: f64,
    ) -> Option<VirtualTruth> {
        if self.out.is_some() {
            self.pending.push_back((us, at));
        }
        self.resolve(Instant::now(), false);
        let p = (self.truth)(at.1)?;
        Some(VirtualTruth {
            rate_rad_s: p.rate_rad_s,
            angle_rad: p.angle_rad,
            t: t_end_s,
            window_mean_rad_s: window_mean(&self.truth, at.0, at.1),
        })
    }

    /// Writes the pending windows that ended [`TRUTH_DELAY`] before `now` (all of them when
    /// `all`).
    fn resolve(&mut self, now: Instant, all: bool) {
        let Some((w, path)) = &mut self.out else {
            return;
        };
        while let Some(&((s, e), (a, b))) = self.pending.front() {
            if !all && b + TRUTH_DELAY > now {
                break;
            }
            self.pending.pop_front();
            let mean = window_mean(&self.truth, a, b);
            let (ts, te) = (crate::samples::seconds(s), crate::samples::seconds(e));
            let r = match mean {
                Some(m) => writeln!(w, "{ts:?},{te:?},{m:?}"),
                None => writeln!(w, "{ts:?},{te:?},"),
            };
            if let Err(err) = r
                && !self.failed
            {
                self.failed = true;
                tracing::error!("writing {path}: {err}; the rest of the truth is lost");
            }
        }
    }

    /// Writes every pending window and flushes (at the end of the run).
    pub(crate) fn finish(&mut self) {
        self.resolve(Instant::now(), true);
        if let Some((w, path)) = &mut self.out
            && let Err(err) = w.flush()
        {
            tracing::error!("writing {path}: {err}");
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A table turning at 0.5 rad/s plus a 0.1 rad/s² acceleration: the mean over a window is
    /// the angle's change over its length.
    fn parabola(t0: Instant) -> TruthFn {
        Arc::new(move |t: Instant| {
            let s = t.checked_duration_since(t0)?.as_secs_f64();
            Some(TruthPoint {
                angle_rad: 0.5 * s + 0.05 * s * s,
                rate_rad_s: 0.5 + 0.1 * s,
            })
        })
    }

    #[test]
    fn the_window_mean_is_the_angle_change_over_the_length() {
        let t0 = Instant::now();
        let f = parabola(t0);
        let (a, b) = (t0 + Duration::from_secs(1), t0 + Duration::from_secs(3));
        // The mean of 0.5 + 0.1 s over [1, 3]: 0.7.
        let m = window_mean(&f, a, b).unwrap();
        assert!((m - 0.7).abs() < 1e-12, "{m}");
        assert_eq!(window_mean(&f, b, a), None, "an empty window has no mean");
        assert_eq!(window_mean(&f, t0 - Duration::from_secs(1), a), None);
    }

    #[test]
    fn truth_csv_has_a_row_per_window_with_the_estimates_times() {
        let t0 = Instant::now();
        let dir = tempfile::tempdir().unwrap();
        let mut track = TruthTrack::new(parabola(t0), Some(dir.path())).unwrap();
        let at = |us: u64| t0 + Duration::from_micros(us);
        let v = track
            .window((1_000_000, 1_010_000), (at(1_000_000), at(1_010_000)), 1.01)
            .expect("a view");
        assert!((v.rate_rad_s - 0.601).abs() < 1e-12 && v.t == 1.01, "{v:?}");
        assert!(
            (v.window_mean_rad_s.unwrap() - 0.6005).abs() < 1e-9,
            "{v:?}"
        );
        // Unknown truth (before the table's start): an empty field, not a made-up number.
        let _ = track.window((0, 5), (t0 - Duration::from_secs(1), at(5)), 5e-6);
        track.finish();
        let text = std::fs::read_to_string(dir.path().join(TRUTH_FILE)).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines[0], "t_start,t_end,rate_rad_s");
        let f: Vec<&str> = lines[1].split(',').collect();
        let secs = |us| format!("{:?}", crate::samples::seconds(us));
        assert_eq!(
            (f[0], f[1]),
            (secs(1_000_000).as_str(), secs(1_010_000).as_str())
        );
        assert!(
            (f[2].parse::<f64>().unwrap() - 0.6005).abs() < 1e-9,
            "{}",
            lines[1]
        );
        assert_eq!(lines[2], format!("0.0,{},", secs(5)));
        assert_eq!(lines.len(), 3);
    }
}
