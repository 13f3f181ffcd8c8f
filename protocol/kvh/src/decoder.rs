//! Streaming decoders: [`Decoder`] over a caller's buffer, [`StreamDecoder`] over chunks.

use std::fmt;

use crate::frame::{Format, Frame, HEADER_A, HEADER_B, MAX_FRAME_LEN, Sequence, parse_checked};

pub use crate::frame::RejectReason;

const HEADER_A_BYTES: [u8; 4] = HEADER_A.to_be_bytes();
const HEADER_B_BYTES: [u8; 4] = HEADER_B.to_be_bytes();
const HEADER_LEN: usize = 4;

/// Which formats a decoder accepts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Formats {
    /// A and B, mixed freely in one stream (the default).
    #[default]
    Both,
    /// Format A only; a format B header is treated as garbage.
    OnlyA,
    /// Format B only; a format A header is treated as garbage.
    OnlyB,
}

impl Formats {
    const fn accepts(self, format: Format) -> bool {
        matches!(
            (self, format),
            (Formats::Both, _) | (Formats::OnlyA, Format::A) | (Formats::OnlyB, Format::B)
        )
    }
}

/// What one [`Decoder::decode`] call found.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Decoded {
    /// A frame that passed its CRC and field checks. The caller drops `consumed` bytes from
    /// the front of its buffer (any garbage before the frame, and the frame).
    Frame {
        /// The frame.
        frame: Frame,
        /// Bytes used from the front of the buffer.
        consumed: usize,
    },
    /// No whole frame yet: the caller drops `consumed` bytes (skipped garbage or rejected
    /// frames, already counted) and calls again when the rest of its buffer holds at least
    /// `needed` bytes. What is left is a possible frame start (a header or a prefix of one),
    /// shorter than `needed`, or nothing: a [`StreamDecoder`] that holds it counts it as
    /// truncated at [`StreamDecoder::finish`].
    Incomplete {
        /// Bytes to drop from the front of the buffer.
        consumed: usize,
        /// Length the rest of the buffer should reach before the next call: 4 while the
        /// header is incomplete (then the decoder can tell a header from garbage), 36 or 40
        /// once it is whole.
        needed: usize,
    },
}

impl Decoded {
    /// Bytes to drop from the front of the buffer.
    pub const fn consumed(&self) -> usize {
        match *self {
            Decoded::Frame { consumed, .. } | Decoded::Incomplete { consumed, .. } => consumed,
        }
    }

    /// The frame, if one was found.
    pub const fn frame(&self) -> Option<&Frame> {
        match self {
            Decoded::Frame { frame, .. } => Some(frame),
            Decoded::Incomplete { .. } => None,
        }
    }
}

/// A frame the decoder saw but did not pass on: where it started and why.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Rejection {
    /// Offset of its header in the stream (bytes since the decoder was made).
    pub offset: u64,
    /// The format its header claims.
    pub format: Format,
    /// Why it was rejected.
    pub reason: RejectReason,
}

impl fmt::Display for Rejection {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "at stream offset {}: {}",
            self.offset,
            self.reason.into_error(self.format)
        )
    }
}

/// Counters of everything a decoder has seen. Every byte it consumed is either in a frame or
/// in `bytes_skipped`: `bytes_consumed == 36 * frames_a + 40 * frames_b + bytes_skipped`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[non_exhaustive]
pub struct DecoderStats {
    /// Frames passed on.
    pub frames: u64,
    /// Of which format A.
    pub frames_a: u64,
    /// Of which format B.
    pub frames_b: u64,
    /// Bytes consumed in total (frames and skipped bytes).
    pub bytes_consumed: u64,
    /// Bytes not part of a passed-on frame: garbage, rejected frames, a truncated end.
    pub bytes_skipped: u64,
    /// Times the decoder lost sync: a run of skipped bytes after a good frame (or at the
    /// start of the stream).
    pub sync_losses: u64,
    /// Header matches whose CRC failed: damaged frames, frames cut short by the next one,
    /// and garbage that happened to contain a header. Never passed on.
    pub crc_errors: u64,
    /// Frames with a good CRC but a reserved status bit set or a sequence number > 127.
    /// Never passed on.
    pub malformed: u64,
    /// Incomplete frames dropped at the end of the stream ([`Decoder::discard_truncated`],
    /// [`StreamDecoder::finish`]).
    pub truncated: u64,
    /// Frames lost, inferred from jumps in the sequence number: the sum over all jumps of
    /// how many numbers were missed, modulo 128 (a loss of exactly 128k frames is invisible).
    pub sequence_gaps: u64,
    /// Jumps in the sequence number (each adds its missed count to `sequence_gaps`).
    pub gap_events: u64,
    /// Frames whose sequence number repeated the previous frame's (not counted as a gap).
    pub sequence_repeats: u64,
    /// Frames passed on with at least one sensor marked invalid (status ≠ 0x77).
    pub invalid_status: u64,
    /// Frames passed on with a NaN or infinite value whose status bit says valid.
    pub non_finite: u64,
}

