//! candump log files (`candump -L` format, as can-utils and python-can write them): read
//! and write.
//!
//! ```text
//! (1436509052.249713) can0 123#DEADBEEF        standard id, 3 hex digits
//! (1436509052.249800) can0 1ABCDEF0#01         extended id, 8 hex digits
//! (1436509052.250000) can0 7FF#R               remote frame, DLC 0
//! (1436509052.250100) can0 7FF#R4              remote frame, DLC 4
//! (1436509052.250200) can0 20000080#0000000000000000   error frame (0x20000000 flag)
//! (1436509052.250300) can0 123#01 R            direction field (candump -x, python-can)
//! ```
//!
//! The grammar is socketcan's [`socketcan::dump`] module's (the can-utils grammar: exactly
//! six fractional digits, the id's width picks standard or extended, an optional `R`/`T`
//! direction field), and frames are converted to any [`embedded_can::Frame`] `F`.
//!
//! # Speed
//! A line in the usual spelling (single spaces, printable ASCII, `\n` or `\r\n`) is read in
//! one pass over its bytes, straight from the `BufRead`'s buffer, without allocation
//! ([`Reader::next_ref`], [`parse_line_ref`]). Any other line goes to socketcan's reader, so
//! what is accepted and every error are that general parser's; the crate's tests check the
//! two agree on generated lines.
//!
//! # Checks
//! This crate adds line
//! numbers and the line text to every error, skips blank lines, bounds line length, turns
//! CAN FD lines (`##`) into a clean [`Error::Unsupported`], and writes lines itself (socketcan's
//! writer is tied to its own frame types).
//!
//! # Records
//! `embedded_can::Frame` has no notion of an error frame, so a line is a [`Record`]:
//! [`Record::Frame`] holds a data or remote frame (`F::is_remote_frame` tells which), and
//! [`Record::Error`] holds an [`ErrorFrame`], the error class bits (the id without the
//! `0x20000000` flag) and the eight data bytes of a SocketCAN error frame.
//!
//! # Crate features
//! - `codec`: `codec::CandumpCodec`, a `tokio_util::codec` decoder and encoder of lines.
//!   Off by default.
#![deny(missing_docs)]

use std::fmt::Write as _;
use std::io::{self, BufRead, Write};

use embedded_can::{Frame, Id};
use socketcan::CanAnyFrame;
use socketcan::dump::{self, ParseError};

#[cfg(feature = "codec")]
pub mod codec;
#[cfg(test)]
mod differential;

/// The `CAN_ERR_FLAG` bit that marks an error frame's id.
pub const ERROR_FLAG: u32 = 0x2000_0000;
/// The error class bits of an error frame's id.
pub const ERROR_CLASS_MASK: u32 = 0x1FFF_FFFF;
/// The longest line the [`Reader`] accepts, newline excluded (a real line is < 100 bytes).
pub const MAX_LINE: usize = 4096;

/// Everything that can go wrong in this crate. Line errors carry the 1-based line number and
/// the line's text (at most 120 characters of it).
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum Error {
    /// A line that does not follow the candump grammar.
    #[error("candump line {line}: {text:?}: {reason}")]
    Syntax {
        /// Line number, from 1.
        line: u64,
        /// The line (trimmed, shortened).
        text: String,
        /// What is wrong and what was allowed.
        reason: &'static str,
    },
    /// A well-formed line of a kind this crate does not carry (CAN FD).
    #[error("candump line {line}: {text:?}: {what} is not supported")]
    Unsupported {
        /// Line number, from 1.
        line: u64,
        /// The line (trimmed, shortened).
        text: String,
        /// What it is.
        what: &'static str,
    },
    /// The frame type `F` refused to build the frame the line describes.
    #[error("candump line {line}: {text:?}: the frame type rejected this frame")]
    FrameRejected {
        /// Line number, from 1.
        line: u64,
        /// The line (trimmed, shortened).
        text: String,
    },
    /// A line longer than [`MAX_LINE`] bytes; it was skipped to its newline.
    #[error("candump line {line} is longer than {max} bytes; skipped")]
    LineTooLong {
        /// Line number, from 1.
        line: u64,
        /// The limit.
        max: usize,
    },
    /// A line that is not UTF-8.
    #[error("candump line {line} is not UTF-8 text")]
    NotText {
        /// Line number, from 1.
        line: u64,
    },
    /// A value with no candump spelling (an interface name with a space, a 12-byte frame, ...).
    #[error("cannot write {what} as a candump line: {reason}")]
    Unencodable {
        /// The value.
        what: String,
        /// Why.
        reason: &'static str,
    },
    /// An IO error reading or writing the log.
    #[error(transparent)]
    Io(#[from] io::Error),
}

/// Which way a frame went on the logging interface (`candump -x` adds it; python-can writes
/// it on every frame line).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Direction {
    /// `R`: received.
    Rx,
    /// `T`: transmitted.
    Tx,
}

