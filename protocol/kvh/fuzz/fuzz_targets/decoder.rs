//! Fuzzes the KVH decoders: they never panic, and what they pass on is exactly what was in
//! the input.
//!
//! Input: byte 0 picks the chunk size for the `StreamDecoder` (1..=64) and, in its top bit,
//! whether to "repair" the stream first (rewrite the CRC of every whole frame that starts at
//! a header, so the fuzzer reaches valid frames, sequence gaps and field checks rather than
//! only CRC failures). The rest is the byte stream.

#![no_main]

use libfuzzer_sys::fuzz_target;
use ratebench_kvh::{Decoded, Decoder, Format, Frame, StreamDecoder, crc32_mpeg2};

fn repair(stream: &mut [u8]) {
    let mut i = 0;
    while i + 4 <= stream.len() {
        let header = u32::from_be_bytes([stream[i], stream[i + 1], stream[i + 2], stream[i + 3]]);
        match Format::from_header(header) {
            Some(f) if i + f.frame_len() <= stream.len() => {
                let end = i + f.frame_len();
                let crc = crc32_mpeg2(&stream[i..end - 4]);
                stream[end - 4..end].copy_from_slice(&crc.to_be_bytes());
                i = end;
            }
            _ => i += 1,
        }
    }
}

fuzz_target!(|data: &[u8]| {
    let Some((&control, rest)) = data.split_first() else {
        return;
    };
    let chunk = usize::from(control & 0x3F) + 1;
    let mut stream = rest.to_vec();
    if control & 0x80 != 0 {
        repair(&mut stream);
    }

    // The slice decoder over the whole stream, checking each answer.
    let mut d = Decoder::new();
    let mut frames = Vec::new();
    let mut pos = 0;
    loop {
        match d.decode(&stream[pos..]) {
            Decoded::Frame { frame, consumed } => {
                let len = frame.encoded_len();
                assert!(consumed >= len && pos + consumed <= stream.len());
                let start = pos + consumed - len;
                // The frame re-encodes to exactly the bytes it came from...
                let mut bytes = Vec::new();
                frame.encode(&mut bytes);
                assert_eq!(&stream[start..start + len], &bytes[..]);
                // ...and those parse strictly to the same frame.
                let again = Frame::decode(&bytes).expect("a passed-on frame must parse strictly");
                let mut bytes2 = Vec::new();
                again.encode(&mut bytes2);
                assert_eq!(bytes, bytes2);
                frames.push(bytes);
                pos += consumed;
            }
            Decoded::Incomplete { consumed, needed } => {
                pos += consumed;
                assert!(pos <= stream.len());
                assert!(stream.len() - pos < needed && needed <= 40);
                d.discard_truncated(stream.len() - pos);
                break;
            }
        }
    }
    let s = *d.stats();
    assert_eq!(s.bytes_consumed, stream.len() as u64);
    assert_eq!(s.frames, s.frames_a + s.frames_b);
    assert_eq!(s.frames, frames.len() as u64);
    assert_eq!(
        36 * s.frames_a + 40 * s.frames_b + s.bytes_skipped,
        s.bytes_consumed
    );

    // The stream decoder in chunks sees the same frames and counts the same.
    let mut sd = StreamDecoder::default();
    let mut frames2 = Vec::new();
    for c in stream.chunks(chunk) {
        sd.feed(c, |f| {
            let mut b = Vec::new();
            f.encode(&mut b);
            frames2.push(b);
        });
        assert!(sd.pending() < 40);
    }
    sd.finish();
    assert_eq!(frames2, frames);
    assert_eq!(*sd.stats(), s);
});
