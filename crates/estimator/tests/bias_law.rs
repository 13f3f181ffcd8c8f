//! The accelerometer channels' honesty over the per-run bias law (issue 14), offline: the
//! simulator on the virtual bench's own config (`devices/bench.toml`: its sensors, biases and
//! plant; the 10 ms window of the live service, the CAN channels thinned to its 250 Hz SYNC,
//! every 4th row), at 0.01, 1, 10 and 100 °/s, one bias draw per seed.
//!
//! One run shows one draw of each per-run bias: its windows' errors share a mean error `m`
//! (the draw through the rate's sensitivity to it), about which they scatter by their noise.
//! So a channel whose `u` is mostly systematic cannot be judged on its RMS(z) in one run, and
//! is judged here three ways:
//! - over the law: `z = (ω̃ − ω)/u` pooled over the seeds (each its own draw);
//! - the random part: `(e − m)/u_random` within each run, pooled;
//! - the systematic part: `m/u_systematic` over the seeds, whose RMS is 1 for an honest
//!   `u_systematic` (`m`'s own noise, `u_random/√N`, is far below it); and, run by run,
//!   against the bias the simulator drew, `b/(d/√3)`: for an accelerometer (whose
//!   systematic part is its own bias's) `m/u_systematic` is that draw, to `m`'s noise.

mod common;

use common::{Err4, name, rms_cov};
use ratebench_core::{BenchConfig, Channel};
use ratebench_estimator::{Method, build};
use ratebench_sim::{SimConfig, Simulator};

const LEVELS_DEG_S: [f64; 4] = [0.01, 1.0, 10.0, 100.0];
/// Each rate is held this long, s (the ramps up to it included).
const HOLD_S: f64 = 5.0;
/// Left out after a rate is first reached, s.
const SETTLE_S: f64 = 1.5;

/// The virtual bench with the live service's window, `reference = "rows"`.
fn bench() -> BenchConfig {
    let (t, dir) = common::virtual_bench_table();
    common::bench_from(&t, &dir)
}

/// The channels judged: the fused rate (`None`) and each channel.
const JUDGED: [Option<Channel>; 5] = [
    None,
    Some(Channel::Gyro),
    Some(Channel::Tangential),
    Some(Channel::Centripetal),
    Some(Channel::Encoder),
];

/// The errors of each judged channel at each level in one run.
fn run(bench: &BenchConfig, seed: u64) -> Vec<[Vec<Err4>; 5]> {
    let rows = common::simulated(bench, &LEVELS_DEG_S, HOLD_S, seed);
    let mut est = build(Method::Ml, bench).unwrap();
    let steady = common::steady_estimates(
        est.as_mut(),
        &rows,
        bench.window_s,
        &LEVELS_DEG_S,
        (HOLD_S, SETTLE_S),
    );
    common::judged_errors(steady, LEVELS_DEG_S.len(), JUDGED)
}

/// One level's and channel's figures over the runs.
#[derive(Debug, Default)]
struct Row {
    /// Windows pooled.
    n: usize,
    /// RMS and coverage of `e/u`, pooled over the runs (over the bias law).
    rms: f64,
    cov: f64,
    /// RMS and coverage of `(e − m)/u_random`, `m` each run's mean error.
    rms_r: f64,
    cov_r: f64,
    /// RMS of `m/u_systematic` over the runs (0 without a systematic part), and the runs.
    rms_s: f64,
    runs: usize,
    /// Mean `u_systematic²/u²`.
    share: f64,
    /// RMS over the runs of `m/u_systematic − b/(d/√3)` (an accelerometer's own draw).
    off: Option<f64>,
}

