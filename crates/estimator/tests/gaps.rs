//! Windows with missing samples (issue 14), offline: does a channel whose samples the service
//! refused become over-confident? Live, the service refuses some TPDOs (a slow SYNC round
//! trip), 7–10 % of the encoder's and with a 1 ms margin ~10 % of the accelerometers'.
//!
//! The simulator on the virtual bench's config (`devices/bench.toml`, its torque ripple and
//! cogging included), the live service's 10 ms window (`devices/virtual-service.toml`:
//! `rate_hz = 100`) and the CAN channels thinned to its 250 Hz SYNC (`crates/virtual`:
//! `sync_rate_hz`), every 4th row: 2 or 3 samples of each CAN channel a window. At 10 and
//! 100 °/s, `ml`; then 0 %, 10 % or 30 % of the tangential (or, separately, the encoder)
//! samples removed, at random one by one, or in bursts of 3 consecutive samples (a stall).
//! Per channel: RMS(z) and coverage (|z| < 1.96) of `z = e/u` against the truth (the true mean
//! rate over the window's rows, `reference = "rows"`), pooled over the seeds, and of the random
//! part `(e − m)/u_random` within each run (`m` the run's mean error: one run shows one draw of
//! each per-run bias, `bias_law.rs`), pooled.
//!
//! Found: on the virtual bench's own plant no case is over-confident (the encoder is
//! untouched by gaps; the tangential channel's random part rose by at most 0.09 with 30 %
//! removed in bursts). But the tangential integral assumed contiguous samples: its `u` left
//! out the acceleration a gap hides, which with a more varying acceleration made it
//! over-confident (1.6–3.0). It now bridges a gap and counts what the gap can hide
//! (`a_gap_in_the_tangential_samples_hides_acceleration_that_u_does_not_count`).

mod common;

use common::{Err4, name, rms_cov};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use ratebench_core::{BenchConfig, Channel, SampleRow};
use ratebench_estimator::{Method, build};

const LEVELS_DEG_S: [f64; 2] = [10.0, 100.0];
/// Each rate is held this long, s (the ramp up to it included).
const HOLD_S: f64 = 5.0;
/// Left out after a rate is first reached, s.
const SETTLE_S: f64 = 1.5;
/// Runs (seeds) pooled per case: `RATEBENCH_GAP_SEEDS`, default 3.
fn seeds() -> u64 {
    std::env::var("RATEBENCH_GAP_SEEDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(3)
}

/// The plant's variation of the acceleration: the virtual bench's (`ripple` its torque ripple
/// and cogging, `mains` times its 50 Hz disturbance), or less, or more (a diagnostic).
#[derive(Clone, Copy, Debug, PartialEq)]
struct Plant {
    ripple: bool,
    mains: f64,
}

/// The virtual bench's own plant.
const VIRTUAL: Plant = Plant {
    ripple: true,
    mains: 1.0,
};

/// The virtual bench with the live service's 10 ms window, `reference = "rows"`, and `plant`.
fn bench(plant: Plant) -> BenchConfig {
    bench_with(plant, None)
}

/// [`bench`] with a window of `window_s` instead of the live service's.
fn bench_with(plant: Plant, window_s: Option<f64>) -> BenchConfig {
    let (mut t, dir) = common::virtual_bench_table();
    if let Some(w) = window_s {
        t.get_mut("bench")
            .and_then(toml::Value::as_table_mut)
            .expect("devices/bench.toml has a [bench]")
            .insert("window_s".into(), w.into());
    }
    let sim = t
        .get_mut("simulation")
        .and_then(toml::Value::as_table_mut)
        .expect("devices/bench.toml has a [simulation]");
    fn sub<'a>(sim: &'a mut toml::Table, table: &str) -> &'a mut toml::Table {
        sim.get_mut(table)
            .and_then(toml::Value::as_table_mut)
            .unwrap_or_else(|| panic!("devices/bench.toml has no [simulation.{table}]"))
    }
    if !plant.ripple {
        sub(sim, "plant").insert("ripple".into(), toml::Value::Array(Vec::new()));
    }
    let sines = sub(sim, "disturbance")
        .get_mut("sinusoids")
        .and_then(toml::Value::as_array_mut)
        .expect("[simulation.disturbance] has sinusoids");
    for s in sines.iter_mut().filter_map(toml::Value::as_table_mut) {
        let a = s["amplitude_nm"]
            .as_float()
            .expect("a sinusoid's amplitude_nm");
        s.insert("amplitude_nm".into(), (a * plant.mains).into());
    }
    common::bench_from(&t, &dir)
}

