//! Timestamped samples and the estimator's windows over them (pure; shared by the live
//! service and `replay`, so both build the very same windows).
//!
//! Times are integer microseconds since the service's epoch (its start on the host's monotonic
//! clock), so a recording stores them exactly. A window `[t_start, t_end)` holds, for every
//! channel that is fresh at `t_end` (a sample before `t_end` no older than its timeout), the
//! samples with `t_start <= t < t_end`, as [`SampleRow`]s sorted by time; samples of one
//! receipt (one KVH frame carries the gyro and both accelerometers) share a row.

use std::collections::VecDeque;

use ratebench_core::{Channel, SampleRow};

/// One channel's sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sample {
    /// The channel.
    pub channel: Channel,
    /// Host receipt time, µs since the epoch.
    pub t_us: u64,
    /// The device's own time stamp, µs, where the frame has one (KVH format B).
    pub device_us: Option<u64>,
    /// The raw value in the bench config's unit of the channel (gyro unit, g, rad).
    pub value: f64,
}

/// A µs time as seconds.
pub fn seconds(t_us: u64) -> f64 {
    t_us as f64 * 1e-6
}

/// The latest samples of every channel.
#[derive(Debug, Clone)]
pub struct SampleStore {
    per_channel: [VecDeque<Sample>; 4],
    timeouts_us: [u64; 4],
    keep_us: u64,
    /// The end of the latest window taken.
    cut_us: u64,
}

impl SampleStore {
    /// A store that keeps `keep_us` µs of history, with per-channel timeouts (µs).
    pub fn new(timeouts_us: [u64; 4], keep_us: u64) -> Self {
        SampleStore {
            per_channel: Default::default(),
            timeouts_us,
            keep_us,
            cut_us: 0,
        }
    }

    /// A receipt time as the store takes it: `t_us`, but never before the end of a window
    /// already taken. A frame stamped when its bytes were read may reach the store after a
    /// window that its time falls in was cut; it then belongs to the next window, so that what a
    /// window held is final when it is cut (a recording of the stamped times replays exactly).
    pub fn stamp(&self, t_us: u64) -> u64 {
        t_us.max(self.cut_us)
    }

    /// Adds a sample (times of one channel are non-decreasing; an older one is dropped).
    pub fn push(&mut self, s: Sample) -> bool {
        let q = &mut self.per_channel[s.channel.index()];
        if q.back().is_some_and(|b| b.t_us > s.t_us) || !s.value.is_finite() {
            return false;
        }
        q.push_back(s);
        while q
            .front()
            .is_some_and(|f| s.t_us.saturating_sub(f.t_us) > self.keep_us)
        {
            q.pop_front();
        }
        true
    }

    /// `channel`'s newest sample.
    pub fn latest(&self, channel: Channel) -> Option<Sample> {
        self.per_channel[channel.index()].back().copied()
    }

    /// `channel`'s samples received after `t_us` (every one kept when `None`), oldest first.
    pub fn after(&self, channel: Channel, t_us: Option<u64>) -> impl Iterator<Item = &Sample> {
        let q = &self.per_channel[channel.index()];
        let a = t_us.map_or(0, |t| q.partition_point(|s| s.t_us <= t));
        q.range(a..)
    }

    /// The time of `channel`'s newest sample before `t_us`.
    pub fn last_before(&self, channel: Channel, t_us: u64) -> Option<u64> {
        let q = &self.per_channel[channel.index()];
        let n = q.partition_point(|s| s.t_us < t_us);
        n.checked_sub(1).map(|i| q[i].t_us)
    }

    /// Whether `channel` is fresh at `t_us`.
    pub fn fresh(&self, channel: Channel, t_us: u64) -> bool {
        self.last_before(channel, t_us)
            .is_some_and(|l| t_us - l <= self.timeouts_us[channel.index()])
    }

