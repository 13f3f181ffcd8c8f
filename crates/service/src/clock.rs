//! A device's clock mapped to host time: the offset-and-drift estimator for time stamps a
//! device puts in its frames (the KVH 1775's format B time stamp, µs, 32 bits).
//!
//! A frame stamped `d` by the device is read by the host at `h = d·(1 + drift) + offset +
//! delay`, with `delay ≥ 0` (transmission, UART and scheduler latency), varying from frame to
//! frame. The host receipt time alone carries that variation into the samples' times; the
//! device's stamps do not. The estimator follows the lower envelope of `h − d`: per block of
//! [`DeviceClock::BLOCK`] frames it keeps the frame of least `h − d` (the one least delayed),
//! and fits a line in `d` under the last [`DeviceClock::BLOCKS`] such minima (their lower
//! envelope: the slope between the least delayed of the older and of the newer half, through
//! the lowest). [`DeviceClock::map`] gives `d` in host time through that line: the device's
//! time base with the host's offset and rate, plus the least delay seen (a constant latency,
//! which no receiver can tell from the offset).
//!
//! The 32-bit device counter is unwrapped (it wraps every 71.6 min at 1 µs); a jump of the
//! device's time against the host's by more than [`DeviceClock::MAX_STEP_US`] (a device
//! reset, a reopened link) starts the estimate again. Pure: no IO, no clock of its own.
//!
//! `SerialStamper` (crate-private) applies it to a KVH link's samples (format B frames; format A frames,
//! which have no device time, keep their receipt time), the same way live and in replay.

/// The offset-and-drift estimator of one device's clock (see the module docs).
#[derive(Debug, Clone, Default)]
pub struct DeviceClock {
    /// The last raw device stamp and the number of wraps counted.
    last_raw: Option<u32>,
    wraps: u64,
    /// The current block's least `h − d` and its `(d, h)`.
    block_min: Option<(i128, u64, u64)>,
    in_block: usize,
    /// The minima of the last blocks, `(d, h)`, oldest first.
    minima: std::collections::VecDeque<(u64, u64)>,
    /// The fitted line: `h = h0 + (d − d0)·rate` (rate = 1 + drift).
    fit: Option<Line>,
    /// Times the estimate started again after a jump.
    restarts: u64,
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct Line {
    d0: u64,
    h0: f64,
    rate: f64,
}

impl DeviceClock {
    /// Frames per block: the least delayed of each block is kept.
    pub const BLOCK: usize = 100;
    /// Blocks the line is fitted through.
    pub const BLOCKS: usize = 32;
    /// A jump of `h − d` beyond this (µs) against the fit restarts the estimate.
    pub const MAX_STEP_US: f64 = 1e6;

    /// A clock with no frame seen yet.
    pub fn new() -> DeviceClock {
        DeviceClock::default()
    }