/// A SocketCAN error frame as logged: id `0x20000000 | class`, eight data bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct ErrorFrame {
    /// The error class bits (`CAN_ERR_*` in `linux/can/error.h`), at most 29 bits.
    pub class: u32,
    /// The error detail bytes (a shorter logged payload is padded with zeros).
    pub data: [u8; 8],
}

/// What one log line carries.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Record<F> {
    /// A data or remote frame.
    Frame(F),
    /// An error frame.
    Error(ErrorFrame),
}

/// One log line.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Entry<F> {
    /// Time stamp, microseconds since the Unix epoch (or any origin the log used).
    pub timestamp_us: u64,
    /// Interface name, e.g. `can0` (no whitespace).
    pub interface: String,
    /// The frame.
    pub record: Record<F>,
    /// The direction field, when the line has one.
    pub direction: Option<Direction>,
}

/// One log line with its interface name borrowed: what [`Reader::next_ref`] and
/// [`parse_line_ref`] return, without allocating.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EntryRef<'a, F> {
    /// Time stamp, microseconds since the Unix epoch (or any origin the log used).
    pub timestamp_us: u64,
    /// Interface name, e.g. `can0` (no whitespace).
    pub interface: &'a str,
    /// The frame.
    pub record: Record<F>,
    /// The direction field, when the line has one.
    pub direction: Option<Direction>,
}

impl<F> EntryRef<'_, F> {
    /// The owned [`Entry`] (allocates the interface name).
    pub fn into_entry(self) -> Entry<F> {
        Entry {
            timestamp_us: self.timestamp_us,
            interface: self.interface.to_owned(),
            record: self.record,
            direction: self.direction,
        }
    }
}

/// A hex digit's value, or `NOT_HEX`.
const NOT_HEX: u8 = 0xFF;
static HEX: [u8; 256] = {
    let mut t = [NOT_HEX; 256];
    let mut i = 0;
    while i < 10 {
        t[b'0' as usize + i] = i as u8;
        i += 1;
    }
    let mut i = 0;
    while i < 6 {
        t[b'a' as usize + i] = 10 + i as u8;
        t[b'A' as usize + i] = 10 + i as u8;
        i += 1;
    }
    t
};

/// What [`scan`] read from the start of a buffer.
struct Scanned<F> {
    timestamp_us: u64,
    /// The interface name's byte range in the buffer.
    interface: (usize, usize),
    record: Record<F>,
    direction: Option<Direction>,
    /// Bytes of the line, its `\n` or `\r\n` included.
    len: usize,
    /// Whether the line ended with a newline (rather than with the buffer).
    newline: bool,
}

impl<F> Scanned<F> {
    fn into_ref(self, interface: &str) -> EntryRef<'_, F> {
        EntryRef {
            timestamp_us: self.timestamp_us,
            interface,
            record: self.record,
            direction: self.direction,
        }
    }
}

/// The fast path: one pass over a line at the start of `b`, in the spelling candump,
/// python-can and this crate write: `(digits.6digits) name id#data[ R|T]`, single spaces,
/// printable ASCII, an optional `\r` before the newline. It returns `None` for anything else,
/// and then the caller asks [`parse_line_slow`], so it must never accept a line the slow
/// path would reject or read differently (the crate's tests check this on generated lines).
/// No allocation; no indexing that can panic.
#[inline]
fn scan<F: Frame>(b: &[u8]) -> Option<Scanned<F>> {
    let (timestamp_us, mut i) = scan_timestamp(b)?;
    // The interface: printable ASCII, then a space.
    let name_start = i;
    while let Some(&c) = b.get(i)
        && c.is_ascii_graphic()
    {
        i += 1;
    }
    if i == name_start || b.get(i) != Some(&b' ') {
        return None;
    }
    let interface = (name_start, i);
    i += 1;
    let (record, end) = scan_record(b, i)?;
    i = end;
    // An optional direction field.
    let mut direction = None;
    if b.get(i) == Some(&b' ') {
        direction = Some(match b.get(i + 1)? {
            b'R' | b'r' => Direction::Rx,
            b'T' | b't' => Direction::Tx,
            _ => return None,
        });
        i += 2;
    }
    // The end of the line.
    let (len, newline) = match b.get(i) {
        None => (i, false),
        Some(b'\n') => (i + 1, true),
        Some(b'\r') => match b.get(i + 1) {
            None => (i + 1, false),
            Some(b'\n') => (i + 2, true),
            Some(_) => return None,
        },
        Some(_) => return None,
    };
    Some(Scanned {
        timestamp_us,
        interface,
        record,
        direction,
        len,
        newline,
    })
}