/// The streaming decoder, mini-redis style: the caller owns the buffer, calls
/// [`Decoder::decode`], drops what it says was consumed, and reads more bytes on
/// [`Decoded::Incomplete`].
///
/// It never fails and never allocates. Garbage, damaged frames and frames with bad fields
/// are counted in [`DecoderStats`] and skipped; after a bad CRC it slides one byte on and
/// searches for the next header, so a good frame that starts inside a damaged one is found.
/// The latest rejection is kept for diagnostics ([`Decoder::last_rejection`]).
#[derive(Debug, Clone)]
pub struct Decoder {
    formats: Formats,
    stats: DecoderStats,
    last_sequence: Option<Sequence>,
    in_sync: bool,
    last_rejection: Option<Rejection>,
}

impl Default for Decoder {
    fn default() -> Self {
        Decoder::new()
    }
}

impl Decoder {
    /// A decoder that accepts formats A and B mixed in one stream.
    pub fn new() -> Self {
        Self::with_formats(Formats::Both)
    }

    /// A decoder that accepts only `formats`.
    pub fn with_formats(formats: Formats) -> Self {
        Decoder {
            formats,
            stats: DecoderStats::default(),
            last_sequence: None,
            in_sync: true,
            last_rejection: None,
        }
    }

    /// The formats it accepts.
    pub fn formats(&self) -> Formats {
        self.formats
    }

    /// Its counters.
    pub fn stats(&self) -> &DecoderStats {
        &self.stats
    }

    /// The latest frame it rejected, if any.
    pub fn last_rejection(&self) -> Option<&Rejection> {
        self.last_rejection.as_ref()
    }

    /// Forgets the previous sequence number, so that the next frame counts no gap (e.g.
    /// after reopening the port).
    pub fn reset_sequence(&mut self) {
        self.last_sequence = None;
    }

    /// Decodes from the front of `buf`. See [`Decoded`] for what to do with the answer.
    #[inline]
    pub fn decode(&mut self, buf: &[u8]) -> Decoded {
        // Fast path, the steady state: a whole frame at the front of the buffer.
        if let Some(head) = buf.first_chunk::<4>()
            && let Some(format) = Format::from_header(u32::from_be_bytes(*head))
            && self.formats.accepts(format)
            && let Some(Ok(frame)) = parse_checked(format, buf)
        {
            self.accept(&frame, format);
            let consumed = format.frame_len();
            self.stats.bytes_consumed += consumed as u64;
            return Decoded::Frame { frame, consumed };
        }
        self.decode_slow(buf)
    }

    /// [`Decoder::decode`] after the fast path failed: searches, counts, rejects.
    #[inline(never)]
    fn decode_slow(&mut self, buf: &[u8]) -> Decoded {
        let mut pos = 0;
        loop {
            let skip = self.find_candidate(&buf[pos..]);
            if skip > 0 {
                self.skip(skip);
                pos += skip;
            }
            let rest = &buf[pos..];
            let Some(head) = rest.first_chunk::<4>() else {
                return self.incomplete(pos, HEADER_LEN);
            };
            let format = match Format::from_header(u32::from_be_bytes(*head)) {
                Some(f) if self.formats.accepts(f) => f,
                // find_candidate only stops at an accepted header; skip a byte if not.
                _ => {
                    self.skip(1);
                    pos += 1;
                    continue;
                }
            };
            match parse_checked(format, rest) {
                None => return self.incomplete(pos, format.frame_len()),
                Some(Ok(frame)) => {
                    self.accept(&frame, format);
                    let consumed = pos + format.frame_len();
                    self.stats.bytes_consumed += consumed as u64;
                    return Decoded::Frame { frame, consumed };
                }
                Some(Err(reason)) => {
                    let offset = self.stats.bytes_consumed + pos as u64;
                    self.last_rejection = Some(Rejection {
                        offset,
                        format,
                        reason,
                    });
                    // A bad CRC says nothing about where the frame ends: slide one byte and
                    // search again. A good CRC with bad fields is a whole frame: skip it.
                    let n = match reason {
                        RejectReason::Crc { .. } => {
                            self.stats.crc_errors += 1;
                            1
                        }
                        _ => {
                            self.stats.malformed += 1;
                            format.frame_len()
                        }
                    };
                    self.skip(n);
                    pos += n;
                }
            }
        }
    }

