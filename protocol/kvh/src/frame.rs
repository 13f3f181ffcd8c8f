//! One KVH message: layout, validated field types, CRC, encoder and strict parser.

use std::fmt;

use crc::{CRC_32_MPEG_2, Crc, Table};

use crate::channel::Field;
use crate::error::Error;

/// Header of a format A frame (36 bytes), big-endian.
pub const HEADER_A: u32 = 0xFE81_FF55;
/// Header of a format B frame (40 bytes, with a µs timestamp), big-endian.
pub const HEADER_B: u32 = 0xFE81_FF56;
/// Length of the shorter frame (format A).
pub const MIN_FRAME_LEN: usize = 36;
/// Length of the longer frame (format B).
pub const MAX_FRAME_LEN: usize = 40;

/// CRC-32/MPEG-2 with the `crc` crate's slice-by-16 tables (16 KiB, built at compile time).
pub(crate) static CRC: Crc<u32, Table<16>> = Crc::<u32, Table<16>>::new(&CRC_32_MPEG_2);

/// CRC-32/MPEG-2 of `bytes` (poly 0x04C11DB7, init 0xFFFFFFFF, not reflected, xorout 0), the
/// frame check of every KVH message. Check value: `crc32_mpeg2(b"123456789") == 0x0376_E6E7`.
pub fn crc32_mpeg2(bytes: &[u8]) -> u32 {
    CRC.checksum(bytes)
}

/// The two message layouts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Format {
    /// 36 bytes, header `FE 81 FF 55`, no timestamp.
    A,
    /// 40 bytes, header `FE 81 FF 56`, a u32 µs timestamp before the status byte.
    B,
}

impl Format {
    /// The frame length in bytes, CRC included.
    pub const fn frame_len(self) -> usize {
        match self {
            Format::A => MIN_FRAME_LEN,
            Format::B => MAX_FRAME_LEN,
        }
    }

    /// The 4-byte header, big-endian.
    pub const fn header(self) -> u32 {
        match self {
            Format::A => HEADER_A,
            Format::B => HEADER_B,
        }
    }

    /// The format whose header is `header`, if any.
    pub const fn from_header(header: u32) -> Option<Format> {
        match header {
            HEADER_A => Some(Format::A),
            HEADER_B => Some(Format::B),
            _ => None,
        }
    }
}

impl fmt::Display for Format {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Format::A => "A",
            Format::B => "B",
        })
    }
}

/// A sensor axis.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Axis {
    /// X axis.
    X,
    /// Y axis.
    Y,
    /// Z axis.
    Z,
}

impl Axis {
    /// X, Y, Z in order.
    pub const ALL: [Axis; 3] = [Axis::X, Axis::Y, Axis::Z];

    /// 0 for X, 1 for Y, 2 for Z: the index into [`Frame::gyro`] and [`Frame::accel`].
    pub const fn index(self) -> usize {
        match self {
            Axis::X => 0,
            Axis::Y => 1,
            Axis::Z => 2,
        }
    }
}

/// The status byte: bits 0–2 say gyro X/Y/Z valid, bits 4–6 accel X/Y/Z valid; bits 3 and 7
/// are always 0, so a `Status` with them set cannot be built.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Status(u8);

impl Status {
    /// Every sensor valid: 0x77, the normal value.
    pub const NORMAL: Status = Status(0x77);
    /// No sensor valid: 0x00.
    pub const NONE_VALID: Status = Status(0);
    /// The bits that may be set.
    pub const DEFINED_BITS: u8 = 0x77;

    /// The status with these bits, or [`Error::ReservedStatusBits`] if bit 3 or 7 is set.
    pub const fn from_bits(bits: u8) -> Result<Status, Error> {
        if bits & !Self::DEFINED_BITS != 0 {
            Err(Error::ReservedStatusBits(bits))
        } else {
            Ok(Status(bits))
        }
    }

    /// The raw byte.
    pub const fn bits(self) -> u8 {
        self.0
    }

    /// Whether the gyro on `axis` is valid.
    pub const fn gyro_valid(self, axis: Axis) -> bool {
        self.0 & (1 << axis.index()) != 0
    }

    /// Whether the accelerometer on `axis` is valid.
    pub const fn accel_valid(self, axis: Axis) -> bool {
        self.0 & (0x10 << axis.index()) != 0
    }

    /// Whether the sensor behind `field` is valid.
    pub const fn field_valid(self, field: Field) -> bool {
        if field.is_gyro() {
            self.gyro_valid(field.axis())
        } else {
            self.accel_valid(field.axis())
        }
    }

