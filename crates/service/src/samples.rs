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
use serde::Deserialize;

pub mod latch;

use latch::{LatchCounts, LatchLearner, LatchPrior, TimeLaw};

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
    /// The whole standard uncertainty of its time stamp, s, in place of the channel's
    /// `time_jitter_s`: an encoder sample's from its TPDO's round trip
    /// ([`SyncClock::encoder_time`]). `None`: the channel's `time_jitter_s`. Only the
    /// encoder's reaches the windows' rows ([`SampleRow::encoder_time_u`]).
    pub time_u_s: Option<f64>,
}

/// A µs time as seconds.
pub fn seconds(t_us: u64) -> f64 {
    t_us as f64 * 1e-6
}

/// The latest samples of every channel.
#[derive(Debug, Clone)]
pub struct SampleStore {
    per_channel: [VecDeque<Sample>; 4],
    /// Per channel, the stamps (their SYNC's time) of the samples rejected for their TPDO's
    /// round trip ([`Stamp::SlowRoundTrip`]), oldest first.
    rejected: [VecDeque<u64>; 4],
    timeouts_us: [u64; 4],
    keep_us: u64,
    /// The end of the latest window taken.
    cut_us: u64,
    /// How far behind the time it was cut at a window ends (`[service.estimator]
    /// window_lag_s`), µs.
    lag_us: u64,
    /// When the latest window was cut: its end plus the lag (0 before the first).
    cut_made_us: u64,
    /// The SYNCs sent, that the CAN samples are stamped with (under the store's lock).
    pub sync: SyncClock,
}

impl SampleStore {
    /// A store that keeps `keep_us` µs of history, with per-channel timeouts (µs).
    pub fn new(timeouts_us: [u64; 4], keep_us: u64) -> Self {
        SampleStore {
            per_channel: Default::default(),
            rejected: Default::default(),
            timeouts_us,
            keep_us,
            cut_us: 0,
            lag_us: 0,
            cut_made_us: 0,
            sync: SyncClock::default(),
        }
    }

    /// The same store, with windows that end `lag_us` before the time they are cut at (see
    /// [`SampleStore::receipt`]).
    pub fn with_lag(mut self, lag_us: u64) -> Self {
        self.lag_us = lag_us;
        self
    }

    /// The end of the latest window taken (0 before the first): a sample stamped before it
    /// came too late for its window, and is dropped (see `crate::clock::SerialStamper` and
    /// [`SyncClock::stamp`]), so that what a window held is final when it is cut.
    pub fn cut_end(&self) -> u64 {
        self.cut_us
    }

    /// A read's receipt time as the readers take it, under the store's lock: `now_us`, but
    /// strictly after the time the latest window was cut at (its end plus the lag). With the
    /// service's clock monotonic and every cut made under the same lock, the windows cut
    /// before a read are then exactly those cut at a time before its receipt time, which
    /// replay finds from the recorded window ends alone ([`cut_before`]).
    pub fn receipt(&self, now_us: u64) -> u64 {
        now_us.max(self.cut_made_us + 1)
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

    /// A sample of `channel` rejected for its TPDO's round trip ([`Stamp::SlowRoundTrip`]),
    /// which would have taken the time `t_us` (its SYNC's): counted for the window that holds
    /// `t_us` ([`SampleStore::rejected_in`]), kept as long as the samples.
    pub fn reject(&mut self, channel: Channel, t_us: u64) {
        let q = &mut self.rejected[channel.index()];
        let at = q.partition_point(|t| *t <= t_us);
        q.insert(at, t_us);
        while q
            .front()
            .is_some_and(|f| t_us.saturating_sub(*f) > self.keep_us)
        {
            q.pop_front();
        }
    }

    /// How many samples of `channel` stamped in `[t_start_us, t_end_us)` were rejected for
    /// their TPDO's round trip ([`SampleStore::reject`]): the estimator task adds each
    /// window's count to `ratebench_channel_rejected_samples_total{reason="slow_round_trip"}`.
    pub fn rejected_in(&self, channel: Channel, t_start_us: u64, t_end_us: u64) -> usize {
        let q = &self.rejected[channel.index()];
        q.partition_point(|t| *t < t_end_us)
            .saturating_sub(q.partition_point(|t| *t < t_start_us))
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
    /// The window is cut at `t_end_us` plus the store's lag: live, the estimator takes
    /// `t_end_us` = now − lag.
    pub fn window(&mut self, t_start_us: u64, t_end_us: u64) -> (Vec<SampleRow>, Option<u64>) {
        self.cut_us = self.cut_us.max(t_end_us);
        self.cut_made_us = self
            .cut_made_us
            .max(self.cut_us.saturating_add(self.lag_us));
        self.rows(t_start_us, t_end_us)
    }

    /// The rows [`SampleStore::window`] gives, without cutting the window: a sample stamped
    /// in it may still arrive, and is not late for it (the control-only window,
    /// `runtime::control_window`).
    pub fn rows(&self, t_start_us: u64, t_end_us: u64) -> (Vec<SampleRow>, Option<u64>) {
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
                if s.channel == Channel::Encoder {
                    r.encoder_time_u = s.time_u_s;
                }
            }
            last_t = Some(s.t_us);
        }
        (rows, newest)
    }
}

/// How CAN samples are stamped (`[service.can] stamp`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CanStamp {
    /// With the time of the SYNC the TPDO answers (see [`SyncClock`]).
    #[default]
    Sync,
    /// With the host's receipt time of the frame (recordings made before SYNC stamping).
    Receipt,
}

impl CanStamp {
    /// The name in `[service.can] stamp` and in a recording's `meta.toml` (`can_stamps`).
    pub fn name(self) -> &'static str {
        match self {
            CanStamp::Sync => "sync",
            CanStamp::Receipt => "receipt",
        }
    }
}

/// A TPDO sent on every `every`-th SYNC from the SYNC whose counter is `start` on (its
/// transmission type and SYNC start value, sub-index 6, with the SYNC counter on): the SYNC it
/// answers is known from the counter, even when it comes after the next SYNC
/// (`[[service.can.tpdo_sync]]`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TpdoSync {
    /// The TPDO's COB-ID.
    pub cob_id: u16,
    /// Its transmission type: it answers every `every`-th SYNC, 1..=240.
    pub every: u8,
    /// Its SYNC start value: the counter of the first SYNC it answers, 1..=the overflow value.
    pub start: u8,
}

impl TpdoSync {
    /// Whether the TPDO answers the SYNC with `counter` (1..=overflow; `overflow` is a
    /// multiple of `every`, so the counters it answers are the same in every cycle).
    fn answers(&self, counter: u8) -> bool {
        let every = self.every.max(1);
        counter >= 1 && (counter % every) == (self.start % every)
    }
}

/// What the CAN samples' stamping needs to know: the mode, the SYNC counter, the TPDOs whose
/// SYNC the counter tells, and the SYNC period.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct SyncStamping {
    /// How CAN samples are stamped.
    pub mode: CanStamp,
    /// The SYNC counter's overflow value (0x1019): 0, no counter; 2..=240, the SYNC carries a
    /// counter 1..=overflow.
    pub counter_overflow: u8,
    /// The TPDOs whose SYNC the counter tells.
    pub tpdos: Vec<TpdoSync>,
    /// The SYNC period, µs.
    pub period_us: u64,
    /// The link's `latency_s`, µs: subtracted from every stamp.
    pub latency_us: u64,
    /// `[service.can] round_trip_margin_s`, µs: a TPDO whose round trip from the SYNC it
    /// answers exceeds the least seen (for its COB-ID) by more than this is
    /// [`Stamp::SlowRoundTrip`]; `None`, no such check (as before it, and in recordings
    /// made before it).
    pub round_trip_margin_us: Option<u64>,
    /// Per COB-ID, a margin of its own, µs, in place of `round_trip_margin_us` when that is
    /// set (`[service.can] encoder_round_trip_margin_s`).
    pub tpdo_margins_us: Vec<(u16, u64)>,
    /// The COB-ID whose SYNC-stamped samples carry a time uncertainty from their round trip's
    /// excess ([`SyncClock::encoder_time`]): the encoder's TPDO1 with `[service.can]
    /// encoder_time_u = "round_trip"` or `"learned"`; `None`, no sample does (`"off"`, and
    /// recordings made before it).
    pub time_u_cob_id: Option<u16>,
    /// The encoder channel's `time_jitter_s`, s: the part of the round-trip model's u that the
    /// excess does not explain (a sample's u is its whole time uncertainty).
    pub time_jitter_s: f64,
    /// The learned law's prior and the encoder's angle noise (`encoder_time_u = "learned"`);
    /// `None`, the fixed round-trip model ([`SyncClock::round_trip_time`]).
    pub learn: Option<LatchPrior>,
}

