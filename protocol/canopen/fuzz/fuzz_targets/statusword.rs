#![no_main]
//! CiA 402 statusword decoding, the drive state machine under arbitrary controlwords and fault
//! events, and the master: never panic; the drive's statusword always decodes to its state;
//! torque is allowed only in operation enabled.

use libfuzzer_sys::fuzz_target;
use ratebench_canopen::cia402::{Drive, DriveState, Goal, Master, QuickStopOption};

fuzz_target!(|data: &[u8]| {
    let option = if data.first().is_some_and(|b| b & 1 != 0) {
        QuickStopOption::StopAndStay
    } else {
        QuickStopOption::StopThenDisable
    };
    let mut d = Drive::new(option);
    let mut m = Master::new(Goal::OperationEnabled);
    for chunk in data.chunks_exact(3) {
        let word = u16::from_le_bytes([chunk[0], chunk[1]]);
        if let Ok(s) = DriveState::from_statusword(word) {
            let _ = m.next_for_state(s);
        }
        let _ = m.next(word);
        match chunk[2] % 8 {
            0 => d.raise_fault(),
            1 => d.clear_fault(),
            2 => d.fault_reaction_done(),
            3 => d.quick_stop_done(),
            4 => d.initialised(),
            5 => m.set_goal(
                [Goal::OperationEnabled, Goal::QuickStop, Goal::Disabled]
                    [usize::from(chunk[2] / 8 % 3)],
            ),
            _ => {
                d.apply_controlword(word);
            }
        }
        d.extra_status = word;
        let sw = d.statusword();
        assert_eq!(
            DriveState::from_statusword(sw).ok(),
            Some(d.state()),
            "statusword {sw:#06x}"
        );
        assert_eq!(
            d.torque_allowed(),
            d.state() == DriveState::OperationEnabled
        );
    }
});
