//! One control cycle's decision, pure: from what the cycle saw (a [`Snapshot`]) and the loop's
//! state ([`State`]: the controller, the supervisor, the arming and the stop) to what it does
//! ([`Decision`]: the drive's goal, the torque or velocity, the quick stops to count, whether
//! the service is done). No IO besides log lines; the control task gathers the snapshot and
//! emits the decision (frames, metrics, status).
//!
//! The rules:
//! - the drive is kept disabled until it has been heard from (heartbeat and TPDO), its
//!   boot-up has ended, no safety trigger holds, and the certified estimates are steady:
//!   [`ARM_WINDOWS`] new windows came in a run of cycles that each saw every check clear and
//!   an estimate at most half `estimate_timeout_s` old. Then the loop is
//!   armed, the profile starts from where the table is and the drive is enabled. After that,
//!   any trigger latches a quick stop. One good cycle is not enough: a host that starts under
//!   load, or an estimator still starting, delivers its first windows late, and arming on an
//!   estimate that is already aging enabled the drive only for the `no_estimate` quick stop to
//!   follow within the timeout (`decide_tests`, `arming_waits_for_steady_estimates`). The
//!   timeout is never loosened: the hold-off only delays the start.
//! - the wait is bounded: the loop logs what it waits for at its first cycle, and when it is
//!   not armed [`START_TIMEOUT_US`] after it, it logs an error naming what holds and replaces
//!   the profile with the hold profile, so that the table never starts a profile by itself
//!   long after it was launched (when a link comes back, say); the drive is then enabled to
//!   hold at rest once every check is clear, and a new `POST /profile` moves it.
//! - an operator's quick stop latches at once; a latched quick stop stays until the operator's
//!   reset, taken only when no trigger holds and the table is at rest (the refusal names what
//!   holds), after which the hold profile runs; a profile posted while one is latched is
//!   refused; a (controlled) stop request runs the hold profile.
//! - stopping is final: from shutdown on, no request starts motion (a profile or a reset is
//!   refused), and the loop does not arm.
//! - at shutdown the controller ramps to rate 0 under the acceleration limit; the drive is
//!   disabled once the table has been stopped for 0.2 s, when the stop timed out, or when there
//!   is nothing to stop. A trigger during the stop hands it to the drive's quick stop. The
//!   service is done once the drive says it is disabled, or 1 s after asking it to.

use std::sync::Arc;

use ratebench_canopen::NodeId;
use ratebench_canopen::cia402::{DriveFeedback, DriveState, Goal};
use ratebench_canopen::nmt::NmtState;
use ratebench_core::angle::wrap_pi;
use ratebench_core::config::SystematicTable;
use ratebench_core::profile::Profile;
use ratebench_estimator::Fused;

use super::shared::{Answer, ControlRequest, DriveError, ProfileDoc, Refusal};
use crate::controller::{Command, Controller};
use crate::safety::{QuickStopReason, SafetyInputs, Supervisor, Verdict};
use crate::samples::{Sample, seconds};

/// How long the table must stay below the stopped rate before the drive is disabled, µs.
const STOPPED_FOR_US: u64 = 200_000;
/// How long the drive may take to report itself disabled at shutdown, µs (a vanished drive
/// never will).
const DISABLE_GRACE_US: u64 = 1_000_000;
/// How long `POST /reset` sends the fault reset for a drive in fault to leave it, µs (a
/// drive leaves fault within a few SYNC periods once its cause is gone).
pub(crate) const FAULT_RESET_TIMEOUT_US: u64 = 1_000_000;

/// How many new certified windows, in a run of cycles with every check clear and the estimate
/// at most half `estimate_timeout_s` old, the loop waits for before it arms.
pub(crate) const ARM_WINDOWS: u32 = 5;

/// How long the loop waits, from its first cycle, to be armed before it withdraws the profile
/// it was to start (see the module's rules), µs.
pub(crate) const START_TIMEOUT_US: u64 = 30_000_000;

