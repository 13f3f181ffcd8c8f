//! Cost of one sample period of the example bench (plant with 10 RK4 sub-steps and all four
//! sensors), and of the closed-loop profile run per sample: the real-time margin of a virtual
//! bench at 1 kHz.

#![allow(missing_docs)] // `criterion_group!` generates an undocumented function

use std::hint::black_box;
use std::path::Path;

use criterion::{Criterion, criterion_group, criterion_main};
use ratebench_core::BenchConfig;
use ratebench_core::profile::Profile;
use ratebench_sim::{SimConfig, Simulator, run_profile};

fn example() -> (BenchConfig, SimConfig) {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/bench.toml");
    let bench = match BenchConfig::load(&path) {
        Ok(b) => b,
        Err(e) => panic!("{e}"),
    };
    let sim = match SimConfig::from_section(&bench.file, bench.simulation.as_ref()) {
        Ok(s) => s,
        Err(e) => panic!("{e}"),
    };
    (bench, sim)
}

fn bench_step(c: &mut Criterion) {
    let (bench, sim) = example();
    let mut s = match Simulator::new(&bench, &sim, 7) {
        Ok(s) => s,
        Err(e) => panic!("{e}"),
    };
    // Spin the table up so the sliding branch (not the stuck one) is measured.
    for _ in 0..1000 {
        s.step(0.5);
    }
    c.bench_function("step (example bench, 10 sub-steps, 4 sensors)", |b| {
        b.iter(|| black_box(s.step(black_box(0.05))))
    });
    let mut stuck = match Simulator::new(&bench, &sim, 7) {
        Ok(s) => s,
        Err(e) => panic!("{e}"),
    };
    c.bench_function("step (table held by stiction)", |b| {
        b.iter(|| black_box(stuck.step(black_box(0.01))))
    });
}

fn bench_run(c: &mut Criterion) {
    let (bench, sim) = example();
    let mut group = c.benchmark_group("run_profile");
    group.sample_size(10);
    group.bench_function("1 s at 1 kHz, CSV to memory", |b| {
        b.iter(|| {
            let mut out = Vec::with_capacity(1 << 17);
            let r = run_profile(
                &bench,
                &sim,
                Profile::constant(0.2),
                1.0,
                7,
                &mut out,
                "buf",
            );
            black_box((r.is_ok(), out.len()))
        })
    });
    group.finish();
}

criterion_group!(benches, bench_step, bench_run);
criterion_main!(benches);
