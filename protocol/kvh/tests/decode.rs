//! Decoder behaviour: the test vector, round trips, damaged streams, counters.

use proptest::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use ratebench_kvh::{
    Axis, Decoded, Decoder, Error, Field, Format, Formats, Frame, RejectReason, Sequence, Status,
    StreamDecoder, crc32_mpeg2,
};

/// The real format A packet from the issue, CRC included.
const VECTOR: [u8; 36] = [
    0xfe, 0x81, 0xff, 0x55, 0xb6, 0x06, 0xd8, 0x1e, 0xb6, 0xc4, 0x94, 0x0f, 0x36, 0xd9, 0x5a, 0x83,
    0x3c, 0x61, 0xad, 0x86, 0x3b, 0xe5, 0xd0, 0x86, 0x3f, 0x7f, 0xdc, 0xd4, 0x77, 0x72, 0x00, 0x26,
    0xc0, 0xf2, 0xd5, 0x40,
];

fn decode_stream(bytes: &[u8], decoder: &mut Decoder) -> Vec<Frame> {
    let mut out = Vec::new();
    let mut buf = bytes;
    loop {
        match decoder.decode(buf) {
            Decoded::Frame { frame, consumed } => {
                out.push(frame);
                buf = &buf[consumed..];
            }
            Decoded::Incomplete { consumed, needed } => {
                buf = &buf[consumed..];
                assert!(
                    buf.len() < needed,
                    "Incomplete left {} bytes, needed {needed}",
                    buf.len()
                );
                decoder.discard_truncated(buf.len());
                return out;
            }
        }
    }
}

fn feed_chunks(chunks: &[&[u8]]) -> (Vec<Frame>, StreamDecoder) {
    let mut d = StreamDecoder::default();
    let mut out = Vec::new();
    for c in chunks {
        d.feed(c, |f| out.push(f));
    }
    d.finish();
    (out, d)
}

fn bytes_of(frames: &[Frame]) -> Vec<u8> {
    let mut v = Vec::new();
    for f in frames {
        f.encode(&mut v);
    }
    v
}

/// Frames with seeded random values and consecutive sequence numbers from `first_seq`.
fn frames(n: usize, first_seq: u64, mix_b: bool, seed: u64) -> Vec<Frame> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|i| Frame {
            gyro: [
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
            ],
            accel: [
                rng.random_range(-2.0..2.0),
                rng.random_range(-2.0..2.0),
                rng.random_range(-2.0..2.0),
            ],
            status: Status::NORMAL,
            sequence: Sequence::wrapping(first_seq + i as u64),
            temperature: rng.random_range(-40..85),
            timestamp_us: (mix_b && rng.random_bool(0.5)).then(|| rng.random()),
        })
        .collect()
}

#[test]
fn crc_check_value() {
    assert_eq!(crc32_mpeg2(b"123456789"), 0x0376_E6E7);
}

#[test]
fn test_vector_crc_and_fields() {
    assert_eq!(crc32_mpeg2(&VECTOR[..32]), 0xc0f2_d540);
    let f = Frame::decode(&VECTOR).unwrap();
    assert_eq!(f.format(), Format::A);
    assert_eq!(f.gyro[0].to_bits(), 0xb606_d81e);
    assert_eq!(f.gyro[1].to_bits(), 0xb6c4_940f);
    assert_eq!(f.gyro[2].to_bits(), 0x36d9_5a83);
    assert_eq!(f.accel[0].to_bits(), 0x3c61_ad86);
    assert_eq!(f.accel[1].to_bits(), 0x3be5_d086);
    assert_eq!(f.accel[2].to_bits(), 0x3f7f_dcd4);
    assert!(
        (f.accel[2] - 0.99946).abs() < 1e-5,
        "accel z {} g",
        f.accel[2]
    );
    assert_eq!(f.status, Status::NORMAL);
    assert_eq!(f.sequence.get(), 0x72);
    assert_eq!(f.temperature, 38);
    assert_eq!(f.timestamp_us, None);
    let mut again = Vec::new();
    f.encode(&mut again);
    assert_eq!(again, VECTOR);

    let mut d = Decoder::new();
    assert_eq!(
        d.decode(&VECTOR),
        Decoded::Frame {
            frame: f,
            consumed: 36
        }
    );
    assert_eq!(d.stats().frames, 1);
    assert_eq!(d.stats().bytes_skipped, 0);
}