    /// Whether all six sensors are valid (the byte is 0x77).
    pub const fn all_valid(self) -> bool {
        self.0 == Self::NORMAL.0
    }

    /// This status with the gyro on `axis` marked valid or not.
    #[must_use]
    pub const fn with_gyro_valid(self, axis: Axis, valid: bool) -> Status {
        self.with_bit(1 << axis.index(), valid)
    }

    /// This status with the accelerometer on `axis` marked valid or not.
    #[must_use]
    pub const fn with_accel_valid(self, axis: Axis, valid: bool) -> Status {
        self.with_bit(0x10 << axis.index(), valid)
    }

    const fn with_bit(self, bit: u8, on: bool) -> Status {
        if on {
            Status(self.0 | bit)
        } else {
            Status(self.0 & !bit)
        }
    }
}

impl Default for Status {
    fn default() -> Self {
        Status::NORMAL
    }
}

impl TryFrom<u8> for Status {
    type Error = Error;
    fn try_from(bits: u8) -> Result<Self, Error> {
        Status::from_bits(bits)
    }
}

/// A sequence number, 0..=127, incremented by one per message and wrapping from 127 to 0.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Default)]
pub struct Sequence(u8);

impl Sequence {
    /// The largest sequence number.
    pub const MAX: u8 = 127;

    /// The sequence number `n`, or [`Error::SequenceOutOfRange`] if `n > 127`.
    pub const fn new(n: u8) -> Result<Sequence, Error> {
        if n > Self::MAX {
            Err(Error::SequenceOutOfRange(n))
        } else {
            Ok(Sequence(n))
        }
    }

    /// `n` modulo 128: a counter of any width becomes a sequence number.
    pub const fn wrapping(n: u64) -> Sequence {
        Sequence((n & 0x7F) as u8)
    }

    /// The number, 0..=127.
    pub const fn get(self) -> u8 {
        self.0
    }

    /// The next number, 127 wrapping to 0.
    #[must_use]
    pub const fn next(self) -> Sequence {
        Sequence((self.0 + 1) & 0x7F)
    }

    /// How many steps forward from `earlier` to `self`, modulo 128 (0..=127).
    pub const fn steps_since(self, earlier: Sequence) -> u8 {
        self.0.wrapping_sub(earlier.0) & 0x7F
    }
}

impl TryFrom<u8> for Sequence {
    type Error = Error;
    fn try_from(n: u8) -> Result<Self, Error> {
        Sequence::new(n)
    }
}

/// One KVH message.
///
/// The format follows from [`Frame::timestamp_us`]: `None` is format A, `Some` is format B, so
/// a frame cannot be inconsistent with its layout.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Frame {
    /// Gyro X, Y, Z: angular rate or delta angle, in rad or deg, as the device is configured.
    /// Not converted here; the consumer that knows the configuration converts.
    pub gyro: [f32; 3],
    /// Accelerometer X, Y, Z in g.
    pub accel: [f32; 3],
    /// Which sensors are valid.
    pub status: Status,
    /// Sequence number, wrapping at 128.
    pub sequence: Sequence,
    /// Temperature as the device reports it: whole degrees (°C or °F, as configured).
    pub temperature: i16,
    /// Format B's timestamp in µs (wraps at 2³² µs, about 71.6 min); `None` for format A.
    pub timestamp_us: Option<u32>,
}

impl Frame {
    /// The frame's format.
    pub const fn format(&self) -> Format {
        match self.timestamp_us {
            None => Format::A,
            Some(_) => Format::B,
        }
    }

    /// Its length on the wire: 36 or 40.
    pub const fn encoded_len(&self) -> usize {
        self.format().frame_len()
    }

    /// The value of `field`, or `None` if the status says that sensor is invalid or the value
    /// is not finite (NaN or infinite; a device never sends one with its valid bit set, but a
    /// frame built by hand might).
    pub fn field(&self, field: Field) -> Option<f32> {
        if !self.status.field_valid(field) {
            return None;
        }
        let axis = field.axis().index();
        let v = if field.is_gyro() {
            self.gyro[axis]
        } else {
            self.accel[axis]
        };
        v.is_finite().then_some(v)
    }

    /// Whether any value whose status bit is set is NaN or infinite.
    #[inline]
    pub fn has_non_finite_valid_value(&self) -> bool {
        // Branch-free: bit i of `bad` is set if value i has an all-ones exponent, laid out
        // like the status byte (gyro in bits 0-2, accel in bits 4-6).
        const EXP: u32 = 0x7F80_0000;
        let mut bad = 0u8;
        for i in 0..3 {
            bad |= u8::from(self.gyro[i].to_bits() & EXP == EXP) << i;
            bad |= u8::from(self.accel[i].to_bits() & EXP == EXP) << (4 + i);
        }
        bad & self.status.bits() != 0
    }

