//! The `tokio_util::codec` adapter (feature `codec`).

use bytes::BytesMut;
use futures::StreamExt;
use ratebench_kvh::{Formats, Frame, KvhCodec, Sequence, Status};
use tokio_util::codec::{Decoder as _, Encoder as _, FramedRead};

fn frame(seq: u8, b: bool) -> Frame {
    Frame {
        gyro: [0.5, -0.25, f32::from(seq)],
        accel: [0.0, 0.01, 1.0],
        status: Status::NORMAL,
        sequence: Sequence::new(seq).unwrap(),
        temperature: 21,
        timestamp_us: b.then_some(u32::from(seq) * 1000),
    }
}

#[test]
fn encodes_and_decodes_through_bytes_mut() {
    let mut codec = KvhCodec::default();
    let mut buf = BytesMut::new();
    buf.extend_from_slice(b"junk");
    for i in 0..4 {
        codec.encode(frame(i, i % 2 == 1), &mut buf).unwrap();
    }
    codec.encode(&frame(4, false), &mut buf).unwrap();
    buf.extend_from_slice(&[0xFE, 0x81, 0xFF]); // a header prefix left at the end
    let mut got = Vec::new();
    while let Some(f) = codec.decode(&mut buf).unwrap() {
        got.push(f);
    }
    assert_eq!(
        got,
        (0..5).map(|i| frame(i, i % 2 == 1)).collect::<Vec<_>>()
    );
    assert_eq!(buf.len(), 3, "the prefix waits for more bytes");
    assert_eq!(codec.decode_eof(&mut buf).unwrap(), None);
    assert!(buf.is_empty());
    let s = codec.stats();
    assert_eq!((s.frames, s.bytes_skipped, s.truncated), (5, 7, 1));
}

#[test]
fn restricted_codec_skips_the_other_format() {
    let mut codec = KvhCodec::new(ratebench_kvh::Decoder::with_formats(Formats::OnlyB));
    let mut buf = BytesMut::new();
    codec.encode(frame(0, false), &mut buf).unwrap();
    codec.encode(frame(1, true), &mut buf).unwrap();
    assert_eq!(codec.decode(&mut buf).unwrap(), Some(frame(1, true)));
    assert_eq!(codec.stats().bytes_skipped, 36);
    assert_eq!(
        codec.stats().sequence_gaps,
        0,
        "the first accepted frame starts the sequence"
    );
}

/// An `AsyncRead` that returns at most 7 bytes per read, so frames straddle reads.
struct Trickle {
    data: Vec<u8>,
    pos: usize,
}

impl tokio::io::AsyncRead for Trickle {
    fn poll_read(
        mut self: std::pin::Pin<&mut Self>,
        _cx: &mut std::task::Context<'_>,
        buf: &mut tokio::io::ReadBuf<'_>,
    ) -> std::task::Poll<std::io::Result<()>> {
        let n = (self.data.len() - self.pos).min(7).min(buf.remaining());
        let pos = self.pos;
        buf.put_slice(&self.data[pos..pos + n]);
        self.pos += n;
        std::task::Poll::Ready(Ok(()))
    }
}

#[tokio::test]
async fn framed_read_over_an_async_reader() {
    let mut wire = Vec::new();
    for i in 0..100u8 {
        frame(i, false).encode(&mut wire);
        if i == 50 {
            wire.extend_from_slice(&[0xFF; 17]);
        }
    }
    wire.truncate(wire.len() - 5); // the last frame is cut off
    let reader = Trickle { data: wire, pos: 0 };
    let mut framed = FramedRead::new(reader, KvhCodec::default());
    let mut n = 0u8;
    while let Some(f) = framed.next().await {
        assert_eq!(f.unwrap(), frame(n, false));
        n += 1;
    }
    assert_eq!(n, 99);
    let s = framed.decoder().stats();
    assert_eq!((s.frames, s.bytes_skipped, s.truncated), (99, 17 + 31, 1));
}
