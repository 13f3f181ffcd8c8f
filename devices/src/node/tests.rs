//! The drive's watch on the master (consumer heartbeat 0x1016, RPDO deadline): judged at each
//! frame's receipt time, so frames a held-up task reads late are not a lapse, and a real lapse
//! hidden in such a backlog still is.
//!
//! The first tests give the node its frames with chosen receipt instants (no clock runs); the
//! last ones run the node's task on a runtime whose thread the test blocks, with the master on
//! a thread of its own, as a starved host does to the virtual bench.

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use ratebench_canopen::NodeId;
use ratebench_canopen::cia402::{DriveState, controlword as cw};
use ratebench_link::{CanEvent, CanFrame, CanRx, CanTx, MemoryBus};
use tokio::sync::watch;

use super::{EMCY_HEARTBEAT, EMCY_RPDO_TIMEOUT, Node, Role};
use crate::config::{DriveNodeConfig, IdentityConfig};
use crate::drive::{DriveCore, DriveRole};
use crate::faults::{Caps, FaultHandle, FaultSettings};
use crate::runner::TrueState;

const DRIVE: u8 = 1;
/// 0x1016:01: node 127 within 300 ms.
const CONSUMER: u32 = 0x007F_012C;
const CONSUMER_TIME: Duration = Duration::from_millis(300);

fn frame(id: u16, data: &[u8]) -> CanFrame {
    ratebench_canopen::build_frame(id, data).expect("a valid frame")
}

fn master_heartbeat() -> CanFrame {
    frame(0x77F, &[0x05])
}

/// RPDO1 of the default mapping: controlword, target torque (‰), mode.
fn rpdo1(controlword: u16) -> CanFrame {
    let [c0, c1] = controlword.to_le_bytes();
    frame(0x200 + u16::from(DRIVE), &[c0, c1, 0, 0, 10])
}

/// A drive node (0x6007 = `abort`, RPDO deadline `rpdo_timeout_ms`) on `bus`, watching node
/// 127 within 300 ms, and its core.
fn drive_node(
    bus: &MemoryBus,
    abort: i16,
    rpdo_timeout_ms: u16,
) -> (Node, CanRx, Arc<Mutex<DriveCore>>) {
    let config = DriveNodeConfig {
        consumer_heartbeat: vec![CONSUMER],
        abort_connection_option: abort,
        rpdo_timeout_ms,
        ..DriveNodeConfig::default()
    };
    let core = Arc::new(Mutex::new(DriveCore::new(config)));
    let id = NodeId::new(DRIVE).expect("node-ID");
    let faults = FaultHandle::new(
        "drive",
        FaultSettings::default(),
        Caps {
            garbage: false,
            device_fault: true,
        },
    );
    let (tx, rx): (CanTx, CanRx) = bus.open();
    let (_, state) = watch::channel(TrueState::default());
    let node = Node::new(
        "drive",
        id,
        100,
        IdentityConfig::default().resolve(0x0402, id, "drive"),
        Role::Drive(Box::new(DriveRole::new(core.clone()))),
        faults,
        1,
        0,
        tx,
        state,
    );
    (node, rx, core)
}

fn state(core: &Mutex<DriveCore>) -> Option<DriveState> {
    core.lock().unwrap_or_else(|e| e.into_inner()).state()
}

/// The EMCY codes in `frames` (COB-ID 0x80 + the drive).
fn emcy_codes<'a>(frames: impl IntoIterator<Item = &'a CanFrame>) -> Vec<u16> {
    use embedded_can::Frame as _;
    frames
        .into_iter()
        .filter(|f| ratebench_canopen::standard_data_id(*f) == Some(0x80 + u16::from(DRIVE)))
        .map(|f| u16::from_le_bytes([f.data()[0], f.data()[1]]))
        .collect()
}

