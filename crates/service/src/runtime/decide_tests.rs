//! [`decide`] fed snapshots, cycle by cycle, as `safety.rs` is tested: arming, quick stops,
//! requests and the controlled stop.

use std::collections::BTreeMap;

use ratebench_canopen::NodeId;
use ratebench_canopen::cia402::{DriveState, Goal};
use ratebench_canopen::nmt::NmtState;
use ratebench_core::profile::Profile;
use ratebench_estimator::Fused;

use super::decide::{ARM_WINDOWS, START_TIMEOUT_US, Snapshot, State, bus_nmt, decide};
use super::shared::{ControlRequest, ProfileDoc, Refusal};
use crate::config::{ControlConfig, DriveMode};
use crate::controller::Controller;
use crate::safety::{QuickStopReason, Supervisor};

const PERIOD_US: u64 = 1_000;

/// The answers given in the cycle (a `None`, waiting for a fault reset, fails the test).
fn now(d: &super::decide::Decision) -> Vec<super::shared::Answer> {
    d.answers
        .iter()
        .map(|a| a.clone().expect("an answer now, not after a fault reset"))
        .collect()
}

/// The state as the control loop builds it, with the default configuration.
fn state_as_built(profile: Profile, has_drive: bool) -> State {
    let cfg = ControlConfig::default();
    State::new(
        Controller::new(cfg, DriveMode::Cst, profile, 0.0, 0.0),
        Supervisor::new(&cfg),
        has_drive,
        cfg.stop_timeout_s,
        None,
    )
}

/// [`state_as_built`] arming at the first cycle whose checks are clear (no wait for steady
/// estimates): for the tests of what comes after arming. The wait has its own tests
/// (`arming_waits_for_steady_estimates`, ...).
fn state(profile: Profile, has_drive: bool) -> State {
    let mut st = state_as_built(profile, has_drive);
    st.arm_windows = 0;
    st
}

/// A cycle at `now_us` that sees everything well: a fresh, precise estimate of `rate`, the
/// drive heard from and in operation.
fn good(now_us: u64, rate: f64) -> Snapshot {
    Snapshot {
        now_us,
        any_fresh: true,
        fused: Some(Fused {
            omega: rate,
            u: 1e-4,
        }),
        estimate_age_s: 0.001,
        drive_state: Some(DriveState::OperationEnabled),
        heartbeat_age_s: Some(0.01),
        ..Snapshot::default()
    }
}

/// Runs `decide` on `good(t, rate)` for each cycle in `from_us..to_us`, returning the last
/// decision's goal.
fn run_good(st: &mut State, from_us: u64, to_us: u64, rate: f64) -> Goal {
    let mut goal = Goal::Disabled;
    let mut t = from_us;
    while t < to_us {
        goal = decide(&good(t, rate), st).goal;
        t += PERIOD_US;
    }
    goal
}

#[test]
fn the_drive_stays_disabled_until_heard_from_and_every_trigger_is_clear() {
    let mut st = state(Profile::constant(1.0), true);
    // No heartbeat yet.
    let mut s = good(0, 0.0);
    s.heartbeat_age_s = None;
    let d = decide(&s, &mut st);
    assert_eq!(d.goal, Goal::Disabled);
    assert!(!st.armed);
    assert_eq!((d.torque_nm, d.velocity_rad_s), (0.0, 0.0));
    // Heard from, but no estimate: a trigger holds; no quick stop before arming.
    let mut s = good(PERIOD_US, 0.0);
    s.fused = None;
    let d = decide(&s, &mut st);
    assert_eq!(d.goal, Goal::Disabled);
    assert!(d.new_quick_stops.is_empty() && !d.urgent);
    assert!(!st.armed);
    // Everything clear: armed and enabled; the profile's ramp asks for positive torque.
    let d = decide(&good(2 * PERIOD_US, 0.0), &mut st);
    assert!(st.armed);
    assert_eq!(d.goal, Goal::OperationEnabled);
    let d = decide(&good(3 * PERIOD_US, 0.0), &mut st);
    assert!(d.torque_nm > 0.0, "{d:?}");
    assert_eq!(d.torque_nm, d.command.torque_nm);
    assert_eq!(d.done, None);
}

