//! A device's clock mapped to host time: the offset-and-drift estimator for time stamps a
//! device puts in its frames (the KVH 1775's format B time stamp, µs, 32 bits).
//!
//! A frame stamped `d` by the device is read by the host at `h = d·(1 + drift) + offset +
//! delay`, with `delay ≥ 0` (transmission, UART and scheduler latency), varying from frame to
//! frame. The host receipt time alone carries that variation into the samples' times; the
//! device's stamps do not. The estimator follows the lower envelope of `h − d`: per block of
//! [`DeviceClock::BLOCK`] frames it keeps the frame of least `h − d` (the one least delayed),
//! and fits a line in `d` under the last [`DeviceClock::BLOCKS`] such minima (their lower
//! envelope: the edge of their lower convex hull over their mean, [`DeviceClock::stamp`]). A
//! frame's stamp is `d` in host time through that line: the device's time base with the host's
//! offset and rate, plus the least delay seen (a constant latency, which no receiver can tell
//! from the offset); before the first fit, `d` plus the least delay seen so far. A stamp is
//! never after the frame's receipt.
//!
//! A frame read late (a stalled reader, the burst of frames it then reads at once) is late:
//! its delay lies above the envelope and moves neither the line nor the other stamps. A frame
//! whose device time cannot be right is rejected, counted, and leaves the estimate as it was:
//! one stamped before the last frame taken (the device's counter does not go back), ahead of
//! its own receipt through the line by more than [`DeviceClock::EARLY_US`], or, before the line
//! is mature, read too early for the last frames taken (its lag `h − d` below theirs by more
//! than a frame's lag can fall in their span, [`DeviceClock::stamp`]). One such frame is an
//! absurd device time; [`DeviceClock::RESTART_AFTER`] in a row are a step of the device's
//! clock (a reset, a reopened link), and the estimate starts again from the latest. The 32-bit
//! device counter is unwrapped (it wraps every 71.6 min at 1 µs). Pure: no IO, no clock of its
//! own.
//!
//! [`SerialStamper`] applies it to a KVH link's samples (format B frames; format A frames, which
//! have no device time, keep their receipt time), the same way live, in replay and in the
//! measurement tests that stamp a recording again.

/// The offset-and-drift estimator of one device's clock (see the module docs).
#[derive(Debug, Clone, Default)]
pub struct DeviceClock {
    /// The last accepted raw device stamp, and its unwrapped value with the host time it was
    /// read at.
    last_raw: Option<u32>,
    last: Option<(u64, u64)>,
    wraps: u64,
    /// The current block's least `h − d` and its `(d, h)`.
    block_min: Option<(i128, u64, u64)>,
    in_block: usize,
    /// The minima of the last blocks, `(d, h)`, oldest first.
    minima: std::collections::VecDeque<(u64, u64)>,
    /// The fitted line: `h = h0 + (d − d0)·rate` (rate = 1 + drift).
    fit: Option<Line>,
    /// Until the first fit: rate 1 through the least delayed frame since the (re)start.
    provisional: Option<Line>,
    /// The last frame taken was below the mature line by more than [`DeviceClock::BELOW_US`].
    below: bool,
    /// The last [`DeviceClock::RECENT`] frames taken since the (re)start, `(d, h)`, oldest
    /// first: what a frame is judged by before the fit is mature.
    recent: std::collections::VecDeque<(u64, u64)>,
    /// Frames rejected in a row, and in all.
    suspects: usize,
    rejected: u64,
    /// Times the estimate started again after a jump.
    restarts: u64,
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct Line {
    d0: u64,
    h0: f64,
    rate: f64,
}

/// Whether a frame's device time agrees with the clock.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Verdict {
    /// It does (a frame read late is late, not a step of the clock).
    Agrees,
    /// It does not: its device time went back, or it is ahead of its own receipt.
    Disagrees,
}

impl DeviceClock {
    /// Frames per block: the least delayed of each block is kept.
    pub const BLOCK: usize = 100;
    /// Blocks the line is fitted through (12.8 s at 1 kHz): longer than a loaded host holds
    /// every frame up (then the envelope would rise with the delays, and every stamp with it).
    pub const BLOCKS: usize = 128;
    /// Blocks the line must span to be followed alone (1.6 s at 1 kHz).
    pub const MATURE: usize = 16;
    /// How far (µs) a frame may seem read before its device time, through the fitted line, and
    /// still be taken (the line's own error, and a fit that was too late); a frame earlier
    /// than that is rejected: the device time is ahead of its receipt.
    pub const EARLY_US: f64 = 300.0;
    /// How far (µs) below a mature line a frame must be read to count as below it: such a frame
    /// alone, its predecessor not below, does not enter the envelope (see
    /// [`DeviceClock::stamp`]).
    pub const BELOW_US: f64 = 50.0;
    /// [`DeviceClock::EARLY_US`] before the fit is mature ([`DeviceClock::MATURE`]).
    pub const EARLY_PROVISIONAL_US: f64 = 5e6;
    /// Frames taken whose lags `h − d` judge a frame before the fit is mature (see
    /// [`DeviceClock::stamp`]).
    pub const RECENT: usize = 16;
    /// Frames in a row whose device time disagrees with the clock after which the estimate
    /// starts again from the latest (a device reset, a step of its clock, a reopened link):
    /// fewer are rejected one by one (an absurd device time), and the estimate kept.
    pub const RESTART_AFTER: usize = 10;