/// One seed's samples, the CAN channels kept on every 4th row only (the 250 Hz SYNC), the
/// encoder's read at its stamp plus a Gaussian jitter of the bench's `time_jitter_s` (the
/// simulator's stamps are exact; live, the node latches its angle off its SYNC's stamp, and
/// the estimator's `u` counts that spread: without it the encoder's RMS(z) is ~0.07).
fn simulated(bench: &BenchConfig, seed: u64) -> Vec<SampleRow> {
    let mut rows = common::simulated(bench, &LEVELS_DEG_S, HOLD_S, seed);
    let jitter = bench
        .channels
        .encoder
        .as_ref()
        .expect("the virtual bench's encoder")
        .time_jitter_s;
    common::jitter_encoder(&mut rows, jitter, 9000 + seed);
    rows
}

/// How samples are removed.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Gaps {
    /// None removed.
    None,
    /// Each sample of the channel removed with probability `p`.
    Random(Channel, f64),
    /// Bursts of 3 consecutive samples of the channel, a fraction `p` of them in all.
    Bursts(Channel, f64),
    /// Every CAN channel's sample at the same SYNC removed together, with probability `p` (a
    /// slow round trip refuses each of that SYNC's TPDOs with a margin on every TPDO).
    Syncs(f64),
    /// The same in bursts of 3 SYNCs.
    SyncBursts(f64),
}

impl Gaps {
    fn label(self) -> String {
        match self {
            Gaps::None => "none".into(),
            Gaps::Random(c, p) => format!("{} {:.0} % random", c.name(), p * 100.0),
            Gaps::Bursts(c, p) => format!("{} {:.0} % bursts of 3", c.name(), p * 100.0),
            Gaps::Syncs(p) => format!("all CAN channels {:.0} % of the SYNCs", p * 100.0),
            Gaps::SyncBursts(p) => {
                format!(
                    "all CAN channels {:.0} % of the SYNCs, bursts of 3",
                    p * 100.0
                )
            }
        }
    }
}

fn field(r: &mut SampleRow, c: Channel) -> &mut Option<f64> {
    match c {
        Channel::Gyro => &mut r.gyro,
        Channel::Tangential => &mut r.accel_tangential,
        Channel::Centripetal => &mut r.accel_centripetal,
        Channel::Encoder => &mut r.encoder,
    }
}

/// Removes samples as `gaps` says; returns the fraction removed.
fn remove(rows: &mut [SampleRow], gaps: Gaps, seed: u64) -> f64 {
    let (c, p, burst, all) = match gaps {
        Gaps::None => return 0.0,
        Gaps::Random(c, p) => (c, p, 1usize, false),
        Gaps::Bursts(c, p) => (c, p, 3, false),
        // The encoder stands for the SYNC: every CAN channel has a sample at each.
        Gaps::Syncs(p) => (Channel::Encoder, p, 1, true),
        Gaps::SyncBursts(p) => (Channel::Encoder, p, 3, true),
    };
    let mut rng = ChaCha8Rng::seed_from_u64(7000 + seed);
    let have: Vec<usize> = (0..rows.len())
        .filter(|&i| field(&mut rows[i], c).is_some())
        .collect();
    // A burst starts at a sample with probability q, which takes that sample and the next
    // two: the fraction removed is 1 − (1 − q)^3 (overlapping bursts), so q = 1 − (1 − p)^(1/3).
    let q = 1.0 - (1.0 - p).powf(1.0 / burst as f64);
    let mut gone = vec![false; have.len()];
    for k in 0..have.len() {
        if rng.random::<f64>() < q {
            for g in gone.iter_mut().skip(k).take(burst) {
                *g = true;
            }
        }
    }
    for (&i, &g) in have.iter().zip(&gone) {
        if g {
            *field(&mut rows[i], c) = None;
            if all {
                rows[i].accel_tangential = None;
                rows[i].accel_centripetal = None;
            }
        }
    }
    gone.iter().filter(|g| **g).count() as f64 / have.len().max(1) as f64
}

/// The channels judged: the fused rate (`None`) and the CAN channels.
const JUDGED: [Option<Channel>; 4] = [
    None,
    Some(Channel::Tangential),
    Some(Channel::Centripetal),
    Some(Channel::Encoder),
];