/// The start-up race: the first estimate came, then the estimator stalls (a host starting
/// under load) while the drive's boot-up ends. Arming on the first clear cycle (the estimate
/// 40 ms old, within the 50 ms timeout) enabled the drive for a `no_estimate` quick stop 11 ms
/// later. The loop now waits for the estimates to be steady ([`ARM_WINDOWS`] new windows, each
/// cycle's estimate at most half the timeout old), never quick-stops before it has armed, and
/// arms once they are.
#[test]
fn arming_waits_for_steady_estimates() {
    let mut st = state_as_built(Profile::constant(1.0), true);
    assert_eq!(st.arm_windows, ARM_WINDOWS);
    // Cut at t = 0, nothing newer until 60 ms; the drive heard from 40 ms on.
    for t in (0..60_000).step_by(PERIOD_US as usize) {
        let mut s = good(t, 0.0);
        s.estimate_age_s = t as f64 * 1e-6;
        if t < 40_000 {
            s.heartbeat_age_s = None;
        }
        let d = decide(&s, &mut st);
        assert!(
            !st.armed,
            "armed at {t} µs on an estimate {} s old",
            s.estimate_age_s
        );
        assert!(
            d.new_quick_stops.is_empty(),
            "{t} µs: {:?}",
            d.new_quick_stops
        );
        assert_eq!(d.goal, Goal::Disabled);
        assert_eq!((d.torque_nm, d.velocity_rad_s), (0.0, 0.0));
    }
    // A window every 10 ms from 60 ms on: armed at the fifth, not before.
    let mut armed_at = None;
    for t in (60_000..200_000).step_by(PERIOD_US as usize) {
        let mut s = good(t, 0.0);
        s.seq = t / 10_000;
        let d = decide(&s, &mut st);
        assert!(
            d.new_quick_stops.is_empty(),
            "{t} µs: {:?}",
            d.new_quick_stops
        );
        if st.armed && armed_at.is_none() {
            armed_at = Some(t);
            assert_eq!(d.goal, Goal::OperationEnabled);
        }
    }
    assert_eq!(armed_at, Some(60_000 + u64::from(ARM_WINDOWS - 1) * 10_000));
    // A stall after arming is still a quick stop at the timeout, as before.
    let mut s = good(200_000, 0.0);
    s.estimate_age_s = 0.051;
    assert_eq!(
        decide(&s, &mut st).new_quick_stops,
        vec![QuickStopReason::NoEstimate]
    );
}

/// Steady means every cycle of the run: one estimate aging past half the timeout, or one
/// trigger, starts the count of windows again.
#[test]
fn the_wait_starts_again_on_an_aging_estimate_or_a_trigger() {
    /// One cycle with window `*seq` (the next), its estimate `age` s old.
    fn step(st: &mut State, seq: &mut u64, age: f64, emcy: bool) {
        *seq += 1;
        let mut s = good(*seq * PERIOD_US, 0.0);
        s.seq = *seq;
        s.estimate_age_s = age;
        s.emcy = emcy;
        assert!(decide(&s, st).new_quick_stops.is_empty());
    }
    let mut st = state_as_built(Profile::hold(), true);
    let mut seq = 0;
    for _ in 1..ARM_WINDOWS {
        step(&mut st, &mut seq, 0.001, false);
    }
    assert!(!st.armed, "one window short");
    // 26 ms old: more than half the 50 ms timeout (not a trigger yet): the count restarts.
    step(&mut st, &mut seq, 0.026, false);
    for _ in 1..ARM_WINDOWS {
        step(&mut st, &mut seq, 0.001, false);
    }
    assert!(!st.armed);
    // So does a trigger.
    step(&mut st, &mut seq, 0.001, true);
    assert!(!st.armed, "an EMCY before arming");
    for _ in 1..ARM_WINDOWS {
        step(&mut st, &mut seq, 0.001, false);
    }
    assert!(!st.armed);
    step(&mut st, &mut seq, 0.001, false);
    assert!(st.armed, "{ARM_WINDOWS} windows steady");
}