/// What one cycle saw.
#[derive(Debug, Clone, Default)]
pub(crate) struct Snapshot {
    /// Now, µs since the run's epoch.
    pub(crate) now_us: u64,
    /// Whether at least one configured channel is fresh.
    pub(crate) any_fresh: bool,
    /// The encoder's newest reading, when fresh.
    pub(crate) encoder: Option<Sample>,
    /// The fused rate in force.
    pub(crate) fused: Option<Fused>,
    /// Its age from the end of its window, s (infinite before the first).
    pub(crate) estimate_age_s: f64,
    /// Its window, s.
    pub(crate) window: Option<(f64, f64)>,
    /// The newest receipt in that window, µs.
    pub(crate) newest_frame_us: Option<u64>,
    /// Counts the published windows.
    pub(crate) seq: u64,
    /// Newer windows than `fused`'s were passed over: their uncertainty is above the bound.
    pub(crate) uncertain_newer: bool,
    /// The fresh rate in force (`super::fresh`): what the controller acts on when present.
    pub(crate) fresh: Option<super::fresh::FreshRate>,
    /// Without a fresh rate, the control window in force (`super::control_window`): what the
    /// controller acts on when present, instead of the certified window.
    pub(crate) control: Option<super::control_window::ControlRate>,
    /// The drive's latest TPDO.
    pub(crate) feedback: Option<DriveFeedback>,
    /// The drive's state from its statusword.
    pub(crate) drive_state: Option<DriveState>,
    /// The bus's NMT state: operational only when the drive and every other node heard from
    /// are (`None` before the drive's first heartbeat).
    pub(crate) nmt: Option<NmtState>,
    /// The NMT state of the drive's own last heartbeat (`None` before the first).
    pub(crate) drive_nmt: Option<NmtState>,
    /// The drive's heartbeat has timed out (or never came).
    pub(crate) heartbeat_lost: bool,
    /// The drive was heard from, then its heartbeat timed out and no TPDO came for half the
    /// heartbeat timeout: its state is unknown (`drive_state` is `None`), and at shutdown it cannot be
    /// confirmed disabled.
    pub(crate) drive_lost: bool,
    /// The time since the drive's last heartbeat, s.
    pub(crate) heartbeat_age_s: Option<f64>,
    /// An EMCY with a non-zero error code arrived since the last cycle from a bench node or
    /// an unknown node (not the DUT's: `super::can`).
    pub(crate) emcy: bool,
    /// The drive's last error (its last EMCY with a non-zero code).
    pub(crate) drive_error: Option<DriveError>,
    /// The HTTP API's requests since the last cycle, in order.
    pub(crate) requests: Vec<ControlRequest>,
    /// Shutdown was requested.
    pub(crate) shutting_down: bool,
    /// A configured node's boot-up has not ended ready (waiting, configuring or failed): the
    /// drive is kept disabled.
    pub(crate) boot_pending: bool,
}

/// The control loop's state across cycles.
pub(crate) struct State {
    pub(crate) controller: Controller,
    pub(crate) supervisor: Supervisor,
    /// Whether there is a drive (a CAN bus); without one the loop runs the controller alone.
    pub(crate) has_drive: bool,
    /// Every trigger was clear once, with the drive heard from: the drive may be enabled.
    pub(crate) armed: bool,
    /// When shutdown began, µs.
    pub(crate) shutdown_since: Option<u64>,
    stopped_since: Option<u64>,
    disabled_since: Option<u64>,
    stop_timeout_us: u64,
    stop_timeout_s: f64,
    /// The encoder's systematic error table, removed from its readings for the angle.
    encoder_systematic: Option<SystematicTable>,
    /// Whether an encoder reading has set the controller's angle (the first one sets the turn).
    angle_seen: bool,
    /// The hold profile, serialised once.
    hold: Arc<ProfileDoc>,
    /// Since when the fault reset of `POST /reset` is sent, µs.
    pub(crate) fault_reset_since: Option<u64>,
    /// How many new windows the estimates must be steady for before the loop arms
    /// ([`ARM_WINDOWS`]).
    pub(crate) arm_windows: u32,
    /// The windows seen in the current run of cycles, before arming, in which every check was
    /// clear and the estimate at most half `estimate_timeout_s` old, and the last one's `seq`.
    steady: (u32, Option<u64>),
    /// The first cycle's time, µs (the start of the bounded wait to arm).
    first_cycle_us: Option<u64>,
    /// The wait to arm was logged.
    wait_logged: bool,
    /// The wait to arm passed [`START_TIMEOUT_US`]: the profile was withdrawn.
    start_timed_out: bool,
}