/// A SYNC the service sent.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct SentSync {
    /// Its number since the start (every SYNC sent counts).
    seq: u64,
    /// Its counter, if it carries one.
    counter: Option<u8>,
    /// When it was handed to the bus, µs since the epoch.
    t_us: u64,
}

/// The time a received TPDO's samples take.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stamp {
    /// The time of the SYNC it answers.
    Sync {
        /// The SYNC's time, µs (less the link's latency).
        t_us: u64,
        /// Its round trip's excess over the floor of its COB-ID's round trips
        /// ([`FLOOR_QUANTILE`] of the latest [`FLOOR_KEEP`], this one included), µs: how much
        /// longer than the quick ones it took, which bounds how much later than theirs its
        /// node may have latched (`docs/config.md`, "Round trips").
        excess_us: u64,
    },
    /// Its receipt time: CAN samples are stamped on receipt, no SYNC it could answer was sent
    /// before it, or the last one is older than [`SyncClock::max_age_us`] (a TPDO that is not
    /// synchronous, or SYNCs that stopped).
    Receipt(u64),
    /// It answers a SYNC before the end of the latest window cut (it came after the window
    /// its SYNC falls in was estimated), or one no longer kept: it is dropped (and counted),
    /// never stamped into the past nor moved to another time.
    Late,
    /// Its round trip from the SYNC it answers (sent at `sync_us`) to its receipt exceeds the
    /// least seen by more than the margin (`[service.can] round_trip_margin_s`): the node
    /// latched its reading somewhere in that round trip, at an instant the service does not
    /// know, so its samples are rejected (and counted), not stamped with the SYNC.
    SlowRoundTrip {
        /// The SYNC's time, µs (less the link's latency).
        sync_us: u64,
        /// The round trip, µs.
        rtt_us: u64,
        /// The floor of the round trips of the TPDO's COB-ID ([`FLOOR_QUANTILE`]), µs.
        least_us: u64,
    },
}

/// The SYNCs the service sent and the stamps of the TPDOs that answer them.
///
/// The writer registers each SYNC ([`SyncClock::sent`]) under the store's lock just before it
/// hands the frame to the bus, and the reader stamps each TPDO ([`SyncClock::stamp`]) under the
/// same lock: a TPDO answering SYNC n can only be read after SYNC n was registered, so it is
/// never stamped with SYNC n−1. The SYNC's time is when the writer hands it to the bus, not
/// when the control loop queued it: the nodes latch their readings when they receive the SYNC,
/// which is the hand-over plus the frame's time on the wire (on a real bus about 50 µs at
/// 1 Mbit/s, the same for every SYNC; on the memory bus nothing), while the queue and the
/// writer's wake-up are host jitter that the nodes never see.
///
/// Which SYNC a TPDO answers: a TPDO carries no SYNC counter (CiA 301), so
/// - a TPDO of [`SyncStamping::tpdos`] (SYNC counter on, its SYNC start value and transmission
///   type known) answers the latest SYNC whose counter it answers: one read after the next
///   SYNC went out still gets its own SYNC's time, as long as the next SYNC is not one it
///   answers (a TPDO sent on every SYNC gains nothing from the counter);
/// - a TPDO listed with `every = 1` (sent on every SYNC, with or without the counter) answers
///   each SYNC once: read after SYNC n went out while its answer to SYNC n−1 is missing, it is
///   that answer (never twice in a row: a frame the node did not send moves one frame, not
///   the rest; `SyncClock::answer_every_sync`);
/// - any other answers the last SYNC sent before its receipt time (the link's: the kernel's
///   stamp on SocketCAN, the bus instant on the memory bus), so a frame the reader gets late,
///   after the next SYNC went out, still takes its own SYNC; one the node sent a period late
///   takes the next SYNC's time. Nothing on the bus tells the two apart; a node that answers a
///   period late is out of its synchronous window (0x1007).
///
/// A TPDO whose SYNC falls before the end of the latest window cut came too late for its
/// window: it is [`Stamp::Late`], dropped and counted, so what a window held is final when it
/// is cut. Its receipt time is taken strictly after the time that cut was made (its end plus
/// the window lag: [`SampleStore::receipt`]), so the windows cut before it are those whose end
/// plus the lag is before its receipt time ([`cut_before`]): the
/// decision depends on the recorded SYNCs, receipt times and window ends only, and replay makes
/// it again exactly as live did.
///
/// The round trip (issue 14): the node latched its reading when the SYNC reached it, somewhere
/// between the SYNC's hand-over (the stamp) and the TPDO's receipt, on any bus. The clock keeps
/// per COB-ID the least round trip from the SYNC a TPDO takes the time of to its receipt; one
/// more than [`SyncStamping::round_trip_margin_us`] above it is [`Stamp::SlowRoundTrip`],
/// rejected: its latch instant is not known, up to its round trip after the stamp. Measured on
/// the virtual bench (its latch instants traced against the recording), the latch of a TPDO
/// stamped with the SYNC it answered came after the stamp, and its delay correlated with the
/// round trip (0.66 to 0.72); the round trip does not tell a TPDO the node sent on the next
/// SYNC's time (see above). With the check on, a TPDO on every SYNC that skips a SYNC (the one
/// after its previous frame's got no answer) is rejected too, its round trip taken from the
/// skipped SYNC: it may be that SYNC's late answer, read after an earlier late one, and would
/// then take the next SYNC's time, a period off with a round trip that looks short (measured
/// live, `tests/tests/system_encoder_time.rs`: at 100 °/s on a loaded host 0.6–5 % of the
/// encoder's TPDOs were latched on the SYNC before the one they took; with this rule, none
/// within a 1 ms margin to 0.1 %). The "least" is a floor: a low quantile of the latest round
/// trips ([`FLOOR_QUANTILE`]), not the least ever seen. The floor and the decisions depend on
/// the recorded SYNC and receipt times only, in their recorded order, so replay decides the
/// same.
#[derive(Debug, Clone, Default)]
pub struct SyncClock {
    config: SyncStamping,
    sent: VecDeque<SentSync>,
    seq: u64,
    counter: u8,
    late: u64,
    /// TPDOs rejected as [`Stamp::SlowRoundTrip`].
    slow: u64,
    /// Per COB-ID, the latest [`FLOOR_KEEP`] round trips from a SYNC to a TPDO taking its
    /// time, µs, oldest first: their [`FLOOR_QUANTILE`] is the floor the margin is over.
    recent_rtt: Vec<(u16, VecDeque<u64>)>,
    /// Per TPDO answering every SYNC (`tpdo_sync` with `every = 1`): the number of the SYNC
    /// its last frame was taken to answer, and how many SYNCs before the last one that was.
    answers: Vec<(u16, u64, u64)>,
    /// The encoder's latch-time law, learned (`encoder_time_u = "learned"`).
    learner: Option<LatchLearner>,
}

/// How many SYNCs the clock keeps: enough for a TPDO that answers every 240th SYNC.
const KEEP_SYNCS: usize = 256;

/// How many of a COB-ID's latest round trips its floor is taken over (about 1 s at 250 Hz).
pub const FLOOR_KEEP: usize = 256;