/// No certified estimate for [`START_TIMEOUT_US`]: the profile the loop was to start is
/// withdrawn (the hold profile replaces it), so the table does not start it by itself when
/// the estimates come at last; it then only holds at rest.
#[test]
fn a_start_that_never_arms_withdraws_the_profile_after_the_bound() {
    let mut st = state_as_built(Profile::constant(1.0), true);
    let mut t = 0;
    while t < START_TIMEOUT_US {
        let mut s = good(t, 0.0);
        s.fused = None;
        s.estimate_age_s = f64::INFINITY;
        let d = decide(&s, &mut st);
        assert!(d.profile.is_none(), "{t} µs");
        assert!(!st.armed && d.new_quick_stops.is_empty());
        t += 10 * PERIOD_US;
    }
    let mut s = good(t, 0.0);
    s.fused = None;
    let d = decide(&s, &mut st);
    let withdrawn = d
        .profile
        .expect("the hold profile replaces the start-up profile");
    assert_eq!(withdrawn.profile, Profile::hold());
    assert!(!st.armed);
    // Only once.
    s.now_us += PERIOD_US;
    assert!(decide(&s, &mut st).profile.is_none());
    // The estimates come: armed once they are steady, holding at rest (reference 0).
    let from = s.now_us + PERIOD_US;
    for k in 0..200 {
        let mut s = good(from + k * PERIOD_US, 0.0);
        s.seq = k;
        let d = decide(&s, &mut st);
        assert_eq!(d.command.reference_rate, 0.0, "{d:?}");
        assert!(d.new_quick_stops.is_empty());
    }
    assert!(st.armed);
}

#[test]
fn no_torque_while_the_drive_is_not_yet_in_operation() {
    let mut st = state(Profile::constant(1.0), true);
    let mut s = good(0, 0.0);
    s.drive_state = Some(DriveState::SwitchedOn);
    decide(&s, &mut st);
    s.now_us = PERIOD_US;
    let d = decide(&s, &mut st);
    assert!(st.armed);
    assert_eq!(d.goal, Goal::OperationEnabled);
    assert_eq!(d.torque_nm, 0.0);
    assert!(d.command.torque_nm != 0.0, "{d:?}");
}

#[test]
fn a_trigger_after_arming_latches_one_quick_stop() {
    let mut st = state(Profile::hold(), true);
    assert_eq!(
        run_good(&mut st, 0, 10 * PERIOD_US, 0.0),
        Goal::OperationEnabled
    );
    let mut s = good(10 * PERIOD_US, 0.0);
    s.heartbeat_lost = true;
    let d = decide(&s, &mut st);
    assert_eq!(d.goal, Goal::QuickStop);
    assert!(d.urgent);
    assert_eq!(d.new_quick_stops, vec![QuickStopReason::HeartbeatLost]);
    assert_eq!((d.torque_nm, d.velocity_rad_s), (0.0, 0.0));
    // Latched: still a quick stop once the trigger clears, but not a new one.
    let d = decide(&good(11 * PERIOD_US, 0.0), &mut st);
    assert_eq!(d.goal, Goal::QuickStop);
    assert!(!d.urgent && d.new_quick_stops.is_empty());
    assert_eq!(
        st.supervisor.latched(),
        Some(QuickStopReason::HeartbeatLost)
    );
}

#[test]
fn a_drive_fault_is_a_trigger_only_with_a_drive() {
    let mut st = state(Profile::hold(), true);
    run_good(&mut st, 0, 5 * PERIOD_US, 0.0);
    let mut s = good(5 * PERIOD_US, 0.0);
    s.drive_state = Some(DriveState::Fault);
    assert_eq!(
        decide(&s, &mut st).new_quick_stops,
        vec![QuickStopReason::DriveFault]
    );
}

