//! The safety supervisor and the channel monitor: pure, time passed in.
//!
//! [`Supervisor::check`] runs once per control cycle, before the command is built. When any
//! trigger holds it latches a quick stop, and the cycle that saw the trigger already sends
//! controlword 0x02: a condition that appears between two cycles is acted on at the next one,
//! so the quick stop goes out within 2 control cycles of it. The triggers, in the order they
//! are reported when several hold at once:
//! drive fault, EMCY, drive heartbeat lost, no fused estimate (none, too old, or no channel
//! fresh), uncertainty above the bound, rate above the trip limit.
//!
//! A latched quick stop stays until [`Supervisor::clear`] (a new profile posted while no
//! trigger holds).
//!
//! [`ChannelMonitor`] marks a channel stale when it has given no sample for its timeout; a
//! stale channel is left out of the estimator's windows (so the rest are fused), counted and
//! logged by the caller from the transitions it returns, and used again from its next sample.

use ratebench_core::Channel;
use ratebench_estimator::Fused;

use crate::config::{ChannelTimeouts, ControlConfig};

/// Why a quick stop was commanded (label of `ratebench_quick_stops_total{reason}`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum QuickStopReason {
    /// The drive reports a fault (statusword).
    DriveFault,
    /// The drive sent an emergency message.
    Emcy,
    /// The drive's heartbeat stopped.
    HeartbeatLost,
    /// No fused estimate: none yet, too old, or every channel stale.
    NoEstimate,
    /// The fused uncertainty is above the configured bound.
    Uncertainty,
    /// The fused rate is above the trip limit.
    TripRate,
    /// The operator asked for it (`POST /stop`).
    Operator,
}

impl QuickStopReason {
    /// Every reason, for metrics initialisation.
    pub const ALL: [QuickStopReason; 7] = [
        QuickStopReason::DriveFault,
        QuickStopReason::Emcy,
        QuickStopReason::HeartbeatLost,
        QuickStopReason::NoEstimate,
        QuickStopReason::Uncertainty,
        QuickStopReason::TripRate,
        QuickStopReason::Operator,
    ];

    /// The metric label.
    pub fn label(self) -> &'static str {
        match self {
            QuickStopReason::DriveFault => "drive_fault",
            QuickStopReason::Emcy => "emcy",
            QuickStopReason::HeartbeatLost => "heartbeat_lost",
            QuickStopReason::NoEstimate => "no_estimate",
            QuickStopReason::Uncertainty => "uncertainty",
            QuickStopReason::TripRate => "trip_rate",
            QuickStopReason::Operator => "operator",
        }
    }
}

/// What the supervisor looks at each cycle.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct SafetyInputs {
    /// The newest fused estimate, if any.
    pub fused: Option<Fused>,
    /// Its age, s.
    pub estimate_age_s: f64,
    /// Whether at least one channel is fresh.
    pub any_channel_fresh: bool,
    /// The drive's statusword says fault or fault reaction.
    pub drive_fault: bool,
    /// An EMCY with a non-zero error code arrived since the last cycle.
    pub emcy: bool,
    /// The drive's heartbeat is lost.
    pub heartbeat_lost: bool,
}

/// The supervisor's verdict for one cycle.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    /// Run.
    Run,
    /// Quick stop; `new` on the cycle that latched it.
    QuickStop {
        /// The reason that latched it.
        reason: QuickStopReason,
        /// Whether this cycle latched it.
        new: bool,
    },
}

/// The safety supervisor.
#[derive(Debug, Clone)]
pub struct Supervisor {
    max_uncertainty: f64,
    trip_rate: f64,
    estimate_timeout: f64,
    latched: Option<QuickStopReason>,
}

impl Supervisor {
    /// A supervisor with the bounds of `cfg`.
    pub fn new(cfg: &ControlConfig) -> Self {
        Supervisor {
            max_uncertainty: cfg.max_uncertainty_rad_s,
            trip_rate: cfg.trip_rate_rad_s,
            estimate_timeout: cfg.estimate_timeout_s,
            latched: None,
        }
    }

