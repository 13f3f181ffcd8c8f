//! Frame lines (`t`, `T`, `r`, `R`) and the hex helpers both sides share.

use embedded_can::{ExtendedId, Frame, Id, StandardId};

use crate::error::{Error, Fault};
use crate::types::Timestamp;

const HEX_UPPER: &[u8; 16] = b"0123456789ABCDEF";

/// Value of one hex digit, either case.
#[inline]
pub(crate) fn hex_val(b: u8) -> Option<u8> {
    match b {
        b'0'..=b'9' => Some(b - b'0'),
        b'A'..=b'F' => Some(b - b'A' + 10),
        b'a'..=b'f' => Some(b - b'a' + 10),
        _ => None,
    }
}

/// Parses `digits` as hex; `start` is the column of its first digit in the line.
#[inline]
pub(crate) fn hex_u32(digits: &[u8], start: usize, field: &'static str) -> Result<u32, Fault> {
    let mut v = 0u32;
    for (i, &b) in digits.iter().enumerate() {
        let d = hex_val(b).ok_or(Fault::BadChar {
            field,
            column: start + i,
            found: b,
            allowed: "a hex digit",
        })?;
        v = (v << 4) | u32::from(d);
    }
    Ok(v)
}

/// Appends `v`'s low `digits` nibbles as upper-case hex.
#[inline]
pub(crate) fn push_hex(out: &mut Vec<u8>, v: u32, digits: u32) {
    for i in (0..digits).rev() {
        out.push(HEX_UPPER[((v >> (4 * i)) & 0xF) as usize]);
    }
}

/// Parses a frame line (first byte `t`, `T`, `r` or `R`). With `allow_timestamp`, four
/// more hex digits after the data are taken as a time stamp.
pub(crate) fn parse_frame<F: Frame>(
    line: &[u8],
    allow_timestamp: bool,
) -> Result<(F, Option<Timestamp>), Fault> {
    let (extended, remote) = match line.first() {
        Some(b't') => (false, false),
        Some(b'T') => (true, false),
        Some(b'r') => (false, true),
        Some(b'R') => (true, true),
        _ => return Err(Fault::Unknown("frame line (t T r R)")),
    };
    let id_len = if extended { 8 } else { 3 };
    let expected = match (remote, allow_timestamp) {
        (false, false) => "1 + id digits + 1 + 2*DLC",
        (false, true) => "1 + id digits + 1 + 2*DLC, plus 4 with a time stamp",
        (true, false) => "1 + id digits + 1",
        (true, true) => "1 + id digits + 1, plus 4 with a time stamp",
    };
    let head = 1 + id_len + 1;
    if line.len() < head {
        return Err(Fault::BadLength {
            got: line.len(),
            expected,
        });
    }
    let raw_id = hex_u32(&line[1..1 + id_len], 1, "identifier")?;
    let id: Id = if extended {
        ExtendedId::new(raw_id).map(Id::Extended).ok_or(Fault::Id {
            id: raw_id,
            max: ExtendedId::MAX.as_raw(),
        })?
    } else {
        u16::try_from(raw_id)
            .ok()
            .and_then(StandardId::new)
            .map(Id::Standard)
            .ok_or(Fault::Id {
                id: raw_id,
                max: u32::from(StandardId::MAX.as_raw()),
            })?
    };
    let dlc_byte = line[1 + id_len];
    let dlc = match dlc_byte {
        b'0'..=b'8' => dlc_byte - b'0',
        b'9' => return Err(Fault::Dlc(9)),
        _ => match hex_val(dlc_byte) {
            Some(d) => return Err(Fault::Dlc(d)),
            None => {
                return Err(Fault::BadChar {
                    field: "DLC",
                    column: 1 + id_len,
                    found: dlc_byte,
                    allowed: "a digit 0..8",
                });
            }
        },
    };
    let data_len = if remote { 0 } else { usize::from(dlc) * 2 };
    let rest = line.len() - head;
    let has_ts = if rest == data_len {
        false
    } else if allow_timestamp && rest == data_len + 4 {
        true
    } else {
        return Err(Fault::BadLength {
            got: line.len(),
            expected,
        });
    };
    let frame = if remote {
        F::new_remote(id, usize::from(dlc))
    } else {
        let mut data = [0u8; 8];
        let hex = &line[head..head + data_len];
        for (i, pair) in hex.chunks_exact(2).enumerate() {
            let col = head + 2 * i;
            let hi = hex_val(pair[0]).ok_or(Fault::BadChar {
                field: "data",
                column: col,
                found: pair[0],
                allowed: "a hex digit",
            })?;
            let lo = hex_val(pair[1]).ok_or(Fault::BadChar {
                field: "data",
                column: col + 1,
                found: pair[1],
                allowed: "a hex digit",
            })?;
            data[i] = (hi << 4) | lo;
        }
        F::new(id, &data[..usize::from(dlc)])
    }
    .ok_or(Fault::Rejected)?;
    let ts = if has_ts {
        let start = head + data_len;
        let ms = hex_u32(&line[start..start + 4], start, "time stamp")?;
        // Four hex digits fit a u16.
        let ms = ms as u16;
        Some(Timestamp::new(ms).ok_or(Fault::Timestamp(ms))?)
    } else {
        None
    };
    Ok((frame, ts))
}

/// Appends a frame line (without its CR), upper-case hex.
pub(crate) fn encode_frame<F: Frame>(
    frame: &F,
    ts: Option<Timestamp>,
    out: &mut Vec<u8>,
) -> Result<(), Error> {
    let remote = frame.is_remote_frame();
    let dlc = frame.dlc();
    let data = frame.data();
    if dlc > 8 || (!remote && data.len() != dlc) {
        return Err(Error::Unencodable {
            what: format!("frame with DLC {dlc} and {} data bytes", data.len()),
            reason: "slcan carries classical CAN frames only, DLC 0..=8 with DLC data bytes",
        });
    }
    match frame.id() {
        Id::Standard(id) => {
            out.push(if remote { b'r' } else { b't' });
            push_hex(out, u32::from(id.as_raw()), 3);
        }
        Id::Extended(id) => {
            out.push(if remote { b'R' } else { b'T' });
            push_hex(out, id.as_raw(), 8);
        }
    }
    // dlc <= 8 was checked above.
    out.push(b'0' + dlc as u8);
    if !remote {
        for &b in data {
            out.push(HEX_UPPER[usize::from(b >> 4)]);
            out.push(HEX_UPPER[usize::from(b & 0xF)]);
        }
    }
    if let Some(ts) = ts {
        push_hex(out, u32::from(ts.millis()), 4);
    }
    Ok(())
}