    /// Takes the frame stamped `device_us` by the device and read at `host_us`, and returns
    /// its time in host time: through the fitted line once there is one, else `host_us`.
    pub fn observe(&mut self, device_us: u32, host_us: u64) -> u64 {
        let d = self.unwrap(device_us);
        if let Some(line) = self.fit {
            let predicted = line.at(d);
            // The frame cannot have been read before it was stamped (by more than the fit's
            // error): a large step either way is a reset of the device or of the link.
            if (host_us as f64 - predicted).abs() > Self::MAX_STEP_US {
                self.restart(device_us);
                return self.observe(device_us, host_us);
            }
        }
        let lag = i128::from(host_us) - i128::from(d);
        if self.block_min.is_none_or(|(m, _, _)| lag < m) {
            self.block_min = Some((lag, d, host_us));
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
        self.map_unwrapped(d).unwrap_or(host_us)
    }

    /// The time in host time of the device stamp `device_us` (of a frame already observed or
    /// close to one), once the line is fitted.
    pub fn map(&self, device_us: u32) -> Option<u64> {
        let raw = u64::from(device_us);
        let last = self.last_raw.map(u64::from)?;
        // The unwrapped stamp nearest the last one.
        let base = self.wraps << 32;
        let d = if raw + (1 << 31) < last {
            base + (1 << 32) + raw
        } else if raw > last + (1 << 31) && base > 0 {
            base - (1 << 32) + raw
        } else {
            base + raw
        };
        self.map_unwrapped(d)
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

    fn map_unwrapped(&self, d: u64) -> Option<u64> {
        let h = self.fit?.at(d);
        (h.is_finite() && h >= 0.0).then(|| h.round() as u64)
    }

    fn unwrap(&mut self, raw: u32) -> u64 {
        if let Some(last) = self.last_raw
            && raw < last
            && last - raw > 1 << 31
        {
            self.wraps += 1;
        }
        self.last_raw = Some(raw);
        (self.wraps << 32) + u64::from(raw)
    }

    fn restart(&mut self, raw: u32) {
        let restarts = self.restarts + 1;
        *self = DeviceClock::new();
        self.restarts = restarts;
        // The new epoch starts at this stamp: no wrap counted against the old one.
        self.last_raw = Some(raw);
    }
}

/// The time stamps of one KVH link's samples, live ([`crate::runtime`]'s serial reader) and in
/// `replay`, from the same inputs: each read's bytes, its receipt time and the end of the
/// latest estimation window cut before it.
///
/// A format B frame's samples are stamped at the frame's device time mapped to host time by
/// the link's [`DeviceClock`] (observed once per frame, at the read's receipt time): the
/// instant the IMU took the sample, plus the least delay seen, instead of the receipt time
/// with its jitter (the IMU's frames wait in the UART, the pty or the reader's scheduling for
/// 0.1 to several ms). Until the clock has its first fit (the first [`DeviceClock::BLOCK`]
/// frames) and after a restart, the receipt time. A format A frame has no device time: its
/// samples keep the receipt time.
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
pub(crate) struct SerialStamper {
    clock: DeviceClock,
    /// The link's `latency_s`, µs: subtracted from every stamp.
    latency_us: u64,
    /// The device time of the last frame observed.
    last_device: Option<u64>,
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
    pub(crate) fn new(latency_us: u64) -> Self {
        SerialStamper {
            latency_us,
            ..SerialStamper::default()
        }
    }

    /// Stamps in place the samples `samples[from..]` of one read (received at their `t_us`),
    /// with `cut_us` the end of the latest window cut before the read, and drops the late ones:
    /// those whose stamp (the device time mapped to host time, or the receipt time for format
    /// A, less the latency) falls before `cut_us`.
    pub(crate) fn stamp(
        &mut self,
        samples: &mut Vec<crate::samples::Sample>,
        from: usize,
        cut_us: u64,
    ) {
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
                        self.clock.observe(d as u32, s.t_us);
                    }
                    self.clock.map(d as u32).unwrap_or(s.t_us)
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
    pub(crate) fn delays(&self) -> &[u64] {
        &self.delays
    }

    /// Frames dropped because their stamp fell in a window already cut.
    pub(crate) fn late_frames(&self) -> u64 {
        self.late_frames
    }

    /// Times the device clock's estimate started again (a device reset, a reopened link).
    pub(crate) fn restarts(&self) -> u64 {
        self.clock.restarts()
    }

    /// Samples dropped because their stamp fell in a window already cut.
    pub(crate) fn late(&self) -> u64 {
        self.late
    }

    /// The fitted drift of the device's clock, once fitted.
    pub(crate) fn drift(&self) -> Option<f64> {
        self.clock.drift()
    }
}

impl Line {
    fn at(&self, d: u64) -> f64 {
        self.h0 + (d as f64 - self.d0 as f64) * self.rate
    }

    /// The lower envelope of `points` `(d, h)`: the slope through the least delayed point of
    /// the older half and that of the newer half, and the line through the lowest point with it
    /// (every point on or above it); with one point, rate 1 through it. Least squares through
    /// the minima would follow a stretch of blocks whose every frame was held up (a device or a
    /// host busy for a second): their raised minima tilt its slope and lift its mean, and that
    /// delay went into every stamp (on a loaded host the virtual IMU's stamps came out 2 ms and
    /// more late against the truth).
    fn fit(points: &std::collections::VecDeque<(u64, u64)>) -> Option<Line> {
        let &(d0, h0) = points.back()?;
        // Centred on the newest point, in f64 (spans of hours in µs keep full precision).
        let xs: Vec<(f64, f64)> = points
            .iter()
            .map(|&(d, h)| (d as f64 - d0 as f64, h as f64 - h0 as f64))
            .collect();
        let lowest_of = |part: &[(f64, f64)]| {
            part.iter()
                .copied()
                .min_by(|a, b| (a.1 - a.0).total_cmp(&(b.1 - b.0)))
        };
        let half = xs.len() / 2;
        let rate = match (lowest_of(&xs[..half]), lowest_of(&xs[half..])) {
            (Some(a), Some(b)) if b.0 > a.0 => (b.1 - a.1) / (b.0 - a.0),
            _ => 1.0,
        };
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

    /// Ten blocks (1 s) in which every frame is held up by 2 ms more (a busy device or host):
    /// the stamps stay at the least delay (300 µs), not 2 ms later, during and after it.
    #[test]
    fn a_stretch_of_held_up_frames_does_not_move_the_stamps() {
        let mut c = DeviceClock::new();
        let mut worst: f64 = 0.0;
        for i in 0..6_000u64 {
            let d = i * 1000;
            let held = if (3_000..4_000).contains(&i) {
                2_000
            } else {
                0
            };
            let h = 5_000_000 + d + 300 + (i * 7919 % 200) + held;
            let mapped = c.observe(d as u32, h) as f64;
            if i >= 2_000 {
                worst = worst.max((mapped - (5_000_000 + d + 300) as f64).abs());
            }
        }
        assert!(worst < 20.0, "stamps moved by {worst} µs");
    }

    #[test]
    fn a_device_reset_restarts_the_estimate_and_receipt_time_is_used_until_refitted() {
        let mut c = DeviceClock::new();
        for i in 0..1_000u32 {
            c.observe(i * 1000, 5_000_000 + u64::from(i) * 1000 + 300);
        }
        assert!(c.drift().is_some());
        // The device restarts its counter at 0, 1 s later.
        let host = 7_000_000;
        assert_eq!(c.observe(0, host), host);
        assert_eq!(c.restarts(), 1);
        assert_eq!(c.drift(), None);
    }
}