    /// A clock with no frame seen yet.
    pub fn new() -> DeviceClock {
        DeviceClock::default()
    }

    /// Takes the frame stamped `device_us` by the device and read at `host_us`, and returns
    /// its time in host time ([`DeviceClock::stamp`]), or `host_us` for a frame rejected.
    pub fn observe(&mut self, device_us: u32, host_us: u64) -> u64 {
        self.stamp(device_us, host_us).unwrap_or(host_us)
    }

    /// Takes the frame stamped `device_us` by the device and read at `host_us`, and returns
    /// its time in host time: through the fitted line once there is one, else through the
    /// least delay seen since the (re)start; never after `host_us` (a frame is read after it
    /// was stamped). `None` for a frame whose device time disagrees with the clock: earlier
    /// than the last one taken, or more than [`DeviceClock::EARLY_US`] ahead of its receipt
    /// through the line; it is counted ([`DeviceClock::rejected`]) and not used. After
    /// [`DeviceClock::RESTART_AFTER`] such frames in a row the estimate starts again from the
    /// latest ([`DeviceClock::restarts`]). A frame read late (a stalled reader, a burst
    /// after it) agrees: it is late, its delay above the envelope, which it does not move. A
    /// frame read below a mature line by more than [`DeviceClock::BELOW_US`] is stamped but
    /// enters the envelope only if the frame before it was below too. Before the fit is
    /// mature a frame is judged against the last [`DeviceClock::RECENT`] frames taken: one
    /// whose lag `h − d` is below their median by more than [`DeviceClock::EARLY_US`] plus
    /// [`DeviceClock::RECENT`] of their median device step is ahead, and disagrees (see
    /// `ahead_of_recent`).
    pub fn stamp(&mut self, device_us: u32, host_us: u64) -> Option<u64> {
        let d = self.unwrapped(device_us);
        if self.verdict(d, host_us) == Verdict::Disagrees {
            self.suspects += 1;
            if self.suspects < Self::RESTART_AFTER {
                self.rejected += 1;
                return None;
            }
            self.restart();
            return self.stamp(device_us, host_us);
        }
        self.suspects = 0;
        self.accept(device_us, d, host_us);
        self.map_unwrapped(d).map(|t| t.min(host_us))
    }

    /// Whether the fit spans enough blocks ([`DeviceClock::MATURE`]) to be followed alone
    /// and to judge a frame by [`DeviceClock::EARLY_US`].
    fn mature(&self) -> bool {
        self.fit.is_some() && self.minima.len() >= Self::MATURE
    }

    /// The host time of the unwrapped device time `d`: the fit's once mature; before, the lower
    /// of the fit's and the provisional line's (each lies above the true mapping plus the least
    /// delay: the fit of a few blocks of a burst read at once may have rate 1 through its
    /// first block's least delayed frame, which later frames undercut).
    fn mapped(&self, d: u64) -> Option<f64> {
        let fit = self.fit.map(|l| l.at(d));
        if self.mature() {
            return fit;
        }
        let provisional = self.provisional.map(|l| l.at(d));
        match (fit, provisional) {
            (Some(a), Some(b)) => Some(a.min(b)),
            (a, b) => a.or(b),
        }
    }

    /// Whether the unwrapped device time `d`, read at `h`, agrees with the clock.
    fn verdict(&self, d: u64, h: u64) -> Verdict {
        if self.last.is_some_and(|(last, _)| d < last) {
            return Verdict::Disagrees;
        }
        let Some(mapped) = self.mapped(d) else {
            return Verdict::Agrees;
        };
        // Before the fit is mature the least delay seen may still fall by as much as the
        // first reads were late (frames queued before the link was read, a burst); the
        // recent frames' lags bound it more closely.
        let early = if self.mature() {
            mapped - Self::EARLY_US
        } else {
            mapped - Self::EARLY_PROVISIONAL_US
        };
        if (h as f64) < early || self.ahead_of_recent(d, h) {
            Verdict::Disagrees
        } else {
            Verdict::Agrees
        }
    }

    /// Before the fit is mature: whether the frame `(d, h)` is read too early for the recent
    /// frames taken, its lag `h − d` below their median lag by more than
    /// [`DeviceClock::EARLY_US`] plus [`DeviceClock::RECENT`] of their median device step.
    ///
    /// The frames are read in the order they were stamped (`h` never goes back) and a frame's
    /// delay is never negative, so a lag falls by at most the device's step from one frame to
    /// the next, and at most by `k` steps from the frame `k` before: the median lag of the
    /// last `n` frames lies at most about `n/2` steps above a sound frame's lag, in a burst of
    /// frames queued before the link was read as in a stall. A device time ahead by more than
    /// that (a frame 0.5 s ahead is 500 steps at 1 kHz) is an absurd device time: rejected,
    /// it leaves the estimate and the frames after it as they were. Taken, as the 5 s bound
    /// alone did, it became the last frame, and the sound frames after it went back from it
    /// until the estimate restarted. A real step of the device's clock is rejected frame
    /// after frame and restarts the estimate after [`DeviceClock::RESTART_AFTER`]. Judged
    /// from the third frame taken (two steps to take a median of).
    fn ahead_of_recent(&self, d: u64, h: u64) -> bool {
        if self.mature() || self.recent.len() < 3 {
            return false;
        }
        let median = |mut v: Vec<f64>| {
            v.sort_by(f64::total_cmp);
            v[v.len() / 2]
        };
        let lag = |(d, h): (u64, u64)| h as f64 - d as f64;
        let lags = median(self.recent.iter().map(|&p| lag(p)).collect());
        let step = median(
            self.recent
                .iter()
                .zip(self.recent.iter().skip(1))
                .map(|(a, b)| b.0.saturating_sub(a.0) as f64)
                .collect(),
        );
        lag((d, h)) < lags - Self::EARLY_US - Self::RECENT as f64 * step
    }