    /// The frame's bytes, CRC included, in a fixed array; the first [`Frame::encoded_len`]
    /// bytes are the frame (the rest are zero).
    pub fn to_array(&self) -> ([u8; MAX_FRAME_LEN], usize) {
        let mut out = [0u8; MAX_FRAME_LEN];
        let format = self.format();
        out[0..4].copy_from_slice(&format.header().to_be_bytes());
        for (i, v) in self.gyro.iter().enumerate() {
            out[4 + 4 * i..8 + 4 * i].copy_from_slice(&v.to_be_bytes());
        }
        for (i, v) in self.accel.iter().enumerate() {
            out[16 + 4 * i..20 + 4 * i].copy_from_slice(&v.to_be_bytes());
        }
        let mut at = 28;
        if let Some(ts) = self.timestamp_us {
            out[28..32].copy_from_slice(&ts.to_be_bytes());
            at = 32;
        }
        out[at] = self.status.bits();
        out[at + 1] = self.sequence.get();
        out[at + 2..at + 4].copy_from_slice(&self.temperature.to_be_bytes());
        let len = format.frame_len();
        let crc = crc32_mpeg2(&out[..len - 4]);
        out[len - 4..len].copy_from_slice(&crc.to_be_bytes());
        (out, len)
    }

    /// Appends the frame's bytes (CRC included) to `buf`.
    pub fn encode(&self, buf: &mut Vec<u8>) {
        let (bytes, len) = self.to_array();
        buf.extend_from_slice(&bytes[..len]);
    }

    /// Writes the frame's bytes to the start of `out` and returns their number, or
    /// [`Error::BufferTooSmall`].
    pub fn write_to(&self, out: &mut [u8]) -> Result<usize, Error> {
        let (bytes, len) = self.to_array();
        let available = out.len();
        let dst = out.get_mut(..len).ok_or(Error::BufferTooSmall {
            needed: len,
            available,
        })?;
        dst.copy_from_slice(&bytes[..len]);
        Ok(len)
    }

    /// Parses exactly one frame: `bytes` must be a whole frame of 36 or 40 bytes, with the
    /// matching header, a good CRC, no reserved status bit and a sequence number ≤ 127. For
    /// a stream of bytes use [`crate::Decoder`] instead, which resynchronises.
    pub fn decode(bytes: &[u8]) -> Result<Frame, Error> {
        let len = bytes.len();
        let format = match len {
            MIN_FRAME_LEN => Format::A,
            MAX_FRAME_LEN => Format::B,
            _ => return Err(Error::WrongLength { len }),
        };
        let found = match bytes.first_chunk::<4>() {
            Some(h) => u32::from_be_bytes(*h),
            None => return Err(Error::WrongLength { len }),
        };
        if found != format.header() {
            return Err(Error::BadHeader {
                len,
                found,
                expected: format.header(),
            });
        }
        match parse_checked(format, bytes) {
            Some(Ok(frame)) => Ok(frame),
            Some(Err(reason)) => Err(reason.into_error(format)),
            None => Err(Error::WrongLength { len }),
        }
    }
}

/// Why a frame with a good header was not accepted; [`crate::Rejection`] says where.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum RejectReason {
    /// The CRC carried by the frame does not match its bytes (a damaged or truncated frame,
    /// or header-like garbage).
    Crc {
        /// CRC in the frame's last four bytes.
        received: u32,
        /// CRC-32/MPEG-2 of the bytes before it.
        computed: u32,
    },
    /// The CRC is good but the status byte has bit 3 or 7 set.
    ReservedStatusBits(u8),
    /// The CRC is good but the sequence number is above 127.
    SequenceOutOfRange(u8),
}

impl RejectReason {
    /// The same as an [`Error`], for a frame of `format`.
    pub fn into_error(self, format: Format) -> Error {
        match self {
            RejectReason::Crc { received, computed } => Error::CrcMismatch {
                format,
                received,
                computed,
            },
            RejectReason::ReservedStatusBits(b) => Error::ReservedStatusBits(b),
            RejectReason::SequenceOutOfRange(n) => Error::SequenceOutOfRange(n),
        }
    }
}

/// Checks the CRC and the fields of the frame of `format` at the start of `bytes` (whose
/// header the caller has matched). `None` if `bytes` is shorter than the frame.
#[inline]
pub(crate) fn parse_checked(format: Format, bytes: &[u8]) -> Option<Result<Frame, RejectReason>> {
    match format {
        Format::A => {
            let b = bytes.first_chunk::<MIN_FRAME_LEN>()?;
            Some(parse_a(b))
        }
        Format::B => {
            let b = bytes.first_chunk::<MAX_FRAME_LEN>()?;
            Some(parse_b(b))
        }
    }
}