/// The errors of each judged channel at each level in one run with `gaps`, and the fraction
/// of samples removed.
fn run(
    bench: &BenchConfig,
    rows: &[SampleRow],
    gaps: Gaps,
    seed: u64,
) -> (Vec<[Vec<Err4>; 4]>, f64) {
    let mut rows = rows.to_vec();
    let removed = remove(&mut rows, gaps, seed);
    let mut est = build(Method::Ml, bench).unwrap();
    let steady = common::steady_estimates(
        est.as_mut(),
        &rows,
        bench.window_s,
        &LEVELS_DEG_S,
        (HOLD_S, SETTLE_S),
    );
    (
        common::judged_errors(steady, LEVELS_DEG_S.len(), JUDGED),
        removed,
    )
}

/// One case's figures for a level and channel.
#[derive(Clone, Copy, Debug, Default)]
struct Row {
    /// Windows pooled.
    n: usize,
    /// RMS and coverage of `e/u`, pooled over the runs.
    rms: f64,
    cov: f64,
    /// RMS and coverage of `(e − m)/u_random`, pooled.
    rms_r: f64,
    cov_r: f64,
    /// The RMS of `u`, rad/s (the channel's efficiency, before and after a change).
    u: f64,
}

/// A case's table: a row per level and judged channel, and the mean fraction removed.
type Table = (Vec<[Option<Row>; 4]>, f64);

/// The study of each case in `cases` over `seeds` runs (the same simulated runs for each).
fn study(cases: &[Gaps], seeds: u64, plant: Plant) -> Vec<Table> {
    study_on(&bench(plant), cases, seeds)
}

/// [`study`] on `bench`.
fn study_on(bench: &BenchConfig, cases: &[Gaps], seeds: u64) -> Vec<Table> {
    let sims: Vec<Vec<SampleRow>> = (0..seeds).map(|s| simulated(bench, 100 + s)).collect();
    cases
        .iter()
        .map(|&gaps| {
            let runs: Vec<_> = sims
                .iter()
                .zip(0..)
                .map(|(rows, s)| run(bench, rows, gaps, s))
                .collect();
            let removed = runs.iter().map(|r| r.1).sum::<f64>() / runs.len() as f64;
            let table = (0..LEVELS_DEG_S.len())
                .map(|k| {
                    [0, 1, 2, 3].map(|j| {
                        let (mut z, mut zr) = (Vec::new(), Vec::new());
                        for (r, _) in &runs {
                            let w = &r[k][j];
                            if w.len() < 50 {
                                continue;
                            }
                            let m = w.iter().map(|x| x.0).sum::<f64>() / w.len() as f64;
                            z.extend(w.iter().map(|x| x.0 / x.1));
                            zr.extend(w.iter().map(|x| (x.0 - m) / x.2));
                        }
                        if z.is_empty() {
                            return None;
                        }
                        let (rms, cov) = rms_cov(&z);
                        let (rms_r, cov_r) = rms_cov(&zr);
                        let u2 = runs
                            .iter()
                            .flat_map(|(r, _)| r[k][j].iter().map(|x| x.1 * x.1))
                            .collect::<Vec<_>>();
                        let u = (u2.iter().sum::<f64>() / u2.len() as f64).sqrt();
                        Some(Row {
                            u,
                            n: z.len(),
                            rms,
                            cov,
                            rms_r,
                            cov_r,
                        })
                    })
                })
                .collect();
            (table, removed)
        })
        .collect()
}

fn print(cases: &[Gaps], tables: &[Table], seeds: u64) {
    println!("{seeds} seeds, CAN at 250 Hz; RMS(z) cover pooled | random part | RMS u");
    for (gaps, (table, removed)) in cases.iter().zip(tables) {
        println!(
            "-- removed: {} (removed {:.1} %)",
            gaps.label(),
            removed * 100.0
        );
        for (k, level) in LEVELS_DEG_S.into_iter().enumerate() {
            for (j, c) in JUDGED.into_iter().enumerate() {
                match &table[k][j] {
                    None => println!("{level:>6} °/s {:<12} (too few)", name(c)),
                    Some(r) => println!(
                        "{level:>6} °/s {:<12} {:>6}  {:>6.3} {:>5.3} | {:>6.3} {:>5.3} | {:.3e}",
                        name(c),
                        r.n,
                        r.rms,
                        r.cov,
                        r.rms_r,
                        r.cov_r,
                        r.u
                    ),
                }
            }
        }
    }
}

