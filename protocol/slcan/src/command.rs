//! What the host sends to the adapter: [`Command`].

use embedded_can::Frame;

use crate::error::{Error, Fault};
use crate::frame::{encode_frame, hex_u32, parse_frame, push_hex};
use crate::types::Bitrate;
use crate::{CR, SlcanLine};

/// One line from the host to the adapter.
///
/// Encoded by the host side ([`Command::encode`]), decoded by the adapter side
/// ([`AdapterDecoder`](crate::AdapterDecoder)).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Command<F> {
    /// A bare CR. Hosts send it to flush a half-typed line (python-can sends one while setting
    /// the bit rate); adapters answer CR.
    Empty,
    /// `O`: open the channel (join the bus).
    Open,
    /// `L`: open the channel listen-only (no ACKs, no transmission).
    ListenOnly,
    /// `C`: close the channel.
    Close,
    /// `S0`..`S8`: select a standard bit rate (only while closed).
    SetBitrate(Bitrate),
    /// `sxxyy`: set the SJA1000 bus timing registers BTR0 and BTR1 directly.
    SetBtr {
        /// BTR0.
        btr0: u8,
        /// BTR1.
        btr1: u8,
    },
    /// `Z1` (on) / `Z0` (off): append a millisecond time stamp to received frames.
    Timestamps(bool),
    /// `V`: read the version.
    ReadVersion,
    /// `N`: read the serial number.
    ReadSerial,
    /// `F`: read (and clear) the status flags.
    ReadStatus,
    /// `tiiiL…`, `TiiiiiiiiL…`, `riiiL`, `RiiiiiiiiL`: transmit a frame.
    Transmit(F),
}

const UNKNOWN_COMMAND: &str = "command (one of CR O L C S s Z V N F t T r R)";

fn exact(line: &[u8], n: usize, expected: &'static str) -> Result<(), Fault> {
    if line.len() == n {
        Ok(())
    } else {
        Err(Fault::BadLength {
            got: line.len(),
            expected,
        })
    }
}

fn parse_command<F: Frame>(line: &[u8]) -> Result<Command<F>, Fault> {
    let Some(&first) = line.first() else {
        return Ok(Command::Empty);
    };
    match first {
        b't' | b'T' | b'r' | b'R' => parse_frame(line, false).map(|(f, _)| Command::Transmit(f)),
        b'O' => exact(line, 1, "1").map(|()| Command::Open),
        b'L' => exact(line, 1, "1").map(|()| Command::ListenOnly),
        b'C' => exact(line, 1, "1").map(|()| Command::Close),
        b'V' => exact(line, 1, "1").map(|()| Command::ReadVersion),
        b'N' => exact(line, 1, "1").map(|()| Command::ReadSerial),
        b'F' => exact(line, 1, "1").map(|()| Command::ReadStatus),
        b'S' => {
            exact(line, 2, "2 (S and a digit 0..8)")?;
            let d = line[1];
            d.checked_sub(b'0')
                .and_then(Bitrate::from_code)
                .map(Command::SetBitrate)
                .ok_or(Fault::BadChar {
                    field: "bit rate code",
                    column: 1,
                    found: d,
                    allowed: "a digit 0..8",
                })
        }
        b'Z' => {
            exact(line, 2, "2 (Z0 or Z1)")?;
            match line[1] {
                b'0' => Ok(Command::Timestamps(false)),
                b'1' => Ok(Command::Timestamps(true)),
                d => Err(Fault::BadChar {
                    field: "time stamp switch",
                    column: 1,
                    found: d,
                    allowed: "0 or 1",
                }),
            }
        }
        b's' => {
            exact(line, 5, "5 (s and 4 hex digits)")?;
            let v = hex_u32(&line[1..5], 1, "bus timing registers")?;
            // Four hex digits fit a u16.
            let [btr0, btr1] = (v as u16).to_be_bytes();
            Ok(Command::SetBtr { btr0, btr1 })
        }
        _ => Err(Fault::Unknown(UNKNOWN_COMMAND)),
    }
}

impl<F: Frame> Command<F> {
    /// Parses one line from the host (without its CR). An empty line is [`Command::Empty`].
    pub fn parse(line: &[u8]) -> Result<Command<F>, Error> {
        <Self as SlcanLine>::parse_line(line, 0)
    }

    /// Appends this command's bytes, CR included.
    pub fn encode(&self, out: &mut Vec<u8>) -> Result<(), Error> {
        let start = out.len();
        match self {
            Command::Empty => {}
            Command::Open => out.push(b'O'),
            Command::ListenOnly => out.push(b'L'),
            Command::Close => out.push(b'C'),
            Command::SetBitrate(b) => out.extend_from_slice(&[b'S', b'0' + b.code()]),
            Command::SetBtr { btr0, btr1 } => {
                out.push(b's');
                push_hex(out, u32::from(u16::from_be_bytes([*btr0, *btr1])), 4);
            }
            Command::Timestamps(on) => out.extend_from_slice(if *on { b"Z1" } else { b"Z0" }),
            Command::ReadVersion => out.push(b'V'),
            Command::ReadSerial => out.push(b'N'),
            Command::ReadStatus => out.push(b'F'),
            Command::Transmit(frame) => {
                if let Err(e) = encode_frame(frame, None, out) {
                    out.truncate(start);
                    return Err(e);
                }
            }
        }
        out.push(CR);
        Ok(())
    }
}

impl<F: Frame> SlcanLine for Command<F> {
    fn parse_line(line: &[u8], offset: u64) -> Result<Self, Error> {
        parse_command(line).map_err(|f| f.at(offset, line))
    }

    fn from_bel(offset: u64) -> Result<Self, Error> {
        Err(Error::UnknownLine {
            offset,
            line: "\u{7}".to_owned(),
            expected: UNKNOWN_COMMAND,
        })
    }
}
