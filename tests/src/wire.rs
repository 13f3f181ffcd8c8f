//! CANopen on the wire: picking the drive's controlword out of the frames on the bus.

use embedded_can::Frame as _;
use socketcan::CanFrame;

/// The drive's node-ID in the virtual bench's profile.
pub const DRIVE_NODE: u32 = 1;

/// The controlword of an RPDO1 frame of the drive (COB-ID 0x200 + node; the controlword is its
/// first mapped object, 16 bits little-endian, in every mapping the profile uses).
pub fn controlword(frame: &CanFrame) -> Option<u16> {
    let id = match frame.id() {
        embedded_can::Id::Standard(s) => u32::from(s.as_raw()),
        embedded_can::Id::Extended(_) => return None,
    };
    if id != 0x200 + DRIVE_NODE || frame.data().len() < 2 {
        return None;
    }
    Some(u16::from_le_bytes([frame.data()[0], frame.data()[1]]))
}

/// Whether a controlword is the CiA 402 "quick stop" command (bit 1 set, bit 2 clear: xxxx x01x
/// without the fault-reset bit), e.g. 0x0002.
pub fn is_quick_stop(cw: u16) -> bool {
    cw & 0x0086 == 0x0002
}

/// The 11-bit identifier of a standard frame.
pub fn std_id(frame: &CanFrame) -> Option<u16> {
    match frame.id() {
        embedded_can::Id::Standard(s) => Some(s.as_raw()),
        embedded_can::Id::Extended(_) => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quick_stop_controlwords() {
        assert!(is_quick_stop(0x0002));
        assert!(is_quick_stop(0x000A));
        for cw in [0x0000, 0x0006, 0x0007, 0x000F, 0x0080, 0x0082] {
            assert!(!is_quick_stop(cw), "{cw:#06x}");
        }
    }
}
