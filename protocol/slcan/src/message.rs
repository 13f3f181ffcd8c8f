//! What the adapter sends to the host: [`Message`].

use embedded_can::Frame;

use crate::error::{Error, Fault};
use crate::frame::{encode_frame, hex_u32, parse_frame, push_hex};
use crate::types::{BusErrorKind, BusState, StatusFlags, Timestamp};
use crate::{BEL, CR, SlcanLine};

/// The longest version or serial-number text accepted after `V` or `N`.
pub const MAX_ID_TEXT: usize = 16;

/// One line from the adapter to the host.
///
/// Decoded by the host side ([`HostDecoder`](crate::HostDecoder)), encoded by the adapter side
/// ([`Message::encode`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Message<F> {
    /// A bare CR: the last command succeeded.
    Ack,
    /// BEL (0x07): the last command failed.
    Nack,
    /// `z` CR (after `t`/`r`) or `Z` CR (after `T`/`R`): a frame was queued for transmission
    /// (Lawicel CANUSB; Linux slcan and some firmwares send a bare CR instead).
    TransmitAck {
        /// `Z`, the reply to an extended-id frame.
        extended: bool,
    },
    /// A frame received from the bus, with its time stamp when time stamps are on (`Z1`).
    Frame {
        /// The frame, data or remote.
        frame: F,
        /// The 4-hex-digit millisecond time stamp, if the line had one.
        timestamp: Option<Timestamp>,
    },
    /// The reply to `V`: the version text after `V` (Lawicel: 4 characters, e.g. `1013`).
    Version(String),
    /// The reply to `N`: the serial number text after `N` (Lawicel: 4 characters).
    Serial(String),
    /// The reply to `F`: status flags.
    Status(StatusFlags),
    /// A state report `s<state><rx:3 digits><tx:3 digits>`, e.g. `sb256256` (Linux slcan).
    State {
        /// The controller state.
        state: BusState,
        /// Receive error counter (0..=999 on the wire).
        rx_errors: u16,
        /// Transmit error counter (0..=999 on the wire).
        tx_errors: u16,
    },
    /// A bus error report `e<n><n cause letters>`, e.g. `e1a` (Linux slcan).
    BusErrors(Vec<BusErrorKind>),
}

fn parse_id_text(line: &[u8]) -> Result<String, Fault> {
    let text = &line[1..];
    if text.is_empty() || text.len() > MAX_ID_TEXT {
        return Err(Fault::BadLength {
            got: line.len(),
            expected: "1 + 1..=16 characters",
        });
    }
    for (i, &b) in text.iter().enumerate() {
        if !b.is_ascii_alphanumeric() {
            return Err(Fault::BadChar {
                field: "version/serial text",
                column: 1 + i,
                found: b,
                allowed: "an ASCII letter or digit",
            });
        }
    }
    // All bytes are ASCII alphanumerics.
    Ok(text.iter().map(|&b| char::from(b)).collect())
}

fn parse_dec3(line: &[u8], start: usize, field: &'static str) -> Result<u16, Fault> {
    let mut v = 0u16;
    for (i, &b) in line[start..start + 3].iter().enumerate() {
        if !b.is_ascii_digit() {
            return Err(Fault::BadChar {
                field,
                column: start + i,
                found: b,
                allowed: "a decimal digit",
            });
        }
        v = v * 10 + u16::from(b - b'0');
    }
    Ok(v)
}

const UNKNOWN_MESSAGE: &str = "adapter message (one of CR BEL z Z t T r R V N F s e)";

