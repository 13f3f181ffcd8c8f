//! The safety supervisor: pure, time passed in.
//!
//! [`Supervisor::check`] runs once per control cycle, before the command is built. When any
//! trigger holds it latches a quick stop, and the cycle that saw the trigger already sends
//! controlword 0x02: a condition that appears between two cycles is acted on at the next one,
//! so the quick stop goes out within 2 control cycles of it. The triggers, in the order they
//! are reported when several hold at once:
//! EMCY (it says more than the statusword; from a bench node, or from a node nobody configured:
//! a device under test's EMCY is recorded, not a trigger, see `runtime::can`), drive fault,
//! drive lost (heartbeat and TPDOs), drive heartbeat lost, no fused estimate (none yet, the
//! last one older than `estimate_timeout_s`, or no channel fresh), uncertainty above the
//! bound, rate above the trip limit.
//!
//! A window whose fused uncertainty is above the bound is not acted on: the control loop keeps
//! the last window within it ([`Supervisor::certain`]), whose age then grows. One starved
//! window (a host that stalled the service for a few milliseconds, a window left with one
//! encoder reading) is thus ridden through, and a quick stop with reason `uncertainty` comes
//! once no window within the bound has ended for `estimate_timeout_s`.
//!
//! A latched quick stop stays until [`Supervisor::release`] (the operator's `POST /reset`,
//! taken only while no trigger holds; the refusal names the triggers that still hold).
//!
//! Channel timeouts are applied where the windows are built ([`crate::samples::SampleStore`]):
//! a channel with no sample for its timeout is stale, left out of the fusion (the rest are
//! fused), counted and logged, and used again from its next sample.

use ratebench_estimator::Fused;

use crate::config::ControlConfig;