const ALL: [Gaps; 12] = [
    Gaps::None,
    Gaps::Random(Channel::Tangential, 0.1),
    Gaps::Random(Channel::Tangential, 0.3),
    Gaps::Bursts(Channel::Tangential, 0.1),
    Gaps::Bursts(Channel::Tangential, 0.3),
    Gaps::Random(Channel::Encoder, 0.1),
    Gaps::Random(Channel::Encoder, 0.3),
    Gaps::Bursts(Channel::Encoder, 0.1),
    Gaps::Bursts(Channel::Encoder, 0.3),
    Gaps::Syncs(0.1),
    Gaps::Syncs(0.3),
    Gaps::SyncBursts(0.3),
];

/// Where a case's figures miss: every judged channel's random part within [0.8, 1.2] with
/// 90–99 % inside 1.96, and its RMS(z) pooled over the runs at most 1.2 (an over-confident `u`);
/// pooled over only a few runs, an accelerometer's RMS(z) is mostly its few bias draws' luck
/// (`bias_law.rs`), so its floor is left to that study.
fn dishonest(cases: &[Gaps], tables: &[Table]) -> Vec<String> {
    dishonest_of(cases, tables, |_| true)
}

/// [`dishonest`] over the judged channels `c` for which `judge(c)`.
fn dishonest_of(
    cases: &[Gaps],
    tables: &[Table],
    judge: impl Fn(Option<Channel>) -> bool,
) -> Vec<String> {
    let mut failures = Vec::new();
    for (gaps, (table, _)) in cases.iter().zip(tables) {
        for (k, level) in LEVELS_DEG_S.into_iter().enumerate() {
            for (j, c) in JUDGED.into_iter().enumerate().filter(|(_, c)| judge(*c)) {
                let what = format!("{} removed, {level} °/s, {}", gaps.label(), name(c));
                match &table[k][j] {
                    None => failures.push(format!("{what}: too few windows")),
                    Some(r)
                        if !(0.8..=1.2).contains(&r.rms_r)
                            || !(0.90..=0.99).contains(&r.cov_r)
                            || r.rms > 1.2 =>
                    {
                        failures.push(format!("{what}: {r:?}"));
                    }
                    Some(_) => {}
                }
            }
        }
    }
    failures
}

/// On the virtual bench's own plant, 0, 10 or 30 % of the tangential or of the encoder's
/// samples removed at random or in bursts of 3, or every CAN channel's at the same SYNCs:
/// every channel stays honest, and the encoder's random part moves by less than 0.06 from
/// its figure without gaps (its line fit takes the samples at their own times, not as a
/// contiguous run).
///
/// Measured (`RATEBENCH_GAP_SEEDS=10 cargo test -p ratebench-estimator --test gaps --
/// --nocapture gaps_on_the_virtual_bench`, 2340 and 2440 windows at 10 and 100 °/s), the
/// random part's RMS(z) without gaps / 10 % random / 30 % random / 30 % in bursts:
/// tangential 1.007/1.017/1.026/1.058 at 10 °/s and 1.003/1.021/1.041/1.091 at 100 °/s;
/// encoder 1.010/1.014/1.009/1.014 and 1.002/1.010/0.994/1.010; fused 0.945 and 0.963
/// throughout. The tangential channel's small rise is the plant's 50 Hz disturbance and
/// ripple seen through the gaps (see
/// `a_gap_in_the_tangential_samples_hides_acceleration_that_u_does_not_count`).
#[test]
fn gaps_on_the_virtual_bench_leave_every_channel_honest() {
    let seeds = seeds();
    let tables = study(&ALL, seeds, VIRTUAL);
    print(&ALL, &tables, seeds);
    let mut failures = dishonest(&ALL, &tables);
    let enc = JUDGED
        .iter()
        .position(|c| *c == Some(Channel::Encoder))
        .unwrap();
    let none = ALL.iter().position(|g| *g == Gaps::None).unwrap();
    for (gaps, (table, _)) in ALL.iter().zip(&tables) {
        for k in 0..LEVELS_DEG_S.len() {
            if let (Some(r), Some(r0)) = (&table[k][enc], &tables[none].0[k][enc])
                && (r.rms_r - r0.rms_r).abs() >= 0.06
            {
                failures.push(format!(
                    "{} removed, {} °/s: the encoder's random part {:.3} against {:.3} \
                         without gaps",
                    gaps.label(),
                    LEVELS_DEG_S[k],
                    r.rms_r,
                    r0.rms_r
                ));
            }
        }
    }
    assert!(failures.is_empty(), "{failures:#?}");
}

