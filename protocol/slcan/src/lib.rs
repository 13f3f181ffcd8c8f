//! slcan (Lawicel) ASCII CAN protocol, adapter side and host side, without IO.
//!
//! slcan is the line protocol of USB–CAN adapters such as the Lawicel CANUSB, CANable and
//! USBtin, and of the Linux `slcan` line discipline. Every line is ASCII, ends in CR (0x0D),
//! and a failed command is answered by a lone BEL (0x07).
//!
//! | line | meaning |
//! |------|---------|
//! | `tiiiL<data>` / `TiiiiiiiiL<data>` | data frame, standard (3 hex digits) or extended (8) id, DLC `L` 0..8, 2·L hex digits |
//! | `riiiL` / `RiiiiiiiiL` | remote frame |
//! | … `tttt` | adapter → host only, after `Z1`: a millisecond time stamp, 4 hex digits, rolling at 60000 (`0xEA60`) |
//! | `O` `L` `C` | open, open listen-only, close |
//! | `S0`..`S8` | 10k 20k 50k 100k 125k 250k 500k **800k** 1M bit/s ([`Bitrate`]) |
//! | `sxxyy` | BTR0/BTR1 bus timing |
//! | `Z1` / `Z0` | time stamps on / off |
//! | `V` `N` `F` | read version, serial number, status flags; replies `Vxxxx` `Nxxxx` `Fxx` |
//! | `z` / `Z` | adapter → host: frame queued (Lawicel reply to `t`/`r` and `T`/`R`) |
//! | `s<a/w/p/b><rx:3><tx:3>` | adapter → host: bus state and error counters, e.g. `sb256256` (Linux slcan) |
//! | `e<n><causes>` | adapter → host: bus error causes, e.g. `e1a` (Linux slcan) |
//!
//! Output uses upper-case hex; input accepts either case.
//!
//! # The two sides
//! - Host side (ratebench talking to a real adapter): [`Command::encode`] writes commands and
//!   frames to send, [`HostDecoder`] turns the adapter's byte stream into [`Message`]s.
//! - Adapter side (a virtual adapter on a pty, as the virtual bench runs it):
//!   [`AdapterDecoder`] turns the host's byte stream into [`Command`]s, [`Message::encode`]
//!   writes the replies, and [`Adapter`] keeps the channel state (open, bit rate, time stamps)
//!   and picks the reply to each command.
//!
//! Frames are any [`embedded_can::Frame`]: SocketCAN's, a replayed log's, an in-memory bus's.
//! Only classical CAN is carried (DLC 0..=8); encoding an FD frame is an
//! [`Error::Unencodable`].
//!
//! # Streams and bad input
//! A [`Decoder`] takes bytes in pieces of any size and yields one [`Decoded`] per line:
//! an item, an error (the bad line is named, with its byte offset, and skipped to its CR),
//! or "need more bytes". Unknown lines are error values for the caller to count; nothing
//! panics, whatever the bytes.
//!
//! Time stamps need no decoder state: a frame line's DLC fixes its data length, so four extra
//! hex digits can only be a time stamp. The host decoder accepts frames with and without them.
//!
//! # Crate features
//! - `codec`: `codec::HostCodec` and `codec::AdapterCodec`, `tokio_util::codec`
//!   decoders/encoders over the pure decoder and encoders, for `Framed` on a serial port or
//!   pty. Off by default.
#![deny(missing_docs)]

mod adapter;
mod command;
mod decoder;
mod error;
mod frame;
mod message;
mod types;

#[cfg(feature = "codec")]
pub mod codec;

pub use adapter::{Adapter, OpenMode, Reaction};
pub use command::Command;
pub use decoder::{DecodeIter, Decoded, Decoder};
pub use error::Error;
pub use message::{MAX_ID_TEXT, Message};
pub use types::{Bitrate, BusErrorKind, BusState, StatusFlags, Timestamp};

/// Carriage return: ends every line.
pub const CR: u8 = b'\r';
/// Bell: the adapter's "command failed" reply.
pub const BEL: u8 = 0x07;
/// The longest line a decoder accepts, terminator excluded. The longest valid frame line is
/// 30 bytes (`T`, 8 id digits, DLC, 16 data digits, 4 time stamp digits).
pub const MAX_LINE: usize = 64;

/// The host side's decoder: the adapter's bytes in, [`Message`]s out.
pub type HostDecoder<F> = Decoder<Message<F>>;
/// The adapter side's decoder: the host's bytes in, [`Command`]s out.
pub type AdapterDecoder<F> = Decoder<Command<F>>;

/// A line type a [`Decoder`] can produce: [`Message`] or [`Command`].
pub trait SlcanLine: Sized {
    /// Parses one line without its terminator; `offset` is the line's byte offset in the
    /// stream, for error messages.
    fn parse_line(line: &[u8], offset: u64) -> Result<Self, Error>;
    /// What a lone BEL at `offset` means on this side.
    fn from_bel(offset: u64) -> Result<Self, Error>;
}
