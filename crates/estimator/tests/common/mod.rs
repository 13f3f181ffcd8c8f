//! What the studies on the virtual bench's simulated samples share (`bias_law.rs`, `gaps.rs`,
//! `time_u.rs`, `fused_best.rs`):
//! the bench, its level profile, the simulated rows with the CAN channels at the SYNC's rate,
//! the encoder's time jitter, the judged channels' errors, and the figures of a set of z values.

use std::path::{Path, PathBuf};

use ratebench_core::profile::Profile;
use ratebench_core::samples::read_samples;
use ratebench_core::{BenchConfig, Channel, SampleRow};
use ratebench_estimator::{ChannelStatus, RateEstimator, WindowEstimate, windows};
use ratebench_sim::{SimConfig, run_profile};

/// `devices/bench.toml` as a table, with the live service's 10 ms window and
/// `reference = "rows"` (the simulator's samples are instantaneous, on a common tick: the truth
/// is the mean over the rows), and the folder its relative paths are read from.
pub fn virtual_bench_table() -> (toml::Table, PathBuf) {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../devices");
    let text = std::fs::read_to_string(dir.join("bench.toml")).expect("devices/bench.toml");
    let mut t: toml::Table = text.parse().expect("devices/bench.toml parses");
    let mut set = |table: &str, key: &str, v: toml::Value| {
        t.get_mut(table)
            .and_then(toml::Value::as_table_mut)
            .unwrap_or_else(|| panic!("devices/bench.toml has no [{table}]"))
            .insert(key.into(), v);
    };
    set("bench", "window_s", 0.01.into());
    set("estimator", "reference", "rows".into());
    (t, dir)
}

/// The bench of a table from [`virtual_bench_table`].
pub fn bench_from(t: &toml::Table, dir: &Path) -> BenchConfig {
    BenchConfig::from_toml(&toml::to_string(t).unwrap(), "bench.toml", dir)
        .expect("the virtual bench")
}

/// Each of `levels` (°/s) reached by a ramp and held for `hold_s` (the ramp included).
fn profile(levels: &[f64], hold_s: f64) -> Profile {
    let mut text = String::from("unit = \"deg\"\n");
    for r in levels {
        text.push_str(&format!(
            "[[segment]]\nkind = \"ramp\"\nrate = {r}\naccel = {}\nduration = {hold_s}\n",
            r.max(1.0)
        ));
    }
    Profile::from_toml(&text, "levels.toml").unwrap()
}

/// One seed's samples over the levels' profile, the CAN channels kept on every 4th row only
/// (the virtual bench's 250 Hz SYNC).
pub fn simulated(bench: &BenchConfig, levels: &[f64], hold_s: f64, seed: u64) -> Vec<SampleRow> {
    let sim = SimConfig::from_section(&bench.file, bench.simulation.as_ref()).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("samples.csv");
    let file = std::io::BufWriter::new(std::fs::File::create(&path).unwrap());
    let duration = levels.len() as f64 * hold_s;
    run_profile(
        bench,
        &sim,
        profile(levels, hold_s),
        duration,
        seed,
        file,
        "samples.csv",
    )
    .unwrap();
    let mut rows = read_samples(&path).unwrap();
    for (k, r) in rows.iter_mut().enumerate() {
        if k % 4 != 0 {
            r.accel_tangential = None;
            r.accel_centripetal = None;
            r.encoder = None;
        }
    }
    rows
}

/// Reads each row's encoder at its stamp plus a Gaussian jitter of `jitter_s` (drawn from
/// ChaCha8 seeded with `seed`): the simulator's stamps are exact; live, the node latches its
/// angle off its SYNC's stamp, and the estimator's `u` counts that spread.
#[allow(dead_code)]
pub fn jitter_encoder(rows: &mut [SampleRow], jitter_s: f64, seed: u64) {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    for r in rows.iter_mut() {
        if let (Some(a), Some(w)) = (r.encoder, r.omega_true) {
            let dt: f64 = jitter_s * rng.sample::<f64, _>(rand_distr::StandardNormal);
            r.encoder = Some((a + w * dt).rem_euclid(std::f64::consts::TAU));
        }
    }
}

/// The fused rate's name (`None`) or a channel's.
pub fn name(c: Option<Channel>) -> &'static str {
    c.map_or("fused", Channel::name)
}

