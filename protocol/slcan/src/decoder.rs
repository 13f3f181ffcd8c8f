//! The streaming decoder both sides use: bytes in, lines parsed into values out.

use core::marker::PhantomData;

use crate::error::{Error, line_text};
use crate::{BEL, CR, MAX_LINE, SlcanLine};

/// The outcome of one [`Decoder::decode`] step.
#[derive(Debug)]
pub enum Decoded<T> {
    /// A complete, valid line.
    Item(T),
    /// A complete line that was not valid; the decoder has already moved past it (to the
    /// byte after its CR) and goes on with the next line.
    Error(Error),
    /// Every input byte was taken into the decoder's line buffer; call again with more.
    NeedMore,
}

/// A streaming slcan decoder: feed it bytes as they arrive, in pieces of any size, and it
/// yields one value or error per CR-terminated line (and one per BEL, which is a line of
/// its own).
///
/// `T` is the side's line type: [`Message`](crate::Message) for the host side
/// ([`HostDecoder`](crate::HostDecoder)), [`Command`](crate::Command) for the adapter side
/// ([`AdapterDecoder`](crate::AdapterDecoder)).
///
/// Resynchronisation: a bad line is reported and the decoder starts afresh after its CR.
/// A line longer than [`MAX_LINE`] is skipped to its CR and reported once. A BEL in the
/// middle of a line ends that line (reported as [`Error::Truncated`]) and is then decoded as
/// a BEL, as the Linux driver treats it. The decoder holds at most [`MAX_LINE`] bytes.
#[derive(Debug, Clone)]
pub struct Decoder<T> {
    buf: [u8; MAX_LINE],
    /// Bytes of the current line held in `buf`.
    len: usize,
    /// Bytes of the current line seen so far (more than `len` once the line is too long).
    line_len: u64,
    /// Stream offset of the next byte to be decoded.
    offset: u64,
    _t: PhantomData<fn() -> T>,
}

impl<T: SlcanLine> Default for Decoder<T> {
    fn default() -> Self {
        Self::new()
    }
}

impl<T: SlcanLine> Decoder<T> {
    /// A decoder at the start of a stream.
    pub fn new() -> Self {
        Decoder {
            buf: [0; MAX_LINE],
            len: 0,
            line_len: 0,
            offset: 0,
            _t: PhantomData,
        }
    }

    /// Stream offset of the next byte the decoder will read (bytes consumed so far).
    pub fn offset(&self) -> u64 {
        self.offset
    }

    /// Bytes of an unfinished line held in the decoder.
    pub fn pending(&self) -> u64 {
        self.line_len
    }

    fn line_start(&self) -> u64 {
        self.offset - self.line_len
    }

    fn reset_line(&mut self) {
        self.len = 0;
        self.line_len = 0;
    }

    fn take(&mut self, bytes: &[u8]) {
        let room = MAX_LINE - self.len;
        let n = room.min(bytes.len());
        self.buf[self.len..self.len + n].copy_from_slice(&bytes[..n]);
        self.len += n;
        self.line_len += bytes.len() as u64;
        self.offset += bytes.len() as u64;
    }

    fn too_long(&self) -> Error {
        Error::LineTooLong {
            offset: self.line_start(),
            max: MAX_LINE,
            start: line_text(&self.buf[..self.len.min(24)]),
        }
    }

    /// Decodes from `input`: returns how many bytes were consumed and what they gave.
    ///
    /// The bytes not consumed (after a returned item or error) must be passed again on the
    /// next call; on [`Decoded::NeedMore`] all of `input` was consumed.
    pub fn decode(&mut self, input: &[u8]) -> (usize, Decoded<T>) {
        let Some(i) = input.iter().position(|&b| b == CR || b == BEL) else {
            self.take(input);
            return (input.len(), Decoded::NeedMore);
        };
        if input[i] == BEL {
            if i == 0 && self.line_len == 0 {
                let at = self.offset;
                self.offset += 1;
                return (1, into_decoded(T::from_bel(at)));
            }
            // A BEL ends the line before it; it is decoded on the next call.
            self.take(&input[..i]);
            return (i, Decoded::Error(self.cut_short("BEL")));
        }
        // A CR ends the line.
        if self.line_len == 0 {
            // Fast path: the whole line is in `input`.
            let at = self.offset;
            self.offset += i as u64 + 1;
            if i > MAX_LINE {
                return (
                    i + 1,
                    Decoded::Error(Error::LineTooLong {
                        offset: at,
                        max: MAX_LINE,
                        start: line_text(&input[..24]),
                    }),
                );
            }
            return (i + 1, into_decoded(T::parse_line(&input[..i], at)));
        }
        self.take(&input[..i]);
        let out = if self.line_len > MAX_LINE as u64 {
            Decoded::Error(self.too_long())
        } else {
            into_decoded(T::parse_line(&self.buf[..self.len], self.line_start()))
        };
        self.offset += 1;
        self.reset_line();
        (i + 1, out)
    }

    /// Decodes all of `input`, yielding every complete line's value or error; a trailing
    /// partial line stays in the decoder for the next call.
    pub fn decode_iter<'a>(&'a mut self, input: &'a [u8]) -> DecodeIter<'a, T> {
        DecodeIter { dec: self, input }
    }

    /// Ends the stream: reports an unfinished line, if the decoder holds one, and forgets it.
    pub fn finish(&mut self) -> Option<Error> {
        if self.line_len == 0 {
            return None;
        }
        Some(self.cut_short("end of stream"))
    }

    /// The error for the held line, ended early `by` a BEL or the end of the stream (a line
    /// already too long is reported as such), and forgets the line.
    fn cut_short(&mut self, by: &'static str) -> Error {
        let err = if self.line_len > MAX_LINE as u64 {
            self.too_long()
        } else {
            Error::Truncated {
                offset: self.line_start(),
                line: line_text(&self.buf[..self.len]),
                by,
            }
        };
        self.reset_line();
        err
    }
}

fn into_decoded<T>(r: Result<T, Error>) -> Decoded<T> {
    match r {
        Ok(v) => Decoded::Item(v),
        Err(e) => Decoded::Error(e),
    }
}

/// The iterator of [`Decoder::decode_iter`].
#[derive(Debug)]
pub struct DecodeIter<'a, T> {
    dec: &'a mut Decoder<T>,
    input: &'a [u8],
}

impl<T: SlcanLine> Iterator for DecodeIter<'_, T> {
    type Item = Result<T, Error>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.input.is_empty() {
            return None;
        }
        let (n, d) = self.dec.decode(self.input);
        self.input = &self.input[n..];
        match d {
            Decoded::Item(v) => Some(Ok(v)),
            Decoded::Error(e) => Some(Err(e)),
            Decoded::NeedMore => None,
        }
    }
}
