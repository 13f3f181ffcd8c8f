//! The crate's one error type.

use crate::sdo::AbortCode;

/// Everything that can go wrong when decoding, encoding or configuring CANopen messages.
///
/// Each variant names the input that was wrong (COB-ID, object index, config key), the value
/// that was found and what was allowed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum Error {
    /// The frame has a 29-bit identifier; CANopen (CiA 301) uses 11-bit identifiers only.
    #[error(
        "{what}: frame has the extended (29-bit) identifier {id:#010x}, CANopen uses 11-bit identifiers"
    )]
    ExtendedId {
        /// What was being decoded.
        what: &'static str,
        /// The raw 29-bit identifier.
        id: u32,
    },
    /// The frame is a remote (RTR) frame where a data frame was expected.
    #[error("{what}: COB-ID {id:#05x} is a remote frame, expected a data frame")]
    RemoteFrame {
        /// What was being decoded.
        what: &'static str,
        /// The COB-ID.
        id: u16,
    },
    /// The frame's COB-ID is not one of the message being decoded.
    #[error("{what}: COB-ID {id:#05x} is not allowed, expected {expected}")]
    WrongId {
        /// What was being decoded.
        what: &'static str,
        /// The COB-ID found.
        id: u16,
        /// The COB-ID or range that was allowed.
        expected: &'static str,
    },
    /// The frame has the wrong number of data bytes.
    #[error("{what}: COB-ID {id:#05x} has {len} data bytes, expected {expected}")]
    Length {
        /// What was being decoded.
        what: &'static str,
        /// The COB-ID.
        id: u16,
        /// The number of data bytes found.
        len: usize,
        /// The allowed length(s).
        expected: &'static str,
    },
    /// A node-ID outside 1..=127.
    #[error("node-ID {0} is out of range, allowed 1..=127")]
    NodeId(u8),
    /// A byte that is no NMT command specifier.
    #[error("NMT: command specifier {0:#04x} is unknown, allowed 0x01, 0x02, 0x80, 0x81, 0x82")]
    NmtCommand(u8),
    /// A heartbeat state byte that is no NMT state.
    #[error(
        "heartbeat from node {node}: state byte {state:#04x} is unknown, allowed 0x00, 0x04, 0x05, 0x7f"
    )]
    HeartbeatState {
        /// The node that sent it.
        node: u8,
        /// The state byte.
        state: u8,
    },
    /// A SYNC counter outside 1..=240.
    #[error("SYNC: counter {0} is out of range, allowed 1..=240")]
    SyncCounter(u8),
    /// A PDO number outside 1..=4.
    #[error("PDO number {0} is out of range, allowed 1..=4")]
    PdoNumber(u8),
    /// A PDO mapping entry with a bit length of 0 or more than 64.
    #[error(
        "PDO mapping entry {index:#06x}:{subindex:#04x}: bit length {bits} is out of range, allowed 1..=64"
    )]
    MappingBits {
        /// Object index.
        index: u16,
        /// Object subindex.
        subindex: u8,
        /// The bit length found.
        bits: u8,
    },
    /// A PDO mapping longer than the 64 bits of a CAN frame.
    #[error("PDO mapping has {bits} bits in total, a CAN frame holds at most 64")]
    MappingTooLong {
        /// Total bits of all entries.
        bits: u32,
    },
    /// A PDO frame shorter than its mapping.
    #[error("PDO COB-ID {id:#05x}: {len} data bytes, the mapping needs {needed}")]
    PdoTooShort {
        /// The COB-ID.
        id: u16,
        /// Data bytes found.
        len: usize,
        /// Data bytes the mapping needs.
        needed: usize,
    },
    /// A different number of values than the mapping has entries.
    #[error("PDO mapping has {expected} entries, {found} values were given")]
    PdoValueCount {
        /// Entries in the mapping.
        expected: usize,
        /// Values given.
        found: usize,
    },
    /// A value that does not fit the bit length of its mapping entry.
    #[error(
        "PDO mapping entry {index:#06x}:{subindex:#04x}: value {value} does not fit in {bits} bits"
    )]
    PdoValueOverflow {
        /// Object index.
        index: u16,
        /// Object subindex.
        subindex: u8,
        /// The value given (as a signed number when it was one).
        value: i128,
        /// The entry's bit length.
        bits: u8,
    },
    /// A PDO transmission type that is reserved (241..=251).
    #[error("PDO transmission type {0} is reserved, allowed 0..=240 and 252..=255")]
    TransmissionType(u8),
    /// The SDO command specifier is unknown or not one this crate supports (block transfers).
    #[error(
        "SDO {direction} for {index:#06x}:{subindex:#04x}: command byte {command:#04x} is unknown or unsupported (expedited and segmented transfers and aborts are, block transfers are not)"
    )]
    SdoCommand {
        /// `request` or `response`.
        direction: &'static str,
        /// The command byte.
        command: u8,
        /// Object index from the frame.
        index: u16,
        /// Object subindex from the frame.
        subindex: u8,
    },
    /// The SDO peer aborted the transfer.
    #[error("SDO transfer of {index:#06x}:{subindex:#04x} aborted: {code}")]
    SdoAbort {
        /// Object index.
        index: u16,
        /// Object subindex.
        subindex: u8,
        /// The abort code.
        code: AbortCode,
    },
    /// An SDO reply for a different object or of a different kind than the request.
    #[error(
        "SDO reply for {found_index:#06x}:{found_subindex:#04x} ({found_kind}) does not match the request for {index:#06x}:{subindex:#04x} ({kind})"
    )]
    SdoMismatch {
        /// Requested index.
        index: u16,
        /// Requested subindex.
        subindex: u8,
        /// Requested kind (upload/download).
        kind: &'static str,
        /// Index in the reply.
        found_index: u16,
        /// Subindex in the reply.
        found_subindex: u8,
        /// Kind of the reply.
        found_kind: &'static str,
    },
    /// No SDO reply arrived in time.
    #[error("SDO transfer of {index:#06x}:{subindex:#04x} timed out after {waited_ms} ms")]
    SdoTimeout {
        /// Object index.
        index: u16,
        /// Object subindex.
        subindex: u8,
        /// How long the client waited.
        waited_ms: u128,
    },
    /// Expedited SDO data of a length outside 1..=4.
    #[error("expedited SDO data has {0} bytes, allowed 1..=4")]
    SdoDataLength(usize),
    /// An object-dictionary value of the wrong type for the object.
    #[error(
        "object {index:#06x}:{subindex:#04x}: value of type {found} given, the object is {expected}"
    )]
    ValueType {
        /// Object index.
        index: u16,
        /// Object subindex.
        subindex: u8,
        /// The object's type.
        expected: &'static str,
        /// The given type.
        found: &'static str,
    },
    /// An object missing from an object dictionary.
    #[error("object {index:#06x}:{subindex:#04x} does not exist in the object dictionary")]
    NoObject {
        /// Object index.
        index: u16,
        /// Object subindex.
        subindex: u8,
    },
    /// A configuration value outside what is allowed.
    #[error("config `{key}`: {value} is not allowed, {allowed}")]
    Config {
        /// The config key.
        key: String,
        /// The value found.
        value: String,
        /// What is allowed.
        allowed: String,
    },
    /// A decoded reading that is not a finite number (an f32 field holding NaN or infinity).
    #[error("accelerometer field `{field}`: decoded value {value} is not finite")]
    NonFinite {
        /// Which field.
        field: &'static str,
        /// The value.
        value: f64,
    },
    /// A value that does not fit the field's raw type when encoding.
    #[error("accelerometer field `{field}`: {value_g} g is raw {raw}, outside the range of {kind}")]
    RawOverflow {
        /// Which field.
        field: &'static str,
        /// The value in g.
        value_g: f64,
        /// The raw value it scales to.
        raw: f64,
        /// The raw type.
        kind: &'static str,
    },
    /// A CiA 402 statusword that matches none of the state patterns.
    #[error("CiA 402 statusword {0:#06x} matches no state of the drive state machine")]
    Statusword(u16),
    /// A mode of operation this crate does not know.
    #[error("CiA 402 mode of operation {0} is unknown")]
    Mode(i8),
    /// A raw encoder position at or above the counter's range.
    #[error("encoder position {raw} is outside the counter range 0..{range}")]
    PositionRange {
        /// The raw position.
        raw: u64,
        /// The counter modulus.
        range: u64,
    },
    /// The frame type refused to build a frame (identifier or length it does not support).
    #[error("could not build a frame with COB-ID {id:#05x} and {len} data bytes")]
    FrameBuild {
        /// The COB-ID.
        id: u16,
        /// Data bytes.
        len: usize,
    },
}

/// The crate's result type.
pub type Result<T, E = Error> = core::result::Result<T, E>;