fn parse_message<F: Frame>(line: &[u8]) -> Result<Message<F>, Fault> {
    let Some(&first) = line.first() else {
        return Ok(Message::Ack);
    };
    match first {
        b't' | b'T' | b'r' | b'R' => {
            let (frame, timestamp) = parse_frame(line, true)?;
            Ok(Message::Frame { frame, timestamp })
        }
        b'z' | b'Z' if line.len() == 1 => Ok(Message::TransmitAck {
            extended: first == b'Z',
        }),
        b'z' | b'Z' => Err(Fault::BadLength {
            got: line.len(),
            expected: "1",
        }),
        b'V' => parse_id_text(line).map(Message::Version),
        b'N' => parse_id_text(line).map(Message::Serial),
        b'F' => {
            if line.len() != 3 {
                return Err(Fault::BadLength {
                    got: line.len(),
                    expected: "3 (F and two hex digits)",
                });
            }
            // Two hex digits fit a u8.
            Ok(Message::Status(StatusFlags(
                hex_u32(&line[1..3], 1, "status flags")? as u8,
            )))
        }
        b's' => {
            if line.len() != 8 {
                return Err(Fault::BadLength {
                    got: line.len(),
                    expected: "8 (s, state letter, 3 + 3 decimal digits)",
                });
            }
            let state = BusState::from_letter(line[1]).ok_or(Fault::BadChar {
                field: "bus state",
                column: 1,
                found: line[1],
                allowed: "one of a w p b",
            })?;
            let rx_errors = parse_dec3(line, 2, "receive error counter")?;
            let tx_errors = parse_dec3(line, 5, "transmit error counter")?;
            Ok(Message::State {
                state,
                rx_errors,
                tx_errors,
            })
        }
        b'e' => {
            let n = match line.get(1) {
                Some(&b) if (b'1'..=b'8').contains(&b) => usize::from(b - b'0'),
                Some(&b) => {
                    return Err(Fault::BadChar {
                        field: "error count",
                        column: 1,
                        found: b,
                        allowed: "a digit 1..8",
                    });
                }
                None => {
                    return Err(Fault::BadLength {
                        got: line.len(),
                        expected: "2 + the error count",
                    });
                }
            };
            if line.len() != 2 + n {
                return Err(Fault::BadLength {
                    got: line.len(),
                    expected: "2 + the error count",
                });
            }
            line[2..]
                .iter()
                .enumerate()
                .map(|(i, &b)| {
                    BusErrorKind::from_letter(b).ok_or(Fault::BadChar {
                        field: "error cause",
                        column: 2 + i,
                        found: b,
                        allowed: "one of a b B c f o O s",
                    })
                })
                .collect::<Result<Vec<_>, _>>()
                .map(Message::BusErrors)
        }
        _ => Err(Fault::Unknown(UNKNOWN_MESSAGE)),
    }
}

impl<F: Frame> Message<F> {
    /// Parses one line from the adapter (without its CR). An empty line is [`Message::Ack`].
    pub fn parse(line: &[u8]) -> Result<Message<F>, Error> {
        <Self as SlcanLine>::parse_line(line, 0)
    }

    /// Appends this message's bytes, terminator included (CR, or BEL alone for
    /// [`Message::Nack`]).
    pub fn encode(&self, out: &mut Vec<u8>) -> Result<(), Error> {
        let start = out.len();
        let r = self.encode_inner(out);
        if r.is_err() {
            out.truncate(start);
        }
        r
    }

    fn encode_inner(&self, out: &mut Vec<u8>) -> Result<(), Error> {
        match self {
            Message::Ack => {}
            Message::Nack => {
                out.push(BEL);
                return Ok(());
            }
            Message::TransmitAck { extended } => out.push(if *extended { b'Z' } else { b'z' }),
            Message::Frame { frame, timestamp } => encode_frame(frame, *timestamp, out)?,
            Message::Version(text) | Message::Serial(text) => {
                let ok = !text.is_empty()
                    && text.len() <= MAX_ID_TEXT
                    && text.bytes().all(|b| b.is_ascii_alphanumeric());
                if !ok {
                    return Err(Error::Unencodable {
                        what: format!("version/serial text {text:?}"),
                        reason: "version and serial texts are 1..=16 ASCII letters or digits",
                    });
                }
                out.push(if matches!(self, Message::Version(_)) {
                    b'V'
                } else {
                    b'N'
                });
                out.extend_from_slice(text.as_bytes());
            }
            Message::Status(flags) => {
                out.push(b'F');
                push_hex(out, u32::from(flags.0), 2);
            }
            Message::State {
                state,
                rx_errors,
                tx_errors,
            } => {
                if *rx_errors > 999 || *tx_errors > 999 {
                    return Err(Error::Unencodable {
                        what: format!("state report with counters {rx_errors}/{tx_errors}"),
                        reason: "error counters are 3 decimal digits (0..=999)",
                    });
                }
                out.push(b's');
                out.push(state.letter());
                for v in [*rx_errors, *tx_errors] {
                    out.extend_from_slice(format!("{v:03}").as_bytes());
                }
            }
            Message::BusErrors(kinds) => {
                if kinds.is_empty() || kinds.len() > 8 {
                    return Err(Error::Unencodable {
                        what: format!("bus error report with {} causes", kinds.len()),
                        reason: "a bus error report carries 1..=8 causes",
                    });
                }
                out.push(b'e');
                // 1..=8 was checked above.
                out.push(b'0' + kinds.len() as u8);
                out.extend(kinds.iter().map(|k| k.letter()));
            }
        }
        out.push(CR);
        Ok(())
    }
}

impl<F: Frame> SlcanLine for Message<F> {
    fn parse_line(line: &[u8], offset: u64) -> Result<Self, Error> {
        parse_message(line).map_err(|f| f.at(offset, line))
    }

    fn from_bel(_offset: u64) -> Result<Self, Error> {
        Ok(Message::Nack)
    }
}
