//! The crate's error type.

/// Everything that can go wrong in this crate.
///
/// Decoding errors name the offending line (lossily converted to text, at most
/// [`MAX_LINE`](crate::MAX_LINE) bytes), the byte offset of the line's first byte in the stream
/// (0 for a lone line given to a `parse` function), and what was allowed. A stream decoder
/// yields them as items and goes on with the next line: they are counted rejections, not
/// the end of the stream.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum Error {
    /// The line's first byte is no message or command this side understands.
    #[error("slcan line {line:?} at byte {offset}: unknown {expected}")]
    UnknownLine {
        /// Byte offset of the line in the stream.
        offset: u64,
        /// The line, without its terminator.
        line: String,
        /// What this side accepts, e.g. "command (one of O L C S s Z V N F t T r R)".
        expected: &'static str,
    },
    /// A character is not what the field allows (a hex digit, a decimal digit, a letter).
    #[error(
        "slcan line {line:?} at byte {offset}: {field} at column {column}: {found:?} is not {allowed}"
    )]
    BadCharacter {
        /// Byte offset of the line in the stream.
        offset: u64,
        /// The line, without its terminator.
        line: String,
        /// Which field the character belongs to.
        field: &'static str,
        /// Zero-based column of the character in the line.
        column: usize,
        /// The character found.
        found: char,
        /// What the field allows.
        allowed: &'static str,
    },
    /// The line is too short or too long for what its first bytes say it is.
    #[error("slcan line {line:?} at byte {offset}: {got} characters, expected {expected}")]
    BadLength {
        /// Byte offset of the line in the stream.
        offset: u64,
        /// The line, without its terminator.
        line: String,
        /// Length found.
        got: usize,
        /// Lengths allowed, in words (e.g. "5 + 2*DLC, or 4 more with a time stamp").
        expected: &'static str,
    },
    /// A frame's DLC digit is above 8 (classical CAN only).
    #[error("slcan line {line:?} at byte {offset}: DLC {dlc} is out of range 0..=8")]
    DlcOutOfRange {
        /// Byte offset of the line in the stream.
        offset: u64,
        /// The line, without its terminator.
        line: String,
        /// The DLC found.
        dlc: u8,
    },
    /// A standard identifier above 0x7FF or an extended one above 0x1FFFFFFF.
    #[error("slcan line {line:?} at byte {offset}: identifier {id:#X} is above {max:#X}")]
    IdOutOfRange {
        /// Byte offset of the line in the stream.
        offset: u64,
        /// The line, without its terminator.
        line: String,
        /// The identifier found.
        id: u32,
        /// The largest identifier allowed for this frame type.
        max: u32,
    },
    /// A frame time stamp of 60000 ms or more (they roll over at 60000).
    #[error("slcan line {line:?} at byte {offset}: time stamp {ms} ms is out of range 0..60000")]
    TimestampOutOfRange {
        /// Byte offset of the line in the stream.
        offset: u64,
        /// The line, without its terminator.
        line: String,
        /// The time stamp found.
        ms: u16,
    },
    /// The frame type `F` refused to build a frame from valid fields.
    #[error("slcan line {line:?} at byte {offset}: the frame type rejected this frame")]
    FrameRejected {
        /// Byte offset of the line in the stream.
        offset: u64,
        /// The line, without its terminator.
        line: String,
    },
    /// A line longer than [`MAX_LINE`](crate::MAX_LINE) bytes; it was skipped up to its CR.
    #[error(
        "slcan line at byte {offset} is longer than {max} bytes (it starts {start:?}); skipped to the next CR"
    )]
    LineTooLong {
        /// Byte offset of the line in the stream.
        offset: u64,
        /// The limit.
        max: usize,
        /// The first bytes of the line.
        start: String,
    },
    /// A line cut short: by a BEL in its middle, or by the end of the stream.
    #[error("slcan line {line:?} at byte {offset} was cut short by {by}")]
    Truncated {
        /// Byte offset of the line in the stream.
        offset: u64,
        /// The partial line.
        line: String,
        /// "BEL" or "end of stream".
        by: &'static str,
    },
    /// A value that has no slcan spelling (e.g. a CAN FD frame with 12 bytes, a version
    /// string with a CR in it).
    #[error("cannot encode {what} as slcan: {reason}")]
    Unencodable {
        /// The value, in Debug form.
        what: String,
        /// Why.
        reason: &'static str,
    },
    /// An IO error from the transport (only the `codec` adapters produce it).
    #[error(transparent)]
    Io(#[from] std::io::Error),
}

/// An error found while parsing a line, before the line and offset are attached.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Fault {
    Unknown(&'static str),
    BadChar {
        field: &'static str,
        column: usize,
        found: u8,
        allowed: &'static str,
    },
    BadLength {
        got: usize,
        expected: &'static str,
    },
    Dlc(u8),
    Id {
        id: u32,
        max: u32,
    },
    Timestamp(u16),
    Rejected,
}

/// The line as text for an error message.
pub(crate) fn line_text(line: &[u8]) -> String {
    String::from_utf8_lossy(line).into_owned()
}

impl Fault {
    /// Attaches the line and its offset.
    pub(crate) fn at(self, offset: u64, line: &[u8]) -> Error {
        let line_s = line_text(line);
        match self {
            Fault::Unknown(expected) => Error::UnknownLine {
                offset,
                line: line_s,
                expected,
            },
            Fault::BadChar {
                field,
                column,
                found,
                allowed,
            } => Error::BadCharacter {
                offset,
                line: line_s,
                field,
                column,
                found: char::from(found),
                allowed,
            },
            Fault::BadLength { got, expected } => Error::BadLength {
                offset,
                line: line_s,
                got,
                expected,
            },
            Fault::Dlc(dlc) => Error::DlcOutOfRange {
                offset,
                line: line_s,
                dlc,
            },
            Fault::Id { id, max } => Error::IdOutOfRange {
                offset,
                line: line_s,
                id,
                max,
            },
            Fault::Timestamp(ms) => Error::TimestampOutOfRange {
                offset,
                line: line_s,
                ms,
            },
            Fault::Rejected => Error::FrameRejected {
                offset,
                line: line_s,
            },
        }
    }
}