#[test]
fn an_operator_quick_stop_latches_until_a_reset_and_a_profile_is_refused_meanwhile() {
    let mut st = state(Profile::hold(), true);
    run_good(&mut st, 0, 5 * PERIOD_US, 0.0);
    let mut s = good(5 * PERIOD_US, 0.0);
    s.requests = vec![ControlRequest::Stop { quick: true }];
    let d = decide(&s, &mut st);
    assert_eq!(d.goal, Goal::QuickStop);
    assert!(d.urgent);
    assert_eq!(d.new_quick_stops, vec![QuickStopReason::Operator]);
    assert_eq!(now(&d), vec![Ok(())]);
    // A second one changes nothing.
    s.now_us += PERIOD_US;
    let d = decide(&s, &mut st);
    assert!(!d.urgent && d.new_quick_stops.is_empty());
    // A new profile, no trigger holding: refused, the latch stays, nothing runs.
    let mut s = good(7 * PERIOD_US, 0.0);
    s.requests = vec![ProfileDoc::request(Profile::constant(0.5))];
    let d = decide(&s, &mut st);
    assert_eq!(
        now(&d),
        vec![Err(Refusal::Latched(QuickStopReason::Operator))]
    );
    assert_eq!(d.goal, Goal::QuickStop);
    assert_eq!(d.profile, None);
    assert_eq!(st.supervisor.latched(), Some(QuickStopReason::Operator));
    // The reset clears it and holds; then a profile runs.
    let mut s = good(8 * PERIOD_US, 0.0);
    s.requests = vec![ControlRequest::Reset];
    let d = decide(&s, &mut st);
    assert_eq!(now(&d), vec![Ok(())]);
    assert_eq!(st.supervisor.latched(), None);
    assert_eq!(d.profile.map(|p| p.profile.clone()), Some(Profile::hold()));
    assert_eq!(d.goal, Goal::OperationEnabled);
    let mut s = good(9 * PERIOD_US, 0.0);
    s.requests = vec![ProfileDoc::request(Profile::constant(0.5))];
    let d = decide(&s, &mut st);
    assert_eq!(now(&d), vec![Ok(())]);
    assert_eq!(
        d.profile.map(|p| p.profile.clone()),
        Some(Profile::constant(0.5))
    );
}

#[test]
fn a_reset_is_refused_naming_the_triggers_that_hold_and_a_moving_table() {
    let mut st = state(Profile::hold(), true);
    run_good(&mut st, 0, 5 * PERIOD_US, 0.0);
    let mut s = good(5 * PERIOD_US, 0.0);
    s.emcy = true;
    assert_eq!(
        decide(&s, &mut st).new_quick_stops,
        vec![QuickStopReason::Emcy]
    );
    s.now_us += PERIOD_US;
    s.emcy = false;
    s.heartbeat_lost = true;
    s.requests = vec![ControlRequest::Reset];
    let d = decide(&s, &mut st);
    let refused = Refusal::Holding {
        latched: QuickStopReason::Emcy,
        holding: vec![QuickStopReason::HeartbeatLost],
        rate_rad_s: None,
    };
    assert_eq!(now(&d), vec![Err(refused.clone())]);
    let text = refused.to_string();
    assert!(
        text.contains("emcy") && text.contains("heartbeat_lost"),
        "{text}"
    );
    assert_eq!(d.goal, Goal::QuickStop);
    assert_eq!(st.supervisor.latched(), Some(QuickStopReason::Emcy));
    // Every trigger gone, but the table still turning: refused, naming the rate.
    let mut s = good(7 * PERIOD_US, 0.5);
    s.requests = vec![ControlRequest::Reset];
    let d = decide(&s, &mut st);
    assert_eq!(
        now(&d),
        vec![Err(Refusal::Holding {
            latched: QuickStopReason::Emcy,
            holding: vec![],
            rate_rad_s: Some(0.5),
        })]
    );
    assert_eq!(st.supervisor.latched(), Some(QuickStopReason::Emcy));
}

