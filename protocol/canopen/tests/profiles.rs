//! CiA 406 encoder, accelerometer node and CiA 402 drive: codecs, configuration files, the
//! position unwrapper, the transmit schedule, and both CiA 402 state machines.

use embedded_can::Frame;
use proptest::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use ratebench_canopen::Error;
use ratebench_canopen::accel::{AccelConfig, AccelReading};
use ratebench_canopen::cia402::{
    self, ALL_STATES, Command, Drive, DriveCommand, DriveFeedback, DriveState, Goal, Master, Mode,
    QuickStopOption, controlword as cw,
};
use ratebench_canopen::cia406::{
    Encoder, EncoderConfig, EncoderReading, PositionType, PositionUnwrapper, TpdoScheduler,
    position_to_angle,
};
use ratebench_canopen::pdo::{PdoMapping, TransmissionType};
use socketcan::CanFrame;
use std::f64::consts::TAU;
use std::time::Duration;

mod common;
use common::{frame, node};

fn config() -> ProptestConfig {
    common::proptest_config(0x0402)
}

// ---------------------------------------------------------------- CiA 406

fn encoder(position_type: PositionType, speed: bool) -> Encoder {
    let mut c = EncoderConfig::new(node(0x11));
    c.position_type = position_type;
    c.speed = speed;
    Encoder::new(c).unwrap()
}

proptest! {
    #![proptest_config(config())]

    #[test]
    fn encoder_round_trip_u32(pos: u32, speed: i16, with_speed: bool) {
        let e = encoder(PositionType::U32, with_speed);
        let r = EncoderReading { position: pos.into(), speed: with_speed.then_some(speed) };
        let f: CanFrame = e.encode(&r).unwrap();
        prop_assert_eq!(f.data().len(), if with_speed { 6 } else { 4 });
        prop_assert_eq!(e.decode(&f).unwrap(), Some(r));
    }

    #[test]
    fn encoder_round_trip_i32(pos: i32, speed: i16, with_speed: bool) {
        let e = encoder(PositionType::I32, with_speed);
        let r = EncoderReading { position: pos.into(), speed: with_speed.then_some(speed) };
        let f: CanFrame = e.encode(&r).unwrap();
        prop_assert_eq!(e.decode(&f).unwrap(), Some(r));
    }

    /// A random walk of steps below half the range, seen only through the wrapping counter,
    /// is reconstructed exactly.
    #[test]
    fn unwrapper_follows_any_slow_walk(start in 0u64..4096, steps in proptest::collection::vec(-2047i64..=2047, 1..200)) {
        let range = 4096u64;
        let mut u = PositionUnwrapper::new(range, 4096).unwrap();
        let mut truth = start as i64;
        u.update(truth.rem_euclid(range as i64)).unwrap();
        for s in steps {
            truth += s;
            u.update(truth.rem_euclid(range as i64)).unwrap();
            prop_assert_eq!(u.units(), i128::from(truth));
        }
        prop_assert!((u.angle() - truth as f64 / 4096.0 * TAU).abs() < 1e-9);
    }
}

#[test]
fn encoder_known_frame() {
    let e = encoder(PositionType::U32, false);
    assert_eq!(e.cob_id(), 0x191);
    let f: CanFrame = e
        .encode(&EncoderReading {
            position: 0x0001_2345,
            speed: None,
        })
        .unwrap();
    assert_eq!(f.data(), &[0x45, 0x23, 0x01, 0x00]);
    assert_eq!(
        e.decode(&frame(0x192, &[0; 4])).unwrap(),
        None,
        "another node's TPDO"
    );
    assert_eq!(
        e.decode(&frame(0x191, &[1, 2, 3])),
        Err(Error::PdoTooShort {
            id: 0x191,
            len: 3,
            needed: 4
        })
    );
    assert!(matches!(
        e.encode::<CanFrame>(&EncoderReading {
            position: -1,
            speed: None
        }),
        Err(Error::PdoValueOverflow {
            index: 0x6004,
            value: -1,
            ..
        })
    ));
    let s = encoder(PositionType::I32, false);
    let r = s
        .decode(&frame(0x191, &[0xFF, 0xFF, 0xFF, 0xFF]))
        .unwrap()
        .unwrap();
    assert_eq!(r.position, -1);
}