    /// Takes an agreeing frame into the block minima and the fit.
    fn accept(&mut self, raw: u32, d: u64, h: u64) {
        self.wraps = d >> 32;
        self.last_raw = Some(raw);
        self.last = Some((d, h));
        if !self.mature() {
            if self.recent.len() >= Self::RECENT {
                self.recent.pop_front();
            }
            self.recent.push_back((d, h));
        }
        let lag = i128::from(h) - i128::from(d);
        if !self.mature() && self.provisional.is_none_or(|p| (h as f64) < p.at(d)) {
            self.provisional = Some(Line {
                d0: d,
                h0: h as f64,
                rate: 1.0,
            });
        }
        // A frame below a mature line (by more than its jitter) is taken into the envelope
        // only when the frame before it was below too: the line came out too late and the
        // least delay fell, which shows in frame after frame; one alone may be a device time
        // off by less than the allowance, which would move every stamp of the next blocks.
        let below = self.mature()
            && self
                .mapped(d)
                .is_some_and(|m| (h as f64) < m - Self::BELOW_US);
        let lone = below && !self.below;
        self.below = below;
        if !lone && self.block_min.is_none_or(|(m, _, _)| lag < m) {
            self.block_min = Some((lag, d, h));
        }
        self.in_block += 1;
        if self.in_block >= Self::BLOCK {
            if let Some((_, bd, bh)) = self.block_min.take() {
                self.minima.push_back((bd, bh));
                if self.minima.len() > Self::BLOCKS {
                    self.minima.pop_front();
                }
                self.fit = Line::fit(&self.minima).or(self.fit);
            }
            self.in_block = 0;
        }
    }

    /// The time in host time of the device stamp `device_us` (of a frame already observed or
    /// close to one), once a frame was taken.
    pub fn map(&self, device_us: u32) -> Option<u64> {
        self.last_raw?;
        self.map_unwrapped(self.unwrapped(device_us))
    }

    /// The fitted drift of the device's clock against the host's (e.g. 5e-5: the host counts
    /// 50 ppm more), once fitted.
    pub fn drift(&self) -> Option<f64> {
        self.fit.map(|l| l.rate - 1.0)
    }

    /// Times the estimate started again after a jump.
    pub fn restarts(&self) -> u64 {
        self.restarts
    }

    /// Frames rejected because their device time disagreed with the clock.
    pub fn rejected(&self) -> u64 {
        self.rejected
    }

    fn map_unwrapped(&self, d: u64) -> Option<u64> {
        let h = self.mapped(d)?;
        (h.is_finite() && h >= 0.0).then(|| h.round() as u64)
    }

    /// The unwrapped stamp of `raw` nearest the last one taken (a stamp before the last by
    /// less than half the counter's range is before it, not a wrap).
    fn unwrapped(&self, raw: u32) -> u64 {
        let raw = u64::from(raw);
        let Some(last) = self.last_raw.map(u64::from) else {
            return raw;
        };
        let base = self.wraps << 32;
        if raw + (1 << 31) < last {
            base + (1 << 32) + raw
        } else if raw > last + (1 << 31) && base > 0 {
            base - (1 << 32) + raw
        } else {
            base + raw
        }
    }

    fn restart(&mut self) {
        let (restarts, rejected) = (self.restarts + 1, self.rejected);
        *self = DeviceClock::new();
        self.restarts = restarts;
        self.rejected = rejected;
    }
}