/// What one cycle does.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Decision {
    /// The drive's goal.
    pub(crate) goal: Goal,
    /// The torque to command, N·m (0 unless enabled).
    pub(crate) torque_nm: f64,
    /// The velocity to command, rad/s (0 unless enabled).
    pub(crate) velocity_rad_s: f64,
    /// Send the drive's frames now, not at the next SYNC (a quick stop was just latched).
    pub(crate) urgent: bool,
    /// The quick stops latched in this cycle, to count.
    pub(crate) new_quick_stops: Vec<QuickStopReason>,
    /// The controller's output.
    pub(crate) command: Command,
    /// What the controller acted on: an index into [`crate::metrics::RATE_SOURCES`] (the
    /// fresh rate, the control window, the certified window estimate, none).
    pub(crate) rate_source: usize,
    /// The profile now run, when a request changed it.
    pub(crate) profile: Option<Arc<ProfileDoc>>,
    /// The answer to each of the snapshot's requests, in order; `None` for a `Reset` that
    /// sent the fault reset: answered in [`Decision::reset_done`] once the drive is out of
    /// fault, or stays in it.
    pub(crate) answers: Vec<Option<Answer>>,
    /// The answer to the `Reset`s waiting for the fault reset, when it ended this cycle.
    pub(crate) reset_done: Option<Answer>,
    /// `Some(drive_disabled)` when the service is done.
    pub(crate) done: Option<bool>,
}

impl State {
    /// The state before the first cycle.
    pub(crate) fn new(
        controller: Controller,
        supervisor: Supervisor,
        has_drive: bool,
        stop_timeout_s: f64,
        encoder_systematic: Option<SystematicTable>,
    ) -> State {
        State {
            controller,
            supervisor,
            has_drive,
            armed: false,
            shutdown_since: None,
            stopped_since: None,
            disabled_since: None,
            stop_timeout_us: (stop_timeout_s * 1e6).round() as u64,
            stop_timeout_s,
            encoder_systematic,
            angle_seen: false,
            hold: Arc::new(ProfileDoc::new(Profile::hold())),
            fault_reset_since: None,
            arm_windows: ARM_WINDOWS,
            steady: (0, None),
            first_cycle_us: None,
            wait_logged: false,
            start_timed_out: false,
        }
    }

    /// Takes the HTTP API's requests in order, answering each in `d.answers`; `true` when
    /// one latched a quick stop.
    ///
    /// Stopping is final: from shutdown on, and while a quick stop is latched, no request can
    /// start motion (a profile is refused, a controlled stop changes nothing during shutdown).
    /// Only `Reset` clears a latched quick stop, and only when no trigger holds and the table
    /// is at rest; the refusal names what still holds.
    fn take_requests(&mut self, s: &Snapshot, inputs: &SafetyInputs, d: &mut Seen) -> bool {
        let t = seconds(s.now_us);
        let stopping = s.shutting_down || self.shutdown_since.is_some();
        let rate = s.fused.map(|f| f.omega);
        let mut urgent = false;
        for r in &s.requests {
            let answer = match r {
                ControlRequest::Profile(_) if stopping => Err(Refusal::Stopping),
                ControlRequest::Profile(_) if inputs.drive_fault => {
                    Err(Refusal::DriveFault(s.drive_error))
                }
                ControlRequest::Profile(p) => match self.supervisor.latched() {
                    Some(latched) => Err(Refusal::Latched(latched)),
                    None => {
                        self.controller.set_profile(p.profile.clone(), t);
                        d.profile = Some(p.clone());
                        Ok(())
                    }
                },
                ControlRequest::Stop { quick: true } => {
                    if let Verdict::QuickStop { new: true, .. } =
                        self.supervisor.latch(QuickStopReason::Operator)
                    {
                        d.new_quick_stops.push(QuickStopReason::Operator);
                        urgent = true;
                    }
                    Ok(())
                }
                // Already ramping to rest under the acceleration limit.
                ControlRequest::Stop { quick: false } if stopping => Ok(()),
                ControlRequest::Stop { quick: false } => {
                    self.hold(t, d);
                    Ok(())
                }
                ControlRequest::Reset if stopping => Err(Refusal::Stopping),
                ControlRequest::Reset if inputs.drive_fault => {
                    match self.fault_reset(s, inputs, rate) {
                        Some(answer) => answer,
                        None => {
                            d.answers.push(None);
                            continue;
                        }
                    }
                }
                ControlRequest::Reset => self.reset(inputs, rate, t, d),
            };
            if let Err(e) = &answer {
                tracing::warn!("request refused: {e}");
            }
            d.answers.push(Some(answer));
        }
        urgent
    }