/// The floor of a COB-ID's round trips: this quantile of its latest [`FLOOR_KEEP`] (the least,
/// below 20 of them). Not the least ever seen: a TPDO the node latched on the SYNC before the
/// one it took the time of has a round trip a period too short, and one such frame would pull
/// a least down for good (measured live, issue 14, at 100 °/s: 189 µs against 305 µs for the
/// TPDOs on their own SYNC); nor does one quiet moment of the host set the floor for a run
/// whose round trips grew with its load (a 1 ms margin over the least rejected 14–30 % of the
/// encoder's TPDOs in one run, 44–62 % in the next).
pub const FLOOR_QUANTILE: f64 = 0.05;

impl Stamp {
    /// The SYNC's time, for a [`Stamp::Sync`].
    pub fn sync_us(&self) -> Option<u64> {
        match self {
            Stamp::Sync { t_us, .. } => Some(*t_us),
            _ => None,
        }
    }

    /// The time the samples take: the SYNC's, or the receipt's (`None`: dropped or rejected).
    pub fn time_us(&self) -> Option<u64> {
        match self {
            Stamp::Sync { t_us, .. } | Stamp::Receipt(t_us) => Some(*t_us),
            Stamp::Late | Stamp::SlowRoundTrip { .. } => None,
        }
    }
}

/// How far a sample's stamp moves later per µs of its TPDO's round-trip excess over the floor,
/// as a fraction (numerator, denominator): 0.35 ([`SyncClock::round_trip_time`]).
///
/// Its node latched somewhere in the excess: the SYNC reached it late, or its answer came back
/// late. Measured on the virtual bench (`tests/tests/system_encoder_time.rs`, the node's latch
/// instants against the service's stamps, 1, 10 and 100 °/s, margins off to 0.5 ms, four runs
/// at load 2.7-4.5; `docs/config.md`, "The encoder's own time uncertainty"): the latch − stamp
/// delay grows by 0.15-0.46 µs per µs of excess (least squares, 0.3-0.45 in most cases), and
/// the normal model fitted by maximum likelihood put the shift at 0.3-0.4 in most cases: not
/// the uniform law over `[0, excess]` (0.5), which would put the stamp past the latch.
pub const ROUND_TRIP_SHIFT: (u64, u64) = (7, 20);

/// The standard uncertainty of a sample's stamp, moved by [`ROUND_TRIP_SHIFT`], per µs of its
/// TPDO's round-trip excess ([`SyncClock::round_trip_time`]): 0.27, in quadrature with the
/// channel's `time_jitter_s`, which holds the part the excess does not explain.
/// Measured as [`ROUND_TRIP_SHIFT`] says: the fitted spread was 0.24-0.32 µs per µs in most
/// cases, and 35-90 µs besides. With both and `time_jitter_s = 1.2e-4` the normalised stamp
/// errors had an RMS of 0.57-0.83 over all and 0.39-1.32 in every bin of excess (0-50,
/// 50-150, 150-400, 400-1000, over 1000 µs), against 0.79-3.43 and up to 9 with the fixed
/// 1.2e-4 alone (load 3.1 and 4.5).
pub const ROUND_TRIP_U: f64 = 0.27;

impl SyncClock {
    /// A clock for `config`.
    pub fn new(config: SyncStamping) -> Self {
        SyncClock {
            learner: config.learn.map(LatchLearner::new),
            config,
            ..SyncClock::default()
        }
    }

    /// The learned latch-time law and what became of its blocks (`None` unless
    /// `encoder_time_u = "learned"`).
    pub fn time_law(&self) -> Option<(TimeLaw, LatchCounts)> {
        self.learner.as_ref().map(|l| (l.law(), l.counts()))
    }

    /// For a sample of a TPDO with `cob_id` that took the time `sync_us` of its SYNC with a
    /// round trip `excess_us` over the floor, reading `angle` (the encoder's, rad): how far its
    /// stamp moves later, µs, and the whole standard uncertainty of the stamp moved, s; `None`
    /// for a COB-ID other than [`SyncStamping::time_u_cob_id`]. With a learned law, from the
    /// law as the samples before it left it, and the sample then taught to it (in stamp order,
    /// live and in replay alike: the same bits); else [`SyncClock::round_trip_time`].
    pub fn encoder_time(
        &mut self,
        cob_id: u16,
        sync_us: u64,
        excess_us: u64,
        angle: Option<f64>,
    ) -> Option<(u64, f64)> {
        if self.config.time_u_cob_id != Some(cob_id) {
            return None;
        }
        let cap = self.config.period_us / 2;
        match self.learner.as_mut() {
            Some(l) => {
                let r = l.law().time(excess_us, cap);
                if let Some(a) = angle {
                    l.push(sync_us, excess_us, a);
                }
                Some(r)
            }
            None => self.round_trip_time(cob_id, excess_us),
        }
    }

    /// TPDOs dropped as [`Stamp::Late`].
    #[cfg(test)]
    fn late(&self) -> u64 {
        self.late
    }

    /// TPDOs rejected as [`Stamp::SlowRoundTrip`].
    #[cfg(test)]
    fn slow_round_trips(&self) -> u64 {
        self.slow
    }

    /// The floor of the round trips from a SYNC to a TPDO with COB-ID `cob_id` that took the
    /// SYNC's time (or was rejected for its round trip), µs.
    #[cfg(test)]
    fn least_round_trip_us(&self, cob_id: u16) -> Option<u64> {
        self.least(cob_id)
    }

    /// The round-trip margin of `cob_id`, µs (`None`: the check is off).
    fn margin_us(&self, cob_id: u16) -> Option<u64> {
        let global = self.config.round_trip_margin_us?;
        Some(
            self.config
                .tpdo_margins_us
                .iter()
                .find(|(c, _)| *c == cob_id)
                .map_or(global, |(_, m)| *m),
        )
    }

    /// The floor of `cob_id`'s round trips, µs: the [`FLOOR_QUANTILE`] of its latest
    /// [`FLOOR_KEEP`] (`None` before the first).
    fn least(&self, cob_id: u16) -> Option<u64> {
        let (_, q) = self.recent_rtt.iter().find(|(c, _)| *c == cob_id)?;
        let mut v: Vec<u64> = q.iter().copied().collect();
        if v.is_empty() {
            return None;
        }
        let k = (v.len() as f64 * FLOOR_QUANTILE) as usize;
        let k = k.min(v.len() - 1);
        Some(*v.select_nth_unstable(k).1)
    }

    /// The round trip `rtt_us` of a TPDO with `cob_id` taking a SYNC's time: added to the
    /// latest round trips; returns their floor (this one included).
    fn note_round_trip(&mut self, cob_id: u16, rtt_us: u64) -> u64 {
        let i = match self.recent_rtt.iter().position(|(c, _)| *c == cob_id) {
            Some(i) => i,
            None => {
                self.recent_rtt.push((cob_id, VecDeque::new()));
                self.recent_rtt.len() - 1
            }
        };
        let q = &mut self.recent_rtt[i].1;
        q.push_back(rtt_us);
        if q.len() > FLOOR_KEEP {
            q.pop_front();
        }
        self.least(cob_id).unwrap_or(rtt_us)
    }

    /// For a sample of a TPDO with `cob_id` that took its SYNC's time with a round trip
    /// `excess_us` over the floor: how far its stamp moves later, µs, and the whole standard
    /// uncertainty of the stamp moved, s ([`ROUND_TRIP_SHIFT`], [`ROUND_TRIP_U`], in quadrature
    /// with [`SyncStamping::time_jitter_s`]); `None` for a COB-ID other than
    /// [`SyncStamping::time_u_cob_id`] (its stamp stays the SYNC's).
    /// The shift is at most half a SYNC period, so that the stamps of TPDOs answering
    /// successive SYNCs stay in their order (live, the store drops a sample older than its
    /// channel's newest; replay sorts them); what it falls short by is added to the u in
    /// quadrature. Integer µs and a few products: replay, from the recorded times, gives the
    /// same bits.
    pub fn round_trip_time(&self, cob_id: u16, excess_us: u64) -> Option<(u64, f64)> {
        (self.config.time_u_cob_id == Some(cob_id)).then(|| {
            let want = excess_us.saturating_mul(ROUND_TRIP_SHIFT.0) / ROUND_TRIP_SHIFT.1;
            let shift = want.min(self.config.period_us / 2);
            let short = (want - shift) as f64;
            let spread = ROUND_TRIP_U * excess_us as f64;
            let jitter = self.config.time_jitter_s * 1e6;
            let u = (jitter * jitter + spread * spread + short * short).sqrt();
            (shift, u * 1e-6)
        })
    }

