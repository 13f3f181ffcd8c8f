//! NMT, SYNC, heartbeat and EMCY: round trips, known frames, rejected frames, the NMT node
//! state machine and the heartbeat consumer timeout.

use embedded_can::{ExtendedId, Frame, StandardId};
use proptest::prelude::*;
use ratebench_canopen::emcy::{Emcy, describe_error_code};
use ratebench_canopen::heartbeat::{
    Heartbeat, HeartbeatConsumer, HeartbeatEvent, HeartbeatProducer,
};
use ratebench_canopen::nmt::{NmtCommand, NmtMessage, NmtNode, NmtOutcome, NmtState, NmtTarget};
use ratebench_canopen::sync::Sync;
use ratebench_canopen::{Error, NodeId};
use socketcan::CanFrame;
use std::time::Duration;

mod common;
use common::{frame, node};

fn arb_node() -> impl Strategy<Value = NodeId> {
    (1u8..=127).prop_map(node)
}

fn arb_state() -> impl Strategy<Value = NmtState> {
    prop_oneof![
        Just(NmtState::BootUp),
        Just(NmtState::Stopped),
        Just(NmtState::Operational),
        Just(NmtState::PreOperational)
    ]
}

fn arb_command() -> impl Strategy<Value = NmtCommand> {
    prop_oneof![
        Just(NmtCommand::Start),
        Just(NmtCommand::Stop),
        Just(NmtCommand::EnterPreOperational),
        Just(NmtCommand::ResetNode),
        Just(NmtCommand::ResetCommunication)
    ]
}

/// Seeded, so every run checks the same cases.
fn config() -> ProptestConfig {
    ProptestConfig {
        rng_seed: proptest::test_runner::RngSeed::Fixed(0x0301),
        failure_persistence: None,
        ..ProptestConfig::default()
    }
}

/// COB-IDs near the ones the decoders accept, plus any.
fn arb_id() -> impl Strategy<Value = u16> {
    prop_oneof![
        Just(0x000u16),
        Just(0x080),
        0x07Fu16..=0x100,
        0x6FFu16..=0x780,
        0u16..0x800
    ]
}

proptest! {
    #![proptest_config(config())]

    #[test]
    fn nmt_round_trip(command in arb_command(), target in prop_oneof![Just(NmtTarget::All), arb_node().prop_map(NmtTarget::Node)]) {
        let msg = NmtMessage { command, target };
        let f: CanFrame = msg.encode().unwrap();
        prop_assert_eq!(NmtMessage::decode(&f).unwrap(), msg);
    }

    #[test]
    fn sync_round_trip(counter in proptest::option::of(1u8..=240)) {
        let s = Sync { counter };
        let f: CanFrame = s.encode().unwrap();
        prop_assert_eq!(f.data().len(), usize::from(counter.is_some()));
        prop_assert_eq!(Sync::decode(&f).unwrap(), s);
    }

    #[test]
    fn heartbeat_round_trip(node in arb_node(), state in arb_state()) {
        let hb = Heartbeat { node, state };
        let f: CanFrame = hb.encode().unwrap();
        prop_assert_eq!(Heartbeat::decode(&f).unwrap(), hb);
    }

    #[test]
    fn emcy_round_trip(node in arb_node(), error_code: u16, error_register: u8, vendor: [u8; 5]) {
        let e = Emcy { node, error_code, error_register, vendor };
        let f: CanFrame = e.encode().unwrap();
        prop_assert_eq!(Emcy::decode(&f).unwrap(), e);
    }

    /// Any data on any standard id: the decoders return a value or an error, never panic, and
    /// whatever they accept re-encodes to the same bytes.
    #[test]
    fn decoders_accept_only_what_they_reproduce(id in arb_id(), data in proptest::collection::vec(any::<u8>(), 0..=8)) {
        let f = frame(id, &data);
        if let Ok(m) = NmtMessage::decode(&f) { prop_assert_eq!(m.encode::<CanFrame>().unwrap().data().to_vec(), data.clone()); }
        if let Ok(m) = Sync::decode(&f) { prop_assert_eq!(m.encode::<CanFrame>().unwrap().data().to_vec(), data.clone()); }
        if let Ok(m) = Heartbeat::decode(&f) { prop_assert_eq!(m.encode::<CanFrame>().unwrap().data().to_vec(), data.clone()); }
        if let Ok(m) = Emcy::decode(&f) { prop_assert_eq!(m.encode::<CanFrame>().unwrap().data().to_vec(), data.clone()); }
    }
}

