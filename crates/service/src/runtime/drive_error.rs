//! The drive's error as `/status.drive_error` shows it, from both of its sources:
//!
//! - its EMCYs: an error code, the error register (0x1001) and the manufacturer's bytes, sent
//!   when the error occurs;
//! - its error code object 0x603F (CiA 402: the code of the drive's current error, 0 when
//!   none), which the master reads by SDO each time the statusword's fault bit rises or falls
//!   (the boot-up task makes the transfer, as it holds the SDO replies: so only with
//!   `service.can.master` set).
//!
//! So a fault whose EMCY never came (the drive faulted before the service started, or the
//! frame was lost) still shows its code, and a drive that leaves fault with 0x603F at 0 shows
//! no error, whether or not it sends the error reset (EMCY 0x0000).

use ratebench_canopen::cia402::DriveState;
use ratebench_canopen::emcy::Emcy;

use super::shared::DriveError;

/// The drive's error, kept by the control loop.
#[derive(Debug, Default)]
pub(super) struct ErrorTrack {
    current: Option<DriveError>,
    /// The drive sent the error reset (EMCY 0x0000) since its last error.
    error_reset_seen: bool,
    /// Whether the last state seen was fault (or fault reaction active).
    in_fault: bool,
    /// A read of 0x603F is due (the fault bit changed).
    read_wanted: bool,
}

impl ErrorTrack {
    /// The error shown, if any.
    pub(super) fn current(&self) -> Option<DriveError> {
        self.current
    }

    /// An EMCY from the drive: a non-zero code is its error, 0x0000 its error reset.
    pub(super) fn on_emcy(&mut self, e: &Emcy) {
        if e.error_code == 0 {
            self.error_reset_seen = true;
        } else {
            self.current = Some(DriveError::of(e));
            self.error_reset_seen = false;
        }
    }

    /// The drive's state this cycle (`None`: unknown). A read of 0x603F is wanted when the
    /// fault bit changed; the error is cleared once the drive is out of fault and sent the
    /// error reset.
    pub(super) fn on_state(&mut self, state: Option<DriveState>) {
        let Some(state) = state else { return };
        let in_fault = matches!(state, DriveState::Fault | DriveState::FaultReactionActive);
        if in_fault != self.in_fault {
            self.read_wanted = true;
            self.in_fault = in_fault;
        }
        if self.error_reset_seen && !in_fault {
            self.current = None;
            self.error_reset_seen = false;
        }
    }

    /// Whether a read of 0x603F is due (once per change of the fault bit).
    pub(super) fn take_read_wanted(&mut self) -> bool {
        std::mem::take(&mut self.read_wanted)
    }

    /// The value 0x603F read: in fault, a code other than the one shown becomes the error
    /// (the same code keeps the EMCY's details); out of fault, 0 clears it.
    pub(super) fn on_error_code(&mut self, code: u16) {
        if self.in_fault && code != 0 {
            if self.current.is_none_or(|c| c.code != code) {
                self.current = Some(DriveError::of_error_code(code));
            }
        } else if !self.in_fault && code == 0 {
            self.current = None;
            self.error_reset_seen = false;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ratebench_canopen::NodeId;

    fn emcy(code: u16) -> Emcy {
        Emcy {
            node: NodeId::new(1).unwrap(),
            error_code: code,
            error_register: 0x03,
            vendor: [1, 2, 3, 4, 5],
        }
    }

    #[test]
    fn a_fault_without_emcy_shows_0x603f_and_a_reset_clears_it() {
        let mut t = ErrorTrack::default();
        t.on_state(Some(DriveState::OperationEnabled));
        assert!(!t.take_read_wanted());
        // The fault bit rises, no EMCY: the read is asked for once; its code is the error.
        t.on_state(Some(DriveState::FaultReactionActive));
        t.on_state(Some(DriveState::Fault));
        assert!(t.take_read_wanted());
        assert!(!t.take_read_wanted());
        assert_eq!(t.current(), None);
        t.on_error_code(0x2310);
        let e = t.current().unwrap();
        assert_eq!((e.code, e.register, e.source), (0x2310, None, "0x603F"));
        assert_eq!(e.view().code, "0x2310");
        assert_eq!(e.view().register, None);
        // Unknown states change nothing.
        t.on_state(None);
        assert!(!t.take_read_wanted());
        // Out of fault (fault reset), no EMCY 0x0000: 0x603F = 0 clears the error.
        t.on_state(Some(DriveState::SwitchOnDisabled));
        assert!(t.take_read_wanted());
        assert!(t.current().is_some());
        t.on_error_code(0);
        assert_eq!(t.current(), None);
    }

    #[test]
    fn an_emcy_keeps_its_details_unless_0x603f_names_another_error() {
        let mut t = ErrorTrack::default();
        t.on_state(Some(DriveState::OperationEnabled));
        t.on_emcy(&emcy(0x2310));
        t.on_state(Some(DriveState::Fault));
        assert!(t.take_read_wanted());
        t.on_error_code(0x2310);
        let e = t.current().unwrap();
        assert_eq!((e.register, e.source), (Some(0x03), "emcy"));
        assert_eq!(e.view().vendor.as_deref(), Some("0102030405"));
        // 0x603F is the drive's current error: another code replaces the EMCY's.
        t.on_error_code(0x7500);
        assert_eq!(t.current().unwrap().code, 0x7500);
        assert_eq!(t.current().unwrap().source, "0x603F");
        // A late read of 0 while still in fault does not clear it.
        t.on_error_code(0);
        assert!(t.current().is_some());
        // The error reset (EMCY 0x0000) clears it once the drive is out of fault, not before.
        t.on_emcy(&emcy(0));
        t.on_state(Some(DriveState::Fault));
        assert!(t.current().is_some());
        t.on_state(Some(DriveState::SwitchOnDisabled));
        assert_eq!(t.current(), None);
        // Out of fault, a non-zero 0x603F (a drive that keeps its last code) is not an error.
        t.on_error_code(0x2310);
        assert_eq!(t.current(), None);
    }
}