#[test]
fn encoder_config_file() {
    let c: EncoderConfig = toml::from_str(
        "node = 17\nposition_type = \"i32\"\nunits_per_revolution = 8192\nspeed = true\ntransmission = 254\ncyclic_timer_ms = 10\n",
    )
    .unwrap();
    assert_eq!(c.position_type, PositionType::I32);
    assert_eq!(c.transmission, TransmissionType::EventManufacturer);
    assert_eq!(
        c.tpdo1_mapping().unwrap(),
        PdoMapping::from_raw(&[0x6004_0020, 0x6030_0110]).unwrap()
    );
    let od = c.object_dictionary();
    assert_eq!(
        od.get(0x6001, 0),
        Some(ratebench_canopen::sdo::Value::U32(8192))
    );
    assert_eq!(
        od.get(0x6200, 0),
        Some(ratebench_canopen::sdo::Value::U16(10))
    );
    let err = toml::from_str::<EncoderConfig>("node = 17\nresolution = 4\n")
        .unwrap_err()
        .to_string();
    assert!(err.contains("resolution"), "{err}");
    let err = toml::from_str::<EncoderConfig>("node = 0\n")
        .unwrap_err()
        .to_string();
    assert!(err.contains("node-ID 0"), "{err}");
    let zero: EncoderConfig = toml::from_str("node = 1\nunits_per_revolution = 0\n").unwrap();
    assert!(
        matches!(Encoder::new(zero), Err(Error::Config { key, .. }) if key == "units_per_revolution")
    );
}

#[test]
fn angle_and_single_turn_wrap() {
    assert!((position_to_angle(1024, 4096) - TAU / 4.0).abs() < 1e-12);
    assert!((position_to_angle(4096 + 2048, 4096) - TAU / 2.0).abs() < 1e-12);
    assert!((position_to_angle(-1024, 4096) - 0.75 * TAU).abs() < 1e-12);
    // single-turn encoder of 4096 counts turning forward through the wrap, then back
    let mut u = PositionUnwrapper::new(4096, 4096).unwrap();
    let seq = [4000, 4090, 10, 100, 4000, 3000];
    let expect = [4000, 4090, 4106, 4196, 4000, 3000];
    for (raw, want) in seq.iter().zip(expect) {
        u.update(*raw).unwrap();
        assert_eq!(u.units(), want, "after raw {raw}");
    }
    assert_eq!(
        u.update(4096),
        Err(Error::PositionRange {
            raw: 4096,
            range: 4096
        })
    );
    assert!(PositionUnwrapper::new(1, 4096).is_err());
    // a multi-turn u32 counter wrapping at 2^32
    let mut m = PositionUnwrapper::new(1 << 32, 1 << 16).unwrap();
    m.update(0xFFFF_0000).unwrap();
    m.update(0x0001_0000).unwrap();
    assert_eq!(m.units(), 0xFFFF_0000 + 0x2_0000);
    assert!((m.angle() - (0xFFFF_0000u64 + 0x2_0000) as f64 / 65536.0 * TAU).abs() < 1e-6);
}

#[test]
fn transmit_on_every_nth_sync() {
    let mut s = TpdoScheduler::new(TransmissionType::SyncCyclic(3), Duration::ZERO);
    let sent: Vec<usize> = (1..=10).filter(|_| s.on_sync()).collect();
    assert_eq!(sent, vec![3, 6, 9]);
    let mut every = TpdoScheduler::new(TransmissionType::SyncCyclic(1), Duration::ZERO);
    assert!((0..5).all(|_| every.on_sync()));
    assert!(
        !every.poll_timer(Duration::from_secs(1)),
        "the timer is for event-driven types"
    );
    let mut acyclic = TpdoScheduler::new(TransmissionType::SyncAcyclic, Duration::ZERO);
    assert!(!acyclic.on_sync());
    acyclic.mark_event();
    assert!(acyclic.on_sync());
    assert!(!acyclic.on_sync());
}

#[test]
fn transmit_on_cyclic_timer() {
    let ms = Duration::from_millis;
    let mut s = TpdoScheduler::new(TransmissionType::EventProfile, ms(10));
    let sent: Vec<u64> = (0..=45).filter(|t| s.poll_timer(ms(*t))).collect();
    assert_eq!(sent, vec![0, 10, 20, 30, 40]);
    assert!(!s.on_sync(), "event-driven types ignore SYNC");
    // a caller that falls far behind gets one frame, not a burst
    assert!(s.poll_timer(ms(200)));
    assert!(!s.poll_timer(ms(205)));
    assert!(s.poll_timer(ms(210)));
    let mut off = TpdoScheduler::new(TransmissionType::EventProfile, Duration::ZERO);
    assert!(!off.poll_timer(ms(0)));
}

