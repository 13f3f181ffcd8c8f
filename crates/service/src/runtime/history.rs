//! The ring of the latest fused windows, for `GET /estimates` (see `crate::http`): every
//! window the estimator certified (one with a fused rate), numbered, so that a client reading
//! them all (`sequence run`'s reference) gets each once and is told when some were overwritten
//! before it asked.
//!
//! The ring keeps the windows that ended within [`KEEP_US`] of the newest, and at most
//! [`MAX_WINDOWS`] of them (60 s at the estimator's highest rate, 1000 Hz). A query copies at
//! most [`MAX_PAGE`] windows under the lock (tens of µs); the estimator's push waits at most
//! that long. The HTTP API serves on a single thread of its own, so however many clients ask,
//! however often, one query at a time holds the lock.

use std::collections::VecDeque;

use ratebench_core::Channel;
use ratebench_estimator::Fused;
use serde::Serialize;

use crate::safety::ChannelState;

/// How long a window is kept after its end, measured from the newest window's end: 60 s.
pub(crate) const KEEP_US: u64 = 60_000_000;
/// The most windows kept: 60 s at 1000 Hz, the estimator's highest rate.
pub(crate) const MAX_WINDOWS: usize = 60_000;
/// The most windows one query returns.
pub(crate) const MAX_PAGE: usize = 2_000;

/// One certified window.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub(crate) struct WindowRecord {
    /// Its number: 1 for the first window of the run, one more for each later one.
    pub(crate) seq: u64,
    /// Start of the window, µs since the service's epoch.
    pub(crate) t_start_us: u64,
    /// End of the window, µs since the service's epoch.
    pub(crate) t_end_us: u64,
    /// Fused rate, rad/s.
    pub(crate) rate_rad_s: f64,
    /// Its standard uncertainty, rad/s.
    pub(crate) uncertainty_rad_s: f64,
    /// Each channel's state after the window, in [`Channel::ALL`]'s order.
    #[serde(serialize_with = "channels_as_map")]
    pub(crate) channels: [ChannelState; 4],
}

fn channels_as_map<S: serde::Serializer>(c: &[ChannelState; 4], s: S) -> Result<S::Ok, S::Error> {
    use serde::ser::SerializeMap;
    let mut m = s.serialize_map(Some(4))?;
    for (ch, st) in Channel::ALL.into_iter().zip(c) {
        m.serialize_entry(ch.name(), st.label())?;
    }
    m.end()
}

/// The answer to a query: the windows after a number, and what the ring no longer has.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub(crate) struct Page {
    /// The number of the oldest window kept (0: none yet).
    pub(crate) oldest_seq: u64,
    /// The number of the newest window (0: none yet).
    pub(crate) newest_seq: u64,
    /// Windows after the one asked for that were overwritten before this query: the client
    /// missed them (0 when it asks often enough).
    pub(crate) missed: u64,
    /// More windows are waiting after these (the page was full): ask again from the last.
    pub(crate) more: bool,
    /// The windows, oldest first.
    pub(crate) windows: Vec<WindowRecord>,
}

/// The ring (see the module's docs).
#[derive(Debug)]
pub(crate) struct History {
    ring: VecDeque<WindowRecord>,
    /// The number the next window gets.
    next_seq: u64,
    keep_us: u64,
    max_windows: usize,
}

impl Default for History {
    fn default() -> Self {
        History::new(KEEP_US, MAX_WINDOWS)
    }
}

impl History {
    /// A ring keeping windows for `keep_us` after the newest's end, at most `max_windows`.
    pub(crate) fn new(keep_us: u64, max_windows: usize) -> History {
        History {
            ring: VecDeque::new(),
            next_seq: 1,
            keep_us,
            max_windows: max_windows.max(1),
        }
    }

    /// Adds the window `[t_start_us, t_end_us)` with its fused rate and the channels' states;
    /// drops the windows that are too old or too many. Returns its number.
    pub(crate) fn push(
        &mut self,
        t_start_us: u64,
        t_end_us: u64,
        fused: &Fused,
        channels: [ChannelState; 4],
    ) -> u64 {
        let seq = self.next_seq;
        self.next_seq += 1;
        self.ring.push_back(WindowRecord {
            seq,
            t_start_us,
            t_end_us,
            rate_rad_s: fused.omega,
            uncertainty_rad_s: fused.u,
            channels,
        });
        let horizon = t_end_us.saturating_sub(self.keep_us);
        while self.ring.len() > self.max_windows
            || self.ring.front().is_some_and(|w| w.t_end_us < horizon)
        {
            self.ring.pop_front();
        }
        seq
    }