    /// Counts `n` bytes left over at the end of a stream (an incomplete frame) as truncated
    /// and skipped. For callers of [`Decoder::decode`] whose stream ended; does nothing if
    /// `n == 0`.
    pub fn discard_truncated(&mut self, n: usize) {
        if n > 0 {
            self.stats.truncated += 1;
            self.skip(n);
            self.stats.bytes_consumed += n as u64;
        }
    }

    fn incomplete(&mut self, consumed: usize, needed: usize) -> Decoded {
        self.stats.bytes_consumed += consumed as u64;
        Decoded::Incomplete { consumed, needed }
    }

    /// Counts skipped bytes (not yet in `bytes_consumed`: the caller adds its `pos`).
    #[inline]
    fn skip(&mut self, n: usize) {
        if self.in_sync {
            self.in_sync = false;
            self.stats.sync_losses += 1;
        }
        self.stats.bytes_skipped += n as u64;
    }

    #[inline]
    fn accept(&mut self, frame: &Frame, format: Format) {
        let s = &mut self.stats;
        s.frames += 1;
        match format {
            Format::A => s.frames_a += 1,
            Format::B => s.frames_b += 1,
        }
        if !frame.status.all_valid() {
            s.invalid_status += 1;
        }
        if frame.has_non_finite_valid_value() {
            s.non_finite += 1;
        }
        if let Some(prev) = self.last_sequence {
            let expected = prev.next();
            if frame.sequence == prev {
                s.sequence_repeats += 1;
            } else if frame.sequence != expected {
                s.gap_events += 1;
                s.sequence_gaps += u64::from(frame.sequence.steps_since(expected));
            }
        }
        self.last_sequence = Some(frame.sequence);
        self.in_sync = true;
    }

    /// The accepted format whose header starts `buf`, if any.
    #[inline]
    fn accepted_format_at(&self, buf: &[u8]) -> Option<Format> {
        let head = buf.first_chunk::<4>()?;
        Format::from_header(u32::from_be_bytes(*head)).filter(|f| self.formats.accepts(*f))
    }

    /// Whether `buf` (shorter than a header) is a prefix of an accepted header; an empty
    /// `buf` is not.
    #[inline]
    fn is_header_prefix(&self, buf: &[u8]) -> bool {
        let n = buf.len();
        n > 0
            && n < HEADER_LEN
            && ((self.formats.accepts(Format::A) && buf == &HEADER_A_BYTES[..n])
                || (self.formats.accepts(Format::B) && buf == &HEADER_B_BYTES[..n]))
    }

    /// Index of the first place in `rest` where an accepted header starts, or where a prefix
    /// of one runs to the end of `rest`; `rest.len()` if none.
    #[inline]
    fn find_candidate(&self, rest: &[u8]) -> usize {
        let mut i = 0;
        while let Some(k) = rest[i..].iter().position(|&b| b == 0xFE) {
            i += k;
            let tail = &rest[i..];
            let n = tail.len().min(4);
            let t = &tail[..n];
            if (self.formats.accepts(Format::A) && t == &HEADER_A_BYTES[..n])
                || (self.formats.accepts(Format::B) && t == &HEADER_B_BYTES[..n])
            {
                return i;
            }
            i += 1;
        }
        rest.len()
    }
}

/// A [`Decoder`] with a 40-byte carry buffer, for bytes that come in chunks of any size
/// (a serial read, a fuzzer's input): [`StreamDecoder::feed`] hands each frame to a callback
/// and keeps the tail of an incomplete frame for the next chunk. Whole frames inside a chunk
/// are decoded in place, and the tail of a chunk that starts a frame is kept without a search;
/// only frames split between chunks are copied. No allocation.
#[derive(Debug, Clone)]
pub struct StreamDecoder {
    decoder: Decoder,
    carry: [u8; MAX_FRAME_LEN],
    carry_len: usize,
    /// When `carry_len > 0`: bytes the carry must hold before decoding can go on (0: unknown,
    /// decode now).
    needed: usize,
}

impl Default for StreamDecoder {
    /// A stream decoder accepting both formats.
    fn default() -> Self {
        StreamDecoder::new(Decoder::new())
    }
}