    /// `POST /reset` with the drive in fault: refused while the table moves; else the fault
    /// reset is sent (controlword bit 7, rising edges: the drive's goal is "disabled" while it
    /// is, so the drive is never enabled by it) and the answer waits for its end (`None`).
    fn fault_reset(
        &mut self,
        s: &Snapshot,
        inputs: &SafetyInputs,
        rate: Option<f64>,
    ) -> Option<Answer> {
        let latched = self
            .supervisor
            .latched()
            .unwrap_or(QuickStopReason::DriveFault);
        if !self.controller.at_rest(rate) {
            return Some(Err(Refusal::Holding {
                latched,
                holding: self.supervisor.triggers(inputs),
                rate_rad_s: rate,
            }));
        }
        if self.fault_reset_since.is_none() {
            let error = s.drive_error.map_or_else(
                || "no EMCY received, 0x603F not read".into(),
                |e| e.to_string(),
            );
            tracing::info!(error, "POST /reset: sending the drive's fault reset");
            self.fault_reset_since = Some(s.now_us);
        }
        None
    }

    /// The fault reset under way: once the drive has left fault, the latch is cleared as by
    /// a reset (or the answer names what still holds); after [`FAULT_RESET_TIMEOUT_US`] in
    /// fault, the answer says it stays.
    fn fault_reset_progress(&mut self, s: &Snapshot, inputs: &SafetyInputs, d: &mut Seen) {
        let Some(since) = self.fault_reset_since else {
            return;
        };
        let waited = s.now_us.saturating_sub(since);
        let answer = if s.shutting_down {
            Err(Refusal::Stopping)
        } else if !inputs.drive_fault {
            tracing::info!(
                waited_s = seconds(waited),
                "the drive left fault after the fault reset"
            );
            let rate = s.fused.map(|f| f.omega);
            self.reset(inputs, rate, seconds(s.now_us), d)
        } else if waited > FAULT_RESET_TIMEOUT_US {
            Err(Refusal::FaultStays {
                waited_s: seconds(waited),
                error: s.drive_error,
            })
        } else {
            return;
        };
        if let Err(e) = &answer {
            tracing::warn!("POST /reset refused: {e}");
        }
        self.fault_reset_since = None;
        d.reset_done = Some(answer);
    }

    /// The operator's reset: releases a latched quick stop when no trigger holds and the
    /// table is at rest; the hold profile then runs (nothing starts by itself).
    fn reset(&mut self, inputs: &SafetyInputs, rate: Option<f64>, t: f64, d: &mut Seen) -> Answer {
        let Some(latched) = self.supervisor.latched() else {
            return Ok(());
        };
        let at_rest = self.controller.at_rest(rate);
        let holding = self.supervisor.triggers(inputs);
        if !holding.is_empty() || !at_rest {
            return Err(Refusal::Holding {
                latched,
                holding,
                rate_rad_s: rate.filter(|_| !at_rest),
            });
        }
        if let Err(holding) = self.supervisor.release(inputs) {
            return Err(Refusal::Holding {
                latched,
                holding,
                rate_rad_s: None,
            });
        }
        tracing::info!(
            reason = latched.label(),
            "quick stop cleared by the operator"
        );
        self.controller.reset(rate);
        self.hold(t, d);
        Ok(())
    }

    /// Runs the hold profile from `t`.
    fn hold(&mut self, t: f64, d: &mut Seen) {
        self.controller.set_profile(self.hold.profile.clone(), t);
        d.profile = Some(self.hold.clone());
    }

