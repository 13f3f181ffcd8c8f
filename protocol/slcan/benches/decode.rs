//! slcan decode throughput, in frames per second (criterion `Throughput::Elements`).
//!
//! Run: `cargo bench -p ratebench-slcan --bench decode`.
#![allow(missing_docs)] // `criterion_group!` generates an undocumented function

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use embedded_can::{ExtendedId, Frame, Id, StandardId};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use ratebench_slcan::{Decoded, HostDecoder, Message, Timestamp};
use socketcan::CanFrame;
use std::hint::black_box;

const FRAMES: usize = 10_000;

/// A seeded stream of `FRAMES` adapter lines: mixed standard/extended ids, DLC 0..=8,
/// time stamps on half of them.
fn stream() -> Vec<u8> {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let mut out = Vec::with_capacity(FRAMES * 30);
    for i in 0..FRAMES {
        let id: Id = if rng.random_bool(0.5) {
            Id::Standard(StandardId::new(rng.random_range(0..=0x7FF)).expect("11-bit"))
        } else {
            Id::Extended(ExtendedId::new(rng.random_range(0..=0x1FFF_FFFF)).expect("29-bit"))
        };
        let len = rng.random_range(0..=8);
        let data: Vec<u8> = (0..len).map(|_| rng.random()).collect();
        let frame = CanFrame::new(id, &data).expect("classical frame");
        let timestamp = (i % 2 == 0).then(|| Timestamp::from_millis(i as u64));
        Message::Frame { frame, timestamp }
            .encode(&mut out)
            .expect("encodable");
    }
    out
}

fn bench(c: &mut Criterion) {
    let bytes = stream();
    let mut g = c.benchmark_group("slcan");
    g.throughput(Throughput::Elements(FRAMES as u64));
    g.bench_function("host_decode_frames", |b| {
        b.iter(|| {
            let mut dec = HostDecoder::<CanFrame>::new();
            let mut input = black_box(&bytes[..]);
            let mut n = 0usize;
            loop {
                let (used, d) = dec.decode(input);
                input = &input[used..];
                match d {
                    Decoded::Item(Message::Frame { frame, .. }) => {
                        n += frame.dlc();
                    }
                    Decoded::NeedMore => break,
                    _ => {}
                }
                if input.is_empty() {
                    break;
                }
            }
            black_box(n)
        })
    });
    // The same stream cut into 16-byte reads, as a serial port delivers it.
    g.bench_function("host_decode_frames_16B_reads", |b| {
        b.iter(|| {
            let mut dec = HostDecoder::<CanFrame>::new();
            let mut n = 0usize;
            for chunk in black_box(&bytes[..]).chunks(16) {
                for item in dec.decode_iter(chunk) {
                    if let Ok(Message::Frame { frame, .. }) = item {
                        n += frame.dlc();
                    }
                }
            }
            black_box(n)
        })
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