/// A node booted, operational, its drive enabled by RPDO1, the master's first heartbeat
/// received at `t0`: returns the node, the instant of its time 0 (its boot) and its core.
fn enabled(abort: i16, rpdo_timeout_ms: u16) -> (Node, Instant, Arc<Mutex<DriveCore>>) {
    let bus = MemoryBus::new("node-test", 64);
    let (mut node, _rx, core) = drive_node(&bus, abort, rpdo_timeout_ms);
    node.power(true);
    node.boot(true);
    let t0 = node.epoch.into_std();
    node.handle_frame(&frame(0x000, &[0x01, DRIVE]), t0);
    for word in [cw::SHUTDOWN, cw::SWITCH_ON, cw::ENABLE_OPERATION] {
        node.handle_frame(&rpdo1(word), t0);
    }
    node.handle_frame(&master_heartbeat(), t0);
    assert_eq!(state(&core), Some(DriveState::OperationEnabled));
    node.out.clear();
    (node, t0, core)
}

fn ms(n: u64) -> Duration {
    Duration::from_millis(n)
}

#[test]
fn heartbeats_received_in_time_and_read_late_keep_the_drive_enabled() {
    let (mut node, t0, core) = enabled(3, 0);
    // A task held up for a second reads ten heartbeats, 100 ms apart on the bus, at once;
    // then the present, 50 ms after the last.
    for k in 1..=10 {
        node.handle_frame(&master_heartbeat(), t0 + ms(100 * k));
    }
    node.judge_master(ms(1050));
    assert_eq!(node.comm_error, None);
    assert_eq!(emcy_codes(&node.out), Vec::<u16>::new());
    assert_eq!(state(&core), Some(DriveState::OperationEnabled));
}

#[test]
fn a_gap_of_exactly_the_consumer_time_is_no_lapse_a_millisecond_more_is() {
    let (mut node, t0, core) = enabled(3, 0);
    node.handle_frame(&master_heartbeat(), t0 + CONSUMER_TIME);
    node.judge_master(CONSUMER_TIME * 2);
    assert_eq!(node.comm_error, None, "300 ms is within 0x1016's 300 ms");
    assert_eq!(state(&core), Some(DriveState::OperationEnabled));
    node.judge_master(CONSUMER_TIME * 2 + ms(1));
    assert_eq!(node.comm_error, Some(EMCY_HEARTBEAT));
    assert_eq!(emcy_codes(&node.out), [0x8130]);
    assert_eq!(state(&core), Some(DriveState::QuickStopActive));
}

#[test]
fn a_lapse_inside_a_backlog_stops_the_drive_and_the_stale_burst_does_not_undo_it() {
    let (mut node, t0, core) = enabled(3, 0);
    // On the bus: heartbeats at 100 and 200 ms, none until 550 ms (350 ms), then a burst.
    // All are read at once, the latest fresh: the drive had lost the master at 500 ms.
    let received = [100, 200, 550, 551, 552, 553, 600, 700];
    for t in received {
        node.handle_frame(&master_heartbeat(), t0 + ms(t));
    }
    node.judge_master(ms(710));
    // The lapse (EMCY 0x8130), then the master back (EMCY 0x0000, the register clear): the
    // quick stop stays, the RPDO's enable command no longer enables (CiA 402: after a quick
    // stop, the master starts the enable sequence again).
    assert_eq!(emcy_codes(&node.out), [0x8130, 0x0000]);
    assert_eq!(node.comm_error, None);
    assert_eq!(state(&core), Some(DriveState::QuickStopActive));
    node.handle_frame(&rpdo1(cw::ENABLE_OPERATION), t0 + ms(705));
    let s = state(&core);
    assert!(
        s != Some(DriveState::OperationEnabled),
        "re-enabled by a stale command: {s:?}"
    );
}

