//! KVH decode throughput beside a bare CRC-32/MPEG-2 pass over the same buffer.
//!
//! `cargo bench -p ratebench-kvh`. All benchmarks of the `kvh_decode` group run over one
//! buffer of format A frames and report MB/s (`Throughput::Bytes`), so the decoders can be
//! read against `crc32_mpeg2_bare`: the `crc` crate's slice-by-16 CRC-32/MPEG-2 (the same
//! table the decoder uses) over the whole buffer in one call.

// `criterion_group!` generates an undocumented `pub fn`.
#![allow(missing_docs)]

use std::hint::black_box;

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use ratebench_kvh::{Decoded, Decoder, Frame, Sequence, Status, StreamDecoder, crc32_mpeg2};

/// 64 KiB-ish of back-to-back frames (format A, or every other one B if `mixed`).
fn stream(n: usize, mixed: bool) -> Vec<u8> {
    let mut rng = ChaCha8Rng::seed_from_u64(1775);
    let mut buf = Vec::with_capacity(n * 40);
    for i in 0..n {
        let frame = Frame {
            gyro: [rng.random(), rng.random(), rng.random()],
            accel: [rng.random(), rng.random(), rng.random::<f32>() + 0.5],
            status: Status::NORMAL,
            sequence: Sequence::wrapping(i as u64),
            temperature: 38,
            timestamp_us: (mixed && i % 2 == 1).then_some(i as u32 * 1000),
        };
        frame.encode(&mut buf);
    }
    buf
}

fn decode_all(decoder: &mut Decoder, mut buf: &[u8]) -> f32 {
    let mut acc = 0.0;
    loop {
        match decoder.decode(buf) {
            Decoded::Frame { frame, consumed } => {
                acc += frame.gyro[2];
                buf = &buf[consumed..];
            }
            Decoded::Incomplete { .. } => return acc,
        }
    }
}

fn bench(c: &mut Criterion) {
    let buf = stream(1820, false); // 65 520 bytes
    let mixed = stream(1724, true); // 65 512 bytes
    let mut g = c.benchmark_group("kvh_decode");
    g.throughput(Throughput::Bytes(buf.len() as u64));
    g.bench_function("crc32_mpeg2_bare", |b| {
        b.iter(|| crc32_mpeg2(black_box(&buf)))
    });
    g.bench_function("decoder_slice", |b| {
        b.iter(|| decode_all(&mut Decoder::new(), black_box(&buf)))
    });
    for chunk in [64usize, 4096] {
        g.bench_with_input(
            BenchmarkId::new("stream_decoder_chunks", chunk),
            &chunk,
            |b, &chunk| {
                b.iter(|| {
                    let mut d = StreamDecoder::default();
                    let mut acc = 0.0f32;
                    for c in black_box(&buf).chunks(chunk) {
                        d.feed(c, |f| acc += f.gyro[2]);
                    }
                    acc
                })
            },
        );
    }
    g.throughput(Throughput::Bytes(mixed.len() as u64));
    g.bench_function("decoder_slice_mixed_a_b", |b| {
        b.iter(|| decode_all(&mut Decoder::new(), black_box(&mixed)))
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