// ---------------------------------------------------------------- accelerometer

const ACCEL_TOML: &str = r#"
node = 0x20
tpdo = 2
tangential = { byte_offset = 0, type = "i16", scale = 0.001 }
centripetal = { byte_offset = 4, type = "i32", byte_order = "big", scale = 1e-6, offset = -0.5 }
"#;

#[test]
fn accel_config_and_known_frame() {
    let c: AccelConfig = toml::from_str(ACCEL_TOML).unwrap();
    assert_eq!(c.cob_id(), 0x2A0);
    assert_eq!(c.byte_len(), 8);
    // tangential -250 = 0xFF06 LE; centripetal 1_500_000 = 0x0016E360 BE
    let f = frame(0x2A0, &[0x06, 0xFF, 0xAA, 0xAA, 0x00, 0x16, 0xE3, 0x60]);
    let r = c.decode(&f).unwrap().unwrap();
    assert!((r.tangential - -0.25).abs() < 1e-12);
    assert!((r.centripetal - 1.0).abs() < 1e-12);
    assert_eq!(c.decode(&frame(0x1A0, &[0; 8])).unwrap(), None);
    assert_eq!(
        c.decode(&frame(0x2A0, &[0; 7])),
        Err(Error::PdoTooShort {
            id: 0x2A0,
            len: 7,
            needed: 8
        })
    );
    let back: CanFrame = c.encode(&r).unwrap();
    assert_eq!(&back.data()[4..], &[0x00, 0x16, 0xE3, 0x60]);
    assert_eq!(&back.data()[..2], &[0x06, 0xFF]);
}

#[test]
fn accel_f32_fields() {
    let c: AccelConfig = toml::from_str(
        "node = 1\ntangential = { byte_offset = 0, type = \"f32\", scale = 1.0 }\ncentripetal = { byte_offset = 4, type = \"f32\", byte_order = \"big\", scale = 9.80665e-3 }\n",
    )
    .unwrap();
    let mut d = [0u8; 8];
    d[..4].copy_from_slice(&0.125f32.to_le_bytes());
    d[4..].copy_from_slice(&1000f32.to_be_bytes());
    let r = c.decode(&frame(0x181, &d)).unwrap().unwrap();
    assert!((r.tangential - 0.125).abs() < 1e-7);
    assert!((r.centripetal - 9.80665).abs() < 1e-4);
    d[..4].copy_from_slice(&f32::NAN.to_le_bytes());
    assert!(matches!(
        c.decode(&frame(0x181, &d)),
        Err(Error::NonFinite {
            field: "tangential",
            ..
        })
    ));
}

#[test]
fn accel_config_errors_name_the_key() {
    let cases = [
        (
            "tangential = { byte_offset = 6, type = \"i32\", scale = 1.0 }\ncentripetal = { byte_offset = 0, type = \"i16\", scale = 1.0 }",
            "tangential.byte_offset",
        ),
        (
            "tangential = { byte_offset = 0, type = \"i32\", scale = 1.0 }\ncentripetal = { byte_offset = 2, type = \"i16\", scale = 1.0 }",
            "centripetal.byte_offset",
        ),
        (
            "tangential = { byte_offset = 0, type = \"i16\", scale = 0.0 }\ncentripetal = { byte_offset = 2, type = \"i16\", scale = 1.0 }",
            "tangential.scale",
        ),
        (
            "tpdo = 5\ntangential = { byte_offset = 0, type = \"i16\", scale = 1.0 }\ncentripetal = { byte_offset = 2, type = \"i16\", scale = 1.0 }",
            "tpdo",
        ),
        (
            "tangential = { byte_offset = 0, type = \"i16\", scale = 1.0, gain = 2 }\ncentripetal = { byte_offset = 2, type = \"i16\", scale = 1.0 }",
            "gain",
        ),
        (
            "tangential = { byte_offset = 0, type = \"u16\", scale = 1.0 }\ncentripetal = { byte_offset = 2, type = \"i16\", scale = 1.0 }",
            "u16",
        ),
        (
            "radial = 1\ntangential = { byte_offset = 0, type = \"i16\", scale = 1.0 }\ncentripetal = { byte_offset = 2, type = \"i16\", scale = 1.0 }",
            "radial",
        ),
    ];
    for (body, key) in cases {
        let err = toml::from_str::<AccelConfig>(&format!("node = 3\n{body}\n"))
            .unwrap_err()
            .to_string();
        assert!(err.contains(key), "expected `{key}` in: {err}");
    }
}