    /// The first trigger that holds for `inputs`, if any.
    pub fn trigger(&self, inputs: &SafetyInputs) -> Option<QuickStopReason> {
        use QuickStopReason as R;
        if inputs.drive_fault {
            return Some(R::DriveFault);
        }
        if inputs.emcy {
            return Some(R::Emcy);
        }
        if inputs.heartbeat_lost {
            return Some(R::HeartbeatLost);
        }
        let Some(f) = inputs.fused else {
            return Some(R::NoEstimate);
        };
        if !inputs.any_channel_fresh
            || !(inputs.estimate_age_s <= self.estimate_timeout)
            || !f.omega.is_finite()
        {
            return Some(R::NoEstimate);
        }
        if !(f.u <= self.max_uncertainty) {
            return Some(R::Uncertainty);
        }
        if f.omega.abs() > self.trip_rate {
            return Some(R::TripRate);
        }
        None
    }

    /// Checks one cycle; latches the first trigger.
    pub fn check(&mut self, inputs: &SafetyInputs) -> Verdict {
        if let Some(reason) = self.latched {
            return Verdict::QuickStop { reason, new: false };
        }
        match self.trigger(inputs) {
            None => Verdict::Run,
            Some(reason) => self.latch(reason),
        }
    }

    /// Latches a quick stop for `reason` (e.g. the operator's); `new` if none was latched.
    pub fn latch(&mut self, reason: QuickStopReason) -> Verdict {
        match self.latched {
            Some(r) => Verdict::QuickStop {
                reason: r,
                new: false,
            },
            None => {
                self.latched = Some(reason);
                Verdict::QuickStop { reason, new: true }
            }
        }
    }

    /// The latched reason, if any.
    pub fn latched(&self) -> Option<QuickStopReason> {
        self.latched
    }

    /// Releases the latch if no trigger holds now; returns whether it is released.
    pub fn clear(&mut self, inputs: &SafetyInputs) -> bool {
        if self.trigger(inputs).is_none() {
            self.latched = None;
        }
        self.latched.is_none()
    }
}

/// A channel's state (label of `ratebench_channel_state{state}`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ChannelState {
    /// Fresh and used.
    Ok,
    /// No sample for longer than its timeout: left out of the fusion.
    Stale,
    /// Fresh, but the estimator rejected it in the latest window.
    Rejected,
    /// Not configured, or never heard from.
    Missing,
}

impl ChannelState {
    /// Every state, in label order.
    pub const ALL: [ChannelState; 4] = [
        ChannelState::Ok,
        ChannelState::Stale,
        ChannelState::Rejected,
        ChannelState::Missing,
    ];

    /// The metric label.
    pub fn label(self) -> &'static str {
        match self {
            ChannelState::Ok => "ok",
            ChannelState::Stale => "stale",
            ChannelState::Rejected => "rejected",
            ChannelState::Missing => "missing",
        }
    }
}

/// A channel going stale or coming back.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Transition {
    /// The channel.
    pub channel: Channel,
    /// It went stale (`true`) or came back (`false`).
    pub stale: bool,
    /// Time since its last sample, s.
    pub silent_s: f64,
}

/// Tracks each channel's last sample and its timeout.
#[derive(Debug, Clone)]
pub struct ChannelMonitor {
    timeouts: [f64; 4],
    configured: [bool; 4],
    last: [Option<f64>; 4],
    stale: [bool; 4],
}

impl ChannelMonitor {
    /// A monitor for the `configured` channels with `timeouts`.
    pub fn new(timeouts: &ChannelTimeouts, configured: [bool; 4]) -> Self {
        ChannelMonitor {
            timeouts: Channel::ALL.map(|c| timeouts.get(c)),
            configured,
            last: [None; 4],
            stale: [false; 4],
        }
    }

    /// A sample of `channel` arrived at `t` (s).
    pub fn on_sample(&mut self, channel: Channel, t: f64) {
        let i = channel.index();
        self.last[i] = Some(self.last[i].map_or(t, |l| l.max(t)));
    }

    /// Whether `channel` is fresh at `now`: configured, heard from, within its timeout.
    pub fn is_fresh(&self, channel: Channel, now: f64) -> bool {
        let i = channel.index();
        self.configured[i] && self.last[i].is_some_and(|l| now - l <= self.timeouts[i])
    }