    /// Arms the loop once the drive has been heard from, no trigger holds and the estimates
    /// are steady (see the module's rules), then asks the supervisor; `(quick stop in force,
    /// newly latched)`.
    fn supervise(&mut self, s: &Snapshot, inputs: &SafetyInputs, d: &mut Seen) -> (bool, bool) {
        let drive_heard =
            !self.has_drive || (s.heartbeat_age_s.is_some() && s.drive_state.is_some());
        let first = *self.first_cycle_us.get_or_insert(s.now_us);
        let verdict = if self.armed {
            self.supervisor.check(inputs)
        } else if self.steady(
            s,
            drive_heard
                && !s.boot_pending
                && !s.shutting_down
                && self.shutdown_since.is_none()
                && self.supervisor.trigger(inputs).is_none(),
        ) {
            self.armed = true;
            tracing::info!(
                waited_s = seconds(s.now_us.saturating_sub(first)),
                "every safety check clear and the estimates steady: enabling the drive"
            );
            // The profile starts now, from where the table is (its angle for a move-to), not
            // from the service's start: bring-up took time, and the angle was not known then.
            let profile = self.controller.runner().profile().clone();
            self.controller.set_profile(profile, seconds(s.now_us));
            Verdict::Run
        } else {
            self.wait_to_arm(s, inputs, drive_heard, first, d);
            Verdict::Run
        };
        match verdict {
            Verdict::QuickStop { reason, new } => {
                if new {
                    d.new_quick_stops.push(reason);
                    tracing::error!(reason = reason.label(), ?inputs, "QUICK STOP");
                }
                (true, new)
            }
            Verdict::Run => (false, false),
        }
    }

    /// Whether the loop may arm now: `arm_windows` windows seen in a run of cycles with every
    /// check `clear` and the estimate at most half `estimate_timeout_s` old.
    fn steady(&mut self, s: &Snapshot, clear: bool) -> bool {
        let half = self.supervisor.estimate_timeout_s() / 2.0;
        // A NaN age is not fresh.
        let fresh = s.estimate_age_s <= half;
        if !clear || !fresh {
            self.steady = (0, None);
            return false;
        }
        if self.steady.1 != Some(s.seq) {
            self.steady = (self.steady.0 + 1, Some(s.seq));
        }
        self.steady.0 >= self.arm_windows
    }

    /// Not armed yet: logs the wait at the first cycle, and once it has lasted
    /// [`START_TIMEOUT_US`] from `first`, logs what holds and withdraws the profile.
    fn wait_to_arm(
        &mut self,
        s: &Snapshot,
        inputs: &SafetyInputs,
        drive_heard: bool,
        first: u64,
        d: &mut Seen,
    ) {
        if s.shutting_down || self.shutdown_since.is_some() {
            return;
        }
        if !self.wait_logged {
            self.wait_logged = true;
            tracing::info!(
                steady_windows = self.arm_windows,
                timeout_s = seconds(START_TIMEOUT_US),
                "the drive stays disabled until it is heard from, its boot-up has ended, every \
                 safety check is clear and the certified estimates are steady"
            );
        }
        if self.start_timed_out || s.now_us.saturating_sub(first) < START_TIMEOUT_US {
            return;
        }
        self.start_timed_out = true;
        tracing::error!(
            waited_s = seconds(s.now_us.saturating_sub(first)),
            holding = self.not_ready(s, inputs, drive_heard),
            "NOT STARTED: the drive was not enabled in time; the profile is withdrawn (hold): \
             the table will only hold at rest once the checks clear, POST /profile to move it"
        );
        self.hold(seconds(s.now_us), d);
    }

    /// What keeps the loop from arming, for the log.
    fn not_ready(&self, s: &Snapshot, inputs: &SafetyInputs, drive_heard: bool) -> String {
        let mut why: Vec<String> = self
            .supervisor
            .triggers(inputs)
            .iter()
            .map(|r| r.label().to_string())
            .collect();
        if !drive_heard {
            why.push("the drive not heard from (heartbeat and TPDO)".into());
        }
        if s.boot_pending {
            why.push("a node's boot-up has not ended ready".into());
        }
        if why.is_empty() {
            why.push(format!(
                "the certified estimates not steady (the last {:.3} s old; {} windows at most \
                 {:.3} s old needed)",
                s.estimate_age_s,
                self.arm_windows,
                self.supervisor.estimate_timeout_s() / 2.0,
            ));
        }
        why.join(", ")
    }