/// The study over `seeds` runs: the drawn biases' RMS `b/(d/√3)` (tangential, centripetal)
/// and a [`Row`] per level and judged channel (`None` where too few windows).
fn study(seeds: u64) -> ([f64; 2], Vec<[Option<Row>; 5]>) {
    let bench = bench();
    let runs: Vec<_> = (0..seeds).map(|s| run(&bench, 100 + s)).collect();
    let sim = SimConfig::from_section(&bench.file, bench.simulation.as_ref()).unwrap();
    // Each run's drawn biases over their law's standard deviation, d/√3.
    let draws: Vec<[f64; 2]> = (0..seeds)
        .map(|s| {
            let d = Simulator::new(&bench, &sim, 100 + s).unwrap().draws();
            let sd = |m: Option<&ratebench_core::config::SensorModel>| {
                m.expect("the virtual bench's accelerometers").bias_range / 3f64.sqrt()
            };
            let ch = &bench.channels;
            [
                d.tangential_bias / sd(ch.tangential.as_ref()),
                d.centripetal_bias / sd(ch.centripetal.as_ref()),
            ]
        })
        .collect();
    let drawn = [0, 1].map(|i| rms_cov(&draws.iter().map(|d| d[i]).collect::<Vec<_>>()).0);
    let mut table = Vec::new();
    for k in 0..LEVELS_DEG_S.len() {
        table.push(JUDGED.map(|c| {
            let j = JUDGED.iter().position(|x| *x == c).unwrap();
            let (mut z, mut zr, mut zs, mut off) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
            let (mut share, mut used) = (0.0, 0usize);
            for (r, d) in runs.iter().zip(&draws) {
                let w = &r[k][j];
                if w.len() < 50 {
                    continue;
                }
                let n = w.len() as f64;
                let m = w.iter().map(|x| x.0).sum::<f64>() / n;
                let us = w.iter().map(|x| x.3).sum::<f64>() / n;
                z.extend(w.iter().map(|x| x.0 / x.1));
                zr.extend(w.iter().map(|x| (x.0 - m) / x.2));
                if us > 0.0 {
                    zs.push(m / us);
                    match c {
                        Some(Channel::Tangential) => off.push(m / us - d[0]),
                        Some(Channel::Centripetal) => off.push(m / us - d[1]),
                        _ => {}
                    }
                }
                share += w.iter().map(|x| (x.3 / x.1).powi(2)).sum::<f64>() / n;
                used += 1;
            }
            if z.is_empty() {
                return None;
            }
            let (rms, cov) = rms_cov(&z);
            let (rms_r, cov_r) = rms_cov(&zr);
            Some(Row {
                n: z.len(),
                rms,
                cov,
                rms_r,
                cov_r,
                rms_s: if zs.is_empty() { 0.0 } else { rms_cov(&zs).0 },
                runs: zs.len(),
                share: share / used as f64,
                off: (!off.is_empty()).then(|| rms_cov(&off).0),
            })
        }));
    }
    (drawn, table)
}

/// Prints the study's table.
fn print(seeds: u64, drawn: [f64; 2], table: &[[Option<Row>; 5]]) {
    println!(
        "{seeds} seeds; the drawn biases' RMS b/(d/√3): tangential {:.3}, centripetal {:.3}",
        drawn[0], drawn[1]
    );
    println!(
        "rate °/s  channel      windows  RMS(z) cover | RMS(z_r) cover_r | RMS(m/us) runs | us²/u² | RMS(m/us − b/(d/√3))"
    );
    for (k, level) in LEVELS_DEG_S.into_iter().enumerate() {
        for (j, c) in JUDGED.into_iter().enumerate() {
            let Some(r) = &table[k][j] else {
                println!("{level:>8}  {:<12} (too few)", name(c));
                continue;
            };
            let off = r.off.map_or(String::new(), |o| format!(" | {o:.3}"));
            println!(
                "{level:>8}  {:<12} {:>7}  {:>6.3} {:>5.3} | {:>8.3} {:>7.3} | {:>9.3} {:>4} | {:>6.3}{off}",
                name(c),
                r.n,
                r.rms,
                r.cov,
                r.rms_r,
                r.cov_r,
                r.rms_s,
                r.runs,
                r.share
            );
        }
    }
}

