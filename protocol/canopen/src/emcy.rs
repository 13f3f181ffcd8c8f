//! Emergency messages (COB-ID 0x080 + node): error code, error register, 5 vendor bytes.

use crate::{Error, NodeId, Result, build_frame, cob_id, node_of};
use embedded_can::Frame;

/// Base COB-ID of EMCY messages (0x080 itself is SYNC).
pub const EMCY_BASE: u16 = 0x080;

/// Error register (object 0x1001) bits and their meaning.
pub const ERROR_REGISTER_BITS: [(u8, &str); 7] = [
    (0x01, "generic error"),
    (0x02, "current"),
    (0x04, "voltage"),
    (0x08, "temperature"),
    (0x10, "communication error"),
    (0x20, "device profile specific"),
    (0x80, "manufacturer specific"),
];

/// An emergency message.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Emcy {
    /// The producing node.
    pub node: NodeId,
    /// The emergency error code (0x0000 = error reset / no error).
    pub error_code: u16,
    /// The error register (object 0x1001).
    pub error_register: u8,
    /// Manufacturer-specific bytes.
    pub vendor: [u8; 5],
}

impl Emcy {
    /// Decodes an EMCY frame (8 data bytes; error code little-endian).
    pub fn decode<F: Frame>(frame: &F) -> Result<Self> {
        const WHAT: &str = "EMCY";
        let id = cob_id(frame, WHAT)?;
        let node = node_of(id, EMCY_BASE, WHAT, "0x081..=0x0ff")?;
        let d = frame.data();
        let &[c0, c1, error_register, v0, v1, v2, v3, v4] = d else {
            return Err(Error::Length {
                what: WHAT,
                id,
                len: d.len(),
                expected: "8",
            });
        };
        Ok(Self {
            node,
            error_code: u16::from_le_bytes([c0, c1]),
            error_register,
            vendor: [v0, v1, v2, v3, v4],
        })
    }

    /// Encodes the EMCY frame.
    pub fn encode<F: Frame>(&self) -> Result<F> {
        let [c0, c1] = self.error_code.to_le_bytes();
        let v = self.vendor;
        build_frame(
            EMCY_BASE + u16::from(self.node.get()),
            &[c0, c1, self.error_register, v[0], v[1], v[2], v[3], v[4]],
        )
    }

    /// A description of the error code, see [`describe_error_code`].
    pub fn description(&self) -> &'static str {
        describe_error_code(self.error_code)
    }

    /// The names of the error-register bits that are set.
    pub fn error_register_flags(&self) -> Vec<&'static str> {
        ERROR_REGISTER_BITS
            .iter()
            .filter(|(bit, _)| self.error_register & bit != 0)
            .map(|(_, name)| *name)
            .collect()
    }
}

/// Exact codes of CiA 301 and CiA 402 that benches meet.
const CODES: &[(u16, &str)] = &[
    (0x0000, "error reset or no error"),
    (0x1000, "generic error"),
    (0x2310, "continuous over-current"),
    (0x2320, "short circuit / earth leakage"),
    (0x3210, "DC link over-voltage"),
    (0x3220, "DC link under-voltage"),
    (0x4210, "excess temperature, device"),
    (0x4310, "excess temperature, drive"),
    (0x5530, "data storage (EEPROM) error"),
    (0x6010, "software reset (watchdog)"),
    (0x7121, "motor blocked"),
    (0x7305, "incremental sensor 1 fault"),
    (0x7320, "position sensor error"),
    (0x8110, "CAN overrun (objects lost)"),
    (0x8120, "CAN in error passive mode"),
    (0x8130, "life guard or heartbeat error"),
    (0x8140, "recovered from bus off"),
    (0x8150, "CAN-ID collision"),
    (0x8210, "PDO not processed due to length error"),
    (0x8220, "PDO length exceeded"),
    (0x8240, "unexpected SYNC data length"),
    (0x8250, "RPDO timeout"),
    (0x8400, "velocity speed controller error"),
    (0x8500, "position controller error"),
    (0x8611, "following error"),
    (0x8612, "reference limit"),
];

/// Code classes (high byte, then high nibble) for codes not in the exact list.
const CLASSES: &[(u16, u16, &str)] = &[
    (0xFF00, 0x2100, "current, device input side"),
    (0xFF00, 0x2200, "current inside the device"),
    (0xFF00, 0x2300, "current, device output side"),
    (0xFF00, 0x3100, "mains voltage"),
    (0xFF00, 0x3200, "voltage inside the device"),
    (0xFF00, 0x3300, "output voltage"),
    (0xFF00, 0x4100, "ambient temperature"),
    (0xFF00, 0x4200, "device temperature"),
    (0xFF00, 0x4300, "drive temperature"),
    (0xFF00, 0x6100, "internal software"),
    (0xFF00, 0x6200, "user software"),
    (0xFF00, 0x6300, "data set"),
    (0xFF00, 0x7100, "power"),
    (0xFF00, 0x7300, "sensor"),
    (0xFF00, 0x8100, "communication"),
    (0xFF00, 0x8200, "protocol error"),
    (0xFF00, 0x8300, "torque control"),
    (0xFF00, 0xFF00, "device specific"),
    (0xF000, 0x1000, "generic error"),
    (0xF000, 0x2000, "current"),
    (0xF000, 0x3000, "voltage"),
    (0xF000, 0x4000, "temperature"),
    (0xF000, 0x5000, "device hardware"),
    (0xF000, 0x6000, "device software"),
    (0xF000, 0x7000, "additional modules"),
    (0xF000, 0x8000, "monitoring"),
    (0xF000, 0x9000, "external error"),
    (0xF000, 0xF000, "additional functions"),
];

/// A description of a CiA 301 / CiA 402 emergency error code: the exact meaning for common
/// codes, else the code's class, else "unknown error code".
pub fn describe_error_code(code: u16) -> &'static str {
    if let Some((_, d)) = CODES.iter().find(|(c, _)| *c == code) {
        return d;
    }
    CLASSES
        .iter()
        .find(|(mask, class, _)| code & mask == *class)
        .map_or("unknown error code", |(_, _, d)| d)
}