/// RMS of `z` and the fraction inside ±1.96 (the 95 % interval's coverage).
pub fn rms_cov(z: &[f64]) -> (f64, f64) {
    let n = z.len().max(1) as f64;
    (
        (z.iter().map(|z| z * z).sum::<f64>() / n).sqrt(),
        z.iter().filter(|z| z.abs() < 1.96).count() as f64 / n,
    )
}

/// The level of `levels_deg_s` whose steady part holds the window `[t_start, t_end)` of `rows`
/// (each level held `hold_s` in turn, [`simulated`]): the level its rows' mean true rate is
/// within 5 % of (at least 2e-5 rad/s), once `settle_s` has passed since that level's first
/// window (`first`, per level, set here), and ending 0.2 s before the level's segment does
/// (each level is reached within its own segment). `None` for an empty window or one on no
/// steady level; with it, the rows' mean true rate (rad/s).
pub fn steady_level(
    rows: &[SampleRow],
    (t_start, t_end): (f64, f64),
    levels_deg_s: &[f64],
    (hold_s, settle_s): (f64, f64),
    first: &mut [Option<f64>],
) -> Option<(usize, f64)> {
    if rows.is_empty() {
        return None;
    }
    let deg = std::f64::consts::PI / 180.0;
    let truth = rows.iter().map(|r| r.omega_true.unwrap()).sum::<f64>() / rows.len() as f64;
    let k = levels_deg_s.iter().position(|l| {
        let want = l * deg;
        (truth - want).abs() < (0.05 * want).max(2e-5)
    })?;
    let t0 = *first[k].get_or_insert(t_start);
    let seg_end = (k + 1) as f64 * hold_s;
    (t_start >= t0 + settle_s && t_end <= seg_end - 0.2).then_some((k, truth))
}

/// A window on a steady level ([`steady_level`]) and what the estimator made of it.
pub struct Steady {
    /// The window's rows, as indices into the run's (read by `time_u.rs` only).
    #[allow(dead_code)]
    pub rows: std::ops::Range<usize>,
    /// The estimator's result for the window.
    pub estimate: WindowEstimate,
    /// The level's index.
    pub level: usize,
    /// The rows' mean true rate, rad/s.
    pub truth: f64,
}

/// Runs `est` over every `window_s` window of `rows` in order (a filter carries its state
/// across all of them), and keeps those on a steady level ([`steady_level`]).
pub fn steady_estimates(
    est: &mut dyn RateEstimator,
    rows: &[SampleRow],
    window_s: f64,
    levels_deg_s: &[f64],
    hold_settle_s: (f64, f64),
) -> Vec<Steady> {
    let mut first = vec![None; levels_deg_s.len()];
    let mut out = Vec::new();
    for w in windows(rows, window_s) {
        let in_w = &rows[w.rows.clone()];
        let estimate = est.estimate(w.t_start, w.t_end, in_w);
        if let Some((level, truth)) = steady_level(
            in_w,
            (w.t_start, w.t_end),
            levels_deg_s,
            hold_settle_s,
            &mut first,
        ) {
            out.push(Steady {
                rows: w.rows,
                estimate,
                level,
                truth,
            });
        }
    }
    out
}

/// One window's error and uncertainties: `(e, u, u_random, u_systematic)`, rad/s.
#[allow(dead_code)]
pub type Err4 = (f64, f64, f64, f64);

/// The errors of the fused rate (`None`) and of each channel of `judged` the estimator used,
/// with their split `u`, in the windows `steady`: per level (of `levels`) and judged channel,
/// in the windows' order (read by `bias_law.rs` and `gaps.rs`).
#[allow(dead_code)]
pub fn judged_errors<const J: usize>(
    steady: Vec<Steady>,
    levels: usize,
    judged: [Option<Channel>; J],
) -> Vec<[Vec<Err4>; J]> {
    let mut out: Vec<[Vec<Err4>; J]> = (0..levels)
        .map(|_| std::array::from_fn(|_| Vec::new()))
        .collect();
    for st in steady {
        let (e, k, truth) = (st.estimate, st.level, st.truth);
        for (j, c) in judged.into_iter().enumerate() {
            let got = match c {
                None => e.fused.zip(e.split.fused).map(|(f, s)| (f.omega, f.u, s)),
                Some(c) => e
                    .channel(c)
                    .filter(|r| r.status == ChannelStatus::Used)
                    .zip(e.split.channel(c))
                    .map(|(r, s)| (r.omega, r.u, s)),
            };
            if let Some((omega, u, s)) = got {
                out[k][j].push((omega - truth, u, s.random, s.systematic));
            }
        }
    }
    out
}