#[test]
fn a_silent_master_faults_the_drive_until_the_master_resets_it() {
    let (mut node, t0, core) = enabled(1, 0);
    node.handle_frame(&master_heartbeat(), t0 + ms(100));
    node.judge_master(ms(399));
    assert_eq!(state(&core), Some(DriveState::OperationEnabled));
    node.judge_master(ms(401));
    assert_eq!(emcy_codes(&node.out), [0x8130]);
    assert!(matches!(
        state(&core),
        Some(DriveState::Fault | DriveState::FaultReactionActive)
    ));
    assert_eq!(node.latched, Some(EMCY_HEARTBEAT));
    // Heartbeats again: the cause is gone (EMCY 0x0000), the fault stays until a reset.
    for t in [450, 550] {
        node.handle_frame(&master_heartbeat(), t0 + ms(t));
    }
    node.handle_frame(&rpdo1(cw::ENABLE_OPERATION), t0 + ms(560));
    assert!(matches!(
        state(&core),
        Some(DriveState::Fault | DriveState::FaultReactionActive)
    ));
    // The fault reaction (no torque) is over at the physics' next step.
    let _ = core
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .output_torque(0.0, 1e-3);
    node.handle_frame(&rpdo1(cw::FAULT_RESET), t0 + ms(570));
    assert_eq!(state(&core), Some(DriveState::SwitchOnDisabled));
    assert_eq!(node.latched, None);
}

#[test]
fn rpdos_are_judged_at_their_receipt_against_the_deadline() {
    let (mut node, t0, core) = enabled(3, 50);
    // Every 40 ms on the bus, read late in one go: within the 50 ms deadline.
    for k in 1..=10 {
        node.handle_frame(&master_heartbeat(), t0 + ms(40 * k));
        node.handle_frame(&rpdo1(cw::ENABLE_OPERATION), t0 + ms(40 * k));
    }
    node.judge_master(ms(420));
    assert_eq!(node.comm_error, None);
    assert_eq!(state(&core), Some(DriveState::OperationEnabled));
    // A 60 ms gap between two RPDOs on the bus, read together: a lapse.
    node.handle_frame(&rpdo1(cw::ENABLE_OPERATION), t0 + ms(460));
    // The lapse (EMCY 0x8250), then the RPDO back (EMCY 0x0000); the quick stop stays.
    assert_eq!(emcy_codes(&node.out), [EMCY_RPDO_TIMEOUT, 0x0000]);
    assert_eq!(node.comm_error, None, "the RPDO is back");
    assert_eq!(state(&core), Some(DriveState::QuickStopActive));
}

/// The node's task on a current-thread runtime (`rt`), the master on a thread of its own
/// sending a heartbeat every 100 ms except in `silent` (ms since it started), for `run_ms`:
/// the test blocks the node's thread in each of `stalls` (start, length, ms since the
/// master started). Returns the drive's state at the end, the EMCY codes on the bus, and
/// the master's gaps between heartbeats on the bus.
fn live(
    abort: i16,
    silent: Option<(u64, u64)>,
    stalls: &[(u64, u64)],
    run_ms: u64,
) -> (Option<DriveState>, Vec<u16>, Vec<Duration>) {
    let bus = MemoryBus::new("node-live-test", 8192);
    let (node, rx, core) = drive_node(&bus, abort, 0);
    let mut monitor = bus.monitor();
    let (master_tx, _master_rx) = bus.open();
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .expect("runtime");
    let (stop_tx, stop_rx) = watch::channel(false);
    let start = Instant::now();
    let master = std::thread::spawn(move || {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .expect("the master's runtime");
        rt.block_on(async {
            tokio::time::sleep(ms(50)).await;
            let _ = master_tx.send(frame(0x000, &[0x01, DRIVE])).await;
            for word in [cw::SHUTDOWN, cw::SWITCH_ON, cw::ENABLE_OPERATION] {
                let _ = master_tx.send(rpdo1(word)).await;
            }
            let mut k = 0;
            while start.elapsed() < ms(run_ms) {
                let t = start.elapsed().as_millis() as u64;
                if silent.is_none_or(|(a, len)| t < a || t >= a + len) {
                    let _ = master_tx.send(master_heartbeat()).await;
                }
                k += 1;
                tokio::time::sleep_until((start + ms(50 + 100 * k)).into()).await;
            }
        });
    });
    let end = rt.block_on(async {
        let task = tokio::spawn(super::run(node, rx, stop_rx));
        for &(at, len) in stalls {
            tokio::time::sleep_until((start + ms(at)).into()).await;
            // The node's thread held up: its frames wait in its queue.
            std::thread::sleep(ms(len));
        }
        tokio::time::sleep_until((start + ms(run_ms + 100)).into()).await;
        let end = state(&core);
        let _ = stop_tx.send(true);
        let _ = task.await;
        end
    });
    master.join().expect("the master's thread");
    let mut frames = Vec::new();
    let mut heartbeats = Vec::new();
    rt.block_on(async {
        while let Ok(Ok(ev)) = tokio::time::timeout(ms(10), monitor.recv()).await {
            if let CanEvent::Frame { frame, at } = ev {
                if ratebench_canopen::standard_data_id(&frame) == Some(0x77F) {
                    heartbeats.push(at);
                }
                frames.push(frame);
            }
        }
    });
    let gaps = heartbeats.windows(2).map(|w| w[1] - w[0]).collect();
    (end, emcy_codes(&frames), gaps)
}