/// The `(seconds.microseconds) ` at the start of `b`: the time stamp in µs and the index
/// after it.
#[inline]
fn scan_timestamp(b: &[u8]) -> Option<(u64, usize)> {
    let mut i = 1;
    if *b.first()? != b'(' {
        return None;
    }
    // Seconds: 1 to 19 digits (more overflow once in microseconds: the general parser
    // says so), so the sum cannot overflow.
    let mut sec: u64 = 0;
    while let Some(&c) = b.get(i)
        && c.is_ascii_digit()
    {
        if i == 20 {
            return None;
        }
        sec = sec * 10 + u64::from(c - b'0');
        i += 1;
    }
    if i == 1 || b.get(i) != Some(&b'.') {
        return None;
    }
    i += 1;
    // Exactly six fractional digits, `)` and a space.
    let mut us: u64 = 0;
    for &c in b.get(i..i + 6)? {
        if !c.is_ascii_digit() {
            return None;
        }
        us = us * 10 + u64::from(c - b'0');
    }
    i += 6;
    if b.get(i..i + 2)? != b") " {
        return None;
    }
    i += 2;
    let timestamp_us = sec.checked_mul(1_000_000)?.checked_add(us)?;
    Some((timestamp_us, i))
}

/// The `id#data` (or `id#R`, or an error frame) at `b[i..]`: the record and the index after
/// it.
#[inline]
fn scan_record<F: Frame>(b: &[u8], mut i: usize) -> Option<(Record<F>, usize)> {
    // The id: 3 or 8 hex digits, then `#`.
    let id_start = i;
    let mut raw: u32 = 0;
    loop {
        let h = HEX[usize::from(*b.get(i)?)];
        if h == NOT_HEX {
            break;
        }
        if i - id_start == 8 {
            return None;
        }
        raw = raw << 4 | u32::from(h);
        i += 1;
    }
    let extended = match i - id_start {
        3 => false,
        8 => true,
        _ => return None,
    };
    if b.get(i) != Some(&b'#') {
        return None;
    }
    i += 1;
    let record = if raw & ERROR_FLAG != 0 {
        let (data, _, end) = hex_bytes(b, i)?;
        i = end;
        Record::Error(ErrorFrame {
            class: raw & ERROR_CLASS_MASK,
            data,
        })
    } else {
        let id = if extended {
            Id::Extended(embedded_can::ExtendedId::new(raw)?)
        } else {
            Id::Standard(embedded_can::StandardId::new(u16::try_from(raw).ok()?)?)
        };
        if b.get(i) == Some(&b'R') {
            i += 1;
            let dlc = match b.get(i) {
                Some(&c @ b'0'..=b'8') => {
                    i += 1;
                    usize::from(c - b'0')
                }
                _ => 0,
            };
            Record::Frame(F::new_remote(id, dlc)?)
        } else {
            let (data, n, end) = hex_bytes(b, i)?;
            i = end;
            Record::Frame(F::new(id, data.get(..n)?)?)
        }
    };
    Some((record, i))
}

/// Up to eight bytes as hex pairs from `b[i..]`: the bytes, their number and the index after
/// them. `None` for an odd digit or a ninth byte.
#[inline]
fn hex_bytes(b: &[u8], mut i: usize) -> Option<([u8; 8], usize, usize)> {
    let mut data = [0u8; 8];
    let mut n = 0;
    while let Some(&c) = b.get(i) {
        let hi = HEX[usize::from(c)];
        if hi == NOT_HEX {
            break;
        }
        let lo = HEX[usize::from(*b.get(i + 1)?)];
        if lo == NOT_HEX {
            return None;
        }
        *data.get_mut(n)? = hi << 4 | lo;
        n += 1;
        i += 2;
    }
    Some((data, n, i))
}

