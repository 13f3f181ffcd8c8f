//! The parser of a DUT's plain ASCII line stream: `t,rate` or `rate` per line.
//!
//! Lines end in `\n` (a `\r` before it is dropped). Fields are separated by a comma, a
//! semicolon or white space; blank lines and lines starting with `#` are skipped. A bad line
//! (not UTF-8, too long, wrong number of fields, a field that is not a finite number, a time
//! that does not increase) is rejected: counted, and the first [`KEPT_REJECTIONS`] are kept
//! with their line number, text and reason. Nothing here panics on any input.

use crate::config::AsciiColumns;

/// Longest line accepted, bytes (a longer one is rejected when its end arrives).
pub const MAX_LINE: usize = 256;
/// Rejections kept with their text (all are counted).
pub const KEPT_REJECTIONS: usize = 32;

/// One decoded line.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AsciiRecord {
    /// Line number, 1-based.
    pub line: u64,
    /// The DUT's time stamp, s (`t,rate`); `None` for `rate` lines (the reader stamps them).
    pub t: Option<f64>,
    /// The output, in the DUT's output unit.
    pub rate: f64,
}

/// Why a line was rejected.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum LineError {
    /// Not UTF-8.
    #[error("line {line}: not UTF-8")]
    NotUtf8 {
        /// Line number.
        line: u64,
    },
    /// Longer than [`MAX_LINE`].
    #[error("line {line}: {len} bytes, longer than {MAX_LINE}")]
    TooLong {
        /// Line number.
        line: u64,
        /// Its length, bytes.
        len: usize,
    },
    /// Wrong number of fields.
    #[error("line {line}: `{text}`: {found} fields, expected {expected} ({columns})")]
    Fields {
        /// Line number.
        line: u64,
        /// The line.
        text: String,
        /// Fields found.
        found: usize,
        /// Fields expected.
        expected: usize,
        /// The configured columns.
        columns: &'static str,
    },
    /// A field is not a finite number.
    #[error("line {line}: `{text}`: {column} `{field}` is not a finite number")]
    Number {
        /// Line number.
        line: u64,
        /// The line.
        text: String,
        /// `t` or `rate`.
        column: &'static str,
        /// The field.
        field: String,
    },
    /// The time stamp does not increase.
    #[error("line {line}: `{text}`: t = {t} does not increase (previous {previous})")]
    TimeOrder {
        /// Line number.
        line: u64,
        /// The line.
        text: String,
        /// Its time.
        t: f64,
        /// The last accepted time.
        previous: f64,
    },
}

/// A stateful decoder of the line stream: feed it bytes as they arrive ([`push`]), or whole
/// lines ([`parse_line`]).
///
/// [`push`]: AsciiDecoder::push
/// [`parse_line`]: AsciiDecoder::parse_line
#[derive(Debug, Clone)]
pub struct AsciiDecoder {
    columns: AsciiColumns,
    buf: Vec<u8>,
    overlong: usize,
    line: u64,
    last_t: Option<f64>,
    accepted: u64,
    rejected: u64,
    kept: Vec<LineError>,
}

impl AsciiDecoder {
    /// A decoder for `columns`.
    pub fn new(columns: AsciiColumns) -> Self {
        AsciiDecoder {
            columns,
            buf: Vec::with_capacity(MAX_LINE),
            overlong: 0,
            line: 0,
            last_t: None,
            accepted: 0,
            rejected: 0,
            kept: Vec::new(),
        }
    }

    /// Lines accepted.
    pub fn accepted(&self) -> u64 {
        self.accepted
    }

    /// Lines rejected.
    pub fn rejected(&self) -> u64 {
        self.rejected
    }

    /// The first [`KEPT_REJECTIONS`] rejections.
    pub fn rejections(&self) -> &[LineError] {
        &self.kept
    }

    /// Feeds bytes; returns the records of the lines they complete, in order. Rejected lines
    /// are counted and kept ([`rejections`](Self::rejections)).
    pub fn push(&mut self, bytes: &[u8]) -> Vec<AsciiRecord> {
        let mut out = Vec::new();
        for &b in bytes {
            if b == b'\n' {
                self.line += 1;
                let result = if self.overlong > 0 {
                    Err(LineError::TooLong {
                        line: self.line,
                        len: self.overlong,
                    })
                } else {
                    let mut raw = std::mem::take(&mut self.buf);
                    if raw.last() == Some(&b'\r') {
                        raw.pop();
                    }
                    let r = match std::str::from_utf8(&raw) {
                        Ok(text) => self.decode(text),
                        Err(_) => Err(LineError::NotUtf8 { line: self.line }),
                    };
                    raw.clear();
                    self.buf = raw;
                    r
                };
                self.overlong = 0;
                self.buf.clear();
                match result {
                    Ok(Some(rec)) => out.push(rec),
                    Ok(None) => {}
                    Err(e) => self.reject(e),
                }
            } else if self.overlong > 0 {
                self.overlong += 1;
            } else if self.buf.len() >= MAX_LINE {
                self.overlong = self.buf.len() + 1;
                self.buf.clear();
            } else {
                self.buf.push(b);
            }
        }
        out
    }

    /// Parses one whole line (without its `\n`): `Ok(None)` for a blank or comment line.
    /// A rejection is counted and kept, and also returned.
    pub fn parse_line(&mut self, text: &str) -> Result<Option<AsciiRecord>, LineError> {
        self.line += 1;
        let text = text.strip_suffix('\r').unwrap_or(text);
        let r = if text.len() > MAX_LINE {
            Err(LineError::TooLong {
                line: self.line,
                len: text.len(),
            })
        } else {
            self.decode(text)
        };
        if let Err(e) = &r {
            self.reject(e.clone());
        }
        r
    }