#[test]
fn from_shutdown_on_nothing_starts_motion() {
    let mut st = state(Profile::constant(1.0), true);
    run_good(&mut st, 0, 5 * PERIOD_US, 1.0);
    let mut s = good(5 * PERIOD_US, 1.0);
    s.shutting_down = true;
    // The request arrives in the very cycle that sees the shutdown.
    s.requests = vec![
        ProfileDoc::request(Profile::constant(5.0)),
        ControlRequest::Stop { quick: false },
        ControlRequest::Reset,
    ];
    let d = decide(&s, &mut st);
    assert_eq!(
        now(&d),
        vec![Err(Refusal::Stopping), Ok(()), Err(Refusal::Stopping)]
    );
    assert_eq!(d.profile, None);
    assert!(st.controller.is_stopping());
    // And in a later one: still refused, still stopping, the reference never rises.
    let first_ref = d.command.reference_rate;
    assert!(first_ref > 0.0, "the table was not moving: {first_ref}");
    let mut last_ref = first_ref;
    for k in 1..50u64 {
        let mut s = good((5 + k) * PERIOD_US, 1.0);
        s.shutting_down = true;
        s.requests = vec![ProfileDoc::request(Profile::constant(5.0))];
        let d = decide(&s, &mut st);
        assert_eq!(now(&d), vec![Err(Refusal::Stopping)], "cycle {k}");
        assert!(st.controller.is_stopping(), "cycle {k}");
        assert!(
            d.command.reference_rate <= last_ref,
            "cycle {k}: reference {} after {last_ref}",
            d.command.reference_rate
        );
        last_ref = d.command.reference_rate;
    }
    assert!(
        last_ref < first_ref,
        "the reference did not ramp down: {first_ref} then {last_ref}"
    );
}

#[test]
fn a_controlled_stop_request_runs_the_hold_profile() {
    let mut st = state(Profile::constant(1.0), true);
    run_good(&mut st, 0, 5 * PERIOD_US, 0.0);
    let mut s = good(5 * PERIOD_US, 0.0);
    s.requests = vec![ControlRequest::Stop { quick: false }];
    let d = decide(&s, &mut st);
    assert_eq!(d.profile.map(|p| p.profile.clone()), Some(Profile::hold()));
    assert_eq!(d.goal, Goal::OperationEnabled);
    assert!(d.new_quick_stops.is_empty());
}

#[test]
fn shutdown_disables_the_drive_once_stopped_for_0_2_s_then_is_done() {
    let mut st = state(Profile::hold(), true);
    run_good(&mut st, 0, 5 * PERIOD_US, 0.0);
    let t0 = 5 * PERIOD_US;
    let at = |t: u64| {
        let mut s = good(t, 0.0);
        s.shutting_down = true;
        s
    };
    let d = decide(&at(t0), &mut st);
    assert_eq!(st.shutdown_since, Some(t0));
    assert!(st.controller.is_stopping());
    assert_eq!(d.goal, Goal::OperationEnabled, "not stopped for 0.2 s yet");
    let d = decide(&at(t0 + 199_000), &mut st);
    assert_eq!(d.goal, Goal::OperationEnabled);
    let d = decide(&at(t0 + 200_000), &mut st);
    assert_eq!(d.goal, Goal::Disabled);
    assert_eq!(d.done, None, "the drive has not said it is disabled");
    let mut s = at(t0 + 201_000);
    s.drive_state = Some(DriveState::SwitchOnDisabled);
    let d = decide(&s, &mut st);
    assert_eq!(d.goal, Goal::Disabled);
    assert_eq!(d.done, Some(true));
}

#[test]
fn shutdown_gives_a_silent_drive_1_s_to_say_it_is_disabled() {
    let mut st = state(Profile::hold(), true);
    run_good(&mut st, 0, 5 * PERIOD_US, 0.0);
    let mut s = good(5 * PERIOD_US, 0.0);
    s.shutting_down = true;
    s.drive_state = Some(DriveState::Fault);
    // A fault: not running, so nothing to stop: disabled at once.
    let d = decide(&s, &mut st);
    assert_eq!(d.goal, Goal::Disabled);
    assert_eq!(d.done, None);
    s.now_us += 1_000_000;
    assert_eq!(decide(&s, &mut st).done, None);
    s.now_us += 1;
    assert_eq!(decide(&s, &mut st).done, Some(false));
}

#[test]
fn a_stop_that_never_ends_times_out_and_disables() {
    let mut st = state(Profile::hold(), true);
    run_good(&mut st, 0, 5 * PERIOD_US, 0.0);
    let timeout_us = (ControlConfig::default().stop_timeout_s * 1e6) as u64;
    let t0 = 5 * PERIOD_US;
    // The table keeps turning at 1 rad/s whatever is commanded.
    let mut s = good(t0, 1.0);
    s.shutting_down = true;
    assert_eq!(decide(&s, &mut st).goal, Goal::OperationEnabled);
    s.now_us = t0 + timeout_us;
    assert_eq!(decide(&s, &mut st).goal, Goal::OperationEnabled);
    s.now_us = t0 + timeout_us + 1;
    assert_eq!(decide(&s, &mut st).goal, Goal::Disabled);
}