    /// The rows of the window `[t_start_us, t_end_us)` from the fresh channels, and the newest
    /// receipt time in it.
    pub fn window(&mut self, t_start_us: u64, t_end_us: u64) -> (Vec<SampleRow>, Option<u64>) {
        self.cut_us = self.cut_us.max(t_end_us);
        let mut all: Vec<Sample> = Vec::new();
        for c in Channel::ALL {
            if !self.fresh(c, t_end_us) {
                continue;
            }
            let q = &self.per_channel[c.index()];
            let a = q.partition_point(|s| s.t_us < t_start_us);
            let b = q.partition_point(|s| s.t_us < t_end_us);
            all.extend(q.range(a..b));
        }
        all.sort_by_key(|s| (s.t_us, s.channel.index()));
        let newest = all.last().map(|s| s.t_us);
        let mut rows: Vec<SampleRow> = Vec::new();
        let mut last_t = None;
        for s in all {
            let same =
                last_t == Some(s.t_us) && rows.last().is_some_and(|r| r.get(s.channel).is_none());
            if !same {
                rows.push(SampleRow {
                    t: seconds(s.t_us),
                    ..SampleRow::default()
                });
            }
            if let Some(r) = rows.last_mut() {
                r.set(s.channel, Some(s.value));
            }
            last_t = Some(s.t_us);
        }
        (rows, newest)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn s(channel: Channel, t_us: u64, value: f64) -> Sample {
        Sample {
            channel,
            t_us,
            device_us: None,
            value,
        }
    }

    #[test]
    fn windows_merge_one_receipt_and_drop_stale_channels() {
        let mut st = SampleStore::new([50_000; 4], 1_000_000);
        for k in 0..10u64 {
            assert!(st.push(s(Channel::Gyro, 1000 * k, k as f64)));
            assert!(st.push(s(Channel::Tangential, 1000 * k, -(k as f64))));
        }
        st.push(s(Channel::Encoder, 500, 1.0));
        assert!(!st.push(s(Channel::Gyro, 10, 0.0)), "older than the newest");
        assert!(!st.push(s(Channel::Gyro, 20_000, f64::NAN)));
        let (rows, newest) = st.window(2000, 5000);
        assert_eq!(rows.len(), 3);
        assert_eq!(rows[0].t, 0.002);
        assert_eq!(
            (rows[0].gyro, rows[0].accel_tangential),
            (Some(2.0), Some(-2.0))
        );
        assert_eq!(rows[0].encoder, None);
        assert_eq!(newest, Some(4000));
        // At 60 ms the encoder (last at 0.5 ms) is stale, gyro (9 ms) too; none left.
        assert!(!st.fresh(Channel::Encoder, 60_000));
        assert!(st.fresh(Channel::Gyro, 55_000));
        let (rows, _) = st.window(0, 60_000);
        assert!(rows.is_empty());
        // A sample at exactly t_end is in the next window, not this one.
        let (rows, _) = st.window(8000, 9000);
        assert_eq!(rows.len(), 1);
    }

    #[test]
    fn a_frame_stamped_before_a_window_already_cut_goes_to_the_next() {
        let mut st = SampleStore::new([50_000; 4], 1_000_000);
        assert_eq!(st.stamp(700), 700);
        st.push(s(Channel::Encoder, 500, 1.0));
        let (rows, _) = st.window(0, 1000);
        assert_eq!(rows.len(), 1);
        // Read at 900 µs, but reaching the store after the window [0, 1000) was cut: at 1000.
        let t = st.stamp(900);
        assert_eq!(t, 1000);
        st.push(s(Channel::Encoder, t, 2.0));
        let (rows, _) = st.window(0, 1000);
        assert_eq!(rows.len(), 1, "the cut window is unchanged");
        let (rows, _) = st.window(1000, 2000);
        assert_eq!((rows.len(), rows[0].encoder), (1, Some(2.0)));
        assert_eq!(st.stamp(2500), 2500);
    }
}