/// Why a quick stop was commanded (label of `ratebench_quick_stops_total{reason}`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum QuickStopReason {
    /// The drive reports a fault (statusword).
    DriveFault,
    /// A bench node (the drive, the encoder, the accelerometer), or a node that is neither
    /// the bench's nor the device under test's, sent an emergency message with a non-zero
    /// code (the DUT's EMCYs are recorded, never a quick stop).
    Emcy,
    /// Nothing came from the drive: its heartbeat timed out and no TPDO came for half the
    /// heartbeat timeout; the drive or its bus is gone.
    DriveLost,
    /// The drive's heartbeat stopped.
    HeartbeatLost,
    /// The drive's heartbeat says it is not operational (pre-operational, stopped, boot-up):
    /// it does not take the PDOs, so the loop cannot command it.
    DriveNotOperational,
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
    pub const ALL: [QuickStopReason; 9] = [
        QuickStopReason::DriveFault,
        QuickStopReason::Emcy,
        QuickStopReason::DriveLost,
        QuickStopReason::HeartbeatLost,
        QuickStopReason::DriveNotOperational,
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
            QuickStopReason::DriveLost => "drive_lost",
            QuickStopReason::HeartbeatLost => "heartbeat_lost",
            QuickStopReason::DriveNotOperational => "drive_not_operational",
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
    /// Whether newer windows than `fused` came with an uncertainty above the bound (and were
    /// passed over): a `fused` too old (or none acted on yet) is then reported as
    /// `uncertainty`, not `no_estimate`; stale channels or a non-finite rate stay
    /// `no_estimate`.
    pub uncertain_newer: bool,
    /// The drive's statusword says fault or fault reaction.
    pub drive_fault: bool,
    /// An EMCY with a non-zero error code arrived since the last cycle from a bench node or
    /// an unknown node (the CAN reader keeps the DUT's out: `runtime::can`).
    pub emcy: bool,
    /// The drive's heartbeat is lost.
    pub heartbeat_lost: bool,
    /// The drive's heartbeat timed out and no TPDO came for half the heartbeat timeout.
    pub drive_lost: bool,
    /// The drive's last heartbeat says it is not operational.
    pub drive_not_operational: bool,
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

    /// `estimate_timeout_s`: how old the estimate in force may be, s.
    pub fn estimate_timeout_s(&self) -> f64 {
        self.estimate_timeout
    }

    /// Whether `fused`'s uncertainty is within the bound, so the loop may act on it.
    pub fn certain(&self, fused: &Fused) -> bool {
        fused.u <= self.max_uncertainty
    }

    /// The first trigger that holds for `inputs`, if any.
    pub fn trigger(&self, inputs: &SafetyInputs) -> Option<QuickStopReason> {
        self.each_trigger(inputs).next()
    }

    /// Every trigger that holds for `inputs`, in the order they are reported.
    pub fn triggers(&self, inputs: &SafetyInputs) -> Vec<QuickStopReason> {
        self.each_trigger(inputs).collect()
    }

    /// The triggers that hold, lazily (no allocation in the control cycle). "No estimate"
    /// hides the uncertainty and trip-rate checks: they need an estimate.
    fn each_trigger<'a>(
        &'a self,
        inputs: &'a SafetyInputs,
    ) -> impl Iterator<Item = QuickStopReason> + 'a {
        use QuickStopReason as R;
        let stale = !inputs.any_channel_fresh;
        let bad_rate = inputs.fused.is_some_and(|f| !f.omega.is_finite());
        let too_old = inputs.fused.is_none()
            || inputs.estimate_age_s.is_nan()
            || inputs.estimate_age_s > self.estimate_timeout;
        let no_estimate = stale || bad_rate || too_old;
        // Windows passed over as too uncertain explain an estimate that aged out (or none
        // acted on yet), not channels gone stale nor a non-finite rate.
        let uncertain_out = inputs.uncertain_newer && too_old && !stale && !bad_rate;
        let fused = inputs.fused.filter(|_| !no_estimate);
        [
            (R::Emcy, inputs.emcy),
            (R::DriveFault, inputs.drive_fault),
            (R::DriveLost, inputs.drive_lost),
            (R::HeartbeatLost, inputs.heartbeat_lost),
            (R::DriveNotOperational, inputs.drive_not_operational),
            (R::NoEstimate, no_estimate && !uncertain_out),
            (
                R::Uncertainty,
                uncertain_out || fused.is_some_and(|f| !self.certain(&f)),
            ),
            (
                R::TripRate,
                fused.is_some_and(|f| f.omega.abs() > self.trip_rate),
            ),
        ]
        .into_iter()
        .filter_map(|(r, holds)| holds.then_some(r))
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

    /// Releases the latch if no trigger holds now; else keeps it and returns the triggers
    /// that still hold.
    pub fn release(&mut self, inputs: &SafetyInputs) -> Result<(), Vec<QuickStopReason>> {
        let holding = self.triggers(inputs);
        if holding.is_empty() {
            self.latched = None;
            Ok(())
        } else {
            Err(holding)
        }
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
        type Case = (fn(&mut SafetyInputs), QuickStopReason);
        let cases: [Case; 11] = [
            (|i| i.drive_fault = true, QuickStopReason::DriveFault),
            (|i| i.emcy = true, QuickStopReason::Emcy),
            (|i| i.heartbeat_lost = true, QuickStopReason::HeartbeatLost),
            (|i| i.drive_lost = true, QuickStopReason::DriveLost),
            (
                |i| i.drive_not_operational = true,
                QuickStopReason::DriveNotOperational,
            ),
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
        // Several at once are all named, in the order of the module's list.
        let s = Supervisor::new(&cfg);
        let mut bad = good();
        bad.emcy = true;
        bad.heartbeat_lost = true;
        bad.fused.as_mut().unwrap().omega = -13.0;
        assert_eq!(
            s.triggers(&bad),
            vec![
                QuickStopReason::Emcy,
                QuickStopReason::HeartbeatLost,
                QuickStopReason::TripRate
            ]
        );
        bad.fused = None;
        assert_eq!(
            s.triggers(&bad),
            vec![
                QuickStopReason::Emcy,
                QuickStopReason::HeartbeatLost,
                QuickStopReason::NoEstimate
            ]
        );
        assert!(s.triggers(&good()).is_empty());
        // Newer windows passed over as too uncertain: a usable one still fresh holds nothing;
        // once it is too old, the reason is the uncertainty, not a missing estimate.
        let mut passed = good();
        passed.uncertain_newer = true;
        assert!(s.triggers(&passed).is_empty());
        passed.estimate_age_s = 1.0;
        assert_eq!(s.triggers(&passed), vec![QuickStopReason::Uncertainty]);
        passed.fused = None;
        assert_eq!(s.triggers(&passed), vec![QuickStopReason::Uncertainty]);
        // Stale channels are no estimate, whatever was passed over before they went stale.
        let mut stale = good();
        stale.uncertain_newer = true;
        stale.any_channel_fresh = false;
        assert_eq!(s.triggers(&stale), vec![QuickStopReason::NoEstimate]);
        stale.estimate_age_s = 1.0;
        assert_eq!(s.triggers(&stale), vec![QuickStopReason::NoEstimate]);
        stale.fused = None;
        assert_eq!(s.triggers(&stale), vec![QuickStopReason::NoEstimate]);
        // So is a non-finite rate in force.
        let mut nan = good();
        nan.uncertain_newer = true;
        nan.fused.as_mut().unwrap().omega = f64::NAN;
        assert_eq!(s.triggers(&nan), vec![QuickStopReason::NoEstimate]);
        assert!(s.certain(&Fused {
            omega: 1.0,
            u: 0.01
        }));
        assert!(!s.certain(&Fused {
            omega: 1.0,
            u: f64::NAN
        }));
        for (make, reason) in cases {
            let mut s = Supervisor::new(&cfg);
            assert_eq!(s.check(&good()), Verdict::Run);
            let mut bad = good();
            make(&mut bad);
            assert_eq!(s.check(&bad), Verdict::QuickStop { reason, new: true });
            // Latched even when the trigger goes away, until cleared.
            assert_eq!(s.check(&good()), Verdict::QuickStop { reason, new: false });
            assert_eq!(s.release(&bad), Err(vec![reason]));
            assert_eq!(s.latched(), Some(reason));
            assert_eq!(s.release(&good()), Ok(()));
            assert_eq!(s.check(&good()), Verdict::Run);
        }
    }
}