fn shorten(line: &str) -> String {
    line.chars().take(120).collect()
}

fn reason(e: &ParseError) -> &'static str {
    match e {
        ParseError::UnexpectedEndOfLine => {
            "too few fields: expected \"(seconds.microseconds) interface id#data\""
        }
        ParseError::InvalidTimestamp => {
            "bad time stamp: expected \"(seconds.microseconds)\" with exactly six digits after the point"
        }
        ParseError::InvalidDeviceName => "bad interface name",
        ParseError::InvalidCanFrame => {
            "bad frame: expected 3 (standard, <= 7FF) or 8 (extended, <= 1FFFFFFF) hex id digits, \
             '#', then 0..=8 data bytes as hex pairs, or R with an optional DLC digit 0..8"
        }
        ParseError::InvalidFrameDirection => "bad direction field: expected R or T",
        ParseError::ConstructionError(_) => "the frame's fields do not form a CAN frame",
        _ => "not a candump line",
    }
}

/// Parses one line (a newline, if any, ends it); `line_no` (from 1) goes into errors.
///
/// Blank lines are not records: use [`Reader`], which skips them, or check first. The
/// interface name is the one allocation on a good line; [`parse_line_ref`] borrows it instead.
pub fn parse_line<F: Frame>(line: &str, line_no: u64) -> Result<Entry<F>, Error> {
    parse_line_ref(line, line_no).map(EntryRef::into_entry)
}

/// Parses one line like [`parse_line`], with the interface name borrowed from `line`: a good
/// line in the usual spelling does not allocate.
pub fn parse_line_ref<F: Frame>(line: &str, line_no: u64) -> Result<EntryRef<'_, F>, Error> {
    if let Some(s) = scan::<F>(line.as_bytes())
        && s.len == line.len()
        && let Some(interface) = line.get(s.interface.0..s.interface.1)
    {
        return Ok(s.into_ref(interface));
    }
    let e = parse_line_slow::<F>(line, line_no)?;
    // The slow path's interface is one of the line's fields: borrow an equal slice of it.
    let Some(at) = line.find(e.interface.as_str()) else {
        return Err(Error::Syntax {
            line: line_no,
            text: shorten(line.trim()),
            reason: "bad interface name",
        });
    };
    Ok(EntryRef {
        timestamp_us: e.timestamp_us,
        interface: &line[at..at + e.interface.len()],
        record: e.record,
        direction: e.direction,
    })
}

/// The general parser, socketcan's `dump` reader with this crate's checks: every line the
/// fast [`scan`] declines comes here, so its verdicts (and error texts) are the reference.
fn parse_line_slow<F: Frame>(line: &str, line_no: u64) -> Result<Entry<F>, Error> {
    let text = line.trim();
    let frame_field = text.split_whitespace().nth(2).unwrap_or("");
    if frame_field.contains("##") {
        return Err(Error::Unsupported {
            line: line_no,
            text: shorten(text),
            what: "a CAN FD frame (##)",
        });
    }
    let syntax = |e: &ParseError| Error::Syntax {
        line: line_no,
        text: shorten(text),
        reason: reason(e),
    };
    let rec = dump::Reader::from_reader(text.as_bytes())
        .next_record()
        .map_err(|e| syntax(&e))?
        .ok_or(Error::Syntax {
            line: line_no,
            text: String::new(),
            reason: "empty line",
        })?;
    let rejected = || Error::FrameRejected {
        line: line_no,
        text: shorten(text),
    };
    let record = match rec.frame {
        CanAnyFrame::Normal(f) => {
            Record::Frame(F::new(Frame::id(&f), Frame::data(&f)).ok_or_else(rejected)?)
        }
        CanAnyFrame::Remote(f) => {
            Record::Frame(F::new_remote(Frame::id(&f), Frame::dlc(&f)).ok_or_else(rejected)?)
        }
        CanAnyFrame::Error(f) => {
            let mut data = [0u8; 8];
            let d = Frame::data(&f);
            let n = d.len().min(8);
            data[..n].copy_from_slice(&d[..n]);
            Record::Error(ErrorFrame {
                class: f.error_bits() & ERROR_CLASS_MASK,
                data,
            })
        }
        CanAnyFrame::Fd(_) => {
            return Err(Error::Unsupported {
                line: line_no,
                text: shorten(text),
                what: "a CAN FD frame (##)",
            });
        }
    };
    // socketcan splits fields on ' ' only, so a tab or a control byte can end up in the
    // name; such a name is garbage (and could not be written back).
    if !valid_interface(&rec.device) {
        return Err(Error::Syntax {
            line: line_no,
            text: shorten(text),
            reason: "bad interface name: it has a control or whitespace character",
        });
    }
    let direction = rec.direction.map(|d| match d {
        dump::Direction::Received => Direction::Rx,
        dump::Direction::Transmitted => Direction::Tx,
    });
    Ok(Entry {
        timestamp_us: rec.t_us,
        interface: rec.device,
        record,
        direction,
    })
}