    /// The oldest a SYNC may be at a TPDO's receipt for the TPDO to take its time: four SYNC
    /// periods, and at least 50 ms (a slow adapter's latency).
    pub fn max_age_us(&self) -> u64 {
        (4 * self.config.period_us).max(50_000)
    }

    /// A SYNC handed to the bus at `t_us`; returns its counter (1..=overflow), when the
    /// SYNC carries one.
    pub fn sent(&mut self, t_us: u64) -> Option<u8> {
        let counter = (self.config.counter_overflow >= 2).then(|| {
            self.counter = if self.counter >= self.config.counter_overflow {
                1
            } else {
                self.counter + 1
            };
            self.counter
        });
        self.seq += 1;
        self.sent.push_back(SentSync {
            seq: self.seq,
            counter,
            t_us,
        });
        if self.sent.len() > KEEP_SYNCS {
            self.sent.pop_front();
        }
        counter
    }

    /// A SYNC seen in a recording: sent at `t_us` with `counter`. Replay registers the
    /// recorded SYNCs with it, so the counter is the recorded one.
    pub fn replayed(&mut self, t_us: u64, counter: Option<u8>) {
        self.sent(t_us);
        if let Some(s) = self.sent.back_mut() {
            s.counter = counter;
        }
        if let Some(c) = counter {
            self.counter = c;
        }
    }

    /// The stamp of a TPDO with COB-ID `cob_id` received at `t_rx_us` (its receipt time as the
    /// store took it), with `cut_us` the end of the latest window cut before it, less the
    /// link's latency; a late one (its stamp before `cut_us`) is counted.
    pub fn stamp(&mut self, cob_id: u16, t_rx_us: u64, cut_us: u64) -> Stamp {
        let latency = self.config.latency_us;
        match self.stamp_unshifted(cob_id, t_rx_us, cut_us.saturating_add(latency)) {
            Stamp::Late => Stamp::Late,
            Stamp::SlowRoundTrip {
                sync_us,
                rtt_us,
                least_us,
            } => Stamp::SlowRoundTrip {
                sync_us: sync_us - latency,
                rtt_us,
                least_us,
            },
            Stamp::Sync { t_us, excess_us } => Stamp::Sync {
                t_us: t_us - latency,
                excess_us,
            },
            Stamp::Receipt(t) if t.saturating_sub(latency) < cut_us => {
                self.late += 1;
                Stamp::Late
            }
            Stamp::Receipt(t) => Stamp::Receipt(t.saturating_sub(latency)),
        }
    }

    /// [`SyncClock::stamp`] without the latency (`cut_us` shifted by it instead).
    fn stamp_unshifted(&mut self, cob_id: u16, t_rx_us: u64, cut_us: u64) -> Stamp {
        if self.config.mode != CanStamp::Sync {
            return Stamp::Receipt(t_rx_us);
        }
        if self.sent.is_empty() {
            return Stamp::Receipt(t_rx_us);
        }
        let every_sync = self
            .config
            .tpdos
            .iter()
            .any(|t| t.cob_id == cob_id && t.every == 1);
        let told = if self.config.counter_overflow >= 2 {
            self.config.tpdos.iter().find(|t| t.cob_id == cob_id)
        } else {
            None
        };
        // By time, not by the order of the reads: a frame read late, after the next SYNC was
        // registered, was still received before it (its receipt time is the link's).
        let mut before = self.sent.iter().rev().filter(|s| s.t_us <= t_rx_us);
        let (answered, skipped_us) = match told {
            _ if every_sync => match self.answer_every_sync(cob_id, t_rx_us) {
                Some((s, skipped)) => (Some(s), skipped),
                None => (None, None),
            },
            Some(t) => (
                before
                    .find(|s| s.counter.is_some_and(|c| t.answers(c)))
                    .copied(),
                None,
            ),
            None => (before.next().copied(), None),
        };
        let Some(s) = answered else {
            // Received before every SYNC kept that it could answer: not an answer to one.
            return Stamp::Receipt(t_rx_us);
        };
        if t_rx_us.saturating_sub(s.t_us) > self.max_age_us() {
            return Stamp::Receipt(t_rx_us);
        }
        if s.t_us < cut_us {
            self.late += 1;
            return Stamp::Late;
        }
        if let (Some(skipped_us), Some(_)) = (skipped_us, self.config.round_trip_margin_us) {
            // It may answer the SYNC that got no answer, a period or more before: its round
            // trip is then the one from that SYNC (and the least is not judged by it).
            let rtt_us = t_rx_us.saturating_sub(skipped_us);
            self.slow += 1;
            return Stamp::SlowRoundTrip {
                sync_us: s.t_us,
                rtt_us,
                least_us: self.least(cob_id).unwrap_or(rtt_us),
            };
        }
        let rtt_us = t_rx_us.saturating_sub(s.t_us);
        let floor = self.note_round_trip(cob_id, rtt_us);
        if let Some(margin) = self.margin_us(cob_id)
            && rtt_us > floor.saturating_add(margin)
        {
            self.slow += 1;
            return Stamp::SlowRoundTrip {
                sync_us: s.t_us,
                rtt_us,
                least_us: floor,
            };
        }
        Stamp::Sync {
            t_us: s.t_us,
            excess_us: rtt_us.saturating_sub(floor),
        }
    }
}

impl SyncClock {
    /// The SYNC a TPDO that answers every SYNC (`every = 1` in `tpdo_sync`) answers, received
    /// at `t_rx_us`: the oldest SYNC it has not answered yet (the one after the SYNC its last
    /// frame answered), when that is at most [`MAX_BEHIND`] SYNCs before the last one sent
    /// before its receipt, and nearer to it than the previous frame's (a burst of answers read
    /// together after a stalled reader: each its own SYNC); else that last SYNC. So a frame
    /// the node did not send puts one frame on the SYNC before its own, and the next is on
    /// its own again (its SYNC is as far behind as the one before's, not nearer).
    ///
    /// With the SYNC taken, the time of the oldest SYNC it skipped, if any (at most
    /// [`MAX_BEHIND`] SYNCs between the previous frame's and this one's got no answer): the
    /// frame is then either the next answer after one the node did not send or the bus lost,
    /// or the late answer to the skipped SYNC, read after a previous answer that was late
    /// too. Nothing tells the two apart, and the second is a period or more off (measured
    /// live on the virtual bench, issue 14, `tests/tests/system_encoder_time.rs`: 0.6–5 % of
    /// the encoder's TPDOs at 100 °/s on a loaded host, latched up to 3.4 ms before the SYNC
    /// they took), so with the round-trip check on, such a frame is rejected
    /// ([`SyncClock::stamp`]).
    fn answer_every_sync(&mut self, cob_id: u16, t_rx_us: u64) -> Option<(SentSync, Option<u64>)> {
        let latest = *self.sent.iter().rev().find(|s| s.t_us <= t_rx_us)?;
        let Some(i) = self.answers.iter().position(|a| a.0 == cob_id) else {
            // Its first frame: the last SYNC.
            self.answers.push((cob_id, latest.seq, 0));
            return Some((latest, None));
        };
        let (_, last_seq, last_behind) = self.answers[i];
        let behind = latest.seq.saturating_sub(last_seq + 1);
        let oldest = (latest.seq > last_seq
            && (1..=MAX_BEHIND).contains(&behind)
            && (last_behind == 0 || behind < last_behind))
            .then(|| self.sent.iter().find(|s| s.seq == last_seq + 1))
            .flatten()
            .copied();
        let (s, behind) = match oldest {
            Some(s) => (s, behind),
            None => (latest, 0),
        };
        self.answers[i] = (cob_id, s.seq, behind);
        let skipped = (s.seq > last_seq + 1 && s.seq - last_seq - 1 <= MAX_BEHIND)
            .then(|| self.sent.iter().find(|x| x.seq == last_seq + 1))
            .flatten()
            .map(|x| x.t_us);
        Some((s, skipped))
    }
}