    fn reject(&mut self, e: LineError) {
        self.rejected += 1;
        if self.kept.len() < KEPT_REJECTIONS {
            self.kept.push(e);
        }
    }

    fn decode(&mut self, text: &str) -> Result<Option<AsciiRecord>, LineError> {
        let trimmed = text.trim();
        if trimmed.is_empty() || trimmed.starts_with('#') {
            return Ok(None);
        }
        let fields: Vec<&str> = trimmed
            .split(|c: char| c == ',' || c == ';' || c.is_whitespace())
            .filter(|f| !f.is_empty())
            .collect();
        let (expected, name) = match self.columns {
            AsciiColumns::TimeRate => (2, "t,rate"),
            AsciiColumns::Rate => (1, "rate"),
        };
        if fields.len() != expected {
            return Err(LineError::Fields {
                line: self.line,
                text: trimmed.to_string(),
                found: fields.len(),
                expected,
                columns: name,
            });
        }
        let num = |column: &'static str, field: &str| -> Result<f64, LineError> {
            match field.parse::<f64>() {
                Ok(v) if v.is_finite() => Ok(v),
                _ => Err(LineError::Number {
                    line: self.line,
                    text: trimmed.to_string(),
                    column,
                    field: field.to_string(),
                }),
            }
        };
        let (t, rate) = match self.columns {
            AsciiColumns::TimeRate => (Some(num("t", fields[0])?), num("rate", fields[1])?),
            AsciiColumns::Rate => (None, num("rate", fields[0])?),
        };
        if let Some(t) = t {
            if let Some(previous) = self.last_t
                && t <= previous
            {
                return Err(LineError::TimeOrder {
                    line: self.line,
                    text: trimmed.to_string(),
                    t,
                    previous,
                });
            }
            self.last_t = Some(t);
        }
        self.accepted += 1;
        Ok(Some(AsciiRecord {
            line: self.line,
            t,
            rate,
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn decodes_time_rate_lines_and_names_bad_ones() {
        let mut d = AsciiDecoder::new(AsciiColumns::TimeRate);
        let input = b"# header\n0.0,1.5\r\n0.01; 1.25\n\n0.02 abc\n0.005,2\n0.03,nan\n1,2,3\n0.04\t-7e-3\n\xff\xfe\n";
        let recs = d.push(input);
        let got: Vec<(u64, Option<f64>, f64)> =
            recs.iter().map(|r| (r.line, r.t, r.rate)).collect();
        assert_eq!(
            got,
            vec![
                (2, Some(0.0), 1.5),
                (3, Some(0.01), 1.25),
                (9, Some(0.04), -7e-3)
            ]
        );
        assert_eq!(d.accepted(), 3);
        assert_eq!(d.rejected(), 5);
        let msgs: Vec<String> = d.rejections().iter().map(|e| e.to_string()).collect();
        assert_eq!(
            msgs[0],
            "line 5: `0.02 abc`: rate `abc` is not a finite number"
        );
        assert_eq!(
            msgs[1],
            "line 6: `0.005,2`: t = 0.005 does not increase (previous 0.01)"
        );
        assert_eq!(
            msgs[2],
            "line 7: `0.03,nan`: rate `nan` is not a finite number"
        );
        assert_eq!(msgs[3], "line 8: `1,2,3`: 3 fields, expected 2 (t,rate)");
        assert_eq!(msgs[4], "line 10: not UTF-8");
    }

    #[test]
    fn split_input_and_overlong_lines() {
        let mut d = AsciiDecoder::new(AsciiColumns::Rate);
        assert!(d.push(b"1.2").is_empty());
        let r = d.push(b"5\n");
        assert_eq!(r.len(), 1);
        assert_eq!(r[0].rate, 1.25);
        assert_eq!(r[0].t, None);
        let long = vec![b'1'; MAX_LINE + 10];
        assert!(d.push(&long).is_empty());
        let r = d.push(b"\n3\n");
        assert_eq!(r.len(), 1);
        assert_eq!(r[0].rate, 3.0);
        assert_eq!(r[0].line, 3);
        assert_eq!(d.rejected(), 1);
        assert_eq!(
            d.rejections()[0],
            LineError::TooLong {
                line: 2,
                len: MAX_LINE + 10
            }
        );
        assert!(d.parse_line("1,2").is_err());
        assert_eq!(d.parse_line("  ").unwrap(), None);
        assert_eq!(d.rejected(), 2);
    }

    #[test]
    fn arbitrary_bytes_never_panic_and_every_line_is_accounted_for() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        for _ in 0..200 {
            let n = rng.random_range(0..2000);
            let alphabet = b"0123456789.,;-+eE \t\r\nabc#\xff";
            let bytes: Vec<u8> = (0..n)
                .map(|_| alphabet[rng.random_range(0..alphabet.len())])
                .collect();
            let mut d = AsciiDecoder::new(AsciiColumns::TimeRate);
            let recs = d.push(&bytes);
            let lines = bytes.iter().filter(|&&b| b == b'\n').count() as u64;
            assert_eq!(recs.len() as u64, d.accepted());
            assert!(d.accepted() + d.rejected() <= lines);
            assert!(recs.iter().all(|r| r.rate.is_finite()));
            assert!(recs.windows(2).all(|w| w[0].t < w[1].t));
        }
    }
}
