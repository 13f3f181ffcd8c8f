//! The encoder weighted by each reading's own time uncertainty (issue 14,
//! `SampleRow::encoder_time_u`): live, a reading's time error follows its CAN frame's round
//! trip, so it differs from reading to reading.
//!
//! The simulator on the virtual bench's config (`devices/bench.toml`), the live service's
//! 10 ms window and the CAN channels at its 250 Hz SYNC (every 4th row, as `gaps.rs`), at 10
//! and 100 °/s. Each encoder reading draws its own time-stamp standard deviation from a
//! long-tailed law like the live round trips ([`draw_sd`]: 80 % 50 µs, 15 % 200 µs, 5 % 1 ms),
//! its angle is read at its stamp plus a Gaussian time error of that sd, and the row carries
//! that sd as `encoder_time_u`. Compared, on the same data:
//! - **per-sample**: `time_jitter_s = 0` and each row's `encoder_time_u`;
//! - **fixed**: `time_jitter_s` = the sds' RMS and no `encoder_time_u` (what a single figure
//!   can do at best).
//!
//! Judged, against the truth (the true mean rate over the window's rows, `reference =
//! "rows"`), pooled over the seeds: RMS(z) and 95 % coverage of `z = e/u`, the RMS error, the
//! median u. `ml`: the encoder channel and the fused rate (gyro included); `kalman`: the fused
//! rate of the bench without its gyro (with it, the gyro carries the rate and the encoder's
//! update hardly shows).
//!
//! Seeds: `RATEBENCH_TIME_U_SEEDS` (default 2). Run with `--nocapture` for the table.

mod common;

use common::{name, rms_cov};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use ratebench_core::{BenchConfig, Channel, SampleRow};
use ratebench_estimator::{Method, WindowEstimate, build, windows};

const LEVELS_DEG_S: [f64; 2] = [10.0, 100.0];
const HOLD_S: f64 = 6.0;
const SETTLE_S: f64 = 1.5;

