//! Live honesty: the service's live estimates against the virtual bench's truth.
//!
//! - `/status` carries `virtual_truth` and a recording `truth.csv` (the table's true mean rate
//!   over each estimate's window), joined to `estimates.csv` on the window bounds.
//! - At rest, the encoder is not rejected as inconsistent.
//! - At 0.01, 1, 10 °/s (and the bench's limit) the fused rate and each channel's rate are
//!   compared with the truth: RMS of `z = (ω̃ − ω)/u` and the coverage of the 95 % interval.

use std::collections::BTreeMap;
use std::path::Path;
use std::time::Duration;

use ratebench_system_tests::{DEG_PER_S, System, SystemOptions, exclusive, load_average};

/// One row of `estimates.csv`, by column name (empty fields left out).
type Row = BTreeMap<String, f64>;

/// Reads a CSV with a header into rows of named numbers; the time columns are also kept as
/// their text (`t_start`, `t_end`), the key the estimates and the truth join on.
fn read_csv(path: &Path) -> Vec<((String, String), Row)> {
    let text =
        std::fs::read_to_string(path).unwrap_or_else(|e| panic!("reading {}: {e}", path.display()));
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().expect("a header").split(',').collect();
    lines
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            assert_eq!(f.len(), header.len(), "{}: {l}", path.display());
            let row = header
                .iter()
                .zip(&f)
                .filter(|(_, v)| !v.is_empty())
                .map(|(h, v)| {
                    let x = v
                        .parse::<f64>()
                        .unwrap_or_else(|_| panic!("{}: {h} = {v:?}", path.display()));
                    (h.to_string(), x)
                })
                .collect();
            ((f[0].to_string(), f[1].to_string()), row)
        })
        .collect()
}

/// The estimates of a recording joined with its truth: (estimate row, true mean rate).
fn joined(rec: &Path) -> Vec<(Row, f64)> {
    let est = read_csv(&rec.join("estimates.csv"));
    let truth = read_csv(&rec.join("truth.csv"));
    assert_eq!(
        est.len(),
        truth.len(),
        "truth.csv must have a row per estimate"
    );
    est.into_iter()
        .zip(truth)
        .filter_map(|((ke, e), (kt, t))| {
            assert_eq!(
                ke, kt,
                "truth.csv's window bounds differ from estimates.csv's"
            );
            t.get("rate_rad_s").map(|&w| (e, w))
        })
        .collect()
}

/// With `--virtual`, `/status` shows the truth at the newest window's end, and the recording's
/// `truth.csv` the true mean rate over every estimate's window.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn status_and_recording_carry_the_virtual_truth() {
    let _x = exclusive().await;
    let dir = tempfile::tempdir().expect("temp dir");
    let rec = dir.path().join("rec");
    let mut options = SystemOptions::new(61);
    options.record = Some(rec.clone());
    let sys = System::start_running(options).await;
    let s = sys.status().await.expect("GET /status");
    let vt = &s["virtual_truth"];
    assert!(vt["rate_rad_s"].is_number(), "virtual_truth: {vt}");
    assert!(vt["angle_rad"].is_number() && vt["t"].is_number(), "{vt}");
    sys.post_profile(r#"{"unit":"deg","segment":[{"kind":"constant","rate":10.0}]}"#)
        .await
        .expect("POST /profile");
    tokio::time::sleep(Duration::from_secs(3)).await;
    let s = sys.status().await.expect("GET /status");
    let vt = &s["virtual_truth"];
    let rate = vt["rate_rad_s"].as_f64().expect("rate_rad_s");
    let mean = vt["window_mean_rad_s"].as_f64().expect("window_mean_rad_s");
    let t1 = vt["t"].as_f64().expect("t");
    let want = 10.0 * DEG_PER_S;
    assert!((rate - want).abs() < 0.02 * want, "virtual_truth: {vt}");
    assert!((mean - want).abs() < 0.02 * want, "virtual_truth: {vt}");
    // The true angle advances at the true rate.
    let a1 = vt["angle_rad"].as_f64().expect("angle_rad");
    tokio::time::sleep(Duration::from_millis(500)).await;
    let s = sys.status().await.expect("GET /status");
    let vt = &s["virtual_truth"];
    let (a2, t2) = (vt["angle_rad"].as_f64().unwrap(), vt["t"].as_f64().unwrap());
    let w = (a2 - a1) / (t2 - t1);
    assert!(
        (w - want).abs() < 0.02 * want,
        "{a1} → {a2} over {t1} → {t2} s"
    );
    let stopped = sys.stop(Duration::from_secs(15)).await.expect("stop");
    assert_eq!(stopped.report.record_dropped, 0);

    let rows = joined(&rec);
    assert!(rows.len() > 300, "{} windows with a truth", rows.len());
    // In the steady part the fused rate and the truth of the same window agree (to 1 %: the
    // join is right; how honest the estimate is, is the honesty test's business), and the
    // truth is a mean over each window, not one value repeated.
    let steady: Vec<&(Row, f64)> = rows
        .iter()
        .filter(|(e, w)| e.contains_key("omega") && (w - want).abs() < 1e-2 * want)
        .collect();
    assert!(steady.len() > 100, "{} steady windows", steady.len());
    let worst = steady
        .iter()
        .map(|(e, w)| (e["omega"] - w).abs() / want)
        .fold(0.0, f64::max);
    assert!(
        worst < 0.01,
        "worst relative difference from truth.csv: {worst}"
    );
    let distinct: std::collections::BTreeSet<u64> =
        steady.iter().map(|(_, w)| w.to_bits()).collect();
    assert!(
        distinct.len() > steady.len() / 2,
        "truth.csv repeats values"
    );
}