#[test]
fn accel_encode_overflow() {
    let c: AccelConfig = toml::from_str(ACCEL_TOML).unwrap();
    let r = AccelReading {
        tangential: 40.0,
        centripetal: 0.0,
    };
    assert!(matches!(
        c.encode::<CanFrame>(&r),
        Err(Error::RawOverflow {
            field: "tangential",
            ..
        })
    ));
    let r = AccelReading {
        tangential: f64::NAN,
        centripetal: 0.0,
    };
    assert!(c.encode::<CanFrame>(&r).is_err());
}

proptest! {
    #![proptest_config(config())]

    #[test]
    fn accel_round_trip(t in -30.0f64..30.0, c in -2000.0f64..2000.0) {
        let cfg: AccelConfig = toml::from_str(ACCEL_TOML).unwrap();
        let f: CanFrame = cfg.encode(&AccelReading { tangential: t, centripetal: c }).unwrap();
        let r = cfg.decode(&f).unwrap().unwrap();
        prop_assert!((r.tangential - t).abs() <= 0.0005 + 1e-12);
        prop_assert!((r.centripetal - c).abs() <= 0.5e-6 + 1e-9);
    }
}

// ---------------------------------------------------------------- CiA 402

/// A drive brought into `state` through its public interface.
fn drive_in(state: DriveState) -> Drive {
    drive_in_with(state, QuickStopOption::StopAndStay, false)
}

/// A drive in `state` with a quick stop option; `bit7_high`: the last controlword it received
/// had bit 7 set (so a fault reset needs bit 7 low first).
fn drive_in_with(state: DriveState, option: QuickStopOption, bit7_high: bool) -> Drive {
    use DriveState as S;
    let mut d = Drive::new(option);
    let steps: &[u16] = match state {
        S::NotReadyToSwitchOn => return d,
        S::SwitchOnDisabled => &[],
        S::ReadyToSwitchOn => &[cw::SHUTDOWN],
        S::SwitchedOn => &[cw::SHUTDOWN, cw::SWITCH_ON],
        S::OperationEnabled => &[cw::SHUTDOWN, cw::SWITCH_ON, cw::ENABLE_OPERATION],
        S::QuickStopActive => &[
            cw::SHUTDOWN,
            cw::SWITCH_ON,
            cw::ENABLE_OPERATION,
            cw::QUICK_STOP,
        ],
        S::FaultReactionActive | S::Fault => {
            d.initialised();
            if bit7_high {
                d.apply_controlword(cw::FAULT_RESET);
            }
            d.raise_fault();
            if state == S::Fault {
                d.fault_reaction_done();
            }
            d.clear_fault();
            return d;
        }
    };
    d.initialised();
    for c in steps {
        d.apply_controlword(*c | if bit7_high { 0x80 } else { 0 });
    }
    assert_eq!(d.state(), state);
    d
}

#[test]
fn statusword_decodes_every_state_whatever_the_other_bits() {
    let mut rng = ChaCha8Rng::seed_from_u64(402);
    for s in ALL_STATES {
        // bits outside the state mask: 4 (voltage), 7..15, and bit 5 where the mask is 0x4F
        let free: u16 = if matches!(
            s,
            DriveState::NotReadyToSwitchOn
                | DriveState::SwitchOnDisabled
                | DriveState::FaultReactionActive
                | DriveState::Fault
        ) {
            !0x4F
        } else {
            !0x6F
        };
        for _ in 0..200 {
            let sw = s.statusword_bits() | (rng.random::<u16>() & free);
            assert_eq!(
                DriveState::from_statusword(sw).unwrap(),
                s,
                "statusword {sw:#06x}"
            );
        }
    }
    // known statuswords of real drives
    assert_eq!(
        DriveState::from_statusword(0x0250).unwrap(),
        DriveState::SwitchOnDisabled
    );
    assert_eq!(
        DriveState::from_statusword(0x0231).unwrap(),
        DriveState::ReadyToSwitchOn
    );
    assert_eq!(
        DriveState::from_statusword(0x0233).unwrap(),
        DriveState::SwitchedOn
    );
    assert_eq!(
        DriveState::from_statusword(0x1637).unwrap(),
        DriveState::OperationEnabled
    );
    assert_eq!(
        DriveState::from_statusword(0x0217).unwrap(),
        DriveState::QuickStopActive
    );
    assert_eq!(
        DriveState::from_statusword(0x0218).unwrap(),
        DriveState::Fault
    );
    assert_eq!(
        DriveState::from_statusword(0x0001),
        Err(Error::Statusword(0x0001))
    );
    assert_eq!(
        DriveState::from_statusword(0x0061),
        Err(Error::Statusword(0x0061))
    );
}

