//! `tokio_util::codec` adapters (feature `codec`).
//!
//! Each codec wraps a [`Decoder`] and the matching encoder. Decoded items are
//! `Result<_, Error>`: a bad line is an `Ok(Some(Err(..)))` item and the stream goes on; only
//! IO errors end it. At end of stream an unfinished line is reported as
//! [`Error::Truncated`].

use bytes::{Buf, BytesMut};
use embedded_can::Frame;

use crate::{Command, Decoded, Decoder, Error, Message, SlcanLine};

fn decode_into<T: SlcanLine>(dec: &mut Decoder<T>, src: &mut BytesMut) -> Option<Result<T, Error>> {
    if src.is_empty() {
        return None;
    }
    let (n, d) = dec.decode(src);
    src.advance(n);
    match d {
        Decoded::Item(v) => Some(Ok(v)),
        Decoded::Error(e) => Some(Err(e)),
        Decoded::NeedMore => None,
    }
}

fn encode_into(r: Result<(), Error>, buf: Vec<u8>, dst: &mut BytesMut) -> Result<(), Error> {
    r?;
    dst.extend_from_slice(&buf);
    Ok(())
}

/// Defines a codec: a struct over a [`Decoder`] of `$item` lines that encodes `$out` lines.
macro_rules! codec {
    ($(#[$doc:meta])* $name:ident, decodes $item:ident, encodes $out:ident) => {
        $(#[$doc])*
        #[derive(Debug, Clone)]
        pub struct $name<F> {
            dec: Decoder<$item<F>>,
        }

        impl<F: Frame> Default for $name<F> {
            fn default() -> Self {
                Self::new()
            }
        }

        impl<F: Frame> $name<F> {
            /// A codec at the start of a stream.
            pub fn new() -> Self {
                $name {
                    dec: Decoder::new(),
                }
            }
        }

        impl<F: Frame> tokio_util::codec::Decoder for $name<F> {
            type Item = Result<$item<F>, Error>;
            type Error = Error;

            fn decode(&mut self, src: &mut BytesMut) -> Result<Option<Self::Item>, Error> {
                Ok(decode_into(&mut self.dec, src))
            }

            fn decode_eof(&mut self, src: &mut BytesMut) -> Result<Option<Self::Item>, Error> {
                match decode_into(&mut self.dec, src) {
                    Some(item) => Ok(Some(item)),
                    None => Ok(self.dec.finish().map(Err)),
                }
            }
        }

        impl<F: Frame> tokio_util::codec::Encoder<$out<F>> for $name<F> {
            type Error = Error;

            fn encode(&mut self, item: $out<F>, dst: &mut BytesMut) -> Result<(), Error> {
                let mut buf = Vec::with_capacity(32);
                encode_into(item.encode(&mut buf), buf, dst)
            }
        }
    };
}

codec!(
    /// The host side: decodes the adapter's [`Message`]s, encodes [`Command`]s.
    HostCodec, decodes Message, encodes Command
);

codec!(
    /// The adapter side: decodes the host's [`Command`]s, encodes [`Message`]s.
    AdapterCodec, decodes Command, encodes Message
);