/// `ratebench_channel_rejected_windows_total{reason="inconsistent"}` and
/// `ratebench_channel_rejected_samples_total{reason="stuck"}` per channel.
fn rejections(s: &ratebench_system_tests::Scrape) -> ([f64; 4], [f64; 4]) {
    let names = ["gyro", "tangential", "centripetal", "encoder"];
    let get = |metric: &str, c: &str, reason: &str| {
        s.get(metric, &[("channel", c), ("reason", reason)])
            .unwrap_or(0.0)
    };
    (
        names.map(|c| {
            get(
                "ratebench_channel_rejected_windows_total",
                c,
                "inconsistent",
            )
        }),
        names.map(|c| get("ratebench_channel_rejected_samples_total", c, "stuck")),
    )
}

/// At rest on the virtual bench (the table held by its stiction), no channel is rejected as
/// inconsistent, and the stuck test refuses no gyro run: the encoder's few readings per 10 ms
/// window are judged by their own law's tails, the bench's encoder noise is what the model says,
/// and every IMU frame and every SYNC's TPDO carries a sample of its own instant (no repeats). 30 s here (the 60 s figure is in the report of
/// issue 14).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn at_rest_no_channel_is_rejected_as_inconsistent() {
    let _x = exclusive().await;
    let sys = System::start_running(SystemOptions::new(62)).await;
    let before = rejections(&sys.scrape().await.expect("GET /metrics"));
    let span = Duration::from_secs(30);
    tokio::time::sleep(span).await;
    let after = rejections(&sys.scrape().await.expect("GET /metrics"));
    let s = sys.status().await.expect("GET /status");
    let stopped = sys.stop(Duration::from_secs(15)).await.expect("stop");
    let moved = stopped
        .truth
        .iter()
        .map(|t| t.state.omega_rad_s.abs())
        .fold(0.0, f64::max);
    println!(
        "at rest for {span:?}: inconsistent windows {:?}, stuck samples {:?} (gyro, tangential, centripetal, encoder); the table's largest |ω| {moved:.2e} rad/s; /status {}",
        std::array::from_fn::<f64, 4, _>(|i| after.0[i] - before.0[i]),
        std::array::from_fn::<f64, 4, _>(|i| after.1[i] - before.1[i]),
        s["rate_rad_s"]
    );
    assert!(moved < 1e-4, "the table moved: {moved} rad/s");
    for i in 0..4 {
        assert_eq!(
            after.0[i] - before.0[i],
            0.0,
            "inconsistency rejections of channel {i} at rest"
        );
    }
    // Two equal gyro readings in a row happen by chance (its LSB is 1/500 of its noise); a
    // stuck run needs more of them.
    assert!(
        after.1[0] - before.1[0] <= 10.0,
        "stuck gyro samples at rest: {}",
        after.1[0] - before.1[0]
    );
}