#[test]
fn controlword_commands() {
    assert_eq!(Command::decode(0x06, 0), Command::Shutdown);
    assert_eq!(Command::decode(0x0E, 0), Command::Shutdown);
    assert_eq!(Command::decode(0x07, 0), Command::SwitchOn);
    assert_eq!(Command::decode(0x0F, 0), Command::EnableOperation);
    assert_eq!(Command::decode(0x00, 0), Command::DisableVoltage);
    assert_eq!(Command::decode(0x0D, 0), Command::DisableVoltage);
    assert_eq!(Command::decode(0x02, 0), Command::QuickStop);
    assert_eq!(Command::decode(0x0B, 0), Command::QuickStop);
    assert_eq!(Command::decode(0x80, 0), Command::FaultReset);
    assert_eq!(
        Command::decode(0x80, 0x80),
        Command::DisableVoltage,
        "held bit 7 is no reset"
    );
}

/// The CiA 402 transition table, written out from the standard, state by command.
fn expected(state: DriveState, cmd: u16) -> DriveState {
    use DriveState as S;
    match (state, cmd) {
        (S::NotReadyToSwitchOn | S::FaultReactionActive, _) => state,
        (S::Fault, cw::FAULT_RESET) => S::SwitchOnDisabled,
        // outside fault, bit 7's edge means nothing and bits 0-3 (here 0000) command
        (s, cw::FAULT_RESET) => expected(s, cw::DISABLE_VOLTAGE),
        (S::Fault, _) => S::Fault,
        (S::SwitchOnDisabled, cw::SHUTDOWN) => S::ReadyToSwitchOn,
        (S::SwitchOnDisabled, _) => S::SwitchOnDisabled,
        (S::ReadyToSwitchOn, cw::SWITCH_ON) => S::SwitchedOn,
        (S::ReadyToSwitchOn, cw::ENABLE_OPERATION) => S::OperationEnabled,
        (S::ReadyToSwitchOn, cw::DISABLE_VOLTAGE | cw::QUICK_STOP) => S::SwitchOnDisabled,
        (S::SwitchedOn, cw::ENABLE_OPERATION) => S::OperationEnabled,
        (S::SwitchedOn, cw::SHUTDOWN) => S::ReadyToSwitchOn,
        (S::SwitchedOn, cw::DISABLE_VOLTAGE | cw::QUICK_STOP) => S::SwitchOnDisabled,
        (S::OperationEnabled, cw::SWITCH_ON) => S::SwitchedOn,
        (S::OperationEnabled, cw::SHUTDOWN) => S::ReadyToSwitchOn,
        (S::OperationEnabled, cw::DISABLE_VOLTAGE) => S::SwitchOnDisabled,
        (S::OperationEnabled, cw::QUICK_STOP) => S::QuickStopActive,
        (S::QuickStopActive, cw::DISABLE_VOLTAGE) => S::SwitchOnDisabled,
        // option "stop and stay": enable operation resumes (transition 16)
        (S::QuickStopActive, cw::ENABLE_OPERATION) => S::OperationEnabled,
        (S::QuickStopActive, _) => S::QuickStopActive,
        (s, _) => s,
    }
}

#[test]
fn drive_state_machine_from_each_state_and_command() {
    let commands = [
        cw::SHUTDOWN,
        cw::SWITCH_ON,
        cw::ENABLE_OPERATION,
        cw::DISABLE_VOLTAGE,
        cw::QUICK_STOP,
        cw::FAULT_RESET,
    ];
    for s in ALL_STATES {
        for c in commands {
            let mut d = drive_in(s);
            let got = d.apply_controlword(c);
            assert_eq!(got, expected(s, c), "from {s:?} with controlword {c:#04x}");
            assert_eq!(DriveState::from_statusword(d.statusword()).unwrap(), got);
            assert_eq!(d.torque_allowed(), got == DriveState::OperationEnabled);
        }
    }
}