#[test]
fn nmt_known_frame_and_rejections() {
    let m = NmtMessage::decode(&frame(0x000, &[0x01, 0x05])).unwrap();
    assert_eq!(
        m,
        NmtMessage {
            command: NmtCommand::Start,
            target: NmtTarget::Node(node(5))
        }
    );
    let all = NmtMessage::decode(&frame(0x000, &[0x82, 0x00])).unwrap();
    assert_eq!(all.target, NmtTarget::All);
    assert_eq!(
        NmtMessage::decode(&frame(0x000, &[0x03, 0x05])),
        Err(Error::NmtCommand(0x03))
    );
    assert_eq!(
        NmtMessage::decode(&frame(0x000, &[0x01, 0x80])),
        Err(Error::NodeId(0x80))
    );
    assert!(matches!(
        NmtMessage::decode(&frame(0x000, &[0x01])),
        Err(Error::Length { len: 1, .. })
    ));
    assert!(matches!(
        NmtMessage::decode(&frame(0x001, &[0x01, 1])),
        Err(Error::WrongId { id: 1, .. })
    ));
    let ext = CanFrame::new(ExtendedId::new(0).unwrap(), &[1, 1]).unwrap();
    assert!(matches!(
        NmtMessage::decode(&ext),
        Err(Error::ExtendedId { .. })
    ));
    let rtr = CanFrame::new_remote(StandardId::new(0).unwrap(), 2).unwrap();
    assert!(matches!(
        NmtMessage::decode(&rtr),
        Err(Error::RemoteFrame { .. })
    ));
}

#[test]
fn sync_rejects_bad_counter_and_length() {
    assert_eq!(
        Sync::decode(&frame(0x080, &[0])),
        Err(Error::SyncCounter(0))
    );
    assert_eq!(
        Sync::decode(&frame(0x080, &[241])),
        Err(Error::SyncCounter(241))
    );
    assert!(matches!(
        Sync::decode(&frame(0x080, &[1, 2])),
        Err(Error::Length { len: 2, .. })
    ));
    assert_eq!(
        Sync { counter: Some(0) }.encode::<CanFrame>(),
        Err(Error::SyncCounter(0))
    );
}

#[test]
fn nmt_node_state_machine() {
    let n = node(7);
    let mut nmt = NmtNode::new(n);
    assert_eq!(nmt.state(), NmtState::BootUp);
    // commands are ignored while initialising
    let start = NmtMessage {
        command: NmtCommand::Start,
        target: NmtTarget::All,
    };
    assert_eq!(nmt.apply(&start), NmtOutcome::NotAddressed);
    assert_eq!(
        nmt.boot(),
        Heartbeat {
            node: n,
            state: NmtState::BootUp
        }
    );
    assert_eq!(nmt.state(), NmtState::PreOperational);
    assert!(nmt.sdo_allowed() && !nmt.pdo_allowed());
    let other = NmtMessage {
        command: NmtCommand::Start,
        target: NmtTarget::Node(node(8)),
    };
    assert_eq!(nmt.apply(&other), NmtOutcome::NotAddressed);
    assert_eq!(nmt.apply(&start), NmtOutcome::State(NmtState::Operational));
    assert!(nmt.pdo_allowed());
    let stop = NmtMessage {
        command: NmtCommand::Stop,
        target: NmtTarget::Node(n),
    };
    assert_eq!(nmt.apply(&stop), NmtOutcome::State(NmtState::Stopped));
    assert!(!nmt.sdo_allowed() && !nmt.pdo_allowed());
    let preop = NmtMessage {
        command: NmtCommand::EnterPreOperational,
        target: NmtTarget::All,
    };
    assert_eq!(
        nmt.apply(&preop),
        NmtOutcome::State(NmtState::PreOperational)
    );
    let reset = NmtMessage {
        command: NmtCommand::ResetNode,
        target: NmtTarget::Node(n),
    };
    assert_eq!(nmt.apply(&reset), NmtOutcome::Reset { application: true });
    assert_eq!(nmt.state(), NmtState::BootUp);
    nmt.boot();
    let resetc = NmtMessage {
        command: NmtCommand::ResetCommunication,
        target: NmtTarget::All,
    };
    assert_eq!(nmt.apply(&resetc), NmtOutcome::Reset { application: false });
}

#[test]
fn heartbeat_known_frame_and_rejections() {
    let hb = Heartbeat::decode(&frame(0x705, &[0x05])).unwrap();
    assert_eq!(
        hb,
        Heartbeat {
            node: node(5),
            state: NmtState::Operational
        }
    );
    assert_eq!(
        Heartbeat::decode(&frame(0x705, &[0x7F])).unwrap().state,
        NmtState::PreOperational
    );
    assert_eq!(
        Heartbeat::decode(&frame(0x705, &[0x06])),
        Err(Error::HeartbeatState { node: 5, state: 6 })
    );
    assert!(matches!(
        Heartbeat::decode(&frame(0x700, &[0x05])),
        Err(Error::WrongId { id: 0x700, .. })
    ));
    assert!(matches!(
        Heartbeat::decode(&frame(0x705, &[])),
        Err(Error::Length { len: 0, .. })
    ));
}