/// The rates of the live honesty test, °/s: each held 25 s (the first 3 s after reaching it
/// left out), from 0.01 °/s up to 100 °/s (the bench's `max_rate_rad_s` is 10 rad/s).
const LEVELS_DEG_S: [f64; 4] = [0.01, 1.0, 10.0, 100.0];
/// How long each rate is held, s.
const HOLD_S: f64 = 25.0;
/// What is left out after a rate is reached, s.
const SETTLE_S: f64 = 3.0;

/// RMS of `z`, the fraction of `|z| < 1.96`, and the count.
fn honesty(z: &[f64]) -> (f64, f64, usize) {
    let n = z.len();
    let rms = (z.iter().map(|z| z * z).sum::<f64>() / n as f64).sqrt();
    let covered = z.iter().filter(|z| z.abs() < 1.96).count() as f64 / n as f64;
    (rms, covered, n)
}

/// The live test's checks: the accelerometers, whose `u` is mostly their per-run bias, by
/// the split; the fused rate, the gyro and the encoder (no per-run bias) by the whole `u`.
fn live_check(name: &str) -> Check {
    match name {
        "tangential" | "centripetal" => Check::Split,
        _ => Check::Whole,
    }
}

/// The offline study's checks: the fused rate by the whole `u`, the accelerometers by the
/// split; the gyro and the encoder printed (offline the encoder is over-cautious above
/// 0.01 °/s: its model's `time_jitter_s` is the live stamps', which the simulator has not).
fn offline_check(name: &str) -> Check {
    match name {
        "fused" => Check::Whole,
        "tangential" | "centripetal" => Check::Split,
        _ => Check::Print,
    }
}

/// How a channel is judged on one run's windows at one rate.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Check {
    /// `z = e/u` against the whole `u`: RMS in [0.8, 1.2], 90–99 % within 1.96.
    Whole,
    /// The uncertainty's two parts apart (GUM type A and B), for a channel whose `u` is
    /// mostly a per-run bias (the accelerometers), which one run shows one draw of: the
    /// windows' errors less the run's mean error `m` against `ur` (RMS in [0.8, 1.2], 90–99 %
    /// within 1.96), and `|m|` within 3 of `√(us² + se²)`, `se` the standard error of `m`
    /// from the windows' own scatter (lag-1 autocorrelation allowed for).
    Split,
    /// Printed, not judged.
    Print,
}

/// The header of [`judge`]'s table.
const TABLE_HEADER: &str = "rate °/s  channel      windows  RMS(z)  coverage  mean(z) | RMS(zr)  cov_r  m/us  |m|/3√(us²+se²)";

