//! The Kalman filter's cost per sample tick (prediction plus one update per channel), with all
//! four channels present in every row, in ns per sample.
//!
//! `cargo bench -p ratebench-estimator --bench kalman`

// `criterion_group!` defines an undocumented public function.
#![allow(missing_docs)]

use std::hint::black_box;
use std::path::Path;

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use ratebench_core::{BenchConfig, SampleRow};
use ratebench_estimator::RateEstimator;
use ratebench_estimator::kalman::KalmanEstimator;

const CONFIG: &str = r#"
[bench]
radius_m = 0.15
sample_rate_hz = 1000
window_s = 0.1

[channels.gyro]
unit = "deg/h"
bias_range = 40.0
sigma = 2000.0

[channels.tangential]
bias_range = 5e-4
sigma = 2e-4

[channels.centripetal]
bias_range = 5e-4
sigma = 2e-4

[channels.encoder]
sigma = 2e-5
counts_per_turn = 16777216
"#;

/// 1 s at 1 kHz of a 1 rad/s run, generated from the measurement equations.
fn rows() -> Vec<SampleRow> {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let n = Normal::new(0.0, 1.0).unwrap();
    let deg_h = std::f64::consts::PI / 180.0 / 3600.0;
    let omega = 1.0;
    (0..1000)
        .map(|i| {
            let t = i as f64 * 1e-3;
            SampleRow {
                t,
                gyro: Some(omega / deg_h + 2000.0 * n.sample(&mut rng)),
                accel_tangential: Some(2e-4 * n.sample(&mut rng)),
                accel_centripetal: Some(omega * omega * 0.15 / 9.80665 + 2e-4 * n.sample(&mut rng)),
                encoder: Some(
                    (omega * t + 2e-5 * n.sample(&mut rng)).rem_euclid(std::f64::consts::TAU),
                ),
                omega_true: None,
                encoder_time_u: None,
            }
        })
        .collect()
}

fn bench(c: &mut Criterion) {
    let config = BenchConfig::from_toml(CONFIG, "bench.toml", Path::new(".")).unwrap();
    let rows = rows();
    let mut group = c.benchmark_group("kalman");
    group.throughput(Throughput::Elements(rows.len() as u64));
    // The filter runs on and on (as in service): time 100-sample windows of a converged filter.
    group.bench_function("update_per_sample_4ch_1000", |b| {
        let mut est = KalmanEstimator::new(&config).unwrap();
        let mut t_shift = 0.0;
        b.iter(|| {
            for w in rows.chunks(100) {
                // Continue the run: later time, and the angle turned on by 1 rad per second.
                let moved: [SampleRow; 100] = std::array::from_fn(|i| SampleRow {
                    t: w[i].t + t_shift,
                    encoder: w[i]
                        .encoder
                        .map(|a| (a + t_shift).rem_euclid(std::f64::consts::TAU)),
                    ..w[i]
                });
                black_box(est.estimate(moved[0].t, moved[99].t, &moved));
            }
            t_shift += 1.0;
        });
        assert_eq!(
            est.rejected(),
            [0; 4],
            "the benchmark's data must not be gated out"
        );
    });
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