#[test]
fn a_trigger_during_the_stop_hands_it_to_the_drives_quick_stop() {
    let mut st = state(Profile::hold(), true);
    run_good(&mut st, 0, 5 * PERIOD_US, 0.0);
    let mut s = good(5 * PERIOD_US, 1.0);
    s.shutting_down = true;
    decide(&s, &mut st);
    s.now_us += PERIOD_US;
    s.fused = None;
    let d = decide(&s, &mut st);
    assert_eq!(d.goal, Goal::QuickStop);
    assert_eq!(d.new_quick_stops, vec![QuickStopReason::NoEstimate]);
    // Once the drive's quick stop has the table stopped, the drive is disabled.
    s.drive_state = Some(DriveState::QuickStopActive);
    s.fused = Some(Fused {
        omega: 0.0,
        u: 1e-4,
    });
    s.now_us += PERIOD_US;
    assert_eq!(decide(&s, &mut st).goal, Goal::QuickStop);
    s.now_us += 200_000;
    assert_eq!(decide(&s, &mut st).goal, Goal::Disabled);
}

#[test]
fn without_a_drive_the_controller_runs_alone_and_stops_at_once() {
    let mut st = state(Profile::constant(1.0), false);
    let mut s = good(0, 0.0);
    s.drive_state = None;
    s.heartbeat_age_s = None;
    decide(&s, &mut st);
    assert!(st.armed);
    s.now_us = PERIOD_US;
    let d = decide(&s, &mut st);
    assert_eq!(d.goal, Goal::OperationEnabled);
    assert!(d.torque_nm > 0.0);
    // A drive fault cannot be seen without a drive.
    s.drive_state = Some(DriveState::Fault);
    s.now_us += PERIOD_US;
    assert!(decide(&s, &mut st).new_quick_stops.is_empty());
    // Shutdown: nothing to stop, so disabled and done in the same cycle.
    s.drive_state = None;
    s.shutting_down = true;
    s.now_us += PERIOD_US;
    let d = decide(&s, &mut st);
    assert_eq!(d.goal, Goal::Disabled);
    assert_eq!(d.done, Some(true));
}

#[test]
fn the_bus_is_operational_only_when_every_node_heard_from_is() {
    let drive = NodeId::new(1).unwrap();
    let mut nmt = BTreeMap::new();
    assert_eq!(bus_nmt(&nmt, drive), None);
    nmt.insert(5, NmtState::Operational);
    assert_eq!(
        bus_nmt(&nmt, drive),
        None,
        "no heartbeat from the drive yet"
    );
    nmt.insert(1, NmtState::Operational);
    assert_eq!(bus_nmt(&nmt, drive), Some(NmtState::Operational));
    nmt.insert(5, NmtState::PreOperational);
    assert_eq!(bus_nmt(&nmt, drive), Some(NmtState::PreOperational));
}

/// An armed loop that latched a drive fault (EMCY 0x2310, statusword fault) at `t_us`, the
/// table at rest.
fn faulted(t_us: u64) -> (State, Snapshot) {
    let mut st = state(Profile::hold(), true);
    run_good(&mut st, 0, t_us, 0.0);
    let mut s = good(t_us, 0.0);
    s.emcy = true;
    s.drive_state = Some(DriveState::Fault);
    s.drive_error = Some(super::shared::DriveError {
        code: 0x2310,
        register: Some(0x03),
        vendor: Some([1, 2, 3, 4, 5]),
        source: "emcy",
    });
    decide(&s, &mut st);
    s.emcy = false;
    (st, s)
}