/// The live tests one at a time: each wants the host's time for its master and its node.
static LIVE: Mutex<()> = Mutex::new(());

/// Runs `attempt` until the master's heartbeat gaps on the bus are as planned (`planned`: the
/// number of gaps over 250 ms the test makes), at most 3 times: a host that holds up the
/// master's own thread makes a lapse the test did not ask for, and that attempt says nothing
/// of the node.
fn planned_attempt(
    planned: usize,
    attempt: impl Fn() -> (Option<DriveState>, Vec<u16>, Vec<Duration>),
) -> (Option<DriveState>, Vec<u16>, Vec<Duration>) {
    let _one = LIVE.lock().unwrap_or_else(|e| e.into_inner());
    let mut last = attempt();
    for _ in 1..3 {
        let long = last.2.iter().filter(|g| **g > ms(250)).count();
        if long == planned {
            break;
        }
        println!("the master's own gaps {:?}: attempt again", last.2);
        last = attempt();
    }
    let long: Vec<_> = last.2.iter().filter(|g| **g > ms(250)).collect();
    assert_eq!(
        long.len(),
        planned,
        "the host held up the master in 3 attempts: gaps {long:?}"
    );
    last
}

#[test]
fn a_node_task_held_up_longer_than_the_consumer_time_keeps_the_drive_enabled() {
    // Four stalls of 450 ms (1.5 consumer times), one of exactly 300 ms; the master's
    // heartbeats go out every 100 ms throughout.
    let stalls = [
        (400, 450),
        (1100, 450),
        (1800, 300),
        (2400, 450),
        (3100, 450),
    ];
    let (end, emcy, gaps) = planned_attempt(0, || live(3, None, &stalls, 3800));
    let longest = gaps.iter().max();
    println!("held-up node: {end:?}, EMCY {emcy:04x?}, master's longest gap {longest:?}");
    assert_eq!(emcy, Vec::<u16>::new());
    assert_eq!(end, Some(DriveState::OperationEnabled));
}

#[test]
fn a_master_silent_for_longer_than_the_consumer_time_stops_the_drive() {
    // Silent 500 ms on the bus, the node running; then a silence of 500 ms inside a stall of
    // 900 ms of the node (the heartbeats after it arrive in the node's backlog).
    for stalls in [&[][..], &[(900, 900)][..]] {
        let (end, emcy, gaps) = planned_attempt(1, || live(3, Some((1000, 500)), stalls, 2200));
        let longest = gaps.iter().max();
        println!("silent master, stalls {stalls:?}: {end:?}, EMCY {emcy:04x?}, gap {longest:?}");
        assert!(
            longest.is_some_and(|g| *g > CONSUMER_TIME),
            "the master did not lapse: {longest:?}"
        );
        assert_eq!(emcy, [0x8130, 0x0000], "stalls {stalls:?}");
        assert!(
            end != Some(DriveState::OperationEnabled),
            "stalls {stalls:?}: {end:?}"
        );
    }
}
