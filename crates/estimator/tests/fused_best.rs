//! The fused rate is never less precise than its best channel (`ml`, `ivw`): a combination of
//! the channels' rates whose `u` exceeds the most precise channel's own does worse than that
//! channel alone. Without the gyro on the virtual bench (the live service's 10 ms window, the
//! CAN channels at its 250 Hz SYNC, the encoder read with its `time_jitter_s`), the fusion's
//! channels are correlated through the per-run biases: the tangential rate is anchored to the
//! previous fused rate, so it carries that rate's sensitivity to the centripetal bias as well as
//! its own. Weights `∝ 1/u_k²` ignore that correlation.
//!
//! Judged in the steady windows at 10 and 100 °/s: the fused u against the smallest u of the
//! channels it used. Printed: the fused rate's RMS error and RMS(z) against the truth (the
//! true mean rate over the window's rows), pooled over the seeds (`RATEBENCH_FUSED_SEEDS`,
//! default 2; one run shows one draw of each per-run bias, so its RMS(z) is judged over many,
//! `RATEBENCH_FUSED_SEEDS=20`).

mod common;

use common::{name, rms_cov};
use ratebench_core::SampleRow;
use ratebench_estimator::{ChannelStatus, Method, build};

const LEVELS_DEG_S: [f64; 2] = [10.0, 100.0];
const HOLD_S: f64 = 5.0;
const SETTLE_S: f64 = 1.5;

/// Per level: windows, those whose fused u is above their best channel's, and the largest
/// ratio of the two.
type Figures = (usize, usize, f64);

/// Per level, while a study runs: [`Figures`] and each window's `(error, u)`.
type Tally = (usize, usize, f64, Vec<(f64, f64)>);

fn seeds() -> u64 {
    std::env::var("RATEBENCH_FUSED_SEEDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(2)
}

fn study(method: Method) -> Vec<Figures> {
    let (mut t, dir) = common::virtual_bench_table();
    let full = common::bench_from(&t, &dir);
    t.get_mut("channels")
        .and_then(toml::Value::as_table_mut)
        .expect("[channels]")
        .remove("gyro");
    let bench = common::bench_from(&t, &dir);
    let jitter = bench.channels.encoder.as_ref().unwrap().time_jitter_s;
    let mut out: Vec<Tally> = vec![(0, 0, 0.0, Vec::new()); LEVELS_DEG_S.len()];
    for seed in 0..seeds() {
        let mut rows: Vec<SampleRow> = common::simulated(&full, &LEVELS_DEG_S, HOLD_S, 50 + seed);
        common::jitter_encoder(&mut rows, jitter, 60 + seed);
        let mut est = build(method, &bench).unwrap();
        let steady = common::steady_estimates(
            est.as_mut(),
            &rows,
            bench.window_s,
            &LEVELS_DEG_S,
            (HOLD_S, SETTLE_S),
        );
        for st in steady {
            let (e, k, truth) = (st.estimate, st.level, st.truth);
            let Some(f) = e.fused else { continue };
            let best = e
                .channels
                .iter()
                .flatten()
                .filter(|c| c.status == ChannelStatus::Used)
                .map(|c| c.u)
                .fold(f64::INFINITY, f64::min);
            let o = &mut out[k];
            o.0 += 1;
            let ratio = f.u / best;
            if ratio > 1.0 + 1e-9 {
                o.1 += 1;
            }
            o.2 = o.2.max(ratio);
            o.3.push((f.omega - truth, f.u));
        }
    }
    out.into_iter()
        .zip(LEVELS_DEG_S)
        .map(|((n, above, worst, e), level)| {
            let z: Vec<f64> = e.iter().map(|(e, u)| e / u).collect();
            let (rms, cov) = rms_cov(&z);
            let rms_e = (e.iter().map(|x| x.0 * x.0).sum::<f64>() / n.max(1) as f64).sqrt();
            let rms_u = (e.iter().map(|x| x.1 * x.1).sum::<f64>() / n.max(1) as f64).sqrt();
            println!(
                "{} (no gyro) at {level} °/s: {n} windows, fused u above the best channel's in \
                 {above} (largest ratio {worst:.4}); {} RMS e {rms_e:.3e}, RMS u {rms_u:.3e}, \
                 RMS(z) {rms:.3}, coverage {cov:.3}",
                method.name(),
                name(None)
            );
            (n, above, worst)
        })
        .collect()
}

/// In every window the fused u is at most its best channel's.
#[test]
fn the_fused_u_is_never_above_its_best_channels() {
    for method in [Method::Ml, Method::Ivw] {
        for (k, (n, above, worst)) in study(method).into_iter().enumerate() {
            let level = LEVELS_DEG_S[k];
            assert!(n > 400, "{} {level} °/s: {n} windows", method.name());
            assert!(
                above == 0,
                "{} {level} °/s: fused u above the best channel's in {above} of {n} windows \
                 (largest ratio {worst:.4})",
                method.name()
            );
        }
    }
}