/// The most SYNCs before the last one that a TPDO on every SYNC is taken to answer, read late.
const MAX_BEHIND: u64 = 8;

/// The end of the latest window cut before a read received at `t_us`, from the window ends
/// in the order they were cut (`ends`, non-decreasing, as `estimates.csv` lists them) and the
/// lag `lag_us` they were cut with (each was cut at its end plus the lag): the latest end cut
/// strictly before `t_us` (a receipt is taken strictly after the latest cut, and at most at
/// the time of the next one: [`SampleStore::receipt`]), 0 when none.
pub fn cut_before(ends: &[u64], lag_us: u64, t_us: u64) -> u64 {
    let n = ends.partition_point(|e| e.saturating_add(lag_us) < t_us);
    n.checked_sub(1).map_or(0, |i| ends[i])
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
            time_u_s: None,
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
    fn a_receipt_is_taken_strictly_after_the_latest_cut() {
        let mut st = SampleStore::new([50_000; 4], 1_000_000).with_lag(300);
        assert_eq!((st.receipt(700), st.cut_end()), (700, 0));
        st.push(s(Channel::Encoder, 500, 1.0));
        // Cut at 1300 µs (now), ending at 1000 µs (now − lag).
        let (rows, _) = st.window(0, 1000);
        assert_eq!(rows.len(), 1);
        assert_eq!(st.cut_end(), 1000);
        // A read whose clock says 1250 µs but that takes the lock after the cut: after it.
        assert_eq!(st.receipt(1250), 1301);
        assert_eq!(st.receipt(1400), 1400);
        // A sample stamped at 1100 µs (before its read, within the lag) is in the next window.
        st.push(s(Channel::Encoder, 1100, 2.0));
        let (rows, _) = st.window(0, 1000);
        assert_eq!(rows.len(), 1, "the cut window is unchanged");
        let (rows, _) = st.window(1000, 2000);
        assert_eq!((rows.len(), rows[0].encoder), (1, Some(2.0)));
        assert_eq!(st.receipt(2100), 2301);
    }
}

#[cfg(test)]
mod sync_tests {
    use super::*;

    const ENC: u16 = 0x185;
    const ACC: u16 = 0x1A0;

    fn clock(counter_overflow: u8, tpdos: Vec<TpdoSync>) -> SyncClock {
        SyncClock::new(SyncStamping {
            mode: CanStamp::Sync,
            counter_overflow,
            tpdos,
            period_us: 4000,
            latency_us: 0,
            round_trip_margin_us: None,
            tpdo_margins_us: Vec::new(),
            time_u_cob_id: None,
            ..SyncStamping::default()
        })
    }

    /// The link's latency is subtracted from SYNC and receipt stamps alike, and a stamp that
    /// falls before the cut once shifted is late.
    #[test]
    fn the_latency_is_subtracted_and_judged_against_the_cut() {
        let mut c = SyncClock::new(SyncStamping {
            mode: CanStamp::Sync,
            period_us: 4000,
            latency_us: 300,
            ..SyncStamping::default()
        });
        assert_eq!(c.stamp(ENC, 500, 0), Stamp::Receipt(200), "no SYNC yet");
        c.sent(1000);
        assert_eq!(c.stamp(ENC, 1400, 0).sync_us(), Some(700));
        assert_eq!(
            c.stamp(ENC, 1400, 700).sync_us(),
            Some(700),
            "at the cut: kept"
        );
        assert_eq!(c.stamp(ENC, 1400, 701), Stamp::Late);
        assert_eq!(
            c.stamp(ENC, 60_000, 59_800),
            Stamp::Late,
            "receipt, shifted"
        );
        assert_eq!(c.stamp(ENC, 60_000, 59_701), Stamp::Late);
        assert_eq!(c.stamp(ENC, 60_000, 59_700), Stamp::Receipt(59_700));
        assert_eq!(c.late(), 3);
    }

    #[test]
    fn a_tpdo_takes_the_time_of_the_sync_it_answers_not_its_receipt() {
        let mut c = clock(0, Vec::new());
        assert_eq!(
            c.stamp(ENC, 500, 0),
            Stamp::Receipt(500),
            "no SYNC sent yet"
        );
        assert_eq!(c.sent(1000), None, "no counter without sync_counter");
        // Read 340 µs and 410 µs after the SYNC: both take its time.
        assert_eq!(c.stamp(ENC, 1340, 0).sync_us(), Some(1000));
        assert_eq!(c.stamp(ACC, 1410, 0).sync_us(), Some(1000));
        c.sent(5000);
        assert_eq!(c.stamp(ENC, 5200, 0).sync_us(), Some(5000));
    }

    /// Without a counter, a TPDO that answers SYNC n but is received after SYNC n+1 went out
    /// cannot be told from an answer to SYNC n+1: it takes SYNC n+1's time, one period late.
    /// One received before SYNC n+1 but read after it takes SYNC n's.
    #[test]
    fn without_a_counter_a_late_tpdo_takes_the_next_syncs_time() {
        let mut c = clock(0, Vec::new());
        c.sent(1000);
        c.sent(5000);
        assert_eq!(c.stamp(ENC, 5100, 0).sync_us(), Some(5000));
        assert_eq!(
            c.stamp(ENC, 4900, 0).sync_us(),
            Some(1000),
            "received before SYNC 2"
        );
        assert_eq!(c.stamp(ENC, 900, 0), Stamp::Receipt(900), "before any SYNC");
        assert_eq!(c.late(), 0);
    }

    #[test]
    fn the_counter_counts_from_1_to_the_overflow_value() {
        let mut c = clock(3, Vec::new());
        let counters: Vec<_> = (0..7).map(|k| c.sent(1000 * k)).collect();
        let want = [1, 2, 3, 1, 2, 3, 1].map(Some);
        assert_eq!(counters, want);
        // Every counter is one a SYNC frame can carry.
        for n in counters.into_iter().flatten() {
            ratebench_canopen::sync::Sync { counter: Some(n) }
                .encode::<socketcan::CanFrame>()
                .unwrap();
        }
    }

    /// With the counter, a TPDO sent on every 2nd SYNC from counter 1 answers the SYNCs
    /// counted 1 and 3: read after SYNC n+1 (counter 2) went out, it still takes SYNC n's
    /// time.
    #[test]
    fn with_the_counter_a_late_tpdo_keeps_its_own_syncs_time() {
        let every2 = TpdoSync {
            cob_id: ENC,
            every: 2,
            start: 1,
        };
        let mut c = clock(4, vec![every2]);
        assert_eq!(c.sent(1000), Some(1));
        assert_eq!(c.stamp(ENC, 1200, 0).sync_us(), Some(1000));
        assert_eq!(c.sent(5000), Some(2));
        // The answer to SYNC 1, read after SYNC 2 went out.
        assert_eq!(c.stamp(ENC, 5100, 0).sync_us(), Some(1000));
        // Another TPDO (every SYNC, not told by the counter) takes the last SYNC.
        assert_eq!(c.stamp(ACC, 5100, 0).sync_us(), Some(5000));
        assert_eq!(c.sent(9000), Some(3));
        assert_eq!(c.stamp(ENC, 9100, 0).sync_us(), Some(9000));
        assert_eq!(c.late(), 0);
    }

    /// An answer to a SYNC before the latest window cut came after its window was estimated:
    /// dropped and counted, never stamped into the past.
    #[test]
    fn an_answer_to_a_sync_before_the_cut_is_late() {
        let mut c = clock(0, Vec::new());
        c.sent(1000);
        // The window [.., 1200) was cut before the answer was read (at 1201, after the cut).
        assert_eq!(c.stamp(ENC, 1201, 1200), Stamp::Late);
        // A SYNC exactly at the cut is in the next window: fine.
        c.sent(2000);
        assert_eq!(c.stamp(ENC, 2300, 2000).sync_us(), Some(2000));
        assert_eq!(c.late(), 1);
    }