fn valid_interface(name: &str) -> bool {
    !name.is_empty() && !name.chars().any(|c| c.is_whitespace() || c.is_control())
}

/// Appends one line for `entry` to `out`, newline included.
pub fn format_line<F: Frame>(entry: &Entry<F>, out: &mut String) -> Result<(), Error> {
    let iface = &entry.interface;
    if !valid_interface(iface) {
        return Err(Error::Unencodable {
            what: format!("interface name {iface:?}"),
            reason: "an interface name is non-empty, without whitespace or control characters",
        });
    }
    let start = out.len();
    let _ = write!(
        out,
        "({}.{:06}) {iface} ",
        entry.timestamp_us / 1_000_000,
        entry.timestamp_us % 1_000_000
    );
    match &entry.record {
        Record::Frame(f) => {
            let dlc = f.dlc();
            let data = f.data();
            if dlc > 8 || (!f.is_remote_frame() && data.len() != dlc) {
                out.truncate(start);
                return Err(Error::Unencodable {
                    what: format!("a frame with DLC {dlc} and {} data bytes", data.len()),
                    reason: "candump logs carry classical frames here, DLC 0..=8",
                });
            }
            let _ = match f.id() {
                Id::Standard(id) => write!(out, "{:03X}#", id.as_raw()),
                Id::Extended(id) => write!(out, "{:08X}#", id.as_raw()),
            };
            if f.is_remote_frame() {
                out.push('R');
                if dlc > 0 {
                    let _ = write!(out, "{dlc}");
                }
            } else {
                for b in data {
                    let _ = write!(out, "{b:02X}");
                }
            }
        }
        Record::Error(e) => {
            if e.class > ERROR_CLASS_MASK {
                out.truncate(start);
                return Err(Error::Unencodable {
                    what: format!("error class {:#X}", e.class),
                    reason: "error class bits fit in 29 bits",
                });
            }
            let _ = write!(out, "{:08X}#", ERROR_FLAG | e.class);
            for b in e.data {
                let _ = write!(out, "{b:02X}");
            }
        }
    }
    match entry.direction {
        Some(Direction::Rx) => out.push_str(" R"),
        Some(Direction::Tx) => out.push_str(" T"),
        None => {}
    }
    out.push('\n');
    Ok(())
}

/// Reads a candump log line by line.
///
/// Yields one `Result` per non-blank line; a bad line is an error item naming its line number
/// and reading goes on. Only IO errors are worth stopping for ([`Error::Io`]).
///
/// [`Reader::next_ref`] reads without allocating: a line in the usual spelling is parsed in
/// one pass straight from the `BufRead`'s buffer, and the interface name is copied into a
/// buffer the reader keeps. [`Reader::next_entry`] and the `Iterator` allocate the interface
/// name of each owned [`Entry`].
#[derive(Debug)]
pub struct Reader<R, F> {
    inner: R,
    buf: Vec<u8>,
    interface: String,
    line_no: u64,
    blank: u64,
    _f: core::marker::PhantomData<fn() -> F>,
}

impl<R: BufRead, F: Frame> Reader<R, F> {
    /// A reader at the start of `inner`.
    pub fn new(inner: R) -> Self {
        Reader {
            inner,
            buf: Vec::with_capacity(128),
            interface: String::with_capacity(16),
            line_no: 0,
            blank: 0,
            _f: core::marker::PhantomData,
        }
    }

    /// Number of the last line read (from 1; 0 before the first).
    pub fn line_no(&self) -> u64 {
        self.line_no
    }