    /// Sets the controller's angle from the encoder's newest reading `e` (systematic error
    /// removed), brought from its time to `now_us` by the fused rate. The first reading is
    /// taken as it is, in `[0, 2π)`: the move-to angles are the encoder's, turn 0 the one the
    /// table started in. Later ones are unwrapped to the turn nearest the controller's own
    /// angle (the last reading carried forward by the fused rate), which holds while the
    /// rate's error over a gap in the readings stays under half a turn.
    fn observe_angle(&mut self, e: Sample, now_us: u64, rate: Option<f64>) {
        let raw = e.value
            - self
                .encoder_systematic
                .as_ref()
                .map_or(0.0, |t| t.error_at(e.value));
        let ahead = rate.unwrap_or(0.0) * seconds(now_us.saturating_sub(e.t_us));
        let then = if self.angle_seen {
            let predicted = self.controller.angle() - ahead;
            predicted + wrap_pi(raw - predicted)
        } else {
            raw
        };
        self.angle_seen = true;
        self.controller.set_angle(then + ahead);
    }

    /// The drive's goal: disabled until armed, quick stop while one is latched, else enabled;
    /// during shutdown, disabled once the stop is over.
    fn goal(&mut self, s: &Snapshot, quick: bool, rate: Option<f64>) -> Goal {
        let now_us = s.now_us;
        let Some(since) = self.shutdown_since else {
            return if quick && self.fault_reset_since.is_some() {
                // The drive is in fault (no torque): disabled is the goal that sends the
                // fault reset, and it leaves fault to switch on disabled, not to operation.
                Goal::Disabled
            } else if quick {
                Goal::QuickStop
            } else if !self.armed {
                Goal::Disabled
            } else {
                Goal::OperationEnabled
            };
        };
        // Stopped: below the stopped rate for 0.2 s on end (not a zero crossing).
        if self.controller.stop_complete(rate) {
            self.stopped_since.get_or_insert(now_us);
        } else {
            self.stopped_since = None;
        }
        let stopped = self
            .stopped_since
            .is_some_and(|s| now_us.saturating_sub(s) >= STOPPED_FOR_US);
        let timed_out = now_us.saturating_sub(since) > self.stop_timeout_us;
        // The drive is disabled only once the table is stopped, or when the stop timed out,
        // or when there is nothing to stop (never enabled, or no longer in operation).
        let running = self.armed
            && matches!(
                s.drive_state,
                Some(DriveState::OperationEnabled | DriveState::QuickStopActive)
            );
        let done = stopped || timed_out || !running;
        if done && timed_out && !stopped && running {
            tracing::error!(
                stop_timeout_s = self.stop_timeout_s,
                rate_rad_s = ?rate,
                quick_stop = quick,
                "CONTROLLED STOP TIMED OUT: the table is not stopped; disabling the drive anyway (it may coast)"
            );
        }
        if done {
            Goal::Disabled
        } else if quick {
            // A trigger during the stop (no estimate, a fault, ...): the drive's quick stop
            // brings the table down, and the drive is disabled once it is stopped or the
            // stop timed out; never disabled while it runs (that would let it coast).
            Goal::QuickStop
        } else {
            Goal::OperationEnabled
        }
    }

    /// `Some(drive_disabled)` once shutdown has disabled the drive, or given it 1 s to say so.
    fn done(&mut self, s: &Snapshot, goal: Goal) -> Option<bool> {
        if self.shutdown_since.is_none() || goal != Goal::Disabled {
            return None;
        }
        // A lost drive is not confirmed disabled, whatever it last said.
        let disabled = !self.has_drive
            || (!s.drive_lost
                && matches!(
                    s.drive_state,
                    Some(DriveState::SwitchOnDisabled | DriveState::ReadyToSwitchOn) | None
                ));
        let since = *self.disabled_since.get_or_insert(s.now_us);
        (disabled || s.now_us.saturating_sub(since) > DISABLE_GRACE_US).then_some(disabled)
    }
}