#[test]
fn strict_parser_errors_name_the_problem() {
    assert!(matches!(
        Frame::decode(&VECTOR[..35]),
        Err(Error::WrongLength { len: 35 })
    ));
    let mut b = VECTOR;
    b[3] = 0x56; // B header on a 36-byte slice
    let e = Frame::decode(&b).unwrap_err();
    assert!(matches!(
        e,
        Error::BadHeader {
            len: 36,
            found: 0xFE81_FF56,
            expected: 0xFE81_FF55
        }
    ));
    let mut b = VECTOR;
    b[35] ^= 1;
    let e = Frame::decode(&b).unwrap_err();
    assert!(matches!(
        e,
        Error::CrcMismatch {
            format: Format::A,
            received: 0xc0f2_d541,
            computed: 0xc0f2_d540
        }
    ));
    assert!(e.to_string().contains("0xC0F2D541"), "{e}");
}

fn arb_frame() -> impl Strategy<Value = Frame> {
    (
        prop::array::uniform3(any::<u32>()),
        prop::array::uniform3(any::<u32>()),
        any::<u8>(),
        0u8..=127,
        any::<i16>(),
        any::<Option<u32>>(),
    )
        .prop_map(|(g, a, st, seq, temperature, timestamp_us)| Frame {
            gyro: g.map(f32::from_bits),
            accel: a.map(f32::from_bits),
            status: Status::from_bits(st & 0x77).unwrap(),
            sequence: Sequence::new(seq).unwrap(),
            temperature,
            timestamp_us,
        })
}

proptest! {
    /// Any frame (NaNs and all) survives encode → decode bit for bit.
    #[test]
    fn round_trip(frame in arb_frame()) {
        let mut bytes = Vec::new();
        frame.encode(&mut bytes);
        prop_assert_eq!(bytes.len(), frame.encoded_len());
        let back = Frame::decode(&bytes).unwrap();
        let mut again = Vec::new();
        back.encode(&mut again);
        prop_assert_eq!(&again, &bytes);
        prop_assert_eq!(back.timestamp_us, frame.timestamp_us);
        let mut d = Decoder::new();
        let got = decode_stream(&bytes, &mut d);
        prop_assert_eq!(got.len(), 1);
        prop_assert_eq!(bytes_of(&got), bytes);
    }

    /// Arbitrary garbage between frames: every frame comes out, in order, and every
    /// garbage byte is counted as skipped.
    #[test]
    fn garbage_between_frames(
        frames in prop::collection::vec(arb_frame(), 1..8),
        garbage in prop::collection::vec(prop::collection::vec(any::<u8>(), 0..50), 8),
        split in any::<prop::sample::Index>(),
    ) {
        let mut stream = Vec::new();
        let mut total_garbage = 0;
        for (f, g) in frames.iter().zip(&garbage) {
            stream.extend_from_slice(g);
            total_garbage += g.len();
            f.encode(&mut stream);
        }
        let mut d = Decoder::new();
        let got = decode_stream(&stream, &mut d);
        prop_assert_eq!(bytes_of(&got), bytes_of(&frames));
        prop_assert_eq!(d.stats().bytes_skipped, total_garbage as u64);
        prop_assert_eq!(d.stats().bytes_consumed, stream.len() as u64);
        // The same through a StreamDecoder with one arbitrary split.
        let k = split.index(stream.len() + 1);
        let (got2, sd) = feed_chunks(&[&stream[..k], &stream[k..]]);
        prop_assert_eq!(bytes_of(&got2), bytes_of(&frames));
        prop_assert_eq!(sd.stats(), d.stats());
    }
}