    /// Blank lines skipped so far.
    pub fn blank_lines(&self) -> u64 {
        self.blank
    }

    /// Skips the rest of an over-long line, up to and including its newline.
    fn skip_line(&mut self) -> io::Result<()> {
        loop {
            let avail = self.inner.fill_buf()?;
            if avail.is_empty() {
                return Ok(());
            }
            if let Some(p) = avail.iter().position(|&b| b == b'\n') {
                self.inner.consume(p + 1);
                return Ok(());
            }
            let n = avail.len();
            self.inner.consume(n);
        }
    }

    /// The next record, `Ok(None)` at the end of the log.
    pub fn next_entry(&mut self) -> Result<Option<Entry<F>>, Error> {
        Ok(self.next_ref()?.map(EntryRef::into_entry))
    }

    /// The next record with its interface name borrowed from the reader, `Ok(None)` at the
    /// end of the log. No heap allocation once the reader's buffers have grown to the log's
    /// lines (and none at all for lines that fit the `BufRead`'s buffer whole).
    pub fn next_ref(&mut self) -> Result<Option<EntryRef<'_, F>>, Error> {
        // The fast path: a whole line in the usual spelling in the buffer.
        match self.inner.fill_buf() {
            Ok(avail) => {
                if let Some(s) = scan::<F>(avail)
                    && s.newline
                    && let Some(name) = avail.get(s.interface.0..s.interface.1)
                {
                    // Logs name one or two interfaces: copy only when it changes.
                    if self.interface.as_bytes() != name {
                        let Ok(name) = std::str::from_utf8(name) else {
                            return self.next_slow();
                        };
                        self.interface.clear();
                        self.interface.push_str(name);
                    }
                    let len = s.len;
                    self.inner.consume(len);
                    self.line_no += 1;
                    return Ok(Some(s.into_ref(&self.interface)));
                }
            }
            // `read_until` below retries these.
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e.into()),
        }
        self.next_slow()
    }

    /// Everything the fast path leaves: a line split across the buffer's end, the last
    /// line without a newline, blank, over-long, not text, unusual spellings, bad lines.
    fn next_slow(&mut self) -> Result<Option<EntryRef<'_, F>>, Error> {
        loop {
            self.buf.clear();
            let n = io::Read::take(&mut self.inner, MAX_LINE as u64 + 1)
                .read_until(b'\n', &mut self.buf)?;
            if n == 0 {
                return Ok(None);
            }
            self.line_no += 1;
            if self.buf.last() != Some(&b'\n') && n > MAX_LINE {
                self.skip_line()?;
                return Err(Error::LineTooLong {
                    line: self.line_no,
                    max: MAX_LINE,
                });
            }
            let Ok(text) = std::str::from_utf8(&self.buf) else {
                return Err(Error::NotText { line: self.line_no });
            };
            if text.trim().is_empty() {
                self.blank += 1;
                continue;
            }
            let e = parse_line_ref::<F>(text, self.line_no)?;
            self.interface.clear();
            self.interface.push_str(e.interface);
            return Ok(Some(EntryRef {
                timestamp_us: e.timestamp_us,
                interface: &self.interface,
                record: e.record,
                direction: e.direction,
            }));
        }
    }
}

impl<R: BufRead, F: Frame> Iterator for Reader<R, F> {
    type Item = Result<Entry<F>, Error>;

    fn next(&mut self) -> Option<Self::Item> {
        self.next_entry().transpose()
    }
}

/// Writes a candump log.
#[derive(Debug)]
pub struct Writer<W> {
    inner: W,
    line: String,
}

impl<W: Write> Writer<W> {
    /// A writer onto `inner` (wrap a file in a `BufWriter`).
    pub fn new(inner: W) -> Self {
        Writer {
            inner,
            line: String::with_capacity(128),
        }
    }

    /// Writes one line.
    pub fn write<F: Frame>(&mut self, entry: &Entry<F>) -> Result<(), Error> {
        self.line.clear();
        format_line(entry, &mut self.line)?;
        self.inner.write_all(self.line.as_bytes())?;
        Ok(())
    }

    /// Flushes the underlying writer.
    pub fn flush(&mut self) -> Result<(), Error> {
        self.inner.flush()?;
        Ok(())
    }

    /// The underlying writer.
    pub fn into_inner(self) -> W {
        self.inner
    }
}