#[test]
fn fault_entry_and_reset_on_rising_edge_only() {
    for s in ALL_STATES {
        let mut d = drive_in(s);
        d.raise_fault();
        if s != DriveState::Fault {
            assert_eq!(
                d.state(),
                DriveState::FaultReactionActive,
                "fault from {s:?}"
            );
        }
        assert!(!d.torque_allowed());
        d.fault_reaction_done();
        assert_eq!(d.state(), DriveState::Fault);
    }
    let mut d = drive_in(DriveState::OperationEnabled);
    // the master holds bit 7 high while the fault happens: no edge, no reset
    d.apply_controlword(0x8F);
    d.raise_fault();
    d.fault_reaction_done();
    d.clear_fault();
    assert_eq!(
        d.apply_controlword(cw::FAULT_RESET),
        DriveState::Fault,
        "bit 7 held high is no edge"
    );
    assert_eq!(d.apply_controlword(0x00), DriveState::Fault);
    assert_eq!(
        d.apply_controlword(cw::FAULT_RESET),
        DriveState::SwitchOnDisabled
    );
    // a reset while the fault is still present is refused
    let mut d = drive_in(DriveState::OperationEnabled);
    d.raise_fault();
    d.fault_reaction_done();
    assert_eq!(d.apply_controlword(cw::FAULT_RESET), DriveState::Fault);
    d.clear_fault();
    d.apply_controlword(0);
    assert_eq!(
        d.apply_controlword(cw::FAULT_RESET),
        DriveState::SwitchOnDisabled
    );
    // the rising edge in operation enabled is no command of its own
    let mut d = drive_in(DriveState::OperationEnabled);
    assert_eq!(d.apply_controlword(0x8F), DriveState::OperationEnabled);
}

#[test]
fn quick_stop_options() {
    let mut d = Drive::new(QuickStopOption::StopThenDisable);
    d.initialised();
    for c in [
        cw::SHUTDOWN,
        cw::SWITCH_ON,
        cw::ENABLE_OPERATION,
        cw::QUICK_STOP,
    ] {
        d.apply_controlword(c);
    }
    assert!(d.braking() && !d.torque_allowed());
    assert_eq!(d.statusword() & 0x20, 0, "quick stop bit is active low");
    assert_eq!(
        d.apply_controlword(cw::ENABLE_OPERATION),
        DriveState::QuickStopActive,
        "no transition 16 with this option"
    );
    d.quick_stop_done();
    assert_eq!(d.state(), DriveState::SwitchOnDisabled);
    let mut d = drive_in(DriveState::QuickStopActive);
    d.quick_stop_done();
    assert_eq!(d.state(), DriveState::QuickStopActive, "stop and stay");
}

#[test]
fn statusword_flags() {
    let d = drive_in(DriveState::OperationEnabled);
    assert_eq!(d.statusword(), 0x0237);
    let d = drive_in(DriveState::SwitchOnDisabled);
    assert_eq!(d.statusword(), 0x0240);
    let mut d = drive_in(DriveState::Fault);
    d.extra_status |= cia402::SW_WARNING | 0x0F;
    assert_eq!(
        d.statusword(),
        0x0288,
        "extra_status cannot override the state bits"
    );
}

/// Runs master and drive together; returns the states visited.
fn converge(master: &mut Master, drive: &mut Drive, max_steps: usize) -> Vec<DriveState> {
    let mut seen = vec![drive.state()];
    for _ in 0..max_steps {
        let state = drive.state();
        if master.reached(state) {
            break;
        }
        let c = master.next(drive.statusword()).unwrap();
        drive.apply_controlword(c);
        // the drive finishes automatic transitions between cycles
        drive.initialised();
        drive.fault_reaction_done();
        seen.push(drive.state());
    }
    seen
}

#[test]
fn master_brings_drive_from_every_state_to_operation_enabled() {
    for option in [
        QuickStopOption::StopAndStay,
        QuickStopOption::StopThenDisable,
    ] {
        for s in ALL_STATES {
            for held_bit7 in [false, true] {
                let mut d = drive_in_with(s, option, held_bit7);
                let mut m = Master::new(Goal::OperationEnabled);
                if held_bit7 {
                    // a previous master left bit 7 high: the master's last controlword had it
                    assert_eq!(m.next_for_state(DriveState::Fault), cw::FAULT_RESET);
                }
                let path = converge(&mut m, &mut d, 8);
                assert_eq!(
                    d.state(),
                    DriveState::OperationEnabled,
                    "from {s:?} (bit 7 held {held_bit7}): {path:?}"
                );
                assert!(path.len() <= 7, "from {s:?}: too many steps {path:?}");
                assert!(d.torque_allowed());
            }
        }
    }
}