/// Studies `cases` with ten times the virtual bench's 50 Hz disturbance, prints them, and
/// asserts every channel honest in each.
fn assert_honest_with_ten_times_the_50_hz(cases: &[Gaps]) {
    let plant = Plant {
        ripple: true,
        mains: 10.0,
    };
    let tables = study(cases, seeds(), plant);
    print(cases, &tables, seeds());
    let failures = dishonest(cases, &tables);
    assert!(failures.is_empty(), "{failures:#?}");
}

/// Ten times the virtual bench's 50 Hz disturbance (5 mN·m: ±10 mrad/s² of tangential
/// acceleration), no samples removed: the tangential channel's integral over complete windows
/// stays honest (random part 1.008 and 1.003 at 10 and 100 °/s, 10 seeds, before the gap
/// model; its weights then differ from the K-weighted mean's by the triangle's kinks only):
/// with contiguous samples the quadrature is the integral whatever the acceleration does
/// between them.
#[test]
fn complete_windows_stay_honest_under_a_strong_50_hz_acceleration() {
    assert_honest_with_ten_times_the_50_hz(&[Gaps::None]);
}

/// With a varying acceleration (ten times the virtual bench's 50 Hz disturbance) and 10 % of
/// the tangential samples removed at random, or 30 % in bursts of 3 (a stalled host), the
/// tangential channel stays honest.
///
/// It was not (random part's RMS(z) 1.668 and 1.609 at 10 and 100 °/s, coverage 0.786 and
/// 0.807, 10 seeds): `tangential_rate` took the integral of ε over the two-window triangle as
/// the triangle-weighted MEAN of the samples times the span, so the mean of the others stood
/// in for ε over a missing sample's interval, and its variance counted only the samples' own
/// noise. Now (`crates/estimator/src/methods/tangential.rs`) the gap is bridged by the line
/// through its neighbours (or the weighted mean, whichever the channel's own runs of samples
/// say hides less), and `u` counts what the gap can hide, measured on the channel's own runs of
/// samples at the nominal spacing (the median of each gap length's squared sums beyond the
/// noise). Figures in `docs/method.md` and the session note.
#[test]
fn a_gap_in_the_tangential_samples_hides_acceleration_that_u_does_not_count() {
    assert_honest_with_ten_times_the_50_hz(&[
        Gaps::Random(Channel::Tangential, 0.1),
        Gaps::Bursts(Channel::Tangential, 0.3),
    ]);
}

/// The joint window model (the tangential slope as a prior on the encoder cubic) with gaps in
/// the tangential samples: 40 ms windows (10 CAN samples each, so that the encoder fits its
/// cubic and the prior has its 4 tangential samples), the virtual bench's plant; the encoder
/// and the fused rate stay honest with 10 % of the tangential samples missing at random or
/// 30 % in bursts of 3 (the prior's slope is a least-squares fit on the samples present, its
/// variance theirs). The fused rate is printed, not judged: at 40 ms windows its random part is
/// over-covered with or without gaps (0.83, coverage 0.988 at 10 °/s, 3 seeds), which is not
/// this test's question.
#[test]
fn the_joint_model_stays_honest_with_gaps_in_the_tangential_samples() {
    let cases = [
        Gaps::None,
        Gaps::Random(Channel::Tangential, 0.1),
        Gaps::Bursts(Channel::Tangential, 0.3),
    ];
    let tables = study_on(&bench_with(VIRTUAL, Some(0.04)), &cases, seeds());
    print(&cases, &tables, seeds());
    let failures = dishonest_of(&cases, &tables, |c| c.is_some());
    assert!(failures.is_empty(), "{failures:#?}");
}

/// The study over the plant's variation (`RATEBENCH_GAP_SEEDS` seeds): without the ripple and
/// the 50 Hz disturbance the tangential channel's rise with gaps is gone (30 % in bursts:
/// 1.015 and 1.023, 10 seeds); with three and ten times the disturbance it grows (30 % in
/// bursts 1.33, 2.99).
#[ignore = "a study (~10 s a seed): run with --ignored --nocapture"]
#[test]
fn study_the_gaps_over_the_plant() {
    let seeds = seeds();
    let cases = [
        Gaps::None,
        Gaps::Random(Channel::Tangential, 0.1),
        Gaps::Random(Channel::Tangential, 0.3),
        Gaps::Bursts(Channel::Tangential, 0.3),
    ];
    for (ripple, mains) in [
        (false, 0.0),
        (true, 0.0),
        (false, 1.0),
        (true, 3.0),
        (true, 10.0),
    ] {
        let plant = Plant { ripple, mains };
        println!("==== {plant:?}");
        let tables = study(&cases, seeds, plant);
        print(&cases, &tables, seeds);
    }
}