    /// Whether any channel is fresh at `now`.
    pub fn any_fresh(&self, now: f64) -> bool {
        Channel::ALL.into_iter().any(|c| self.is_fresh(c, now))
    }

    /// The link-level state of `channel` at `now` (ok, stale or missing).
    pub fn state(&self, channel: Channel, now: f64) -> ChannelState {
        let i = channel.index();
        match self.last[i] {
            _ if !self.configured[i] => ChannelState::Missing,
            None => ChannelState::Missing,
            Some(_) if self.is_fresh(channel, now) => ChannelState::Ok,
            Some(_) => ChannelState::Stale,
        }
    }

    /// The channels that went stale or came back since the last call.
    pub fn poll(&mut self, now: f64) -> Vec<Transition> {
        let mut out = Vec::new();
        for c in Channel::ALL {
            let i = c.index();
            let Some(last) = self.last[i] else { continue };
            let stale = !self.is_fresh(c, now);
            if stale != self.stale[i] {
                self.stale[i] = stale;
                out.push(Transition {
                    channel: c,
                    stale,
                    silent_s: now - last,
                });
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn good() -> SafetyInputs {
        SafetyInputs {
            fused: Some(Fused {
                omega: 1.0,
                u: 1e-4,
            }),
            estimate_age_s: 0.001,
            any_channel_fresh: true,
            ..SafetyInputs::default()
        }
    }

    #[test]
    fn each_trigger_latches_its_reason() {
        let cfg = ControlConfig::default();
        let cases: [(fn(&mut SafetyInputs), QuickStopReason); 9] = [
            (|i| i.drive_fault = true, QuickStopReason::DriveFault),
            (|i| i.emcy = true, QuickStopReason::Emcy),
            (|i| i.heartbeat_lost = true, QuickStopReason::HeartbeatLost),
            (|i| i.fused = None, QuickStopReason::NoEstimate),
            (|i| i.estimate_age_s = 1.0, QuickStopReason::NoEstimate),
            (|i| i.any_channel_fresh = false, QuickStopReason::NoEstimate),
            (
                |i| i.fused.as_mut().unwrap().u = 0.5,
                QuickStopReason::Uncertainty,
            ),
            (
                |i| i.fused.as_mut().unwrap().u = f64::NAN,
                QuickStopReason::Uncertainty,
            ),
            (
                |i| i.fused.as_mut().unwrap().omega = -13.0,
                QuickStopReason::TripRate,
            ),
        ];
        for (make, reason) in cases {
            let mut s = Supervisor::new(&cfg);
            assert_eq!(s.check(&good()), Verdict::Run);
            let mut bad = good();
            make(&mut bad);
            assert_eq!(s.check(&bad), Verdict::QuickStop { reason, new: true });
            // Latched even when the trigger goes away, until cleared.
            assert_eq!(s.check(&good()), Verdict::QuickStop { reason, new: false });
            assert!(!s.clear(&bad));
            assert!(s.clear(&good()));
            assert_eq!(s.check(&good()), Verdict::Run);
        }
    }

    #[test]
    fn stale_channels_go_and_come_back() {
        let t = ChannelTimeouts::default();
        let mut m = ChannelMonitor::new(&t, [true, false, false, true]);
        assert_eq!(m.state(Channel::Gyro, 0.0), ChannelState::Missing);
        assert!(!m.any_fresh(0.0));
        m.on_sample(Channel::Gyro, 0.0);
        m.on_sample(Channel::Encoder, 0.0);
        assert!(m.poll(0.01).is_empty());
        m.on_sample(Channel::Encoder, 0.04);
        let tr = m.poll(0.06);
        assert_eq!(tr.len(), 1);
        assert_eq!(tr[0].channel, Channel::Gyro);
        assert!(tr[0].stale);
        assert_eq!(m.state(Channel::Gyro, 0.06), ChannelState::Stale);
        assert!(m.any_fresh(0.06));
        m.on_sample(Channel::Gyro, 0.07);
        let tr = m.poll(0.07);
        assert_eq!((tr[0].channel, tr[0].stale), (Channel::Gyro, false));
        // The tangential channel is not configured: samples do not make it fresh.
        m.on_sample(Channel::Tangential, 0.07);
        assert_eq!(m.state(Channel::Tangential, 0.07), ChannelState::Missing);
    }
}