    /// The windows numbered after `after`, oldest first, at most `max` (bounded by
    /// [`MAX_PAGE`]); `missed` counts those after `after` the ring no longer has.
    pub(crate) fn after(&self, after: u64, max: usize) -> Page {
        let max = max.clamp(1, MAX_PAGE);
        let oldest = self.ring.front().map_or(0, |w| w.seq);
        let newest = self.ring.back().map_or(0, |w| w.seq);
        // Overwritten: the numbers from after + 1 up to the oldest kept, exclusive. With an
        // empty ring, everything numbered up to next_seq - 1 is gone.
        let first_kept = if self.ring.is_empty() {
            self.next_seq
        } else {
            oldest
        };
        let missed = first_kept.saturating_sub(after.saturating_add(1));
        // The numbers are consecutive in the ring: the index of `after + 1` is direct.
        let start = after.saturating_add(1).max(oldest);
        let skip = usize::try_from(start.saturating_sub(oldest)).unwrap_or(usize::MAX);
        let windows: Vec<WindowRecord> = self.ring.iter().skip(skip).take(max).copied().collect();
        let more = windows.last().is_some_and(|w| w.seq < newest);
        Page {
            oldest_seq: oldest,
            newest_seq: newest,
            missed,
            more,
            windows,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fused(omega: f64) -> Fused {
        Fused { omega, u: 1e-4 }
    }

    const OK: [ChannelState; 4] = [ChannelState::Ok; 4];

    /// Windows of 10 ms, a ring of 1 s: after 250 windows it holds the last 101 (those ending
    /// within 1 s of the newest), numbered on; a client that read up to 100 missed 49, one
    /// that read up to 200 none; pages are bounded and say when more wait.
    #[test]
    fn the_ring_wraps_and_says_what_was_missed() {
        let mut h = History::new(1_000_000, 10_000);
        let empty = h.after(0, 10);
        assert_eq!(
            (empty.oldest_seq, empty.newest_seq, empty.missed),
            (0, 0, 0)
        );
        assert!(empty.windows.is_empty() && !empty.more);
        for i in 0..250u64 {
            let seq = h.push(i * 10_000, (i + 1) * 10_000, &fused(i as f64), OK);
            assert_eq!(seq, i + 1);
        }
        // the newest ends at 2.5 s: kept are the windows ending at 1.5 s and after
        let all = h.after(0, MAX_PAGE);
        assert_eq!(all.oldest_seq, 150);
        assert_eq!(all.newest_seq, 250);
        assert_eq!(all.windows.len(), 101);
        assert_eq!(all.missed, 149);
        assert!(!all.more);
        assert!(all.windows.windows(2).all(|w| w[1].seq == w[0].seq + 1));
        assert_eq!(all.windows[0].t_end_us, 1_500_000);
        assert_eq!(all.windows[0].rate_rad_s, 149.0);

        let p = h.after(100, MAX_PAGE);
        assert_eq!(p.missed, 49);
        assert_eq!(p.windows[0].seq, 150);
        let p = h.after(200, MAX_PAGE);
        assert_eq!(p.missed, 0);
        assert_eq!(p.windows.len(), 50);
        assert_eq!(p.windows[0].seq, 201);
        let p = h.after(250, MAX_PAGE);
        assert_eq!((p.missed, p.windows.len(), p.more), (0, 0, false));
        // a number from the future: nothing, nothing missed
        let p = h.after(9_999, MAX_PAGE);
        assert_eq!((p.missed, p.windows.len()), (0, 0));

        // paging: 30 at a time, each page starting after the last, until `more` is false
        let (mut after, mut got, mut pages) = (149, Vec::new(), 0);
        loop {
            let p = h.after(after, 30);
            assert_eq!(p.missed, 0);
            pages += 1;
            got.extend(p.windows.iter().map(|w| w.seq));
            after = p.windows.last().map_or(after, |w| w.seq);
            if !p.more {
                break;
            }
        }
        assert_eq!(pages, 4);
        assert_eq!(got, (150..=250).collect::<Vec<_>>());
        // a page is never larger than MAX_PAGE, nor empty for max = 0
        assert_eq!(h.after(149, usize::MAX).windows.len(), 101);
        assert_eq!(h.after(149, 0).windows.len(), 1);
    }

    /// The count bound holds when windows are short: 5 kept of 12, 7 missed from the start.
    #[test]
    fn the_ring_is_bounded_in_count() {
        let mut h = History::new(u64::MAX, 5);
        for i in 0..12u64 {
            h.push(i, i + 1, &fused(0.0), OK);
        }
        let p = h.after(0, 100);
        assert_eq!(p.windows.len(), 5);
        assert_eq!((p.oldest_seq, p.newest_seq, p.missed), (8, 12, 7));
    }

    #[test]
    fn a_window_serialises_with_its_channels_by_name() {
        let mut h = History::default();
        let states = [
            ChannelState::Ok,
            ChannelState::Stale,
            ChannelState::Rejected,
            ChannelState::Missing,
        ];
        h.push(10, 20, &fused(0.5), states);
        let v = serde_json::to_value(h.after(0, 1)).unwrap();
        let w = &v["windows"][0];
        assert_eq!(w["seq"], 1);
        assert_eq!(w["t_start_us"], 10);
        assert_eq!(w["rate_rad_s"], 0.5);
        let names: Vec<&str> = Channel::ALL.iter().map(|c| c.name()).collect();
        for (name, st) in names.iter().zip(states) {
            assert_eq!(w["channels"][*name], st.label(), "{v}");
        }
    }
}