#[test]
fn heartbeat_consumer_reports_timeout_once_and_recovery() {
    let ms = Duration::from_millis;
    let mut c = HeartbeatConsumer::new();
    c.watch(node(3), ms(150), ms(0));
    c.watch(node(4), ms(150), ms(0));
    let ev = c.on_heartbeat(
        &Heartbeat {
            node: node(3),
            state: NmtState::BootUp,
        },
        ms(10),
    );
    assert_eq!(
        ev,
        vec![
            HeartbeatEvent::BootUp(node(3)),
            HeartbeatEvent::StateChanged {
                node: node(3),
                from: None,
                to: NmtState::BootUp
            }
        ]
    );
    let hb3 = Heartbeat {
        node: node(3),
        state: NmtState::Operational,
    };
    c.on_heartbeat(&hb3, ms(100));
    // at 150 ms nothing is late (node 4 was watched at 0 ms and the timeout is strict)
    assert_eq!(c.poll(ms(150)), vec![]);
    // node 4 never sent: late at 151 ms; node 3 sent at 100 ms: not late
    assert_eq!(
        c.poll(ms(151)),
        vec![HeartbeatEvent::Timeout {
            node: node(4),
            silent_for: ms(151)
        }]
    );
    assert_eq!(c.poll(ms(200)), vec![], "a timeout is reported once");
    assert_eq!(
        c.poll(ms(251)),
        vec![HeartbeatEvent::Timeout {
            node: node(3),
            silent_for: ms(151)
        }]
    );
    assert!(c.status(node(3)).unwrap().timed_out);
    let ev = c.on_heartbeat(&hb3, ms(300));
    assert_eq!(ev, vec![HeartbeatEvent::Recovered(node(3))]);
    assert!(!c.status(node(3)).unwrap().timed_out);
    assert_eq!(c.status(node(3)).unwrap().last_seen, Some(ms(300)));
    // time going backwards is no time passed
    assert_eq!(c.poll(ms(10)), vec![]);
    // frames: other ids ignored, unwatched nodes ignored, malformed heartbeat an error
    assert_eq!(c.on_frame(&frame(0x185, &[1]), ms(310)).unwrap(), vec![]);
    assert_eq!(c.on_frame(&frame(0x709, &[5]), ms(310)).unwrap(), vec![]);
    assert!(c.on_frame(&frame(0x703, &[9]), ms(310)).is_err());
}

#[test]
fn heartbeat_producer_period() {
    let ms = Duration::from_millis;
    let mut p = HeartbeatProducer::new(ms(100));
    let sent: Vec<u64> = (0..=350).step_by(10).filter(|t| p.poll(ms(*t))).collect();
    assert_eq!(sent, vec![0, 100, 200, 300]);
    let mut off = HeartbeatProducer::new(Duration::ZERO);
    assert!(!off.poll(ms(0)));
}

#[test]
fn periodic_timers_saturate_instead_of_overflowing() {
    // Regression: `now + period` panicked ("overflow when adding durations") for a huge
    // period or a clock near Duration::MAX.
    let mut p = HeartbeatProducer::new(Duration::MAX);
    assert!(p.poll(Duration::from_secs(1)));
    assert!(!p.poll(Duration::from_secs(2)));
    let mut p = HeartbeatProducer::new(Duration::from_millis(100));
    assert!(p.poll(Duration::MAX - Duration::from_millis(50)));
    assert!(!p.poll(Duration::MAX - Duration::from_millis(1)));
    let mut s = ratebench_canopen::cia406::TpdoScheduler::new(
        ratebench_canopen::pdo::TransmissionType::EventProfile,
        Duration::MAX,
    );
    assert!(s.poll_timer(Duration::from_secs(3)));
    assert!(!s.poll_timer(Duration::from_secs(4)));
}

#[test]
fn emcy_decodes_known_frame() {
    // node 0x12, error 0x8130 (heartbeat error), error register 0x11 (generic + communication)
    let f = frame(0x092, &[0x30, 0x81, 0x11, 0xDE, 0xAD, 0xBE, 0xEF, 0x01]);
    let e = Emcy::decode(&f).unwrap();
    assert_eq!(e.node, node(0x12));
    assert_eq!(e.error_code, 0x8130);
    assert_eq!(e.error_register, 0x11);
    assert_eq!(e.vendor, [0xDE, 0xAD, 0xBE, 0xEF, 0x01]);
    assert_eq!(e.description(), "life guard or heartbeat error");
    assert_eq!(
        e.error_register_flags(),
        vec!["generic error", "communication error"]
    );
    assert!(matches!(
        Emcy::decode(&frame(0x092, &[0x30, 0x81])),
        Err(Error::Length { len: 2, .. })
    ));
    // 0x080 is SYNC, not an EMCY
    assert!(matches!(
        Emcy::decode(&frame(0x080, &[0; 8])),
        Err(Error::WrongId { id: 0x080, .. })
    ));
}

#[test]
fn emcy_error_code_descriptions() {
    assert_eq!(describe_error_code(0x0000), "error reset or no error");
    assert_eq!(describe_error_code(0x2310), "continuous over-current");
    assert_eq!(describe_error_code(0x8611), "following error");
    // class fallbacks
    assert_eq!(describe_error_code(0x4399), "drive temperature");
    assert_eq!(describe_error_code(0x5123), "device hardware");
    assert_eq!(describe_error_code(0xFF42), "device specific");
    assert_eq!(describe_error_code(0x0042), "unknown error code");
}