#[test]
fn master_reaches_quick_stop_and_disabled_from_every_state() {
    for goal in [Goal::QuickStop, Goal::Disabled] {
        for s in ALL_STATES {
            let mut d = drive_in(s);
            let mut m = Master::new(goal);
            let path = converge(&mut m, &mut d, 8);
            assert!(m.reached(d.state()), "{goal:?} from {s:?}: {path:?}");
            assert!(!d.torque_allowed());
        }
    }
    // from operation enabled, the quick stop goal goes through quick stop active
    let mut d = drive_in(DriveState::OperationEnabled);
    let path = converge(&mut Master::new(Goal::QuickStop), &mut d, 4);
    assert_eq!(
        path,
        vec![DriveState::OperationEnabled, DriveState::QuickStopActive]
    );
}

#[test]
fn master_waits_while_a_fault_persists() {
    let mut d = drive_in(DriveState::OperationEnabled);
    d.raise_fault();
    let mut m = Master::new(Goal::OperationEnabled);
    let path = converge(&mut m, &mut d, 10);
    assert!(
        path.iter().skip(1).all(|s| *s == DriveState::Fault),
        "{path:?}"
    );
    d.clear_fault();
    converge(&mut m, &mut d, 8);
    assert_eq!(d.state(), DriveState::OperationEnabled);
}

#[test]
fn master_random_faults_and_goal_changes() {
    let mut rng = ChaCha8Rng::seed_from_u64(0x402);
    let mut d = drive_in(DriveState::SwitchOnDisabled);
    let mut m = Master::new(Goal::OperationEnabled);
    for round in 0..200 {
        match rng.random_range(0..4) {
            0 => {
                d.raise_fault();
                if rng.random() {
                    d.fault_reaction_done();
                }
                d.clear_fault();
            }
            1 => m.set_goal(
                [Goal::OperationEnabled, Goal::QuickStop, Goal::Disabled][rng.random_range(0..3)],
            ),
            _ => {}
        }
        converge(&mut m, &mut d, 8);
        assert!(
            m.reached(d.state()),
            "round {round}: {:?} not reached, drive in {:?}",
            m.goal(),
            d.state()
        );
    }
}

#[test]
fn master_rejects_unknown_statusword() {
    assert_eq!(
        Master::new(Goal::OperationEnabled).next(0x0001),
        Err(Error::Statusword(0x0001))
    );
}

#[test]
fn drive_object_dictionary() {
    use ratebench_canopen::sdo::{AbortCode, ExpeditedData, Value};
    let mut od = cia402::object_dictionary(
        2500,
        &[Mode::CyclicSyncTorque, Mode::CyclicSyncVelocity],
        QuickStopOption::StopAndStay,
    );
    assert_eq!(od.read(cia402::RATED_TORQUE, 0), Ok(Value::U32(2500)));
    assert_eq!(od.read(cia402::QUICK_STOP_OPTION, 0), Ok(Value::I16(6)));
    assert_eq!(
        od.write(
            cia402::MODES_OF_OPERATION,
            0,
            &ExpeditedData::new(&[10]).unwrap()
        ),
        Ok(Value::I8(10))
    );
    assert_eq!(
        od.write(
            cia402::MODES_OF_OPERATION,
            0,
            &ExpeditedData::new(&[8]).unwrap()
        ),
        Err(AbortCode::ValueRangeExceeded)
    );
    assert_eq!(
        od.write(cia402::STATUSWORD, 0, &ExpeditedData::new(&[0, 0]).unwrap()),
        Err(AbortCode::WriteReadOnly)
    );
    assert_eq!(
        od.write(
            cia402::QUICK_STOP_OPTION,
            0,
            &ExpeditedData::new(&[3, 0]).unwrap()
        ),
        Err(AbortCode::ValueRangeExceeded)
    );
}

#[test]
fn modes_and_torque() {
    assert_eq!(Mode::try_from(10).unwrap(), Mode::CyclicSyncTorque);
    assert_eq!(Mode::try_from(9).unwrap().code(), 9);
    assert_eq!(Mode::try_from(-3), Err(Error::Mode(-3)));
    for code in 1i8..=10 {
        match Mode::try_from(code) {
            Ok(m) => assert_eq!(m.code(), code),
            Err(e) => assert!(code == 5, "mode {code}: {e}"),
        }
    }
    // rated 2.5 N·m: 400 ‰ = 1 N·m
    assert!((cia402::torque_from_permille(400, 2500) - 1.0).abs() < 1e-12);
    assert_eq!(cia402::torque_to_permille(-1.0, 2500).unwrap(), -400);
    assert!(cia402::torque_to_permille(100.0, 2500).is_err());
    assert!(cia402::torque_to_permille(1.0, 0).is_err());
}