    #[test]
    fn a_sync_too_old_or_receipt_mode_gives_the_receipt_time() {
        let mut c = clock(0, Vec::new());
        c.sent(1000);
        assert_eq!(c.max_age_us(), 50_000);
        // SYNCs stopped (the link was down): the TPDO is not an answer to the last one.
        assert_eq!(c.stamp(ENC, 51_001, 0), Stamp::Receipt(51_001));
        assert_eq!(c.stamp(ENC, 51_000, 0).sync_us(), Some(1000));
        let mut r = SyncClock::new(SyncStamping {
            mode: CanStamp::Receipt,
            period_us: 4000,
            ..SyncStamping::default()
        });
        r.sent(1000);
        assert_eq!(r.stamp(ENC, 1200, 0), Stamp::Receipt(1200));
    }

    #[test]
    fn the_cut_before_a_receipt_is_the_latest_window_end_before_it() {
        let ends = [10_000, 20_000, 30_001];
        assert_eq!(cut_before(&ends, 0, 5), 0);
        assert_eq!(
            cut_before(&ends, 0, 10_000),
            0,
            "at that µs: before that cut"
        );
        assert_eq!(cut_before(&ends, 0, 10_001), 10_000);
        assert_eq!(cut_before(&ends, 0, 30_001), 20_000);
        assert_eq!(cut_before(&ends, 0, 99_999), 30_001);
        // With a lag of 5 ms each window was cut 5 ms after its end.
        assert_eq!(cut_before(&ends, 5000, 15_000), 0);
        assert_eq!(cut_before(&ends, 5000, 15_001), 10_000);
        assert_eq!(cut_before(&ends, 5000, 30_001), 20_000);
        assert_eq!(cut_before(&ends, 5000, 35_002), 30_001);
    }

