//! A `tokio_util::codec` decoder and encoder of candump lines (feature `codec`).

use bytes::{Buf, BytesMut};
use embedded_can::Frame;

use crate::{Entry, Error, MAX_LINE, format_line, parse_line};

/// Decodes lines into `Result<Entry<F>, Error>` items (a bad line is an item, the stream goes
/// on; blank lines are skipped) and encodes [`Entry`]s. Only IO errors end the stream.
#[derive(Debug, Clone)]
pub struct CandumpCodec<F> {
    line_no: u64,
    skipping: bool,
    _f: core::marker::PhantomData<fn() -> F>,
}

impl<F: Frame> Default for CandumpCodec<F> {
    fn default() -> Self {
        Self::new()
    }
}

impl<F: Frame> CandumpCodec<F> {
    /// A codec at line 1.
    pub fn new() -> Self {
        CandumpCodec {
            line_no: 0,
            skipping: false,
            _f: core::marker::PhantomData,
        }
    }

    fn line(&mut self, bytes: &[u8]) -> Option<Result<Entry<F>, Error>> {
        self.line_no += 1;
        let Ok(text) = std::str::from_utf8(bytes) else {
            return Some(Err(Error::NotText { line: self.line_no }));
        };
        if text.trim().is_empty() {
            return None;
        }
        Some(parse_line(text, self.line_no))
    }
}

impl<F: Frame> tokio_util::codec::Decoder for CandumpCodec<F> {
    type Item = Result<Entry<F>, Error>;
    type Error = Error;

    fn decode(&mut self, src: &mut BytesMut) -> Result<Option<Self::Item>, Error> {
        loop {
            let nl = src.iter().position(|&b| b == b'\n');
            if self.skipping {
                match nl {
                    Some(p) => {
                        src.advance(p + 1);
                        self.skipping = false;
                        self.line_no += 1;
                        return Ok(Some(Err(Error::LineTooLong {
                            line: self.line_no,
                            max: MAX_LINE,
                        })));
                    }
                    None => {
                        src.clear();
                        return Ok(None);
                    }
                }
            }
            match nl {
                Some(p) if p > MAX_LINE => self.skipping = true,
                Some(p) => {
                    let line = src.split_to(p + 1);
                    if let Some(item) = self.line(&line[..p]) {
                        return Ok(Some(item));
                    }
                }
                None if src.len() > MAX_LINE => self.skipping = true,
                None => return Ok(None),
            }
        }
    }

    fn decode_eof(&mut self, src: &mut BytesMut) -> Result<Option<Self::Item>, Error> {
        if let Some(item) = self.decode(src)? {
            return Ok(Some(item));
        }
        if self.skipping {
            self.skipping = false;
            self.line_no += 1;
            return Ok(Some(Err(Error::LineTooLong {
                line: self.line_no,
                max: MAX_LINE,
            })));
        }
        if src.is_empty() {
            return Ok(None);
        }
        // The last line has no newline.
        let rest = src.split();
        Ok(self.line(&rest))
    }
}

impl<F: Frame> tokio_util::codec::Encoder<Entry<F>> for CandumpCodec<F> {
    type Error = Error;

    fn encode(&mut self, item: Entry<F>, dst: &mut BytesMut) -> Result<(), Error> {
        let mut s = String::with_capacity(64);
        format_line(&item, &mut s)?;
        dst.extend_from_slice(s.as_bytes());
        Ok(())
    }
}