#[test]
fn a_profile_during_a_drive_fault_is_refused_naming_the_fault() {
    let (mut st, mut s) = faulted(5 * PERIOD_US);
    s.now_us += PERIOD_US;
    s.requests = vec![ProfileDoc::request(Profile::constant(0.5))];
    let d = decide(&s, &mut st);
    let answers = now(&d);
    let Err(refused) = &answers[0] else {
        panic!("a profile taken during a drive fault: {answers:?}");
    };
    assert!(
        matches!(refused, Refusal::DriveFault(Some(_))),
        "{refused:?}"
    );
    let text = refused.to_string();
    assert!(
        text.contains("0x2310") && text.contains("POST /reset"),
        "{text}"
    );
    assert_eq!(d.profile, None);
}

#[test]
fn a_reset_in_fault_sends_the_fault_reset_then_clears_the_latch() {
    let (mut st, mut s) = faulted(5 * PERIOD_US);
    assert_eq!(st.supervisor.latched(), Some(QuickStopReason::Emcy));
    // Before the reset: quick stop, which a faulted drive answers with nothing.
    s.now_us += PERIOD_US;
    assert_eq!(decide(&s, &mut st).goal, Goal::QuickStop);
    // The reset: answered later; the goal that sends the fault reset (disabled) meanwhile.
    s.now_us += PERIOD_US;
    s.requests = vec![ControlRequest::Reset];
    let d = decide(&s, &mut st);
    assert_eq!(d.answers, vec![None]);
    assert_eq!(d.reset_done, None);
    assert_eq!(d.goal, Goal::Disabled);
    s.requests.clear();
    for _ in 0..3 {
        s.now_us += PERIOD_US;
        let d = decide(&s, &mut st);
        assert_eq!(d.goal, Goal::Disabled);
        assert_eq!(d.reset_done, None);
    }
    // The drive leaves fault: the latch clears, the hold profile runs.
    s.now_us += PERIOD_US;
    s.drive_state = Some(DriveState::SwitchOnDisabled);
    let d = decide(&s, &mut st);
    assert_eq!(d.reset_done, Some(Ok(())));
    assert_eq!(st.supervisor.latched(), None);
    assert_eq!(d.profile.map(|p| p.profile.clone()), Some(Profile::hold()));
    assert_eq!(d.goal, Goal::OperationEnabled);
}

#[test]
fn a_reset_in_fault_names_the_fault_when_the_drive_stays_in_it() {
    let (mut st, mut s) = faulted(5 * PERIOD_US);
    s.now_us += PERIOD_US;
    s.requests = vec![ControlRequest::Reset];
    assert_eq!(decide(&s, &mut st).answers, vec![None]);
    s.requests.clear();
    let start = s.now_us;
    let mut done = None;
    while done.is_none() && s.now_us < start + 2 * super::decide::FAULT_RESET_TIMEOUT_US {
        s.now_us += PERIOD_US;
        done = decide(&s, &mut st).reset_done;
    }
    let waited = s.now_us - start;
    assert!(
        waited > super::decide::FAULT_RESET_TIMEOUT_US
            && waited <= super::decide::FAULT_RESET_TIMEOUT_US + 2 * PERIOD_US,
        "answered after {waited} µs"
    );
    let Some(Err(refused)) = done else {
        panic!("no refusal: {done:?}");
    };
    assert!(matches!(refused, Refusal::FaultStays { .. }), "{refused:?}");
    assert!(refused.to_string().contains("0x2310"), "{refused}");
    assert_eq!(st.supervisor.latched(), Some(QuickStopReason::Emcy));
    // Back to the quick stop's goal.
    s.now_us += PERIOD_US;
    assert_eq!(decide(&s, &mut st).goal, Goal::QuickStop);
}

#[test]
fn a_reset_in_fault_is_refused_while_the_table_moves() {
    let (mut st, _) = faulted(5 * PERIOD_US);
    let mut s = good(7 * PERIOD_US, 0.5);
    s.drive_state = Some(DriveState::Fault);
    s.requests = vec![ControlRequest::Reset];
    let d = decide(&s, &mut st);
    let answers = now(&d);
    let Err(Refusal::Holding { rate_rad_s, .. }) = &answers[0] else {
        panic!("not refused: {answers:?}");
    };
    assert_eq!(*rate_rad_s, Some(0.5));
    assert_eq!(d.goal, Goal::QuickStop, "a fault reset went out");
    assert_eq!(st.fault_reset_since, None);
}