proptest! {
    #![proptest_config(config())]

    #[test]
    fn drive_pdos_round_trip(controlword: u16, torque: i16, velocity: i32, mode: i8, statusword: u16, position: i32, actual_v: i32, actual_t: i16) {
        let cmd = DriveCommand { controlword, target_torque: torque, target_velocity: velocity, mode };
        let mut got = DriveCommand::default();
        for raw in [&cia402::DEFAULT_RPDO1[..], &cia402::DEFAULT_RPDO2[..]] {
            let m = PdoMapping::from_raw(raw).unwrap();
            let f: CanFrame = m.pack_frame(0x201, &cmd.raw_values(&m).unwrap()).unwrap();
            let n = got.apply(&m, &m.unpack(&f).unwrap());
            prop_assert_eq!(n, m.entries().len());
        }
        prop_assert_eq!(got, cmd);
        let fb = DriveFeedback { statusword, position, velocity: actual_v, torque: actual_t, mode_display: mode };
        let mut got = DriveFeedback::default();
        for raw in [&cia402::DEFAULT_TPDO1[..], &cia402::DEFAULT_TPDO2[..]] {
            let m = PdoMapping::from_raw(raw).unwrap();
            let f: CanFrame = m.pack_frame(0x181, &fb.raw_values(&m).unwrap()).unwrap();
            got.apply(&m, &m.unpack(&f).unwrap());
        }
        prop_assert_eq!(got, fb);
    }
}

#[test]
fn drive_pdo_unknown_object() {
    let m = PdoMapping::from_raw(&[0x6040_0010, 0x2000_0008]).unwrap();
    assert_eq!(
        DriveCommand::default().raw_values(&m),
        Err(Error::NoObject {
            index: 0x2000,
            subindex: 0
        })
    );
    let narrow = PdoMapping::from_raw(&[0x6040_0008]).unwrap();
    let c = DriveCommand {
        controlword: 0x10F,
        ..Default::default()
    };
    assert!(matches!(
        c.raw_values(&narrow),
        Err(Error::PdoValueOverflow { index: 0x6040, .. })
    ));
    let fb = DriveFeedback {
        statusword: 0x237,
        position: -40_000,
        ..Default::default()
    };
    let m = PdoMapping::from_raw(&[0x6041_0008]).unwrap();
    assert!(matches!(
        fb.raw_values(&m),
        Err(Error::PdoValueOverflow {
            index: 0x6041,
            value: 0x237,
            bits: 8,
            ..
        })
    ));
    let m = PdoMapping::from_raw(&[0x6064_0010]).unwrap();
    assert!(matches!(
        fb.raw_values(&m),
        Err(Error::PdoValueOverflow {
            index: 0x6064,
            value: -40_000,
            bits: 16,
            ..
        })
    ));
    let m = PdoMapping::from_raw(&[0x6064_0010, 0x2000_0008]).unwrap();
    assert_eq!(
        DriveFeedback::default().raw_values(&m),
        Err(Error::NoObject {
            index: 0x2000,
            subindex: 0
        })
    );
}

#[test]
fn drive_pdo_apply_counts_known_objects_and_sign_extends_narrow_entries() {
    // controlword, an object the type does not hold, target torque in 8 bits
    let m = PdoMapping::from_raw(&[0x6040_0010, 0x2000_0008, 0x6071_0008]).unwrap();
    let f: CanFrame = m.pack_frame(0x201, &[0x000F, 0x55, 0xFE]).unwrap();
    let mut c = DriveCommand::default();
    assert_eq!(c.apply(&m, &m.unpack(&f).unwrap()), 2);
    assert_eq!((c.controlword, c.target_torque), (0x000F, -2));
    let m = PdoMapping::from_raw(&[0x2000_0008, 0x6041_0010, 0x6077_0008]).unwrap();
    let f: CanFrame = m.pack_frame(0x181, &[0x55, 0x0237, 0x80]).unwrap();
    let mut fb = DriveFeedback::default();
    assert_eq!(fb.apply(&m, &m.unpack(&f).unwrap()), 2);
    assert_eq!((fb.statusword, fb.torque), (0x0237, -128));
}