/// `kalman`'s fused rate on `bench` less its gyro (with it the gyro carries the rate and the
/// tangential samples hardly show), for each of `cases`: per level, `(windows, RMS(z),
/// coverage, RMS u)` pooled over the seeds (the filter does not split its u, so the pooled
/// figures are judged; its bias states are estimated with the rate).
fn kalman_study(
    bench: &BenchConfig,
    cases: &[Gaps],
    seeds: u64,
) -> Vec<[(usize, f64, f64, f64); 2]> {
    let mut no_gyro = bench.clone();
    no_gyro.channels.gyro = None;
    let sims: Vec<Vec<SampleRow>> = (0..seeds).map(|s| simulated(bench, 100 + s)).collect();
    cases
        .iter()
        .map(|&gaps| {
            let mut errs: [Vec<(f64, f64)>; 2] = Default::default();
            for (rows, s) in sims.iter().zip(0..) {
                let mut rows = rows.clone();
                remove(&mut rows, gaps, s);
                let mut est = build(Method::Kalman, &no_gyro).unwrap();
                let steady = common::steady_estimates(
                    est.as_mut(),
                    &rows,
                    no_gyro.window_s,
                    &LEVELS_DEG_S,
                    (HOLD_S, SETTLE_S),
                );
                for st in steady {
                    let (e, k, truth) = (st.estimate, st.level, st.truth);
                    if let Some(f) = e.fused {
                        errs[k].push((f.omega - truth, f.u));
                    }
                }
            }
            errs.map(|e| {
                let z: Vec<f64> = e.iter().map(|(e, u)| e / u).collect();
                let (rms, cov) = rms_cov(&z);
                let u = (e.iter().map(|x| x.1 * x.1).sum::<f64>() / e.len().max(1) as f64).sqrt();
                (e.len(), rms, cov, u)
            })
        })
        .collect()
}

/// `kalman` without the gyro across gaps in the tangential samples (10 % at random, 30 % in
/// bursts of 3, and every CAN channel's at 30 % of the SYNCs), on the virtual bench's plant and
/// with ten times its 50 Hz disturbance: its fused rate is never over-confident (RMS(z) at
/// most 1.2, coverage at least 0.9), and on the virtual bench's plant it is honest (RMS(z) at
/// least 0.8 too). The filter needs no gap term of its own: between two tangential readings
/// its acceleration's variance grows by the jerk's process noise, so a gap of `g` readings
/// costs the rate what `g + 1` spacings of that noise give, and the jerk, learned from the
/// readings' increments, takes the plant's variation in. With the strong 50 Hz disturbance
/// and no gaps it is over-cautious (RMS(z) 0.65 at 10 °/s, 3 seeds): a sinusoid's increments
/// read as a random walk's, which wanders further over many samples than the sinusoid does.
#[test]
fn kalman_stays_honest_across_gaps_in_the_tangential_samples() {
    let cases = [
        Gaps::None,
        Gaps::Random(Channel::Tangential, 0.1),
        Gaps::Bursts(Channel::Tangential, 0.3),
        Gaps::SyncBursts(0.3),
    ];
    let mut failures = Vec::new();
    for mains in [1.0, 10.0] {
        let plant = Plant {
            ripple: true,
            mains,
        };
        let tables = kalman_study(&bench(plant), &cases, seeds());
        for (gaps, table) in cases.iter().zip(&tables) {
            for (k, &(n, rms, cov, u)) in table.iter().enumerate() {
                let what = format!(
                    "kalman (no gyro), 50 Hz x{mains}, {} removed, {} °/s",
                    gaps.label(),
                    LEVELS_DEG_S[k]
                );
                println!("{what}: {n} windows, RMS(z) {rms:.3} cover {cov:.3} RMS u {u:.3e}");
                let floor = if mains == 1.0 { 0.8 } else { 0.0 };
                if n < 100 || !(floor..=1.2).contains(&rms) || cov < 0.9 {
                    failures.push(format!(
                        "{what}: {n} windows, RMS(z) {rms:.3}, cover {cov:.3}"
                    ));
                }
            }
        }
    }
    assert!(failures.is_empty(), "{failures:#?}");
}
