//! `sigma = "estimate"` in short windows (issue 14): the uncertainty is widened by Student's t
//! (variance `ν/(ν − 2)` for `ν` degrees of freedom), and a window with too few samples to
//! estimate sigma from is refused with a note instead of giving an over-confident rate (two
//! samples a window gave RMS(z) = 12).

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use ratebench_core::{BenchConfig, Channel, SampleRow};
use ratebench_estimator::{ChannelStatus, Method, build, windows};

/// RMS(z) of the fused rate over `count` windows of `per` gyro samples each (σ estimated),
/// and how many windows had no fused rate.
fn run(per: usize, count: usize, method: Method) -> (f64, usize) {
    let rate = 1000.0;
    let window = per as f64 / rate;
    let text = format!(
        "[bench]\nradius_m = 0.2\nsample_rate_hz = {rate}\nwindow_s = {window}\n\
         [channels.gyro]\nsigma = \"estimate\"\n[estimator]\nmin_samples = 1\n"
    );
    let cfg = BenchConfig::from_toml(&text, "bench.toml", std::path::Path::new(".")).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(per as u64);
    let (w0, eps, sigma) = (0.5, 0.2, 1e-3);
    let rows: Vec<SampleRow> = (0..per * count)
        .map(|i| {
            let t = i as f64 / rate;
            let z: f64 = StandardNormal.sample(&mut rng);
            SampleRow {
                t,
                gyro: Some(w0 + eps * t + sigma * z),
                ..SampleRow::default()
            }
        })
        .collect();
    let mut est = build(method, &cfg).unwrap();
    let (mut z2, mut used, mut none) = (0.0, 0usize, 0usize);
    for w in windows(&rows, cfg.window_s) {
        let rows = &rows[w.rows];
        let e = est.estimate(w.t_start, w.t_end, rows);
        let truth = rows.iter().map(|r| w0 + eps * r.t).sum::<f64>() / rows.len() as f64;
        match e.fused {
            Some(f) => {
                z2 += ((f.omega - truth) / f.u).powi(2);
                used += 1;
            }
            None => {
                none += 1;
                let r = e.channel(Channel::Gyro).unwrap();
                assert!(
                    matches!(&r.status, ChannelStatus::Rejected(why)
                        if why.contains("too few to estimate sigma")),
                    "{r:?}"
                );
            }
        }
    }
    let rms = if used > 0 {
        (z2 / used as f64).sqrt()
    } else {
        f64::NAN
    };
    (rms, none)
}

#[test]
fn few_samples_are_refused_with_a_note() {
    for per in [2, 3, 4] {
        let (_, none) = run(per, 200, Method::Ml);
        assert_eq!(none, 200, "{per} samples a window");
    }
}

#[test]
fn the_uncertainty_of_a_short_window_is_widened_by_student_t() {
    // 5 samples: 3 degrees of freedom, variance ×3 (RMS(z) √3 = 1.73 without the widening);
    // 6: ×2; 10: ×1.33.
    for per in [5usize, 6, 10] {
        for method in [Method::Ml, Method::Ivw] {
            let (rms, none) = run(per, 4000, method);
            assert_eq!(none, 0);
            assert!(
                (0.9..1.1).contains(&rms),
                "{method}, {per} samples a window: RMS(z) = {rms:.3}"
            );
        }
    }
}