/// Judges each channel of one run at `level` °/s on the windows `steady` (an estimate row and
/// its true rate): prints a line of the table per channel ([`TABLE_HEADER`]), the split's
/// columns for every channel that has a systematic part, and pushes to `failures` what misses
/// its [`Check`], which `check` gives by name (`fused`, `gyro`, ...). A channel with fewer
/// than 100 windows (the centripetal one at low rates) is listed as too few, not judged.
fn judge(
    level: f64,
    steady: &[(&Row, f64)],
    check: impl Fn(&str) -> Check,
    failures: &mut Vec<String>,
) {
    for c in ["", "_gyro", "_tangential", "_centripetal", "_encoder"] {
        let name = if c.is_empty() { "fused" } else { &c[1..] };
        let col = |p: &str| {
            if c.is_empty() {
                format!("{p}_omega")
            } else {
                format!("{p}{c}")
            }
        };
        let (k, ku, kr, ks) = (format!("omega{c}"), col("u"), col("ur"), col("us"));
        // (error, u, ur, us) of each window with an estimate of the channel.
        let w: Vec<(f64, f64, Option<f64>, Option<f64>)> = steady
            .iter()
            .filter_map(|(e, truth)| {
                Some((
                    e.get(&k)? - truth,
                    *e.get(&ku)?,
                    e.get(&kr).copied(),
                    e.get(&ks).copied(),
                ))
            })
            .collect();
        if w.len() < 100 {
            println!("{level:>8}  {name:<12} {:>7}  (too few)", w.len());
            continue;
        }
        let z: Vec<f64> = w.iter().map(|x| x.0 / x.1).collect();
        let (rms, covered, n) = honesty(&z);
        let mean_z = z.iter().sum::<f64>() / n as f64;
        let mut line =
            format!("{level:>8}  {name:<12} {n:>7}  {rms:>6.2}  {covered:>8.3}  {mean_z:>+7.2}");
        let check = check(name);
        let mut bad = Vec::new();
        if check == Check::Whole
            && (!(0.8..=1.2).contains(&rms) || !(0.90..=0.99).contains(&covered))
        {
            bad.push(format!("RMS(z) {rms:.2}, coverage {covered:.3}"));
        }
        // The split, where the rows carry it and there is a systematic part.
        let split: Option<Vec<(f64, f64, f64)>> =
            w.iter().map(|x| Some((x.0, x.2?, x.3?))).collect();
        match split.filter(|s| s.iter().any(|x| x.2 > 0.0)) {
            Some(s) => {
                let nf = s.len() as f64;
                let m = s.iter().map(|x| x.0).sum::<f64>() / nf;
                let us = s.iter().map(|x| x.2).sum::<f64>() / nf;
                let zr: Vec<f64> = s.iter().map(|x| (x.0 - m) / x.1).collect();
                let (rms_r, cov_r, _) = honesty(&zr);
                // The standard error of m: the residuals' spread over √n, widened for their
                // lag-1 autocorrelation ρ as an AR(1)'s, √((1 + ρ)/(1 − ρ)).
                let r: Vec<f64> = s.iter().map(|x| x.0 - m).collect();
                let var = r.iter().map(|x| x * x).sum::<f64>() / nf;
                let rho =
                    (r.windows(2).map(|p| p[0] * p[1]).sum::<f64>() / nf / var).clamp(0.0, 0.9);
                let se = (var / nf * (1.0 + rho) / (1.0 - rho)).sqrt();
                let ratio = m.abs() / (3.0 * us.hypot(se));
                line.push_str(&format!(
                    " | {rms_r:>7.2}  {cov_r:>5.3}  {:>+5.2}  {ratio:>6.2}",
                    m / us
                ));
                if check == Check::Split
                    && (!(0.8..=1.2).contains(&rms_r) || !(0.90..=0.99).contains(&cov_r))
                {
                    bad.push(format!(
                        "its random part: RMS {rms_r:.2}, coverage {cov_r:.3}"
                    ));
                }
                if check == Check::Split && ratio > 1.0 {
                    bad.push(format!(
                        "the run's mean error {m:.3e} rad/s is {:.1} times √(us² + se²) = {:.3e}",
                        3.0 * ratio,
                        us.hypot(se)
                    ));
                }
            }
            None if check == Check::Split => {
                bad.push("no systematic part to judge the run's mean error by".into());
            }
            None => {}
        }
        println!("{line}");
        if !bad.is_empty() {
            failures.push(format!(
                "{level} °/s, {name} over {n} windows: {}",
                bad.join("; ")
            ));
        }
    }
}