#[test]
fn garbage_with_headers_and_header_prefixes() {
    let fs = frames(3, 0, true, 1);
    let mut stream = Vec::new();
    stream.extend_from_slice(&[0xFE, 0x81, 0xFF, 0x55, 1, 2, 3]); // a header, then junk
    fs[0].encode(&mut stream);
    stream.extend_from_slice(&[0xFE, 0xFE, 0x81, 0xFE, 0x81, 0xFF]); // prefixes
    fs[1].encode(&mut stream);
    stream.extend_from_slice(&[0xFE, 0x81, 0xFF, 0x56]); // a B header, cut
    fs[2].encode(&mut stream);
    stream.extend_from_slice(&[0xFE, 0x81]); // a prefix at the very end
    let mut d = Decoder::new();
    let got = decode_stream(&stream, &mut d);
    assert_eq!(bytes_of(&got), bytes_of(&fs));
    let s = d.stats();
    assert_eq!(
        s.crc_errors, 2,
        "the two complete headers in the garbage: {s:?}"
    );
    assert_eq!(s.bytes_skipped, 7 + 6 + 4 + 2);
    assert_eq!(s.truncated, 1);
    assert_eq!(s.sync_losses, 4);
    assert_eq!(s.sequence_gaps, 0);
}

/// Each frame cut short at every possible length and followed by a whole frame: the whole
/// frames all come out, each cut one is counted (as a CRC error once its header is whole)
/// and as one lost frame.
#[test]
fn truncated_frames() {
    for mix in [false, true] {
        for cut in 1..40 {
            let fs = frames(3, 120, mix, cut as u64);
            let mut stream = Vec::new();
            let mut cut_bytes = Vec::new();
            fs[1].encode(&mut cut_bytes);
            if cut >= cut_bytes.len() {
                continue;
            }
            fs[0].encode(&mut stream);
            stream.extend_from_slice(&cut_bytes[..cut]);
            fs[2].encode(&mut stream);
            let mut d = Decoder::new();
            let got = decode_stream(&stream, &mut d);
            assert_eq!(
                bytes_of(&got),
                bytes_of(&[fs[0], fs[2]]),
                "cut {cut} mix {mix}"
            );
            let s = d.stats();
            assert_eq!(s.crc_errors, u64::from(cut >= 4), "cut {cut}: {s:?}");
            assert_eq!(s.bytes_skipped, cut as u64);
            assert_eq!(s.sequence_gaps, 1);
            assert_eq!(s.gap_events, 1);
        }
    }
}

#[test]
fn truncated_at_end_of_stream() {
    let fs = frames(2, 0, false, 3);
    let bytes = bytes_of(&fs);
    for cut in 1..36 {
        let stream = &bytes[..36 + cut];
        let (got, sd) = feed_chunks(&[stream]);
        assert_eq!(got, fs[..1]);
        assert_eq!(sd.pending(), 0);
        let s = sd.stats();
        assert_eq!(
            (s.truncated, s.bytes_skipped, s.crc_errors),
            (1, cut as u64, 0),
            "cut {cut}"
        );
        assert_eq!(s.bytes_consumed, stream.len() as u64);
    }
}

/// Every single flipped bit of a frame (A and B) is detected: that frame is dropped and
/// counted, its neighbours come through untouched.
#[test]
fn every_flipped_bit_is_detected() {
    for mix in [false, true] {
        let mut fs = frames(3, 126, false, 9);
        if mix {
            fs[1].timestamp_us = Some(0xDEAD_BEEF);
        }
        let good = bytes_of(&fs);
        let (start, len) = (36, fs[1].encoded_len());
        for bit in 0..len * 8 {
            let mut stream = good.clone();
            stream[start + bit / 8] ^= 1 << (bit % 8);
            let mut d = Decoder::new();
            let got = decode_stream(&stream, &mut d);
            assert_eq!(bytes_of(&got), bytes_of(&[fs[0], fs[2]]), "bit {bit}");
            let s = d.stats();
            assert_eq!(s.bytes_skipped, len as u64, "bit {bit}");
            assert_eq!((s.sequence_gaps, s.malformed), (1, 0), "bit {bit}");
            if bit < 32 {
                // A damaged header is not a header: the frame is skipped as garbage.
                assert_eq!(s.crc_errors, 0, "bit {bit}");
            } else {
                assert_eq!(s.crc_errors, 1, "bit {bit}");
                let r = d.last_rejection().unwrap();
                assert_eq!(r.offset, start as u64);
                assert!(matches!(r.reason, RejectReason::Crc { .. }));
            }
        }
    }
}