#[inline(always)]
fn be_u32(b: &[u8], at: usize) -> u32 {
    u32::from_be_bytes([b[at], b[at + 1], b[at + 2], b[at + 3]])
}

#[inline(always)]
fn be_f32(b: &[u8], at: usize) -> f32 {
    f32::from_bits(be_u32(b, at))
}

#[inline(always)]
fn check_crc<const N: usize>(b: &[u8; N]) -> Result<(), RejectReason> {
    let received = be_u32(b, N - 4);
    let computed = CRC.checksum(&b[..N - 4]);
    if received == computed {
        Ok(())
    } else {
        Err(RejectReason::Crc { received, computed })
    }
}

#[inline(always)]
fn fields(b: &[u8], at: usize, timestamp_us: Option<u32>) -> Result<Frame, RejectReason> {
    let status_bits = b[at];
    let seq = b[at + 1];
    let status = Status::from_bits(status_bits)
        .map_err(|_| RejectReason::ReservedStatusBits(status_bits))?;
    let sequence = Sequence::new(seq).map_err(|_| RejectReason::SequenceOutOfRange(seq))?;
    Ok(Frame {
        gyro: [be_f32(b, 4), be_f32(b, 8), be_f32(b, 12)],
        accel: [be_f32(b, 16), be_f32(b, 20), be_f32(b, 24)],
        status,
        sequence,
        temperature: i16::from_be_bytes([b[at + 2], b[at + 3]]),
        timestamp_us,
    })
}

#[inline]
fn parse_a(b: &[u8; MIN_FRAME_LEN]) -> Result<Frame, RejectReason> {
    check_crc(b)?;
    fields(b, 28, None)
}

#[inline]
fn parse_b(b: &[u8; MAX_FRAME_LEN]) -> Result<Frame, RejectReason> {
    check_crc(b)?;
    fields(b, 32, Some(be_u32(b, 28)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn status_bits_map_to_axes() {
        let s = Status::from_bits(0b0010_0001).unwrap();
        assert!(s.gyro_valid(Axis::X));
        assert!(!s.gyro_valid(Axis::Y));
        assert!(!s.gyro_valid(Axis::Z));
        assert!(!s.accel_valid(Axis::X));
        assert!(s.accel_valid(Axis::Y));
        assert!(!s.accel_valid(Axis::Z));
        assert!(!s.all_valid());
        let all = Axis::ALL.iter().fold(Status::NONE_VALID, |s, &a| {
            s.with_gyro_valid(a, true).with_accel_valid(a, true)
        });
        assert_eq!(all, Status::NORMAL);
        assert_eq!(Status::NORMAL.with_accel_valid(Axis::Z, false).bits(), 0x37);
        assert_eq!(Status::NORMAL.with_gyro_valid(Axis::Y, false).bits(), 0x75);
    }

    #[test]
    fn reserved_status_bits_are_rejected() {
        for bits in [0x08u8, 0x80, 0x88, 0xFF, 0x7F] {
            assert!(
                matches!(Status::from_bits(bits), Err(Error::ReservedStatusBits(b)) if b == bits)
            );
        }
        for bits in 0..=u8::MAX {
            assert_eq!(
                Status::from_bits(bits).is_ok(),
                bits & 0x88 == 0,
                "bits {bits:#04x}"
            );
        }
    }

    #[test]
    fn sequence_range_and_wrap() {
        assert!(Sequence::new(127).is_ok());
        assert!(matches!(
            Sequence::new(128),
            Err(Error::SequenceOutOfRange(128))
        ));
        assert_eq!(Sequence::new(127).unwrap().next().get(), 0);
        assert_eq!(Sequence::wrapping(130).get(), 2);
        let a = Sequence::new(120).unwrap();
        let b = Sequence::new(3).unwrap();
        assert_eq!(b.steps_since(a), 11);
        assert_eq!(a.steps_since(b), 117);
    }

    #[test]
    fn write_to_short_buffer_is_an_error() {
        let f = Frame {
            timestamp_us: Some(5),
            ..Frame::default()
        };
        let mut small = [0u8; 39];
        assert!(matches!(
            f.write_to(&mut small),
            Err(Error::BufferTooSmall {
                needed: 40,
                available: 39
            })
        ));
        let mut big = [0u8; 64];
        assert_eq!(f.write_to(&mut big).unwrap(), 40);
        assert_eq!(Frame::decode(&big[..40]).unwrap(), f);
    }
}