/// [`judge`] itself, on synthetic windows of a channel `tangential` with `ur = 1`, `us = 2`:
/// errors of a mean `m` plus Gaussian noise of sd `sd` (a fixed pseudo-random sequence). An
/// honest channel (`sd` 1, `m` one draw within its `us`) passes the split and fails the whole
/// `u` (its RMS(z) is not 1: the point of the split); noise twice its `ur`, or a mean error 4
/// times its `us`, fails the split.
#[test]
fn the_split_check_passes_an_honest_run_and_fails_a_dishonest_one() {
    // Box–Muller on a 64-bit LCG: Gaussian draws without a dependency.
    let mut state = 0x9e37_79b9_7f4a_7c15_u64;
    let mut uniform = move || {
        state = state
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1_442_695_040_888_963_407);
        ((state >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    };
    let noise: Vec<f64> = (0..2000)
        .map(|_| (-2.0 * uniform().ln()).sqrt() * (std::f64::consts::TAU * uniform()).cos())
        .collect();
    let run = |m: f64, sd: f64, check: Check| {
        let rows: Vec<Row> = noise
            .iter()
            .map(|n| {
                [
                    ("omega_tangential", 10.0 + m + sd * n),
                    ("u_tangential", 5f64.sqrt()),
                    ("ur_tangential", 1.0),
                    ("us_tangential", 2.0),
                ]
                .into_iter()
                .map(|(k, v)| (k.to_string(), v))
                .collect()
            })
            .collect();
        let steady: Vec<(&Row, f64)> = rows.iter().map(|r| (r, 10.0)).collect();
        let mut failures = Vec::new();
        judge(1.0, &steady, |_| check, &mut failures);
        failures
    };
    // One draw of 0.6 us: honest by the split, not by the whole u (RMS(z) ≈ 0.73).
    assert_eq!(run(1.2, 1.0, Check::Split), Vec::<String>::new());
    let whole = run(1.2, 1.0, Check::Whole);
    assert!(
        whole.len() == 1 && whole[0].contains("RMS(z) 0.7"),
        "{whole:?}"
    );
    let wide = run(1.2, 2.0, Check::Split);
    assert!(
        wide.len() == 1 && wide[0].contains("random part"),
        "{wide:?}"
    );
    let biased = run(8.0, 1.0, Check::Split);
    assert!(
        biased.len() == 1 && biased[0].contains("mean error"),
        "{biased:?}"
    );
    // Printed only: never a failure.
    assert!(run(8.0, 2.0, Check::Print).is_empty());
}

/// The live fused rate and each channel's against the truth, at 0.01, 1, 10 and 100 °/s for
/// 25 s each, one table for all ([`judge`]): the fused rate, the gyro and the encoder by
/// RMS(z) in [0.8, 1.2] and the 95 % interval covering 90–99 % of the windows; the
/// accelerometers, whose `u` is mostly their per-run bias and whose one run shows one draw of
/// it, by the split of their `u` (`ur_*`, `us_*` of the estimates): the windows' errors less
/// the run's mean error against `ur` (the same targets), and the run's mean error within 3 of
/// `√(us² + se²)`.
///
/// Run it with `cargo test --release -p ratebench-system-tests --test system_honesty live -- --ignored
/// --test-threads=1 --nocapture` (~105 s in real time); `RATEBENCH_ENCODER_TIME_U` picks the
/// encoder's time uncertainty (`learned`, the virtual bench's; `round_trip`, `off`).
///
/// Figures on the merged tree of 2026-12-18 (the IMU's pty on its own thread, `latency_s`
/// 6.5e-5, the latch law's prior on its log), RMS(z)/coverage at 0.01, 1, 10 and 100 °/s:
/// - load 1.2-1.8: encoder 0.99/0.949, 0.95/0.950, 0.94/0.959, 0.99/0.952; fused 1.03, 0.99,
///   0.99, 1.00;
/// - load 0.5-1.4: encoder 1.00/0.951, 0.97/0.953, 1.03/0.955, 1.00/0.954; fused 1.02, 0.97,
///   0.97, 1.00;
/// - one `yes > /dev/null` beside it (load 0.5-2.6, two runs): encoder 1.01/0.941,
///   0.93/0.966, 0.91/0.965, 0.91/0.965 and 1.00/0.949, 0.98/0.948, 0.97/0.959, 0.99/0.944;
///   fused 0.97-1.05;
/// - a fresh CI machine (load 1.8-0.4): encoder 1.03/0.941, 0.96/0.946, 0.97/0.958,
///   **1.20/0.901**, fused 1.01, 0.97, 0.96, 0.99: every row passed, the encoder at 100 °/s at
///   the edge. Its law is narrow per TPDO (`system_encoder_time`), so the test is not in
///   `.ci/run` yet: at that edge it would fail CI now and then.
///
/// With three `yes` on two cores (load 7) the virtual drive's EMCY quick-stopped the one run
/// tried, before the first rate: the test needs a host that is not starved. Ignored: it needs
/// the release build and about 105 s of real time, and the encoder at 100 °/s is at the edge
/// (above).
#[ignore = "~105 s of real time on the release build; the encoder at 100 deg/s at the edge"]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn live_estimates_are_honest_against_the_truth() {
    let _x = exclusive().await;
    let dir = tempfile::tempdir().expect("temp dir");
    let rec = dir.path().join("rec");
    let mut options = SystemOptions::new(63);
    // The encoder's time uncertainty: the virtual bench's ("learned"), or the mode
    // RATEBENCH_ENCODER_TIME_U names ("round_trip", "off"), to compare.
    if let Ok(mode) = std::env::var("RATEBENCH_ENCODER_TIME_U") {
        options = options.service(&format!("[can]\nencoder_time_u = \"{mode}\"\n"));
    }
    options.record = Some(rec.clone());
    let sys = System::start_running(options).await;
    println!("load at start: {}", load_average());
    let segments: Vec<String> = LEVELS_DEG_S
        .iter()
        .map(|r| {
            format!(
                r#"{{"kind":"ramp","rate":{r},"accel":{},"duration":{HOLD_S}}}"#,
                r.max(1.0)
            )
        })
        .collect();
    let profile = format!(
        r#"{{"unit":"deg","segment":[{},{{"kind":"ramp","rate":0,"accel":100}}]}}"#,
        segments.join(",")
    );
    sys.post_profile(&profile).await.expect("POST /profile");
    let total = HOLD_S * LEVELS_DEG_S.len() as f64 + 3.0;
    tokio::time::sleep(Duration::from_secs_f64(total)).await;
    let end = sys.status().await.expect("GET /status");
    let stopped = sys.stop(Duration::from_secs(30)).await.expect("stop");
    let rows = joined(&rec);
    if std::env::var_os("RATEBENCH_HONESTY_KEEP").is_some() {
        println!("the recording: {}", dir.keep().join("rec").display());
    }

    let mut failures = Vec::new();
    println!(
        "load at end: {}; encoder_time_u {:?}",
        load_average(),
        std::env::var("RATEBENCH_ENCODER_TIME_U").unwrap_or_else(|_| "learned".into())
    );
    println!("{TABLE_HEADER}");
    for level in LEVELS_DEG_S {
        let want = level * DEG_PER_S;
        let near = |w: f64| (w - want).abs() < (0.05 * want).max(2e-5);
        let Some(first) = rows
            .iter()
            .find(|(_, w)| near(*w))
            .map(|(e, _)| e["t_start"])
        else {
            failures.push(format!("{level} °/s was never reached"));
            continue;
        };
        let steady: Vec<(&Row, f64)> = rows
            .iter()
            .filter(|(e, w)| {
                let t = e["t_start"];
                near(*w) && t > first + SETTLE_S && t < first + HOLD_S - 1.0
            })
            .map(|(e, w)| (e, *w))
            .collect();
        judge(level, &steady, live_check, &mut failures);
    }
    assert_eq!(
        stopped.report.quick_stops, 0,
        "a quick stop during the run: {}",
        end["quick_stop"]
    );
    assert!(failures.is_empty(), "not honest: {failures:#?}");
}