/// A stream of frames of both formats, split at every possible boundary (one and two cuts)
/// and fed a byte at a time: always the same frames and counters.
#[test]
fn split_at_every_read_boundary() {
    let fs = frames(4, 0, true, 4);
    let mut stream = vec![0x00, 0xFE, 0x81, 0xFF];
    stream.extend(bytes_of(&fs[..2]));
    stream.extend([0xFE, 0x81, 0xFF, 0x55, 7]);
    stream.extend(bytes_of(&fs[2..]));
    let mut reference = Decoder::new();
    let want = decode_stream(&stream, &mut reference);
    assert_eq!(bytes_of(&want), bytes_of(&fs));
    let n = stream.len();
    for i in 0..=n {
        for j in i..=n {
            let (got, sd) = feed_chunks(&[&stream[..i], &stream[i..j], &stream[j..]]);
            assert_eq!(got, want, "cuts {i} {j}");
            assert_eq!(sd.stats(), reference.stats(), "cuts {i} {j}");
        }
    }
    let bytes: Vec<&[u8]> = stream.chunks(1).collect();
    let (got, sd) = feed_chunks(&bytes);
    assert_eq!(got, want);
    assert_eq!(sd.stats(), reference.stats());
}

#[test]
fn sequence_gaps_across_wrap() {
    let seqs = [125u8, 126, 127, 0, 1, 4, 4, 5, 126, 127, 2];
    let fs: Vec<Frame> = seqs
        .iter()
        .map(|&s| Frame {
            sequence: Sequence::new(s).unwrap(),
            ..Frame::default()
        })
        .collect();
    let mut d = Decoder::new();
    let got = decode_stream(&bytes_of(&fs), &mut d);
    assert_eq!(got.len(), seqs.len());
    let s = d.stats();
    // 1 → 4: 2 and 3 lost; 4 → 4: a repeat; 5 → 126: 6..=125 (120) lost; 127 → 2: 0 and 1 lost.
    assert_eq!(s.sequence_gaps, 2 + 120 + 2);
    assert_eq!(s.gap_events, 3);
    assert_eq!(s.sequence_repeats, 1);

    d.reset_sequence();
    let again = [Frame {
        sequence: Sequence::new(50).unwrap(),
        ..Frame::default()
    }];
    decode_stream(&bytes_of(&again), &mut d);
    assert_eq!(d.stats().gap_events, 3, "no gap after reset_sequence");
}

#[test]
fn invalid_status_is_counted_and_masks_fields() {
    let statuses = [0x77u8, 0x76, 0x37, 0x00, 0x77, 0x70];
    let fs: Vec<Frame> = statuses
        .iter()
        .enumerate()
        .map(|(i, &s)| Frame {
            gyro: [1.0, 2.0, 3.0],
            accel: [0.1, 0.2, 0.3],
            status: Status::from_bits(s).unwrap(),
            sequence: Sequence::wrapping(i as u64),
            ..Frame::default()
        })
        .collect();
    let mut d = Decoder::new();
    let got = decode_stream(&bytes_of(&fs), &mut d);
    assert_eq!(
        got.len(),
        6,
        "frames with invalid sensors are still passed on"
    );
    assert_eq!(d.stats().invalid_status, 4);
    assert_eq!(got[1].field(Field::GyroX), None);
    assert_eq!(got[1].field(Field::GyroY), Some(2.0));
    assert_eq!(got[2].field(Field::AccelZ), None);
    assert_eq!(got[2].field(Field::AccelY), Some(0.2));
    assert!(Field::ALL.iter().all(|&f| got[3].field(f).is_none()));
    assert!(
        Field::ALL
            .iter()
            .all(|&f| got[5].field(f).is_some() != f.is_gyro())
    );
    assert!(!got[5].status.gyro_valid(Axis::Z));
}