fn seeds() -> u64 {
    std::env::var("RATEBENCH_TIME_U_SEEDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(2)
}

/// One reading's time-stamp standard deviation, s: mostly 50 µs, sometimes 200 µs or 1 ms.
fn draw_sd(rng: &mut ChaCha8Rng) -> f64 {
    let p: f64 = rng.random();
    if p < 0.80 {
        50e-6
    } else if p < 0.95 {
        200e-6
    } else {
        1e-3
    }
}

/// The RMS of [`draw_sd`]'s law, s.
fn rms_sd() -> f64 {
    (0.80 * 50e-6f64.powi(2) + 0.15 * 200e-6f64.powi(2) + 0.05 * 1e-3f64.powi(2)).sqrt()
}

/// The virtual bench with the encoder's `time_jitter_s` set, with or without its gyro.
fn bench(jitter: f64, gyro: bool) -> BenchConfig {
    let (mut t, dir) = common::virtual_bench_table();
    let ch = t
        .get_mut("channels")
        .and_then(toml::Value::as_table_mut)
        .expect("[channels]");
    ch.get_mut("encoder")
        .and_then(toml::Value::as_table_mut)
        .expect("[channels.encoder]")
        .insert("time_jitter_s".into(), jitter.into());
    if !gyro {
        ch.remove("gyro");
    }
    common::bench_from(&t, &dir)
}

/// One seed's rows with heteroscedastic encoder stamps: each reading's sd in
/// `encoder_time_u`, its angle read `ω·δt` off, `δt ~ N(0, sd²)`.
fn simulated(seed: u64) -> Vec<SampleRow> {
    // The simulator does not use the estimator's time model: any jitter gives the same rows.
    let mut rows = common::simulated(&bench(0.0, true), &LEVELS_DEG_S, HOLD_S, seed);
    let mut rng = ChaCha8Rng::seed_from_u64(4000 + seed);
    for r in rows.iter_mut() {
        if let (Some(a), Some(w)) = (r.encoder, r.omega_true) {
            let sd = draw_sd(&mut rng);
            let dt = sd * rng.sample::<f64, _>(StandardNormal);
            r.encoder = Some((a + w * dt).rem_euclid(std::f64::consts::TAU));
            r.encoder_time_u = Some(sd);
        }
    }
    rows
}

/// The same rows without their per-sample uncertainties.
fn without_u(rows: &[SampleRow]) -> Vec<SampleRow> {
    rows.iter()
        .map(|r| SampleRow {
            encoder_time_u: None,
            ..*r
        })
        .collect()
}

/// One window's error, its u, and the largest time-stamp sd among its encoder readings.
type Err = (f64, f64, f64);

/// One window's [`Err`] of the judged quantity, per level, over a run; `sds` the true sds
/// of the rows' readings (the rows themselves may not carry them).
fn run(
    method: Method,
    bench: &BenchConfig,
    rows: &[SampleRow],
    sds: &[f64],
    judged: Option<Channel>,
) -> Vec<Vec<Err>> {
    let mut est = build(method, bench).unwrap();
    let mut out = vec![Vec::new(); LEVELS_DEG_S.len()];
    let steady = common::steady_estimates(
        est.as_mut(),
        rows,
        bench.window_s,
        &LEVELS_DEG_S,
        (HOLD_S, SETTLE_S),
    );
    for st in steady {
        let sd_max = sds[st.rows.clone()].iter().copied().fold(0.0, f64::max);
        let (e, k, truth) = (st.estimate, st.level, st.truth);
        let got = match judged {
            None => e.fused.map(|f| (f.omega, f.u)),
            // Every window with an estimate, used or not: the consistency gate leaves out the
            // windows where an over-confident u meets a large error, which would flatter
            // that model's RMS error.
            Some(c) => e
                .channel(c)
                .filter(|r| r.u.is_finite() && r.u > 0.0)
                .map(|r| (r.omega, r.u)),
        };
        if let Some((omega, u)) = got {
            out[k].push((omega - truth, u, sd_max));
        }
    }
    out
}

/// A case's figures at one level.
#[derive(Debug, Clone, Copy)]
struct Figures {
    n: usize,
    rms_z: f64,
    cov: f64,
    rms_e: f64,
    median_u: f64,
    /// RMS(z) over the windows whose readings all had the least sd (50 µs), and over those
    /// holding a 1 ms reading: an honest u is honest in each.
    rms_z_calm: f64,
    rms_z_rough: f64,
}

fn figures(errs: &[Err]) -> Figures {
    let z: Vec<f64> = errs.iter().map(|(e, u, _)| e / u).collect();
    let (rms_z, cov) = rms_cov(&z);
    let n = errs.len();
    let rms_e = (errs.iter().map(|(e, _, _)| e * e).sum::<f64>() / n.max(1) as f64).sqrt();
    let mut us: Vec<f64> = errs.iter().map(|x| x.1).collect();
    us.sort_by(f64::total_cmp);
    let class = |keep: &dyn Fn(f64) -> bool| {
        let z: Vec<f64> = errs
            .iter()
            .filter(|x| keep(x.2))
            .map(|(e, u, _)| e / u)
            .collect();
        rms_cov(&z).0
    };
    Figures {
        n,
        rms_z,
        cov,
        rms_e,
        median_u: us.get(n / 2).copied().unwrap_or(f64::NAN),
        rms_z_calm: class(&|sd| sd <= 50e-6),
        rms_z_rough: class(&|sd| sd >= 1e-3),
    }
}

/// Per level, the per-sample and the fixed model's figures for `method` judging `judged`,
/// pooled over the seeds' runs `sims`.
fn compare(
    method: Method,
    gyro: bool,
    judged: Option<Channel>,
    sims: &[Vec<SampleRow>],
) -> Vec<(Figures, Figures)> {
    let per_sample = bench(0.0, gyro);
    let fixed = bench(rms_sd(), gyro);
    let mut a = vec![Vec::new(); LEVELS_DEG_S.len()];
    let mut b = vec![Vec::new(); LEVELS_DEG_S.len()];
    for rows in sims {
        let sds: Vec<f64> = rows
            .iter()
            .map(|r| r.encoder_time_u.unwrap_or(0.0))
            .collect();
        for (k, w) in run(method, &per_sample, rows, &sds, judged)
            .into_iter()
            .enumerate()
        {
            a[k].extend(w);
        }
        let plain = without_u(rows);
        for (k, w) in run(method, &fixed, &plain, &sds, judged)
            .into_iter()
            .enumerate()
        {
            b[k].extend(w);
        }
    }
    let name = name(judged);
    let out: Vec<(Figures, Figures)> = a
        .iter()
        .zip(&b)
        .map(|(a, b)| (figures(a), figures(b)))
        .collect();
    for (k, (p, f)) in out.iter().enumerate() {
        println!(
            "{} {name}{} at {} °/s: per-sample n {} RMS(z) {:.3} cov {:.3} RMS(z) calm/rough {:.3}/{:.3} RMS e {:.3e} median u {:.3e} | fixed {:.2e} s: RMS(z) {:.3} cov {:.3} RMS(z) calm/rough {:.3}/{:.3} RMS e {:.3e} median u {:.3e} | RMS e fixed/per-sample {:.3}",
            method.name(),
            if gyro { "" } else { " (no gyro)" },
            LEVELS_DEG_S[k],
            p.n,
            p.rms_z,
            p.cov,
            p.rms_z_calm,
            p.rms_z_rough,
            p.rms_e,
            p.median_u,
            rms_sd(),
            f.rms_z,
            f.cov,
            f.rms_z_calm,
            f.rms_z_rough,
            f.rms_e,
            f.median_u,
            f.rms_e / p.rms_e
        );
    }
    out
}

fn sims() -> Vec<Vec<SampleRow>> {
    (0..seeds()).map(|s| simulated(300 + s)).collect()
}

/// `ml`: with each reading's own u the encoder channel is honest (RMS(z) in [0.9, 1.1],
/// coverage near 0.95) and more precise than with the best single `time_jitter_s`; the fused
/// rate stays honest.
#[test]
fn ml_weighs_each_encoder_reading_by_its_own_time_uncertainty() {
    let sims = sims();
    for (k, (p, f)) in compare(Method::Ml, true, Some(Channel::Encoder), &sims)
        .into_iter()
        .enumerate()
    {
        let level = LEVELS_DEG_S[k];
        assert!(p.n > 400, "{level} °/s: {} windows", p.n);
        assert!(
            (0.9..=1.1).contains(&p.rms_z) && (0.92..=0.98).contains(&p.cov),
            "{level} °/s: the per-sample encoder: RMS(z) {:.3}, coverage {:.3}",
            p.rms_z,
            p.cov
        );
        // Honest in the calm windows and in those holding a 1 ms reading alike; the fixed
        // figure is over-wide in the first and over-confident in the second.
        assert!(
            (0.8..=1.2).contains(&p.rms_z_calm) && (0.8..=1.2).contains(&p.rms_z_rough),
            "{level} °/s: the per-sample encoder: RMS(z) calm {:.3}, rough {:.3}",
            p.rms_z_calm,
            p.rms_z_rough
        );
        assert!(
            f.rms_z_calm < 0.5 && f.rms_z_rough > 2.0,
            "{level} °/s: the fixed figure: RMS(z) calm {:.3}, rough {:.3}",
            f.rms_z_calm,
            f.rms_z_rough
        );
        assert!(
            p.rms_e < f.rms_e,
            "{level} °/s: per-sample RMS error {:.3e} against fixed {:.3e}",
            p.rms_e,
            f.rms_e
        );
    }
    // The fused rate, with the gyro (which carries it) and without. Without, at 100 °/s the
    // centripetal accelerometer carries it and its u is a little wide (coverage 0.999 with
    // either time model): the coverage is held to at least 0.9 there.
    for gyro in [true, false] {
        for (k, (p, f)) in compare(Method::Ml, gyro, None, &sims)
            .into_iter()
            .enumerate()
        {
            let cov_max = if gyro { 0.99 } else { 1.0 };
            assert!(
                (0.8..=1.2).contains(&p.rms_z) && (0.90..=cov_max).contains(&p.cov),
                "{} °/s (gyro {gyro}): fused: RMS(z) {:.3}, coverage {:.3}",
                LEVELS_DEG_S[k],
                p.rms_z,
                p.cov
            );
            if !gyro && k == 0 {
                // At 10 °/s without the gyro the encoder counts: the per-sample weights
                // take the fused RMS error down ~1.9 times (2 seeds; 2.5 over 12).
                assert!(
                    f.rms_e > 1.5 * p.rms_e,
                    "fused without gyro at 10 °/s: RMS error {:.3e} per-sample, {:.3e} fixed",
                    p.rms_e,
                    f.rms_e
                );
            }
        }
    }
}

/// `kalman` (its encoder update's per-sample `r`), on the bench without its gyro. Asserted:
/// honest (RMS(z) in [0.8, 1.2], coverage at least 0.9), as honest in the rough windows as in
/// the calm ones (their RMS(z) within 25 % of each other), and at 10 °/s more precise than
/// with the fixed figure. (With the jerk at its 100 rad²/s⁵ ceiling, before it was learned
/// from the tangential samples, the u was wide with either time model at 10 °/s: RMS(z) 0.67
/// per-sample, 0.55 fixed.)
#[test]
fn kalman_weighs_each_encoder_reading_by_its_own_time_uncertainty() {
    let sims = sims();
    for (k, (p, f)) in compare(Method::Kalman, false, None, &sims)
        .into_iter()
        .enumerate()
    {
        let level = LEVELS_DEG_S[k];
        assert!(p.n > 400, "{level} °/s: {} windows", p.n);
        assert!(
            (0.8..=1.2).contains(&p.rms_z) && p.cov >= 0.9,
            "{level} °/s: kalman per-sample: RMS(z) {:.3}, coverage {:.3}",
            p.rms_z,
            p.cov
        );
        let ratio = p.rms_z_rough / p.rms_z_calm;
        assert!(
            (0.8..=1.25).contains(&ratio),
            "{level} °/s: kalman per-sample: RMS(z) calm {:.3}, rough {:.3}",
            p.rms_z_calm,
            p.rms_z_rough
        );
        if level == 10.0 {
            assert!(
                p.rms_e < 0.9 * f.rms_e,
                "{level} °/s: kalman per-sample RMS error {:.3e} against fixed {:.3e}",
                p.rms_e,
                f.rms_e
            );
        }
    }
}

/// The fused rates of a run, one per window (`None` where there is none).
fn fused_run(method: Method, bench: &BenchConfig, rows: &[SampleRow]) -> Vec<Option<(f64, f64)>> {
    let mut est = build(method, bench).unwrap();
    windows(rows, bench.window_s)
        .into_iter()
        .map(|w| {
            let e: WindowEstimate = est.estimate(w.t_start, w.t_end, &rows[w.rows]);
            e.fused.map(|f| (f.omega, f.u))
        })
        .collect()
}

/// One reading with an absurd `encoder_time_u`: no panic, and every window's fused rate
/// within 3 of its u of the run without that reading. NaN, infinite and negative values
/// refuse the reading (counted out of range by the fusion methods); 0 and 1e300 are values
/// (an exact stamp; a stamp whose reading carries no information while the table turns).
#[test]
fn an_absurd_time_uncertainty_cannot_move_the_fused_rate() {
    let rows = simulated(77);
    // A reading in the 10 °/s hold, with the per-sample model and the fixed one with it.
    let i = rows
        .iter()
        .position(|r| r.t > 3.0 && r.encoder.is_some())
        .unwrap();
    let mut gone = rows.clone();
    gone[i].encoder = None;
    gone[i].encoder_time_u = None;
    for (method, gyro) in [
        (Method::Ml, true),
        (Method::Ml, false),
        (Method::Kalman, false),
    ] {
        let b = bench(0.0, gyro);
        let reference = fused_run(method, &b, &gone);
        for bad in [
            1e300,
            0.0,
            -1e-4,
            f64::NAN,
            f64::INFINITY,
            f64::NEG_INFINITY,
        ] {
            let mut r = rows.clone();
            r[i].encoder_time_u = Some(bad);
            let got = fused_run(method, &b, &r);
            assert_eq!(got.len(), reference.len());
            let mut worst: f64 = 0.0;
            for (k, (g, want)) in got.iter().zip(&reference).enumerate() {
                match (g, want) {
                    (Some((g, gu)), Some((w, wu))) => {
                        let z = (g - w) / wu.max(*gu);
                        worst = worst.max(z.abs());
                        assert!(
                            z.abs() <= 3.0,
                            "{} (gyro {gyro}) u = {bad:e}: window {k}: {g} ± {gu} against {w} ± {wu} without the reading",
                            method.name()
                        );
                    }
                    (None, None) => {}
                    other => panic!(
                        "{} (gyro {gyro}) u = {bad:e}: window {k}: {other:?}",
                        method.name()
                    ),
                }
            }
            println!(
                "{} (gyro {gyro}) encoder_time_u = {bad:e}: worst |Δ|/u over the run {worst:.3e}",
                method.name()
            );
        }
    }
    // The refusals are counted.
    let b = bench(0.0, true);
    for bad in [-1e-4, f64::NAN, f64::INFINITY] {
        let mut r = rows.clone();
        r[i].encoder_time_u = Some(bad);
        let mut est = build(Method::Ml, &b).unwrap();
        let mut clean = build(Method::Ml, &b).unwrap();
        for w in windows(&r, b.window_s) {
            est.estimate(w.t_start, w.t_end, &r[w.rows.clone()]);
            clean.estimate(w.t_start, w.t_end, &rows[w.rows]);
        }
        let e = Channel::Encoder.index();
        assert_eq!(
            est.rejections().out_of_range[e],
            clean.rejections().out_of_range[e] + 1,
            "u = {bad:e}"
        );
    }
}

/// The same time uncertainty given two ways, each reading's `encoder_time_u = σ` (its whole
/// time uncertainty, in place of the channel's `time_jitter_s`, here 5σ, which it then does
/// not add to), or `time_jitter_s = σ` with none, is the same model: every window's
/// encoder rate and u, and the fused rate, agree to rounding, for `ml` (the few-reading
/// weighted least squares of 10 ms windows, and the mixture's ML cubic of 100 ms windows,
/// 25 readings), `ivw` (least squares) and `kalman` (its per-sample `r`).
#[test]
fn a_uniform_time_uncertainty_per_reading_is_the_fixed_jitter() {
    let sigma = 1.2e-4;
    let rows = simulated(5);
    let same_u: Vec<SampleRow> = rows
        .iter()
        .map(|r| SampleRow {
            encoder_time_u: r.encoder.map(|_| sigma),
            ..*r
        })
        .collect();
    let plain = without_u(&rows);
    for window_s in [0.01, 0.1] {
        let with_window = |jitter: f64| {
            let mut b = bench(jitter, true);
            b.window_s = window_s;
            b
        };
        let (per_sample, fixed) = (with_window(5.0 * sigma), with_window(sigma));
        for method in [Method::Ml, Method::Ivw, Method::Kalman] {
            let mut a = build(method, &per_sample).unwrap();
            let mut b = build(method, &fixed).unwrap();
            let (mut compared, mut worst) = (0usize, 0.0f64);
            for w in windows(&rows, window_s) {
                let ea = a.estimate(w.t_start, w.t_end, &same_u[w.rows.clone()]);
                let eb = b.estimate(w.t_start, w.t_end, &plain[w.rows]);
                let pairs = [
                    (
                        ea.fused.map(|f| (f.omega, f.u)),
                        eb.fused.map(|f| (f.omega, f.u)),
                    ),
                    (
                        ea.channel(Channel::Encoder).map(|r| (r.omega, r.u)),
                        eb.channel(Channel::Encoder).map(|r| (r.omega, r.u)),
                    ),
                ];
                for (x, y) in pairs {
                    match (x, y) {
                        (Some((xo, xu)), Some((yo, yu))) if xu.is_finite() && yu.is_finite() => {
                            let d = ((xo - yo) / yu).abs().max((xu / yu - 1.0).abs());
                            worst = worst.max(d);
                            compared += 1;
                        }
                        (x, y) => assert_eq!(
                            x.is_some(),
                            y.is_some(),
                            "{} {window_s} s at {}: {x:?} against {y:?}",
                            method.name(),
                            w.t_start
                        ),
                    }
                }
            }
            println!(
                "{} {window_s} s windows: {compared} rates compared, worst difference {worst:.2e} (of u, or relative in u)",
                method.name()
            );
            assert!(
                compared as f64 > 2.0 / window_s,
                "{} {window_s}: {compared}",
                method.name()
            );
            assert!(worst < 1e-6, "{} {window_s} s: {worst:e}", method.name());
        }
    }
}