/// The rows of a samples CSV thinned to the live layout: the CAN channels (encoder,
/// accelerometers) kept on every `every`-th row only (the virtual bench's 250 Hz SYNC against
/// the gyro's 1 kHz), their fields left empty elsewhere.
fn thin_can_channels(text: &str, every: usize) -> String {
    let mut lines = text.lines();
    let header = lines.next().expect("a header");
    let names: Vec<&str> = header.split(',').collect();
    let can: Vec<usize> = names
        .iter()
        .enumerate()
        .filter(|(_, n)| ["accel_tangential", "accel_centripetal", "encoder"].contains(n))
        .map(|(i, _)| i)
        .collect();
    let mut out = format!("{header}\n");
    for (k, l) in lines.enumerate() {
        let f: Vec<&str> = l
            .split(',')
            .enumerate()
            .map(|(i, v)| {
                if k % every != 0 && can.contains(&i) {
                    ""
                } else {
                    v
                }
            })
            .collect();
        out.push_str(&f.join(","));
        out.push('\n');
    }
    out
}

/// Step 1 of issue 14's live-honesty work, offline and deterministic: the estimator's channel
/// models against the simulator's truth, on the virtual bench's own config (its 10 ms window,
/// the CAN channels thinned to its 250 Hz SYNC), at 0.01, 1, 10 and 100 °/s, 25 s each with
/// the simulator's own loop, the first 3 s left out. The truth of a window is the mean of
/// `omega_true` over its rows (the simulator's samples are instantaneous, on a common tick:
/// `[estimator] reference = "rows"`). Prints the table ([`judge`]); fails if the fused rate
/// misses the target, or an accelerometer its split's ([`Check::Split`]: one run shows one
/// draw of its per-run bias, so its RMS(z) against the whole `u` is that draw's `|b|/(d/√3)`
/// mixed with its noise share, not 1).
///
/// Ignored: ~1 min of simulation and estimation; run it with `--ignored --nocapture`.
#[ignore = "a study (~1 min): run with --ignored --nocapture"]
#[test]
fn offline_estimates_are_honest_against_the_simulators_truth() {
    let bin = ratebench_system_tests::ratebench_binary().expect("the ratebench binary");
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../devices");
    let dir = tempfile::tempdir().expect("temp dir");
    let bench = std::fs::read_to_string(root.join("bench.toml")).expect("devices/bench.toml");
    let mut t: toml::Table = bench.parse().expect("devices/bench.toml parses");
    let mut set = |table: &str, key: &str, v: toml::Value| {
        t.get_mut(table)
            .and_then(toml::Value::as_table_mut)
            .unwrap_or_else(|| panic!("devices/bench.toml has no [{table}]"))
            .insert(key.into(), v);
    };
    set("bench", "window_s", 0.01.into());
    set("estimator", "reference", "rows".into());
    let config = dir.path().join("bench.toml");
    std::fs::write(&config, toml::to_string(&t).unwrap()).unwrap();
    std::fs::copy(
        root.join("encoder_sys.csv"),
        dir.path().join("encoder_sys.csv"),
    )
    .unwrap();
    let run = |args: &[&str]| {
        let out = std::process::Command::new(&bin)
            .args(args)
            .output()
            .expect("run ratebench");
        assert!(
            out.status.success(),
            "ratebench {args:?}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    };
    let mut failures = Vec::new();
    println!("offline, seed 63\n{TABLE_HEADER}");
    for level in LEVELS_DEG_S {
        let p = dir.path().join(format!("p{level}.toml"));
        std::fs::write(
            &p,
            format!(
                "unit = \"deg\"\n[[segment]]\nkind = \"ramp\"\nrate = {level}\naccel = {}\n",
                level.max(1.0)
            ),
        )
        .unwrap();
        let (s, th, e) = (
            dir.path().join(format!("s{level}.csv")),
            dir.path().join(format!("t{level}.csv")),
            dir.path().join(format!("e{level}.csv")),
        );
        let d = HOLD_S.to_string();
        run(&[
            "simulate",
            "--config",
            config.to_str().unwrap(),
            "--profile",
            p.to_str().unwrap(),
            "--duration",
            &d,
            "--seed",
            "63",
            "--output",
            s.to_str().unwrap(),
        ]);
        let text = std::fs::read_to_string(&s).unwrap();
        std::fs::write(&th, thin_can_channels(&text, 4)).unwrap();
        run(&[
            "estimate",
            "--config",
            config.to_str().unwrap(),
            "--input",
            th.to_str().unwrap(),
            "--output",
            e.to_str().unwrap(),
        ]);
        let samples = read_csv(&s);
        let est = read_csv(&e);
        let mut rows = samples.iter().map(|(_, r)| r).peekable();
        // The truth of each window: the mean of omega_true over the samples in it.
        let mut joined: Vec<(&Row, f64)> = Vec::new();
        for (_, er) in &est {
            let (a, b) = (er["t_start"], er["t_end"]);
            let (mut sum, mut n) = (0.0, 0usize);
            while let Some(r) = rows.peek() {
                let t = r["t"];
                if t >= b - 1e-9 {
                    break;
                }
                if t >= a - 1e-9 {
                    sum += r["omega_true"];
                    n += 1;
                }
                rows.next();
            }
            if n > 0 && er["t_start"] > SETTLE_S {
                joined.push((er, sum / n as f64));
            }
        }
        let steady: Vec<(&Row, f64)> = joined.iter().map(|(e, w)| (*e, *w)).collect();
        judge(level, &steady, offline_check, &mut failures);
    }
    assert!(failures.is_empty(), "not honest offline: {failures:#?}");
}
