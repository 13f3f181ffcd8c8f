//! KVH 1750 / 1760 / 1775 serial IMU message codec, without IO.
//!
//! Bytes go in, [`Frame`]s or "need more bytes" come out; frames go in, bytes come out. The
//! crate reads nothing and spawns nothing: a serial port, a pty, a file or a test vector are all
//! just byte slices to it.
//!
//! # Wire format
//!
//! All fields are big-endian. Offsets in bytes:
//!
//! | field         | format A (36 B) | format B (40 B) |
//! |---------------|-----------------|-----------------|
//! | header        | 0..4 `FE 81 FF 55` | 0..4 `FE 81 FF 56` |
//! | gyro X, Y, Z  | 4..16, 3 × f32  | 4..16, 3 × f32  |
//! | accel X, Y, Z | 16..28, 3 × f32, g | 16..28, 3 × f32, g |
//! | timestamp     | —               | 28..32, u32, µs |
//! | status        | 28              | 32              |
//! | sequence      | 29, 0..=127     | 33, 0..=127     |
//! | temperature   | 30..32, i16     | 34..36, i16     |
//! | CRC-32        | 32..36          | 36..40          |
//!
//! The CRC is CRC-32/MPEG-2 (poly 0x04C11DB7, init 0xFFFFFFFF, not reflected, xorout 0; check
//! value 0x0376E6E7 on `"123456789"`), computed by the [`crc`] crate over every byte before the
//! CRC, header included.
//!
//! The gyro fields carry whatever the device is configured to output: angular rate or delta
//! angle (integrated over one sample period), in rad or deg. The crate does not know which and
//! does not convert; the consumer that knows the device's configuration (and, for delta angle,
//! its sample rate) converts to the rate unit it needs.
//!
//! # Decoding
//!
//! [`Decoder`] works mini-redis style on a buffer the caller owns: [`Decoder::decode`] returns
//! either a frame and how many bytes it used, or [`Decoded::Incomplete`] with how many bytes
//! the caller may drop (skipped garbage) and how many it needs before it can say more. "Need
//! more bytes" is a value, never an error: a bad frame is counted in [`DecoderStats`] and
//! skipped, so decoding has no error path at all. [`StreamDecoder`] wraps it with a 40-byte
//! carry buffer for callers that get bytes in arbitrary chunks and do not want to keep a
//! buffer. Neither allocates.
//!
//! By default one stream may mix formats A and B (a device is configured to one, but a
//! decoder that accepts both needs no configuration); [`Decoder::with_formats`] restricts it
//! to one, and then the other format's header is treated as garbage.
//!
//! The decoder resynchronises: after garbage, a truncated frame or a bad CRC it slides one
//! byte on and searches for the next header, so a frame that starts inside a damaged one is
//! still found. A frame that fails its CRC is never passed on.
//!
//! # Commands
//!
//! [`command`]: the ASCII commands and replies of the configuration mode (`=CONFIG`, `?BIT`,
//! `=DR`/`?DR`, `=BAUD`/`?BAUD`, `?TEMP`) and the binary BIT message, both sides.
//!
//! # Channels
//!
//! [`ChannelMap`] (deserialisable from a config file) maps a frame's fields to ratebench's
//! gyro, tangential-accelerometer and centripetal-accelerometer channels; fields whose status
//! bit says invalid map to `None`.
//!
//! # Crate features
//!
//! - `codec` (off by default): `KvhCodec`, a `tokio_util::codec::{Decoder, Encoder}` over
//!   [`Decoder`], so a `tokio_serial::SerialStream` (or any `AsyncRead`) becomes a stream of
//!   frames with `FramedRead` / `SerialFramed`. Pulls in `tokio-util` and `bytes`.

#![deny(missing_docs)]

mod channel;
#[cfg(feature = "codec")]
mod codec;
pub mod command;
mod decoder;
mod error;
mod frame;

pub use channel::{ChannelMap, ChannelSample, Field};
#[cfg(feature = "codec")]
pub use codec::KvhCodec;
pub use decoder::{
    Decoded, Decoder, DecoderStats, Formats, RejectReason, Rejection, StreamDecoder,
};
pub use error::Error;
pub use frame::{
    Axis, Format, Frame, HEADER_A, HEADER_B, MAX_FRAME_LEN, MIN_FRAME_LEN, Sequence, Status,
    crc32_mpeg2,
};
