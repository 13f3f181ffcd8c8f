//! candump read and write throughput, in lines per second.
//!
//! Run: `cargo bench -p ratebench-candump --bench read`.
#![allow(missing_docs)] // `criterion_group!` generates an undocumented function

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use embedded_can::{Frame, Id, StandardId};
use ratebench_candump::{Entry, Reader, Record, Writer};
use socketcan::CanFrame;
use std::hint::black_box;

const LINES: u64 = 10_000;

fn entries() -> Vec<Entry<CanFrame>> {
    (0..LINES)
        .map(|i| {
            let id = Id::Standard(StandardId::new((i % 0x800) as u16).expect("11-bit"));
            let data = i.to_le_bytes();
            Entry {
                timestamp_us: 1_700_000_000_000_000 + i * 250,
                interface: "can0".into(),
                record: Record::Frame(
                    <CanFrame as Frame>::new(id, &data[..(i % 9) as usize]).expect("frame"),
                ),
                direction: None,
            }
        })
        .collect()
}

fn bench(c: &mut Criterion) {
    let entries = entries();
    let mut w = Writer::new(Vec::new());
    for e in &entries {
        w.write(e).expect("write");
    }
    let log = w.into_inner();
    let mut g = c.benchmark_group("candump");
    g.throughput(Throughput::Elements(LINES));
    g.bench_function("read_lines", |b| {
        b.iter(|| {
            let n = Reader::<_, CanFrame>::new(black_box(&log[..]))
                .filter(|r| r.is_ok())
                .count();
            black_box(n)
        })
    });
    g.bench_function("read_lines_ref", |b| {
        b.iter(|| {
            let mut r = Reader::<_, CanFrame>::new(black_box(&log[..]));
            let mut n = 0u64;
            while let Ok(Some(e)) = r.next_ref() {
                black_box(&e);
                n += 1;
            }
            black_box(n)
        })
    });
    g.bench_function("write_lines", |b| {
        b.iter(|| {
            let mut w = Writer::new(Vec::with_capacity(log.len()));
            for e in black_box(&entries) {
                w.write(e).expect("write");
            }
            black_box(w.into_inner().len())
        })
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
