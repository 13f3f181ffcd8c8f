//! The crate's error type.

use crate::channel::Field;
use crate::frame::Format;

/// Everything that can go wrong in this crate.
///
/// The streaming decoders never return it for bad bytes: they count and skip them (see
/// [`crate::DecoderStats`] and [`crate::Rejection`]). It comes from the strict one-frame parser
/// [`crate::Frame::decode`], from constructors that validate a value, from encoding into a
/// too-small slice, from a bad [`crate::ChannelMap`] and, with the `codec` feature, from IO.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum Error {
    /// A status byte has bit 3 or bit 7 set; only bits 0–2 (gyro X/Y/Z valid) and 4–6 (accel
    /// X/Y/Z valid) are defined and the others are always 0.
    #[error(
        "KVH status byte 0x{0:02X} has reserved bit 3 or 7 set (allowed: bits 0-2 and 4-6, mask 0x77)"
    )]
    ReservedStatusBits(u8),

    /// A text reply that is none of the device's replies.
    #[error("KVH reply {0:?} is not a reply of the device (CONFIG, DR, BAUD, TEMP, INVALID)")]
    Reply(String),

    /// A BIT message that is missing, cut short or fails its checksum.
    #[error("KVH BIT message: {0}")]
    Bit(String),

    /// A sequence number above 127.
    #[error("KVH sequence number {0} is out of range (allowed 0..=127)")]
    SequenceOutOfRange(u8),

    /// [`crate::Frame::decode`] got a slice whose length is not that of a frame.
    #[error(
        "KVH frame slice of {len} bytes: a frame is 36 bytes (format A) or 40 bytes (format B)"
    )]
    WrongLength {
        /// Length of the slice given.
        len: usize,
    },

    /// The first four bytes are not a KVH header, or are the header of the other format than
    /// the slice length implies.
    #[error(
        "KVH frame of {len} bytes starts with {found:08X}; expected {expected:08X} for that length"
    )]
    BadHeader {
        /// Length of the slice given.
        len: usize,
        /// The first four bytes, big-endian.
        found: u32,
        /// The header that the length calls for.
        expected: u32,
    },

    /// The CRC carried by a frame does not match the CRC of its bytes.
    #[error(
        "KVH format {format} frame CRC mismatch: frame carries 0x{received:08X}, its bytes give 0x{computed:08X}"
    )]
    CrcMismatch {
        /// The frame's format.
        format: Format,
        /// CRC in the frame's last four bytes.
        received: u32,
        /// CRC-32/MPEG-2 of the bytes before it.
        computed: u32,
    },

    /// [`crate::Frame::write_to`] was given a slice too short for the frame.
    #[error("output buffer of {available} bytes is too small for a {needed}-byte KVH frame")]
    BufferTooSmall {
        /// Bytes the frame needs.
        needed: usize,
        /// Bytes the slice has.
        available: usize,
    },

    /// A channel is mapped to a field of the wrong kind (a gyro channel from an accelerometer
    /// field, or an accelerometer channel from a gyro field).
    #[error("KVH channel map: `{channel}` = \"{field}\", but it must be {allowed}")]
    ChannelKind {
        /// The channel key: `gyro`, `tangential` or `centripetal`.
        channel: &'static str,
        /// The field it was mapped to.
        field: Field,
        /// What is allowed for that channel.
        allowed: &'static str,
    },

    /// A field name that is none of the six.
    #[error(
        "unknown KVH field \"{name}\"; allowed: gyro_x, gyro_y, gyro_z, accel_x, accel_y, accel_z"
    )]
    UnknownField {
        /// The name given.
        name: String,
    },

    /// `tangential` and `centripetal` are mapped to the same field.
    #[error(
        "KVH channel map: `tangential` and `centripetal` are both \"{0}\"; they must be different accelerometer axes"
    )]
    DuplicateChannel(Field),

    /// An IO error from the stream under a [`crate::KvhCodec`].
    #[cfg(feature = "codec")]
    #[error("IO error on the KVH byte stream: {0}")]
    Io(#[from] std::io::Error),
}
