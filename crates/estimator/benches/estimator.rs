//! Estimator cost: one channel's ML over a window of N = 100 and N = 1000 samples (a location,
//! the encoder's cubic and line), and all four
//! channels fused per window (`ml` and `ivw`; and both with each encoder reading's own time
//! uncertainty, `encoder_time_u`).
//!
//! `cargo bench -p ratebench-estimator --bench estimator`
#![allow(missing_docs)]

use std::hint::black_box;
use std::path::Path;

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use ratebench_core::{BenchConfig, SampleRow};
use ratebench_estimator::ml::{MlSettings, fit_line, fit_location, fit_poly};
use ratebench_estimator::{ErrorLaw, Method, build};

const BENCH: &str = r#"
[bench]
radius_m = 0.2
sample_rate_hz = 1000
window_s = 0.1
[channels.gyro]
unit = "deg/s"
bias_range = 0.01
sigma = 0.02
[channels.tangential]
bias_range = 2e-5
sigma = 1e-4
[channels.centripetal]
bias_range = 1e-5
sigma = 5e-5
[channels.encoder]
counts_per_turn = 16777216
mixture = [ { weight = 0.8, sigma = 2e-5 }, { weight = 0.2, sigma = 8e-5 } ]
"#;

fn one_channel(c: &mut Criterion) {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let settings = MlSettings::default();
    let erf = ErrorLaw::erf(5.0, 1.0).unwrap();
    let mix = ErrorLaw::mixture(&[(0.8, 0.0, 1.0), (0.2, 0.0, 4.0)]).unwrap();
    let gauss = ErrorLaw::gaussian(1.0).unwrap();
    let mut g = c.benchmark_group("ml_one_channel");
    for n in [100usize, 1000] {
        let y: Vec<f64> = (0..n).map(|_| 0.3 + erf.sample(&mut rng)).collect();
        let t: Vec<f64> = (0..n).map(|i| i as f64 * 1e-3).collect();
        let a: Vec<f64> = t
            .iter()
            .map(|t| 2.0 * t + mix.sample(&mut rng) * 1e-5)
            .collect();
        g.throughput(Throughput::Elements(n as u64));
        g.bench_with_input(BenchmarkId::new("erf_location_d5", n), &y, |b, y| {
            b.iter(|| fit_location(&erf, black_box(y), false, &settings))
        });
        g.bench_with_input(
            BenchmarkId::new("erf_location_and_sigma_d5", n),
            &y,
            |b, y| b.iter(|| fit_location(&erf, black_box(y), true, &settings)),
        );
        g.bench_with_input(BenchmarkId::new("gaussian_location", n), &y, |b, y| {
            b.iter(|| fit_location(&gauss, black_box(y), false, &settings))
        });
        let mix_s = ErrorLaw::mixture(&[(0.8, 0.0, 1e-5), (0.2, 0.0, 4e-5)]).unwrap();
        g.bench_with_input(BenchmarkId::new("encoder_mixture_cubic", n), &a, |b, a| {
            b.iter(|| fit_poly(&mix_s, &t, black_box(a), 3, false, &settings))
        });
        // The line fit over 32 windows of readings in turn: whether a window's last steps
        // fall below the log-likelihood's rounding (and how often the line search would
        // halve them on noise) differs from draw to draw.
        let lines: Vec<Vec<f64>> = (0..32)
            .map(|_| {
                t.iter()
                    .map(|t| 0.2 + 1.3 * t + mix_s.sample(&mut rng))
                    .collect()
            })
            .collect();
        let mut k = 0usize;
        g.bench_function(BenchmarkId::new("encoder_mixture_line", n), |b| {
            b.iter(|| {
                k = (k + 1) % lines.len();
                fit_line(&mix_s, &t, black_box(&lines[k]), false, &settings)
            })
        });
    }
    g.finish();
}

fn rows(cfg: &BenchConfig, n: usize) -> Vec<SampleRow> {
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let mut z = || -> f64 { StandardNormal.sample(&mut rng) };
    let mut out = Vec::with_capacity(n);
    for k in 0..n {
        let t = k as f64 * 1e-3;
        let w = 1.0 + 0.5 * (t * 1.3).sin();
        let eps = 0.65 * (t * 1.3).cos();
        let alpha = t - 0.5 / 1.3 * (t * 1.3).cos();
        out.push(SampleRow {
            t,
            gyro: Some(w.to_degrees() + 0.02 * z()),
            accel_tangential: Some(eps * cfg.radius_m / cfg.g_m_s2 + 1e-4 * z()),
            accel_centripetal: Some(w * w * cfg.radius_m / cfg.g_m_s2 + 5e-5 * z()),
            encoder: Some((alpha + 2e-5 * z()).rem_euclid(std::f64::consts::TAU)),
            omega_true: None,
            encoder_time_u: None,
        });
    }
    let _ = rng.random::<u8>();
    out
}

fn fused(c: &mut Criterion) {
    let cfg = BenchConfig::from_toml(BENCH, "bench.toml", Path::new(".")).unwrap();
    let per = 100;
    let windows = 50;
    let data = rows(&cfg, per * windows);
    let mut g = c.benchmark_group("fused_window_4_channels");
    g.throughput(Throughput::Elements(per as u64));
    for method in [Method::Ml, Method::Ivw, Method::MlPaper] {
        let mut est = build(method, &cfg).unwrap();
        let mut k = 0usize;
        g.bench_function(BenchmarkId::new(method.name(), per), |b| {
            b.iter(|| {
                let w = k % windows;
                k += 1;
                let ts = w as f64 * 0.1;
                est.estimate(ts, ts + 0.1, black_box(&data[w * per..(w + 1) * per]))
            })
        });
    }
    // The same windows with each encoder reading's own time uncertainty (80 % 50 µs, 15 %
    // 200 µs, 5 % 1 ms, as the live round trips): the per-sample laws' ML.
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let with_u: Vec<SampleRow> = data
        .iter()
        .map(|r| {
            let p: f64 = rng.random();
            let u = if p < 0.8 {
                50e-6
            } else if p < 0.95 {
                200e-6
            } else {
                1e-3
            };
            SampleRow {
                encoder_time_u: Some(u),
                ..*r
            }
        })
        .collect();
    for method in [Method::Ml, Method::Ivw] {
        let mut est = build(method, &cfg).unwrap();
        let mut k = 0usize;
        let id = format!("{}_encoder_time_u", method.name());
        g.bench_function(BenchmarkId::new(id, per), |b| {
            b.iter(|| {
                let w = k % windows;
                k += 1;
                let ts = w as f64 * 0.1;
                est.estimate(ts, ts + 0.1, black_box(&with_u[w * per..(w + 1) * per]))
            })
        });
    }
    g.finish();
}

criterion_group!(benches, one_channel, fused);
criterion_main!(benches);