/// The safety supervisor's inputs in `s`.
fn safety_inputs(s: &Snapshot, has_drive: bool) -> SafetyInputs {
    SafetyInputs {
        fused: s.fused,
        estimate_age_s: s.estimate_age_s,
        any_channel_fresh: s.any_fresh,
        uncertain_newer: s.uncertain_newer,
        drive_fault: has_drive
            && matches!(
                s.drive_state,
                Some(DriveState::Fault | DriveState::FaultReactionActive)
            ),
        emcy: s.emcy,
        heartbeat_lost: s.heartbeat_lost,
        drive_lost: has_drive && s.drive_lost,
        // A drive that left operational (or never got there) takes no PDO: like a drive whose
        // boot-up has not ended, it cannot be enabled, and once armed it is a quick stop.
        drive_not_operational: has_drive
            && !s.drive_lost
            && s.drive_nmt.is_some_and(|n| n != NmtState::Operational),
    }
}

/// One cycle's decision (see the module's rules).
pub(crate) fn decide(s: &Snapshot, st: &mut State) -> Decision {
    let inputs = safety_inputs(s, st.has_drive);
    let mut seen = Seen::default();
    let urgent_request = st.take_requests(s, &inputs, &mut seen);
    st.fault_reset_progress(s, &inputs, &mut seen);
    let (quick, urgent_verdict) = st.supervise(s, &inputs, &mut seen);
    if s.shutting_down && st.shutdown_since.is_none() {
        st.shutdown_since = Some(s.now_us);
        st.controller.begin_stop();
    }
    let rate = s.fused.map(|f| f.omega);
    // The controller acts on the fresh rate when one is in force, matched to the reference
    // at its newest sample's stamp (`fresh::matched_window`); the certified window estimate
    // stays what the supervisor and the stop use. Without it, the control window (cut at
    // now, not `window_lag_s` before) when one is in force.
    let (control_rate, control_window, rate_source) = match (s.fresh, s.control) {
        (Some(f), _) => (Some(f.omega), Some(super::fresh::matched_window(&f)), 0),
        (None, Some(c)) => (Some(c.omega), Some(c.window), 1),
        (None, None) => (rate, s.window, if rate.is_some() { 2 } else { 3 }),
    };
    if let Some(e) = s.encoder {
        st.observe_angle(e, s.now_us, control_rate);
    }
    st.controller.set_fresh_feedback(s.fresh.is_some());
    let command = st
        .controller
        .step_measured(seconds(s.now_us), control_rate, control_window);
    let goal = st.goal(s, quick, rate);
    let enabled = s.drive_state == Some(DriveState::OperationEnabled) || !st.has_drive;
    let (torque_nm, velocity_rad_s) = if goal == Goal::OperationEnabled && enabled {
        (command.torque_nm, command.velocity_rad_s)
    } else {
        st.controller.reset(rate);
        (0.0, 0.0)
    };
    Decision {
        goal,
        torque_nm,
        velocity_rad_s,
        urgent: urgent_request || urgent_verdict,
        new_quick_stops: seen.new_quick_stops,
        command,
        rate_source,
        profile: seen.profile,
        answers: seen.answers,
        reset_done: seen.reset_done,
        done: st.done(s, goal),
    }
}

/// What the requests and the supervisor changed in a cycle, for its [`Decision`].
#[derive(Default)]
struct Seen {
    new_quick_stops: Vec<QuickStopReason>,
    profile: Option<Arc<ProfileDoc>>,
    answers: Vec<Option<Answer>>,
    reset_done: Option<Answer>,
}

/// The NMT state of the bus from each node's: operational only when the drive and every other
/// node heard from are; `None` before the drive's first heartbeat.
pub(crate) fn bus_nmt(
    nmt: &std::collections::BTreeMap<u8, NmtState>,
    drive: NodeId,
) -> Option<NmtState> {
    nmt.get(&drive.get()).map(|_| {
        nmt.values()
            .copied()
            .find(|s| *s != NmtState::Operational)
            .unwrap_or(NmtState::Operational)
    })
}