/// The time stamps of one KVH link's samples, live (the runtime's serial reader) and in
/// `replay`, from the same inputs: each read's bytes, its receipt time and the end of the
/// latest estimation window cut before it.
///
/// A format B frame's samples are stamped at the frame's device time mapped to host time by
/// the link's [`DeviceClock`] (observed once per frame, at the read's receipt time): the
/// instant the IMU took the sample, plus the least delay seen, instead of the receipt time
/// with its jitter (the IMU's frames wait in the UART, the pty or the reader's scheduling for
/// 0.1 to several ms). Until the clock has its first fit (the first [`DeviceClock::BLOCK`]
/// frames) and after a restart, the device time plus the least delay seen since. A frame whose
/// device time the clock rejects (an absurd one, or the first of a step of the device's clock)
/// is dropped, its samples counted ([`SerialStamper::rejected`]). A format A frame has no
/// device time: its samples keep the receipt time.
///
/// The link's `latency_s` (a constant delay from the IMU's sampling instant to the stamp: its
/// filter's group delay, the least transport delay that the envelope cannot tell from the
/// offset) is subtracted from every stamp, format A's receipt times included.
///
/// A sample whose stamp falls before the end of a window already cut (`cut_us`) is
/// dropped and counted as late: what a window held is final when it is cut (see
/// [`crate::samples::SampleStore::cut_end`]), and a sample moved to the next window would put
/// a reading of one instant at another (on a loaded host, without a window lag, 14 % of the
/// gyro's samples came after their window was cut, by up to 0.2 s; the window lag,
/// `[service.estimator] window_lag_s`, gives them time). A stamp never goes before the link's
/// previous one (a refit of the line may move the mapping back by a few µs; the store takes a
/// channel's samples in time order).
///
/// Replay reproduces `cut_us` from the recorded window ends and the lag: the live reader
/// takes its receipt time strictly after the time the latest window was cut at
/// ([`crate::samples::SampleStore::receipt`], under the store's lock), so the windows cut
/// before a read are exactly those cut (at their end plus the lag) before its receipt time
/// ([`crate::samples::cut_before`]).
#[derive(Debug, Clone, Default)]
pub struct SerialStamper {
    clock: DeviceClock,
    /// The link's `latency_s`, µs: subtracted from every stamp.
    latency_us: u64,
    /// The device time of the last frame observed, and its stamp (`None`: rejected).
    last_device: Option<u64>,
    device_stamp: Option<u64>,
    /// Samples dropped because their frame's device time disagreed with the clock.
    rejected: u64,
    /// The link's last stamp.
    last_stamp: u64,
    /// Samples and frames dropped as late.
    late: u64,
    late_frames: u64,
    /// The delays of the last read's frames kept (receipt minus stamp), µs.
    delays: Vec<u64>,
}

impl SerialStamper {
    /// A stamper whose stamps are the sampling instants: `latency_us` before the device time
    /// mapped to host time (or the receipt time), the link's `latency_s`.
    pub fn new(latency_us: u64) -> Self {
        SerialStamper {
            latency_us,
            ..SerialStamper::default()
        }
    }

    /// Stamps in place the samples `samples[from..]` of one read (received at their `t_us`),
    /// with `cut_us` the end of the latest window cut before the read, and drops the late ones:
    /// those whose stamp (the device time mapped to host time, or the receipt time for format
    /// A, less the latency) falls before `cut_us`.
    pub fn stamp(&mut self, samples: &mut Vec<crate::samples::Sample>, from: usize, cut_us: u64) {
        let mut keep = from;
        self.delays.clear();
        // The frame of the previous sample (its device time, or its receipt time for format
        // A) and whether it was dropped: samples of one frame share their stamp.
        let mut frame: Option<(Option<u64>, u64)> = None;
        for i in from..samples.len() {
            let mut s = samples[i];
            let key = (s.device_us, s.t_us);
            let new_frame = frame != Some(key);
            frame = Some(key);
            let sampled = match s.device_us {
                Some(d) => {
                    if self.last_device != Some(d) {
                        self.last_device = Some(d);
                        // Format B's stamp is 32 bits: `device_us` holds it as read.
                        self.device_stamp = self.clock.stamp(d as u32, s.t_us);
                    }
                    match self.device_stamp {
                        Some(t) => t,
                        None => {
                            self.rejected += 1;
                            continue;
                        }
                    }
                }
                None => s.t_us,
            };
            let t = sampled.saturating_sub(self.latency_us);
            if t < cut_us {
                self.late += 1;
                if new_frame {
                    self.late_frames += 1;
                }
                continue;
            }
            let t = t.max(self.last_stamp);
            self.last_stamp = t;
            if new_frame {
                self.delays.push(s.t_us.saturating_sub(t));
            }
            s.t_us = t;
            samples[keep] = s;
            keep += 1;
        }
        samples.truncate(keep);
    }

    /// The delays of the frames kept from the last [`SerialStamper::stamp`], from their stamp
    /// to their receipt, µs.
    pub fn delays(&self) -> &[u64] {
        &self.delays
    }

    /// Frames dropped because their stamp fell in a window already cut.
    pub fn late_frames(&self) -> u64 {
        self.late_frames
    }

    /// Times the device clock's estimate started again (a device reset, a reopened link).
    pub fn restarts(&self) -> u64 {
        self.clock.restarts()
    }

    /// Frames dropped because their device time disagreed with the clock
    /// ([`DeviceClock::stamp`]), and their samples.
    pub fn rejected(&self) -> (u64, u64) {
        (self.clock.rejected(), self.rejected)
    }

    /// Samples dropped because their stamp fell in a window already cut.
    pub fn late(&self) -> u64 {
        self.late
    }

    /// The fitted drift of the device's clock, once fitted.
    pub fn drift(&self) -> Option<f64> {
        self.clock.drift()
    }
}

impl Line {
    fn at(&self, d: u64) -> f64 {
        self.h0 + (d as f64 - self.d0 as f64) * self.rate
    }