#[test]
fn non_finite_values_are_counted_and_masked() {
    let f = Frame {
        gyro: [f32::NAN, 0.0, f32::INFINITY],
        ..Frame::default()
    };
    let g = Frame {
        gyro: [f32::NAN, 0.0, 0.0],
        status: Status::NORMAL.with_gyro_valid(Axis::X, false),
        ..f
    };
    let mut d = Decoder::new();
    let got = decode_stream(&bytes_of(&[f, g]), &mut d);
    assert_eq!(got.len(), 2);
    assert_eq!(
        d.stats().non_finite,
        1,
        "only a non-finite value marked valid counts"
    );
    assert_eq!(got[0].field(Field::GyroX), None);
    assert_eq!(got[0].field(Field::GyroY), Some(0.0));
}

/// Hand-made frame bytes with a good CRC.
fn with_crc(mut body: Vec<u8>) -> Vec<u8> {
    let crc = crc32_mpeg2(&body);
    body.extend_from_slice(&crc.to_be_bytes());
    body
}

#[test]
fn good_crc_with_reserved_bits_or_bad_sequence_is_rejected() {
    let mut good = Vec::new();
    Frame::default().encode(&mut good);
    let mut reserved = good[..32].to_vec();
    reserved[28] = 0x7F; // bit 3 set
    let mut seq = good[..32].to_vec();
    seq[29] = 200;
    let mut stream = with_crc(reserved);
    stream.extend(with_crc(seq));
    stream.extend(&good);
    let mut d = Decoder::new();
    let got = decode_stream(&stream, &mut d);
    assert_eq!(got, [Frame::default()]);
    let s = d.stats();
    assert_eq!((s.malformed, s.crc_errors, s.bytes_skipped), (2, 0, 72));
    let r = d.last_rejection().unwrap();
    assert_eq!(
        (r.offset, r.reason),
        (36, RejectReason::SequenceOutOfRange(200))
    );
    assert!(
        r.to_string().contains("offset 36") && r.to_string().contains("200"),
        "{r}"
    );
    assert!(matches!(
        Frame::decode(&stream[..36]),
        Err(Error::ReservedStatusBits(0x7F))
    ));
}

#[test]
fn mixed_formats_and_restricted_decoders() {
    let fs = frames(40, 0, true, 11);
    let n_b = fs.iter().filter(|f| f.format() == Format::B).count();
    assert!(n_b > 5 && n_b < 35, "seeded mix has both formats: {n_b} B");
    let stream = bytes_of(&fs);

    let mut both = Decoder::new();
    assert_eq!(decode_stream(&stream, &mut both), fs);
    assert_eq!(
        (both.stats().frames_a, both.stats().frames_b),
        ((40 - n_b) as u64, n_b as u64)
    );
    assert_eq!(both.stats().sequence_gaps, 0);

    for (formats, keep) in [(Formats::OnlyA, Format::A), (Formats::OnlyB, Format::B)] {
        let mut d = Decoder::with_formats(formats);
        let got = decode_stream(&stream, &mut d);
        let want: Vec<Frame> = fs.iter().copied().filter(|f| f.format() == keep).collect();
        assert_eq!(got, want, "{formats:?}");
        let skipped: usize = fs
            .iter()
            .filter(|f| f.format() != keep)
            .map(|f| f.encoded_len())
            .sum();
        assert_eq!(d.stats().bytes_skipped, skipped as u64, "{formats:?}");
        assert_eq!(
            d.stats().crc_errors,
            0,
            "{formats:?}: the other header is plain garbage"
        );
    }
}

#[test]
fn incomplete_reports_what_it_needs() {
    let mut d = Decoder::new();
    assert_eq!(
        d.decode(&[]),
        Decoded::Incomplete {
            consumed: 0,
            needed: 4
        }
    );
    assert_eq!(
        d.decode(&[1, 2, 0xFE, 0x81]),
        Decoded::Incomplete {
            consumed: 2,
            needed: 4
        }
    );
    assert_eq!(
        d.decode(&[0xFE, 0x81, 0xFF, 0x56, 0]),
        Decoded::Incomplete {
            consumed: 0,
            needed: 40
        }
    );
    let mut b = Decoder::with_formats(Formats::OnlyB);
    assert_eq!(
        b.decode(&[0xFE]),
        Decoded::Incomplete {
            consumed: 0,
            needed: 4
        }
    );
    assert_eq!(
        b.decode(&[0xFE, 0x81, 0xFF, 0x55]),
        Decoded::Incomplete {
            consumed: 4,
            needed: 4
        }
    );
}

