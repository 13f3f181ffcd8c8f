//! `tokio_util::codec` adapter (feature `codec`).

use bytes::{Buf, BufMut, BytesMut};

use crate::decoder::{Decoded, Decoder, DecoderStats};
use crate::error::Error;
use crate::frame::Frame;

/// A `tokio_util::codec::{Decoder, Encoder}` for KVH frames over [`crate::Decoder`]: bad bytes
/// are counted and skipped (see [`KvhCodec::stats`]), never returned as errors; the only error
/// is IO from the stream under it. At end of stream, an incomplete frame left in the buffer is
/// counted as truncated and dropped instead of failing the stream.
#[derive(Debug, Clone, Default)]
pub struct KvhCodec {
    decoder: Decoder,
}

impl KvhCodec {
    /// A codec over `decoder` (e.g. one restricted with [`Decoder::with_formats`]).
    pub fn new(decoder: Decoder) -> Self {
        KvhCodec { decoder }
    }

    /// The decoder's counters.
    pub fn stats(&self) -> &DecoderStats {
        self.decoder.stats()
    }

    /// The decoder.
    pub fn decoder(&self) -> &Decoder {
        &self.decoder
    }

    /// The decoder, mutably (e.g. to reset the sequence tracking after a reconnect).
    pub fn decoder_mut(&mut self) -> &mut Decoder {
        &mut self.decoder
    }
}

impl tokio_util::codec::Decoder for KvhCodec {
    type Item = Frame;
    type Error = Error;

    fn decode(&mut self, src: &mut BytesMut) -> Result<Option<Frame>, Error> {
        match self.decoder.decode(src) {
            Decoded::Frame { frame, consumed } => {
                src.advance(consumed);
                Ok(Some(frame))
            }
            Decoded::Incomplete { consumed, needed } => {
                src.advance(consumed);
                src.reserve(needed.saturating_sub(src.len()));
                Ok(None)
            }
        }
    }

    fn decode_eof(&mut self, src: &mut BytesMut) -> Result<Option<Frame>, Error> {
        if let Some(frame) = self.decode(src)? {
            return Ok(Some(frame));
        }
        if !src.is_empty() {
            self.decoder.discard_truncated(src.len());
            src.clear();
        }
        Ok(None)
    }
}

impl tokio_util::codec::Encoder<Frame> for KvhCodec {
    type Error = Error;

    fn encode(&mut self, frame: Frame, dst: &mut BytesMut) -> Result<(), Error> {
        self.encode(&frame, dst)
    }
}

impl tokio_util::codec::Encoder<&Frame> for KvhCodec {
    type Error = Error;

    fn encode(&mut self, frame: &Frame, dst: &mut BytesMut) -> Result<(), Error> {
        let (bytes, len) = frame.to_array();
        dst.put_slice(&bytes[..len]);
        Ok(())
    }
}