/// What every run shows of the accelerometers' split, on 3 seeds: their windows scatter
/// about the run's mean error as `u_random` says (RMS in [0.8, 1.2], 90–99 % within 1.96),
/// and the run's mean error is the drawn bias through `u_systematic`: `m/u_systematic`
/// within 0.15 of `b/(d/√3)` (RMS over the runs; `m`'s own noise gives ~0.04), which a
/// systematic part off by 20 % or more or a sensitivity of the wrong sign would miss. At 10 and
/// 100 °/s the centripetal channel too (below, it has too few windows).
#[test]
fn each_run_shows_its_bias_draw_through_the_systematic_part() {
    let (drawn, table) = study(3);
    print(3, drawn, &table);
    for (k, level) in LEVELS_DEG_S.into_iter().enumerate() {
        for (j, c) in JUDGED.into_iter().enumerate() {
            let accel = matches!(c, Some(Channel::Tangential | Channel::Centripetal));
            let needed = c == Some(Channel::Tangential) || level >= 10.0;
            let Some(r) = &table[k][j] else {
                assert!(!accel || !needed, "{level} °/s, {}: too few", name(c));
                continue;
            };
            if !accel {
                continue;
            }
            assert_eq!(r.runs, 3, "{level} °/s, {}", name(c));
            assert!(
                (0.8..=1.2).contains(&r.rms_r) && (0.90..=0.99).contains(&r.cov_r),
                "{level} °/s, {}: the random part {r:?}",
                name(c)
            );
            let off = r.off.expect("a systematic part");
            assert!(off < 0.15, "{level} °/s, {}: {r:?}", name(c));
            // The bias is most of an accelerometer's u here (the split's point).
            assert!(r.share > 0.5, "{level} °/s, {}: {r:?}", name(c));
        }
    }
}

/// The study over many seeds (`RATEBENCH_BIAS_SEEDS`, default 20): prints the table and
/// fails when an accelerometer channel's RMS(z) pooled over the runs (against its whole `u`,
/// over the bias law) or of its random part misses [0.8, 1.2].
///
/// Measured (50 seeds, `RATEBENCH_BIAS_SEEDS=50`): pooled RMS(z) tangential 0.943–0.952,
/// centripetal 0.912–0.919 at the four rates, their random parts 1.006–1.014 and 0.989,
/// `RMS(m/us)` 0.921–0.934 and 0.876–0.883, where the 50 drawn biases' own RMS `b/(d/√3)`
/// is 0.926 and 0.883, run by run within 0.04 of `m/us`: the pooled figures below 1 are
/// those 50 draws', and `u_systematic` is what each run's mean error shows.
///
/// Ignored: ~3 s a seed in a debug build; run it with `--ignored --nocapture`.
#[ignore = "a study (~3 s a seed): run with --ignored --nocapture"]
#[test]
fn the_accelerometers_are_honest_over_the_bias_law() {
    let seeds: u64 = std::env::var("RATEBENCH_BIAS_SEEDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(20);
    let (drawn, table) = study(seeds);
    print(seeds, drawn, &table);
    let mut failures = Vec::new();
    for (k, level) in LEVELS_DEG_S.into_iter().enumerate() {
        for (j, c) in JUDGED.into_iter().enumerate() {
            let accel = matches!(c, Some(Channel::Tangential | Channel::Centripetal));
            match &table[k][j] {
                Some(r)
                    if accel
                        && (!(0.8..=1.2).contains(&r.rms) || !(0.8..=1.2).contains(&r.rms_r)) =>
                {
                    failures.push(format!("{level} °/s, {}: {r:?}", name(c)));
                }
                _ => {}
            }
        }
    }
    assert!(
        failures.is_empty(),
        "not honest over the law: {failures:#?}"
    );
}