/// Regression (found by the fuzzer): a header prefix held across chunks that the next chunk
/// turns into garbage is garbage, not a truncated frame, and the counters match the slice
/// decoder's.
#[test]
fn broken_header_prefix_across_chunks_is_garbage() {
    let fs = frames(1, 0, false, 5);
    let mut stream = bytes_of(&fs);
    stream.extend_from_slice(&[0xC0, 0xFF, 0xFE, 0x81, 0x02, 0xF2, 0xD5]);
    let mut reference = Decoder::new();
    assert_eq!(decode_stream(&stream, &mut reference), fs);
    assert_eq!(reference.stats().truncated, 0);
    for chunk in 1..stream.len() {
        let chunks: Vec<&[u8]> = stream.chunks(chunk).collect();
        let (got, sd) = feed_chunks(&chunks);
        assert_eq!(got, fs, "chunk {chunk}");
        assert_eq!(sd.stats(), reference.stats(), "chunk {chunk}");
    }
}

/// Regression (found by the fuzzer): the same when the bytes that break the prefix come in a
/// chunk too short to complete the header.
#[test]
fn broken_header_prefix_in_a_short_chunk_is_garbage() {
    let stream = [0xFE, 0x81, 0x94, 0x00];
    for a in [1, 2] {
        let (got, sd) = feed_chunks(&[&stream[..a], &stream[a..3], &stream[3..]]);
        assert!(got.is_empty());
        assert_eq!(
            (sd.stats().truncated, sd.stats().bytes_skipped),
            (0, 4),
            "split {a}"
        );
        let (_, sd) = feed_chunks(&[&stream[..a], &stream[a..3]]);
        assert_eq!(
            (sd.stats().truncated, sd.stats().bytes_skipped),
            (0, 3),
            "split {a}"
        );
    }
    // A prefix that is still possible when the stream ends is a truncated frame.
    let (_, sd) = feed_chunks(&[&stream[..1], &stream[1..2]]);
    assert_eq!((sd.stats().truncated, sd.stats().bytes_skipped), (1, 2));
}

proptest! {
    /// The fuzz target's invariants, in the test suite: frames of both formats with random
    /// damage (flipped bytes, cuts, insertions), fed in random chunks. The stream decoder
    /// finds exactly what the slice decoder finds; each frame passed on is a frame that was
    /// sent; the counters account for every byte.
    #[test]
    fn damaged_stream_in_random_chunks(
        frames in prop::collection::vec(arb_frame(), 1..12),
        damage in prop::collection::vec((any::<prop::sample::Index>(), 0u8..3, any::<u8>()), 0..6),
        chunk in 1usize..50,
    ) {
        let mut stream = bytes_of(&frames);
        for (at, kind, byte) in &damage {
            let i = at.index(stream.len());
            match kind {
                0 => stream[i] ^= byte | 1,
                1 => { stream.remove(i); }
                _ => stream.insert(i, *byte),
            }
        }
        let mut d = Decoder::new();
        let got = decode_stream(&stream, &mut d);
        let sent: Vec<Vec<u8>> = frames.iter().map(|f| bytes_of(&[*f])).collect();
        let mut next = 0;
        for f in &got {
            // In order: each frame passed on is one of the frames sent, after the previous.
            let b = bytes_of(&[*f]);
            let k = sent[next..].iter().position(|s| *s == b);
            prop_assert!(k.is_some(), "frame not sent (or out of order): {:?}", f);
            next += k.unwrap_or(0) + 1;
        }
        prop_assert!(got.len() + damage.len() >= frames.len(), "each damage costs at most one frame");
        let s = d.stats();
        prop_assert_eq!(s.bytes_consumed, stream.len() as u64);
        prop_assert_eq!(36 * s.frames_a + 40 * s.frames_b + s.bytes_skipped, s.bytes_consumed);
        let chunks: Vec<&[u8]> = stream.chunks(chunk).collect();
        let (got2, sd) = feed_chunks(&chunks);
        prop_assert_eq!(bytes_of(&got2), bytes_of(&got));
        prop_assert_eq!(sd.stats(), s);
    }
}