    /// The lower envelope of `points` `(d, h)`: the line under every point that is highest at
    /// their mean `d` (it minimises the points' summed height above it), i.e. the edge of their
    /// lower convex hull over the mean; with one point, rate 1 through it. A line under the
    /// points follows the least delayed frames, not a stretch of blocks whose every frame was
    /// held up (a device or a host busy for a second), which would tilt and lift a least-squares
    /// line through the minima (on a loaded host the virtual IMU's stamps came out 2 ms and
    /// more late against the truth). The edge over the mean spans the points on both sides of
    /// their middle, so its slope is taken over a long baseline; the slope between the least
    /// delayed point of the older and of the newer half, taken before, came from two
    /// neighbouring blocks when those minima fell at the halves' common end, and its error
    /// moved the stamps by ±150 µs.
    fn fit(points: &std::collections::VecDeque<(u64, u64)>) -> Option<Line> {
        let &(d0, h0) = points.back()?;
        // Centred on the newest point, in f64 (spans of hours in µs keep full precision).
        let xs: Vec<(f64, f64)> = points
            .iter()
            .map(|&(d, h)| (d as f64 - d0 as f64, h as f64 - h0 as f64))
            .collect();
        // The lower hull (monotone chain; the points are in order of d).
        let mut hull: Vec<(f64, f64)> = Vec::with_capacity(xs.len());
        for &p in &xs {
            while hull.len() >= 2 {
                let (a, b) = (hull[hull.len() - 2], hull[hull.len() - 1]);
                // b is not below the chord from a to p: not on the lower hull.
                if (b.0 - a.0) * (p.1 - a.1) - (b.1 - a.1) * (p.0 - a.0) <= 0.0 {
                    hull.pop();
                } else {
                    break;
                }
            }
            hull.push(p);
        }
        let mean = xs.iter().map(|p| p.0).sum::<f64>() / xs.len() as f64;
        let rate = hull
            .windows(2)
            .find(|e| e[1].0 >= mean && e[1].0 > e[0].0)
            .map_or(1.0, |e| (e[1].1 - e[0].1) / (e[1].0 - e[0].0));
        // A device clock off by more than 1 % is not a clock to follow.
        if !(0.99..=1.01).contains(&rate) {
            return None;
        }
        let lowest = xs
            .iter()
            .map(|(x, y)| y - x * rate)
            .fold(f64::INFINITY, f64::min);
        Some(Line {
            d0,
            h0: h0 as f64 + lowest,
            rate,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A device 50 ppm slow against the host, stamping every 1 ms from `start`, read after a
    /// delay of 200 µs plus a heavy-tailed part (up to ~3 ms).
    struct Link {
        seed: u64,
    }

    impl Link {
        fn delay_us(&mut self) -> f64 {
            self.seed = self
                .seed
                .wrapping_mul(6_364_136_223_846_793_005)
                .wrapping_add(1_442_695_040_888_963_407);
            let u = (self.seed >> 11) as f64 / (1u64 << 53) as f64;
            200.0 + 300.0 * (-(1.0 - u).ln())
        }
    }

    fn run(start: u32, n: usize) -> (DeviceClock, Vec<(f64, f64)>) {
        let mut c = DeviceClock::new();
        let mut link = Link { seed: 7 };
        let rate = 1.0 + 50e-6;
        let offset = 5e6;
        let mut out = Vec::new();
        for i in 0..n {
            let d = start.wrapping_add((i as u32) * 1000);
            let d_unwrapped = f64::from(start) + i as f64 * 1000.0;
            let emitted = offset + d_unwrapped * rate;
            let host = (emitted + link.delay_us()).round() as u64;
            let mapped = c.observe(d, host) as f64;
            out.push((mapped - emitted, host as f64 - emitted));
        }
        (c, out)
    }

    fn sd(x: &[f64]) -> f64 {
        let m = x.iter().sum::<f64>() / x.len() as f64;
        (x.iter().map(|v| (v - m).powi(2)).sum::<f64>() / x.len() as f64).sqrt()
    }

    #[test]
    fn the_device_clock_follows_offset_and_drift_with_far_less_jitter_than_receipt() {
        let (c, out) = run(1_000, 20_000);
        let drift = c.drift().unwrap();
        assert!((drift - 50e-6).abs() < 5e-6, "drift {drift}");
        // After the first blocks: the mapped times' error against the emission instants.
        let tail = &out[5_000..];
        let mapped: Vec<f64> = tail.iter().map(|p| p.0).collect();
        let receipt: Vec<f64> = tail.iter().map(|p| p.1).collect();
        let (sm, sr) = (sd(&mapped), sd(&receipt));
        println!(
            "drift {drift:.3e} (true 5e-5); time error sd: mapped {sm:.2} µs, receipt {sr:.1} µs"
        );
        assert!(sr > 250.0, "receipt jitter {sr} µs");
        assert!(sm < 10.0, "mapped jitter {sm} µs against receipt {sr} µs");
        // The constant latency left is about the least delay (200 µs), never negative.
        let mean = mapped.iter().sum::<f64>() / mapped.len() as f64;
        assert!((150.0..260.0).contains(&mean), "latency {mean} µs");
    }

    #[test]
    fn the_32_bit_device_counter_is_unwrapped() {
        // Starts 5 s before the counter wraps, runs 20 s across it.
        let (c, out) = run(u32::MAX - 5_000_000, 20_000);
        assert_eq!(c.restarts(), 0);
        let tail: Vec<f64> = out[6_000..].iter().map(|p| p.0).collect();
        assert!(sd(&tail) < 10.0, "jitter across the wrap {}", sd(&tail));
        assert!(tail.iter().all(|e| e.abs() < 1_000.0));
        // A stamp just before the last one maps to just before it.
        let last = (u32::MAX - 5_000_000).wrapping_add(19_999 * 1000);
        let a = c.map(last).unwrap();
        let b = c.map(last.wrapping_sub(2_000)).unwrap();
        assert!(a > b && (a - b).abs_diff(2_000) < 5, "{a} {b}");
    }

    fn sample(t_us: u64, device_us: Option<u64>) -> crate::samples::Sample {
        crate::samples::Sample {
            channel: ratebench_core::Channel::Gyro,
            t_us,
            device_us,
            value: 0.0,
            time_u_s: None,
        }
    }

    /// Frames stamped every 1 ms by the device, read in bursts of 1 to 4 frames after a
    /// delay of 600 µs plus a heavy tail (mean 1.5 ms), while windows are cut every 10 ms of
    /// host time: once fitted, a sample is stamped at its device time plus a constant (the
    /// least delay), or dropped (counted) when that fell in a window already cut; never
    /// before the cut, never going back. Format A samples keep their receipt time.
    #[test]
    fn a_links_samples_are_stamped_at_their_device_time_after_the_cut_in_order() {
        let mut st = SerialStamper::default();
        let mut link = Link { seed: 11 };
        let offset = 2_000_000u64;
        let (mut dropped, mut n) = (0, 0);
        let mut errors = Vec::new();
        let mut last = 0;
        let mut k = 0u64;
        while k < 20_000 {
            let burst = 1 + k % 4;
            let frames: Vec<u64> = (k..k + burst).collect();
            k += burst;
            let newest = *frames.last().unwrap();
            let receipt = offset + newest * 1000 + (link.delay_us() * 3.0) as u64;
            let cut = (receipt - 1) / 10_000 * 10_000;
            let mut s = vec![sample(receipt, None)];
            s.extend(frames.iter().map(|d| sample(receipt, Some(d * 1000))));
            let late = st.late();
            st.stamp(&mut s, 1, cut);
            assert_eq!(s[0].t_us, receipt, "format A keeps its receipt time");
            assert_eq!(s.len() as u64 - 1 + st.late() - late, burst);
            for x in &s[1..] {
                assert!(
                    x.t_us >= cut && x.t_us >= last,
                    "{x:?} after {last}, cut {cut}"
                );
                last = x.t_us;
                let d = x.device_us.unwrap() / 1000;
                // After the first fits.
                if d >= 5_000 {
                    n += 1;
                    errors.push(x.t_us as f64 - (offset + d * 1000) as f64);
                }
            }
            if frames[0] >= 5_000 {
                dropped += burst - (s.len() as u64 - 1);
            }
        }
        errors.sort_by(f64::total_cmp);
        let median = errors[errors.len() / 2];
        let on_time = errors
            .iter()
            .filter(|e| (**e - median).abs() < 60.0)
            .count();
        println!(
            "{n} samples kept: {on_time} at device time + {median} µs (± 60 µs); {dropped} \
             late, dropped; receipt delays 600 µs + 900 µs on average"
        );
        // The least delay is 600 µs; the lower envelope of blocks of reads is a little above.
        assert!((600.0..700.0).contains(&median), "latency {median} µs");
        assert!(on_time >= n - n / 50, "{on_time} of {n}");
        assert!(dropped > 0 && dropped < n as u64, "{dropped} dropped");
        assert_eq!(st.restarts(), 0);
        assert!(st.drift().is_some_and(|d| d.abs() < 1e-5));
    }

    /// The link's latency comes off every stamp (format A's receipt time as format B's device
    /// time), a stamp before the cut once shifted is late (counted per sample and per frame),
    /// and each frame kept reports its delay from its stamp to its receipt.
    #[test]
    fn the_latency_comes_off_the_stamps_and_the_delays_are_reported() {
        let mut st = SerialStamper::new(500);
        // Two format A frames' samples (the gyro and an accelerometer of each).
        let mut s = vec![sample(10_000, None), sample(10_000, None)];
        st.stamp(&mut s, 0, 9_000);
        assert_eq!((s[0].t_us, s[1].t_us), (9_500, 9_500));
        assert_eq!(st.delays(), [500]);
        let mut s = vec![sample(10_100, None), sample(10_100, None)];
        st.stamp(&mut s, 0, 9_601);
        assert!(s.is_empty(), "9600 is before the cut");
        assert_eq!((st.late(), st.late_frames()), (2, 1));
        assert!(st.delays().is_empty());
        // Format B, before the clock's first fit: the receipt time, less the latency.
        let mut s = vec![sample(20_000, Some(7)), sample(20_000, Some(7))];
        st.stamp(&mut s, 0, 9_601);
        assert_eq!((s[0].t_us, s[1].t_us), (19_500, 19_500));
        assert_eq!(st.delays(), [500]);
    }

    /// Ten blocks (1 s) in which every frame is held up by 2 ms more (a busy device or host), and
    /// later 50 blocks (5 s) by 3 ms: the stamps stay at the least delay (300 µs), not 2 or 3 ms
    /// later, during and after it, and no frame is rejected when the delays end.
    #[test]
    fn a_stretch_of_held_up_frames_does_not_move_the_stamps() {
        // The 5 s one once the line spans its whole history (12.8 s): the hull's edge over the
        // minima's mean is then among the frames before it.
        for (from, stretch, by) in [(3_000, 1_000u64, 2_000u64), (15_000, 5_000, 3_000)] {
            let mut c = DeviceClock::new();
            let mut worst: f64 = 0.0;
            for i in 0..24_000u64 {
                let d = i * 1000;
                let held = if (from..from + stretch).contains(&i) {
                    by
                } else {
                    0
                };
                let h = 5_000_000 + d + 300 + (i * 7919 % 200) + held;
                let mapped = c.observe(d as u32, h) as f64;
                if i >= 2_000 {
                    worst = worst.max((mapped - (5_000_000 + d + 300) as f64).abs());
                }
            }
            assert!(worst < 20.0, "{stretch} frames: stamps moved by {worst} µs");
            assert_eq!((c.rejected(), c.restarts()), (0, 0));
        }
    }

    /// A device 1 ms a frame, read 300 µs plus up to 200 µs later: `(d, h)` of frame `i`.
    fn frame(i: u64) -> (u32, u64) {
        (
            (i * 1000) as u32,
            5_000_000 + i * 1000 + 300 + (i * 7919 % 200),
        )
    }

    /// The error (µs) of `c`'s stamp of frame `i` read at `h` against its true instant plus the
    /// least delay (300 µs).
    fn error(c: &mut DeviceClock, i: u64, h: u64) -> Option<f64> {
        let t = c.stamp((i * 1000) as u32, h)?;
        Some(t as f64 - (5_000_000 + i * 1000 + 300) as f64)
    }

    /// The device restarts its counter at 0 (1 s after its last frame, read 2 s after it): the
    /// first [`DeviceClock::RESTART_AFTER`] − 1 frames are rejected and the estimate kept, then
    /// it starts again, its stamps the device time plus the least delay seen since (not the
    /// receipt times) until the first fit, and the new device time's thereafter.
    #[test]
    fn a_clock_step_is_rejected_then_restarts_the_estimate() {
        let mut c = DeviceClock::new();
        for i in 0..1_000 {
            let (d, h) = frame(i);
            c.stamp(d, h);
        }
        assert!(c.drift().is_some());
        let host0 = 7_000_000;
        assert_eq!(
            c.observe(0, host0 + 300),
            host0 + 300,
            "receipt if rejected"
        );
        for k in 1..DeviceClock::RESTART_AFTER as u64 - 1 {
            assert_eq!(c.stamp((k * 1000) as u32, host0 + k * 1000 + 300), None);
        }
        assert_eq!(c.restarts(), 0);
        assert!(c.drift().is_some(), "the estimate kept");
        // The next frame in a row restarts it: the new time base from there.
        let mut worst: f64 = 0.0;
        for k in DeviceClock::RESTART_AFTER as u64 - 1..3_000 {
            // Read in bursts of 5 (at the last one's receipt): a delay of 0 to 4 ms.
            let last = k - k % 5 + 4;
            let h = host0 + last * 1000 + 300;
            if let Some(t) = c.stamp((k * 1000) as u32, h)
                && k > DeviceClock::RESTART_AFTER as u64 + 5
            {
                worst = worst.max((t as f64 - (host0 + k * 1000 + 300) as f64).abs());
            }
        }
        assert_eq!(c.restarts(), 1);
        assert!(worst < 5.0, "after the step, stamps {worst} µs off");
        assert_eq!(c.rejected(), DeviceClock::RESTART_AFTER as u64 - 1);
    }

    /// One absurd device time of each kind among good frames (1.5 s ahead of its receipt, 3 s
    /// back, half the counter's range ahead, 0, and 250 µs ahead): each rejected alone (the
    /// last, within the line's allowance, taken but kept out of the envelope), no restart, the
    /// other frames' stamps unmoved.
    #[test]
    fn one_absurd_device_time_is_rejected_and_moves_nothing() {
        let mut c = DeviceClock::new();
        let mut worst: f64 = 0.0;
        let absurd: [(u64, i64); 5] = [
            (2_000, 1_500_000),
            (2_500, -3_000_000),
            (3_000, (1 << 31) + 12_345),
            (3_500, -(3_500 * 1000)),
            (4_000, 250),
        ];
        for i in 0..6_000u64 {
            let (d, h) = frame(i);
            if let Some(&(_, off)) = absurd.iter().find(|a| a.0 == i) {
                let bad = (i64::from(d) + off).rem_euclid(1 << 32) as u32;
                let t = c.stamp(bad, h);
                if off == 250 {
                    assert!(t.is_some_and(|t| t <= h), "within the allowance: {t:?}");
                } else {
                    assert_eq!(t, None, "frame {i}, {off:+} µs");
                }
                continue;
            }
            let e = error(&mut c, i, h).expect("a good frame is taken");
            if i >= 1_000 {
                worst = worst.max(e.abs());
            }
        }
        assert_eq!(c.restarts(), 0);
        assert_eq!(c.rejected(), 4);
        assert!(worst < 20.0, "stamps moved by {worst} µs");
        // Extremes of both clocks: no panic, a stamp never after its receipt.
        for (d, h) in [(0, 0), (u32::MAX, 0), (0, u64::MAX), (u32::MAX, u64::MAX)] {
            let mut c = DeviceClock::new();
            assert!(c.stamp(d, h).is_none_or(|t| t <= h));
            let _ = c.stamp(d.wrapping_add(1000), h);
            let _ = c.map(d);
        }
    }

    /// The reader stalls for 1.8 s (the host busy) and then reads the 1800 frames it missed in
    /// bursts of 100, then catches up: no restart, no frame rejected, and every stamp stays at
    /// its device time plus the least delay (the delayed frames' lags lie above the envelope);
    /// the stamps never come after their receipt.
    #[test]
    fn a_stall_and_the_burst_after_it_do_not_move_the_stamps() {
        let mut c = DeviceClock::new();
        let mut worst: f64 = 0.0;
        let mut i = 0u64;
        while i < 8_000 {
            let (_, h) = frame(i);
            let burst: Vec<u64> = if (3_000..4_800).contains(&i) {
                // Read at 4.8 s + 10 ms per burst of 100.
                let read = 5_000_000 + 4_800_000 + (i - 3_000) / 100 * 10_000 + 300;
                let b: Vec<u64> = (i..i + 100).collect();
                for k in &b {
                    let e = error(&mut c, *k, read).expect("a late frame is taken");
                    worst = worst.max(e.abs());
                }
                b
            } else {
                let e = error(&mut c, i, h).expect("taken");
                if i >= 1_000 {
                    worst = worst.max(e.abs());
                }
                vec![i]
            };
            i += burst.len() as u64;
        }
        assert_eq!((c.restarts(), c.rejected()), (0, 0));
        assert!(worst < 50.0, "stamps moved by {worst} µs");
        assert!(c.drift().is_some_and(|d| d.abs() < 5e-6), "{:?}", c.drift());
    }

    /// Before the fit is mature (the first 1.6 s), one frame whose device time is 0.5 s ahead,
    /// 0.5, 1.0 or 1.5 s after the start: it alone is rejected, nothing restarts, and every
    /// good frame is taken and stamped exactly as by a clock that never saw the bad one. The
    /// first frames are a burst queued for 0.3 s before the link was read, so the lags fall
    /// frame by frame as they are read.
    #[test]
    fn one_frame_ahead_before_maturity_costs_only_itself() {
        for bad_at in [500u64, 1_000, 1_500] {
            let (mut clean, mut c) = (DeviceClock::new(), DeviceClock::new());
            for i in 0..3_000u64 {
                let (d, h) = frame(i);
                // The first 300 frames read at once, at the 300th's receipt.
                let h = if i < 300 { frame(299).1 } else { h };
                if i == bad_at {
                    assert_eq!(c.stamp(d + 500_000, h), None, "the frame 0.5 s ahead");
                    continue;
                }
                let kept = c.stamp(d, h).expect("a good frame is taken");
                // The same frames without the bad one, which a clock never shown it stamps.
                let alone = clean.stamp(d, h).expect("a good frame is taken");
                assert_eq!(kept, alone, "bad frame at {bad_at}: frame {i}");
                if i >= 1_000 {
                    let e = kept as f64 - (5_000_000 + i * 1000 + 300) as f64;
                    assert!(
                        e.abs() < 50.0,
                        "bad frame at {bad_at}: frame {i} off by {e} µs"
                    );
                }
            }
            assert_eq!(
                (c.rejected(), c.restarts()),
                (1, 0),
                "bad frame at {bad_at}"
            );
        }
    }

    /// A real step of the device's clock before the fit is mature, forward by 0.5 s or back to
    /// 0, 1 s after the start: the frames after it are rejected until the estimate restarts,
    /// within [`DeviceClock::RESTART_AFTER`] frames, and stamped on the new time base after.
    #[test]
    fn a_clock_step_before_maturity_restarts_within_ten_frames() {
        for step in [500_000i64, -1_000_000] {
            let mut c = DeviceClock::new();
            let mut lost = 0;
            let mut worst: f64 = 0.0;
            for i in 0..3_000u64 {
                let (d, h) = frame(i);
                let d = if i >= 1_000 {
                    (i64::from(d) + step) as u32
                } else {
                    d
                };
                match c.stamp(d, h) {
                    None => lost += 1,
                    Some(t) if i >= 1_100 => {
                        // The new time base: the device time less the step, plus 300 µs.
                        let want = 5_000_000 + i * 1000 + 300;
                        worst = worst.max((t as f64 - want as f64).abs());
                    }
                    Some(_) => {}
                }
            }
            assert_eq!(c.restarts(), 1, "step {step}");
            assert!(
                lost < DeviceClock::RESTART_AFTER,
                "step {step}: {lost} frames lost"
            );
            assert!(worst < 50.0, "step {step}: stamps {worst} µs off after it");
        }
    }

    /// The first reads are a burst of frames queued before the link was read (up to 1 s old):
    /// before the first fit the stamps are the device time plus the least delay seen so far,
    /// so from the burst's last frame on they are within the jitter of the least delay, not at
    /// the burst's receipt time.
    #[test]
    fn before_the_first_fit_the_stamps_follow_the_least_delay() {
        let mut c = DeviceClock::new();
        let read = 5_000_000 + 999_000 + 300;
        for i in 0..1_000 {
            let t = c.stamp((i * 1000) as u32, read).unwrap();
            assert!(t <= read);
        }
        let e = error(&mut c, 1_000, frame(1_000).1).unwrap();
        assert!(e.abs() < 200.0, "{e}");
    }
}