impl StreamDecoder {
    /// A stream decoder over `decoder`.
    pub fn new(decoder: Decoder) -> Self {
        StreamDecoder {
            decoder,
            carry: [0; MAX_FRAME_LEN],
            carry_len: 0,
            needed: 0,
        }
    }

    /// Decodes `chunk`, the next bytes of the stream, calling `on_frame` for each frame in
    /// stream order; returns how many frames it found.
    pub fn feed(&mut self, mut chunk: &[u8], mut on_frame: impl FnMut(Frame)) -> usize {
        let mut frames = 0;
        // First finish the frame (or garbage) held from earlier chunks, a few bytes at a time.
        while self.carry_len > 0 {
            if self.carry_len < self.needed {
                let take = (self.needed - self.carry_len).min(chunk.len());
                if take == 0 {
                    return frames;
                }
                self.carry[self.carry_len..self.carry_len + take].copy_from_slice(&chunk[..take]);
                self.carry_len += take;
                chunk = &chunk[take..];
                // Still short (the chunk is used up): wait, unless the header itself is still
                // incomplete, as the new bytes may have shown the prefix to be garbage, and
                // the carry must hold only a possible frame start.
                if self.carry_len < self.needed && self.carry_len >= HEADER_LEN {
                    return frames;
                }
            }
            let step = self.decoder.decode(&self.carry[..self.carry_len]);
            let consumed = step.consumed();
            self.carry.copy_within(consumed..self.carry_len, 0);
            self.carry_len -= consumed;
            match step {
                Decoded::Frame { frame, .. } => {
                    on_frame(frame);
                    frames += 1;
                    self.needed = 0;
                }
                Decoded::Incomplete { needed, .. } => self.needed = needed,
            }
        }
        // Then decode in place; keep the incomplete tail.
        loop {
            // The steady state, without the general search: a whole frame at the front, or
            // the start of one (a header, or a prefix of one) running to the chunk's end,
            // which is all the carry keeps. Anything else takes the general path.
            if let Some(format) = self.decoder.accepted_format_at(chunk) {
                let len = format.frame_len();
                if chunk.len() < len {
                    self.keep(chunk, len);
                    return frames;
                }
                if let Some(Ok(frame)) = parse_checked(format, chunk) {
                    self.decoder.accept(&frame, format);
                    self.decoder.stats.bytes_consumed += len as u64;
                    on_frame(frame);
                    frames += 1;
                    chunk = &chunk[len..];
                    continue;
                }
            } else if chunk.is_empty()
                || chunk.len() < HEADER_LEN && self.decoder.is_header_prefix(chunk)
            {
                self.keep(chunk, HEADER_LEN);
                return frames;
            }
            match self.decoder.decode(chunk) {
                Decoded::Frame { frame, consumed } => {
                    on_frame(frame);
                    frames += 1;
                    chunk = &chunk[consumed..];
                }
                Decoded::Incomplete { consumed, needed } => {
                    let tail = &chunk[consumed..];
                    // `Incomplete` leaves fewer than `needed` <= 40 bytes.
                    let n = tail.len().min(MAX_FRAME_LEN);
                    self.carry[..n].copy_from_slice(&tail[..n]);
                    self.carry_len = n;
                    self.needed = needed;
                    return frames;
                }
            }
        }
    }

    /// Holds `tail` (a possible frame start, shorter than `needed` <= 40 bytes) for the next
    /// chunk: what [`Decoder::decode`] answers `Incomplete { consumed: 0, needed }` to.
    #[inline]
    fn keep(&mut self, tail: &[u8], needed: usize) {
        let n = tail.len().min(MAX_FRAME_LEN);
        self.carry[..n].copy_from_slice(&tail[..n]);
        self.carry_len = n;
        self.needed = needed;
    }

    /// Bytes held from earlier chunks, waiting for the rest of a frame.
    pub fn pending(&self) -> usize {
        self.carry_len
    }

    /// Ends the stream: the held bytes, if any, are counted as a truncated frame.
    pub fn finish(&mut self) {
        self.decoder.discard_truncated(self.carry_len);
        self.carry_len = 0;
        self.needed = 0;
    }

    /// The decoder's counters.
    pub fn stats(&self) -> &DecoderStats {
        self.decoder.stats()
    }

    /// The decoder.
    pub fn decoder(&self) -> &Decoder {
        &self.decoder
    }

    /// The decoder, mutably.
    pub fn decoder_mut(&mut self) -> &mut Decoder {
        &mut self.decoder
    }
}