    /// The invariant replay rests on: whatever the lag, and however the reads and the cuts
    /// of a live run interleave, the cut a read saw under the lock is the one [`cut_before`]
    /// finds from its receipt time and the window ends.
    #[test]
    fn replay_finds_the_cut_each_read_saw_live() {
        for lag in [0u64, 1, 700, 50_000] {
            let mut st = SampleStore::new([u64::MAX; 4], u64::MAX).with_lag(lag);
            let (mut ends, mut seen) = (Vec::new(), Vec::new());
            // A pseudo-random interleaving of reads and cuts on a monotonic clock that often
            // repeats a µs; windows back to back, 10 ms long, cut at now − lag.
            let (mut now, mut x, mut last_end) = (0u64, 12_345u64, None::<u64>);
            for _ in 0..20_000 {
                x = x.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1);
                now += (x >> 60) * 300;
                if (x >> 32) % 3 == 0 {
                    let Some(end) = now.checked_sub(lag) else {
                        continue;
                    };
                    let start = crate::runtime::next_window_start(last_end, end, 10_000);
                    if end < 10_000 || end <= start {
                        continue;
                    }
                    st.window(start, end);
                    ends.push(end);
                    last_end = Some(end);
                } else {
                    let t = st.receipt(now);
                    seen.push((t, st.cut_end()));
                }
            }
            assert!(ends.len() > 100 && seen.len() > 1000);
            for (t, cut) in seen {
                assert_eq!(
                    cut_before(&ends, lag, t),
                    cut,
                    "lag {lag} µs, read at {t} µs"
                );
            }
        }
    }

    /// A TPDO on every SYNC (`every = 1`, no counter needed) whose answer to SYNC n−1 is read
    /// after SYNC n went out keeps SYNC n−1's time, and its next frame takes SYNC n's; after a
    /// lost frame only one frame takes the SYNC before its own.
    #[test]
    fn a_tpdo_on_every_sync_read_after_the_next_sync_keeps_its_own() {
        let every1 = TpdoSync {
            cob_id: ENC,
            every: 1,
            start: 1,
        };
        let mut c = clock(0, vec![every1]);
        c.sent(1000);
        assert_eq!(c.stamp(ENC, 1500, 0).sync_us(), Some(1000));
        c.sent(5000);
        assert_eq!(c.stamp(ENC, 5500, 0).sync_us(), Some(5000));
        c.sent(9000);
        // The answer to SYNC 3 (9000) is read after SYNC 4 (13_000) went out.
        c.sent(13_000);
        assert_eq!(
            c.stamp(ENC, 13_100, 0).sync_us(),
            Some(9000),
            "its own SYNC"
        );
        assert_eq!(c.stamp(ENC, 13_600, 0).sync_us(), Some(13_000));
        // The answer to SYNC 5 is lost: SYNC 6's answer takes SYNC 5's time (nothing tells them
        // apart), but SYNC 7's is on its own.
        c.sent(17_000);
        c.sent(21_000);
        assert_eq!(c.stamp(ENC, 21_500, 0).sync_us(), Some(17_000));
        c.sent(25_000);
        assert_eq!(c.stamp(ENC, 25_500, 0).sync_us(), Some(25_000));
        // A TPDO not listed takes the last SYNC, as before.
        c.sent(29_000);
        c.sent(33_000);
        assert_eq!(c.stamp(ACC, 33_100, 0).sync_us(), Some(33_000));
        assert_eq!(c.stamp(ENC, 33_200, 0).sync_us(), Some(29_000));
        assert_eq!(c.stamp(ENC, 33_300, 0).sync_us(), Some(33_000));
        // A stalled reader: the answers to SYNCs 11, 12 and 13 read together after SYNC 13.
        c.sent(37_000);
        c.sent(41_000);
        c.sent(45_000);
        assert_eq!(c.stamp(ENC, 45_100, 0).sync_us(), Some(37_000));
        assert_eq!(c.stamp(ENC, 45_100, 0).sync_us(), Some(41_000));
        assert_eq!(c.stamp(ENC, 45_100, 0).sync_us(), Some(45_000));
        // A node that answers more than a period late, every time: nothing tells it from lost
        // frames; every other frame takes the SYNC before the last.
        c.sent(49_000);
        c.sent(53_000);
        assert_eq!(c.stamp(ENC, 53_100, 0).sync_us(), Some(49_000));
        c.sent(57_000);
        assert_eq!(c.stamp(ENC, 57_100, 0).sync_us(), Some(57_000));
    }

    fn margin_clock(margin_us: Option<u64>, tpdos: Vec<TpdoSync>) -> SyncClock {
        SyncClock::new(SyncStamping {
            mode: CanStamp::Sync,
            period_us: 4000,
            tpdos,
            round_trip_margin_us: margin_us,
            ..SyncStamping::default()
        })
    }

    /// A TPDO whose round trip from its SYNC exceeds the least seen (for its COB-ID) by more
    /// than the margin is rejected and counted, with its SYNC, round trip and the least; one
    /// within it is stamped with its SYNC as before; the least is kept per COB-ID.
    #[test]
    fn a_tpdo_with_a_long_round_trip_is_rejected_and_counted() {
        let mut c = margin_clock(Some(1000), Vec::new());
        c.sent(10_000);
        // The first round trip (600 µs) is the least so far: kept.
        assert_eq!(c.stamp(ENC, 10_600, 0).sync_us(), Some(10_000));
        assert_eq!(c.least_round_trip_us(ENC), Some(600));
        c.sent(14_000);
        // 400 µs: a new least, kept; 1400 µs = least + margin: kept (not beyond).
        assert_eq!(c.stamp(ENC, 14_400, 0).sync_us(), Some(14_000));
        assert_eq!(
            c.stamp(ACC, 15_400, 0).sync_us(),
            Some(14_000),
            "ACC's own least"
        );
        c.sent(18_000);
        assert_eq!(c.stamp(ENC, 19_400, 0).sync_us(), Some(18_000));
        c.sent(22_000);
        // 1401 µs: beyond the least (400) by more than the margin.
        assert_eq!(
            c.stamp(ENC, 23_401, 0),
            Stamp::SlowRoundTrip {
                sync_us: 22_000,
                rtt_us: 1401,
                least_us: 400
            }
        );
        // The accelerometer's least is its own (1400 µs): 2300 µs is within its margin.
        assert_eq!(c.stamp(ACC, 24_300, 0).sync_us(), Some(22_000));
        assert_eq!(c.least_round_trip_us(ACC), Some(1400));
        assert_eq!((c.slow_round_trips(), c.late()), (1, 0));
        // A late one is late (dropped for its window), not judged for its round trip.
        c.sent(26_000);
        assert_eq!(c.stamp(ENC, 30_000, 27_000), Stamp::Late);
        assert_eq!((c.slow_round_trips(), c.late()), (1, 1));
    }

    /// Without a margin nothing is rejected for its round trip (the check off, and recordings
    /// made before it), and a receipt stamp is never judged.
    #[test]
    fn without_a_margin_no_round_trip_is_rejected() {
        let mut c = margin_clock(None, Vec::new());
        c.sent(1000);
        assert_eq!(c.stamp(ENC, 1100, 0).sync_us(), Some(1000));
        c.sent(5000);
        assert_eq!(c.stamp(ENC, 8900, 0).sync_us(), Some(5000));
        assert_eq!(c.slow_round_trips(), 0);
        let mut r = SyncClock::new(SyncStamping {
            mode: CanStamp::Receipt,
            period_us: 4000,
            round_trip_margin_us: Some(100),
            ..SyncStamping::default()
        });
        r.sent(1000);
        assert_eq!(r.stamp(ENC, 1050, 0), Stamp::Receipt(1050));
        assert_eq!(r.stamp(ENC, 3000, 0), Stamp::Receipt(3000));
    }

    /// With the round-trip check on, a TPDO on every SYNC that skips a SYNC (the one after
    /// its previous frame's got no answer) may be that SYNC's late answer, a period off: it is
    /// rejected, with the round trip from the skipped SYNC, and the least is not judged by
    /// it; the next frame, on its own SYNC, is kept. Without the check it takes the SYNC as
    /// before. Frames read together after a stalled reader each keep their own SYNC.
    #[test]
    fn a_tpdo_on_every_sync_that_skips_a_sync_is_rejected() {
        let every1 = TpdoSync {
            cob_id: ENC,
            every: 1,
            start: 1,
        };
        for margin in [Some(1000), None] {
            let mut c = margin_clock(margin, vec![every1]);
            c.sent(1000);
            assert_eq!(c.stamp(ENC, 1300, 0).sync_us(), Some(1000));
            c.sent(5000);
            // The answer to SYNC 2 (5000) read late, after SYNC 3 (9000): its own SYNC, and
            // too slow.
            c.sent(9000);
            let slow = c.stamp(ENC, 9200, 0);
            // The answer to SYNC 3, read after SYNC 4 (13_000): taken as SYNC 4's (the
            // previous frame was behind too), skipping SYNC 3; 300 µs after SYNC 4, 4300 µs
            // after SYNC 3.
            c.sent(13_000);
            let skipping = c.stamp(ENC, 13_300, 0);
            // The answer to SYNC 5, on time: kept.
            c.sent(17_000);
            let next = c.stamp(ENC, 17_250, 0);
            match margin {
                Some(_) => {
                    assert_eq!(
                        slow,
                        Stamp::SlowRoundTrip {
                            sync_us: 5000,
                            rtt_us: 4200,
                            least_us: 300
                        }
                    );
                    assert_eq!(
                        skipping,
                        Stamp::SlowRoundTrip {
                            sync_us: 13_000,
                            rtt_us: 4300,
                            least_us: 300
                        }
                    );
                    assert_eq!(c.least_round_trip_us(ENC), Some(250));
                    assert_eq!(c.slow_round_trips(), 2);
                }
                None => {
                    assert_eq!(slow.sync_us(), Some(5000));
                    assert_eq!(skipping.sync_us(), Some(13_000));
                    assert_eq!(c.slow_round_trips(), 0);
                }
            }
            assert_eq!(next.sync_us(), Some(17_000), "{margin:?}");
            // A burst read together after a stall: each its own SYNC, none skipped.
            c.sent(21_000);
            c.sent(25_000);
            c.sent(29_000);
            for (rx, want) in [(29_100, 21_000), (29_150, 25_000), (29_200, 29_000)] {
                let got = c.stamp(ENC, rx, 0);
                match (margin, got) {
                    (Some(_), Stamp::SlowRoundTrip { sync_us, .. }) => {
                        assert_eq!(sync_us, want, "rejected for its round trip only")
                    }
                    (_, got) => assert_eq!(got.sync_us(), Some(want), "{margin:?}"),
                }
            }
        }
    }

    /// The floor is a low quantile of the latest round trips, not the least ever: one round
    /// trip a period too short (a TPDO on the SYNC after its own) does not pull it down, and
    /// when the round trips grow (a loaded host) the floor follows within [`FLOOR_KEEP`] of
    /// them.
    #[test]
    fn the_floor_is_a_low_quantile_of_the_latest_round_trips() {
        let mut c = margin_clock(Some(1000), Vec::new());
        let mut t = 0;
        let mut answer = |c: &mut SyncClock, rtt: u64| {
            t += 4000;
            c.sent(t);
            c.stamp(ENC, t + rtt, 0)
        };
        // 300–700 µs, and one of 50 µs among them.
        for k in 0..200u64 {
            let rtt = if k == 100 { 50 } else { 300 + (k * 37) % 400 };
            assert!(
                matches!(answer(&mut c, rtt), Stamp::Sync { .. }),
                "{k}: {rtt}"
            );
        }
        let floor = c.least_round_trip_us(ENC).unwrap();
        assert!((300..=330).contains(&floor), "floor {floor} µs");
        // 1400 µs: beyond the floor by more than the margin.
        assert!(matches!(
            answer(&mut c, 1400),
            Stamp::SlowRoundTrip { least_us, .. } if least_us == floor
        ));
        // The round trips grow by 1 ms: after FLOOR_KEEP of them the floor is theirs, and
        // they are kept.
        for k in 0..FLOOR_KEEP as u64 {
            answer(&mut c, 1300 + (k * 37) % 400);
        }
        let floor = c.least_round_trip_us(ENC).unwrap();
        assert!((1300..=1330).contains(&floor), "floor {floor} µs");
        assert!(matches!(answer(&mut c, 1700), Stamp::Sync { .. }));
    }

    /// A TPDO that takes its SYNC's time carries its round trip's excess over the floor of
    /// its COB-ID's latest round trips (this one included), with or without the check; the
    /// encoder's (and only its) excess gives its samples a shift and a u.
    #[test]
    fn a_sync_stamp_carries_its_round_trips_excess_over_the_floor() {
        for margin in [None, Some(2000)] {
            let mut c = SyncClock::new(SyncStamping {
                mode: CanStamp::Sync,
                period_us: 4000,
                latency_us: 50,
                round_trip_margin_us: margin,
                time_u_cob_id: Some(ENC),
                ..SyncStamping::default()
            });
            let mut t = 0;
            // 300 µs round trips, then one of 700 µs and one of 1900 µs.
            for k in 0..40u64 {
                t += 4000;
                c.sent(t);
                let want = t - 50;
                let rtt = 300 + (k % 4) * 10;
                let excess = rtt - 300;
                assert_eq!(
                    c.stamp(ENC, t + rtt, 0),
                    Stamp::Sync {
                        t_us: want,
                        excess_us: excess
                    },
                    "{k}"
                );
            }
            for rtt in [700, 1900] {
                t += 4000;
                c.sent(t);
                assert_eq!(
                    c.stamp(ENC, t + rtt, 0),
                    Stamp::Sync {
                        t_us: t - 50,
                        excess_us: rtt - 300
                    }
                );
            }
            // The first frame of another COB-ID is its own floor.
            assert_eq!(
                c.stamp(ACC, t + 2500, 0),
                Stamp::Sync {
                    t_us: t - 50,
                    excess_us: 0
                }
            );
        }
        let c = SyncClock::new(SyncStamping {
            time_u_cob_id: Some(ENC),
            period_us: 4000,
            ..SyncStamping::default()
        });
        let (shift, u) = c.round_trip_time(ENC, 1000).unwrap();
        assert_eq!(shift, 350);
        assert!((u - 2.7e-4).abs() < 1e-12, "{u}");
        assert_eq!(c.round_trip_time(ENC, 0), Some((0, 0.0)));
        // At most half a period (2 ms): 0.35 × 10 ms = 3.5 ms falls 1.5 ms short, added to the
        // u (2.7 ms) in quadrature.
        let (shift, u) = c.round_trip_time(ENC, 10_000).unwrap();
        assert_eq!(shift, 2000);
        assert!(
            (u - (2.7e-3f64.powi(2) + 1.5e-3f64.powi(2)).sqrt()).abs() < 1e-12,
            "{u}"
        );
        assert_eq!(c.round_trip_time(ACC, 1000), None);
        let off = SyncClock::new(SyncStamping::default());
        assert_eq!(off.round_trip_time(ENC, 1000), None);
    }

    /// The encoder's sample's time uncertainty reaches its window's row, and no other
    /// channel's does (only the encoder has the field).
    #[test]
    fn the_encoders_time_u_reaches_its_row() {
        let mut st = SampleStore::new([50_000; 4], 1_000_000);
        let sample = |channel, t_us, time_u_s| Sample {
            channel,
            t_us,
            device_us: None,
            value: 1.0,
            time_u_s,
        };
        assert!(st.push(sample(Channel::Encoder, 1000, Some(2e-5))));
        assert!(st.push(sample(Channel::Tangential, 1000, Some(9e-5))));
        assert!(st.push(sample(Channel::Encoder, 2000, None)));
        assert!(st.push(sample(Channel::Centripetal, 3000, Some(9e-5))));
        let (rows, _) = st.rows(0, 5000);
        assert_eq!(rows.len(), 3);
        assert_eq!(
            (rows[0].encoder, rows[0].encoder_time_u),
            (Some(1.0), Some(2e-5))
        );
        assert_eq!(rows[0].accel_tangential, Some(1.0));
        assert_eq!(rows[1].encoder_time_u, None);
        assert_eq!(rows[2].encoder_time_u, None);
    }

    /// A COB-ID with a margin of its own (the encoder's) is judged by it, the others by the
    /// global one; with the check off, neither applies.
    #[test]
    fn a_tpdo_margin_of_its_own_replaces_the_global_one() {
        let mut c = SyncClock::new(SyncStamping {
            mode: CanStamp::Sync,
            period_us: 4000,
            round_trip_margin_us: Some(2000),
            tpdo_margins_us: vec![(ENC, 500)],
            ..SyncStamping::default()
        });
        c.sent(1000);
        assert_eq!(c.stamp(ENC, 1100, 0).sync_us(), Some(1000));
        assert_eq!(c.stamp(ACC, 1100, 0).sync_us(), Some(1000));
        c.sent(5000);
        // 700 µs above the least: beyond the encoder's 500 µs, within the global 2 ms.
        assert_eq!(
            c.stamp(ENC, 5800, 0),
            Stamp::SlowRoundTrip {
                sync_us: 5000,
                rtt_us: 800,
                least_us: 100
            }
        );
        assert_eq!(c.stamp(ACC, 5800, 0).sync_us(), Some(5000));
        c.sent(9000);
        assert_eq!(
            c.stamp(ENC, 9600, 0).sync_us(),
            Some(9000),
            "500 µs: within"
        );
        let mut off = SyncClock::new(SyncStamping {
            mode: CanStamp::Sync,
            period_us: 4000,
            round_trip_margin_us: None,
            tpdo_margins_us: vec![(ENC, 500)],
            ..SyncStamping::default()
        });
        off.sent(1000);
        assert_eq!(off.stamp(ENC, 1100, 0).sync_us(), Some(1000));
        off.sent(5000);
        assert_eq!(off.stamp(ENC, 8000, 0).sync_us(), Some(5000));
    }

    /// The link's latency shifts the rejected TPDO's SYNC time as it shifts a kept one's.
    #[test]
    fn a_rejected_tpdo_names_its_shifted_sync() {
        let mut c = SyncClock::new(SyncStamping {
            mode: CanStamp::Sync,
            period_us: 4000,
            latency_us: 300,
            round_trip_margin_us: Some(500),
            ..SyncStamping::default()
        });
        c.sent(1000);
        assert_eq!(c.stamp(ENC, 1200, 0).sync_us(), Some(700));
        c.sent(5000);
        assert_eq!(
            c.stamp(ENC, 5701, 0),
            Stamp::SlowRoundTrip {
                sync_us: 4700,
                rtt_us: 701,
                least_us: 200
            }
        );
    }

    /// Replay, registering the recorded SYNCs and stamping the recorded receipts in their
    /// order, makes the same decisions (the least round trip included) as live did.
    #[test]
    fn replay_rejects_the_same_round_trips_as_live() {
        let every1 = TpdoSync {
            cob_id: ENC,
            every: 1,
            start: 1,
        };
        let mut live = margin_clock(Some(1500), vec![every1]);
        let mut replay = margin_clock(Some(1500), vec![every1]);
        let mut x = 99u64;
        let mut decisions = Vec::new();
        for k in 0..2000u64 {
            let t = 4000 * k;
            let c = live.sent(t);
            replay.replayed(t, c);
            // A heavy-tailed round trip: mostly 0.3–1.3 ms, now and then up to 9 ms.
            x = x.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1);
            let tail = if (x >> 59) == 0 { (x >> 40) % 8000 } else { 0 };
            let rtt = 300 + (x >> 33) % 1000 + tail;
            for cob in [ENC, ACC] {
                let a = live.stamp(cob, t + rtt, 0);
                assert_eq!(a, replay.stamp(cob, t + rtt, 0), "SYNC {k}");
                decisions.push(a);
            }
        }
        let slow = decisions
            .iter()
            .filter(|d| matches!(d, Stamp::SlowRoundTrip { .. }))
            .count();
        assert!(slow > 50 && slow < 400, "{slow} rejected");
        assert_eq!(live.slow_round_trips(), slow as u64);
        assert_eq!(replay.slow_round_trips(), slow as u64);
    }

    /// The store counts the rejected samples by the window their SYNC falls in.
    #[test]
    fn the_store_counts_rejected_samples_by_their_window() {
        let mut st = SampleStore::new([50_000; 4], 1_000_000);
        st.reject(Channel::Encoder, 12_000);
        st.reject(Channel::Encoder, 4_000);
        st.reject(Channel::Tangential, 4_000);
        assert_eq!(st.rejected_in(Channel::Encoder, 0, 10_000), 1);
        assert_eq!(st.rejected_in(Channel::Encoder, 4_000, 12_000), 1);
        assert_eq!(st.rejected_in(Channel::Encoder, 4_001, 12_001), 1);
        assert_eq!(st.rejected_in(Channel::Encoder, 0, 20_000), 2);
        assert_eq!(st.rejected_in(Channel::Tangential, 0, 20_000), 1);
        assert_eq!(st.rejected_in(Channel::Gyro, 0, 20_000), 0);
        assert_eq!(
            st.rejected_in(Channel::Encoder, 20_000, 0),
            0,
            "an empty span"
        );
        // Kept as long as the samples.
        st.reject(Channel::Encoder, 2_000_000);
        assert_eq!(st.rejected_in(Channel::Encoder, 0, 2_000_001), 1);
    }

    /// Replay registers the recorded SYNCs with their recorded counters, and stamps as live.
    #[test]
    fn replayed_syncs_stamp_as_live() {
        let every2 = TpdoSync {
            cob_id: ENC,
            every: 2,
            start: 1,
        };
        let mut live = clock(4, vec![every2]);
        let mut replay = clock(4, vec![every2]);
        for (k, t_rx) in [(0u64, 200u64), (1, 4900), (2, 8100), (3, 16_300)] {
            let c = live.sent(4000 * k);
            replay.replayed(4000 * k, c);
            assert_eq!(live.stamp(ENC, t_rx, 0), replay.stamp(ENC, t_rx, 0));
        }
    }
}
