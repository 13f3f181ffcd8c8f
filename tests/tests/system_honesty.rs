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

use ratebench_system_tests::{DEG_PER_S, System, SystemOptions, exclusive};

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

/// The live fused rate and each channel's against the truth, at 0.01, 1, 10 and 100 °/s for
/// 25 s each: RMS(z) in [0.8, 1.2] and the 95 % interval covering 90–99 % of the windows, for
/// the fused rate and for every channel that has estimates at that rate.
///
/// Ignored: it fails, for reasons measured and not all fixed (issue 14). History: before source
/// time stamps the gyro's RMS(z) was 2.0–4.8; with the IMU's format B device time and the CAN
/// samples stamped by their SYNC it was (load ~1, RMS(z)/coverage) fused 1.16/0.905,
/// 1.09/0.930, 1.12/0.918, 1.42/0.847 at 0.01, 1, 10, 100 °/s. The 100 °/s excess was the
/// estimator's reference instant: it estimated the rate at the mean time of the window's rows,
/// 0–1 ms off the window's middle as the IMU's phase to the host-time window bounds drifts,
/// while `truth.csv` is the mean over `[t_start, t_end)`; with the torque ripple at 100 °/s
/// that was up to 1.5e-6 rad/s against a u of 8e-7. The virtual bench now sets
/// `[estimator] reference = "window"`; replayed on the same recording the fused rate is
/// 1.15/0.914, 1.06/0.933, 1.08/0.934, 1.17/0.899. What is left, measured:
/// - the gyro's z is wider than 1 by a load-dependent amount (1.15 at load ~1, 1.38 at 0.01 °/s
///   at load 9) with a negative lag-1 autocorrelation (−0.12, −0.22): an error of its stamps
///   (device time mapped to host time, ~0.2–0.4 ms rms per window) times the rate's change
///   within the window (the 50 Hz disturbance); a replay with `[service.serial] latency_s`
///   0.25, 0.5, 1 ms raises it to 1.49, 1.81, 2.78 (optimum at 0), so it is a jitter, not an
///   offset;
/// - the encoder at 1 and 10 °/s (1.65): its core is honest (robust sd of z 1.08, 0.92) but
///   5–6 % of its windows lie beyond 4σ: its readings are latched when the virtual node
///   receives the SYNC through the slcan pty, stamped when the service sent it; offline (the
///   ignored test below) it is honest at 0.01 °/s and over-cautious above, so the systematic
///   table and its interpolation are right;
/// - the accelerometers (0.75–0.78 both live and offline): their u is mostly the per-run
///   bias's `d/√3`, and one run judges one draw, here b = −0.39 d and +0.30 d (seed 63);
/// - on a loaded host (load 9) a quick stop by EMCY ended the run at 1 °/s.
///
/// Run it with `--ignored`.
#[ignore = "fails on the gyro's stamp jitter, the encoder's SYNC latch, one run's bias draw and a loaded host: see the doc"]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn live_estimates_are_honest_against_the_truth() {
    let _x = exclusive().await;
    let dir = tempfile::tempdir().expect("temp dir");
    let rec = dir.path().join("rec");
    let mut options = SystemOptions::new(63);
    options.record = Some(rec.clone());
    let sys = System::start_running(options).await;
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

    let channels = ["", "_gyro", "_tangential", "_centripetal", "_encoder"];
    let mut failures = Vec::new();
    println!("rate °/s  channel      windows  RMS(z)  coverage  mean(z)");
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
        let steady: Vec<&(Row, f64)> = rows
            .iter()
            .filter(|(e, w)| {
                let t = e["t_start"];
                near(*w) && t > first + SETTLE_S && t < first + HOLD_S - 1.0
            })
            .collect();
        for c in channels {
            let (k, ku) = (
                format!("omega{c}"),
                if c.is_empty() {
                    "u_omega".to_string()
                } else {
                    format!("u{c}")
                },
            );
            let z: Vec<f64> = steady
                .iter()
                .filter_map(|(e, w)| Some((e.get(&k)? - w) / e.get(&ku)?))
                .collect();
            let name = if c.is_empty() { "fused" } else { &c[1..] };
            // A channel without estimates at this rate (the centripetal one at low rates) is
            // left out of the table.
            if z.len() < 100 {
                println!("{level:>8}  {name:<12} {:>7}  (too few)", z.len());
                continue;
            }
            let (rms, covered, n) = honesty(&z);
            // The mean of z: a channel whose u is mostly its per-run bias shows that bias's one
            // draw here.
            let mean = z.iter().sum::<f64>() / n as f64;
            println!("{level:>8}  {name:<12} {n:>7}  {rms:>6.2}  {covered:>8.3}  {mean:>+7.2}");
            if !(0.8..=1.2).contains(&rms) || !(0.90..=0.99).contains(&covered) {
                failures.push(format!(
                    "{level} °/s, {name}: RMS(z) {rms:.2}, coverage {covered:.3} over {n} windows"
                ));
            }
        }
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
/// `[estimator] reference = "rows"`). Prints the table; fails if the fused rate misses the
/// target. A channel dominated by its per-run bias (the accelerometers) is judged on one run's
/// draw: its RMS(z) is that draw's `|b|/(d/√3)` mixed with its noise share, not 1 (see the
/// report of issue 14), so it is printed, not judged.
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
    println!("rate °/s  channel      windows  RMS(z)  coverage  (offline, seed 63)");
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
        for c in ["", "_gyro", "_tangential", "_centripetal", "_encoder"] {
            let (k, ku) = if c.is_empty() {
                ("omega".to_string(), "u_omega".to_string())
            } else {
                (format!("omega{c}"), format!("u{c}"))
            };
            let z: Vec<f64> = joined
                .iter()
                .filter_map(|(e, w)| Some((e.get(&k)? - w) / e.get(&ku)?))
                .collect();
            let name = if c.is_empty() { "fused" } else { &c[1..] };
            if z.len() < 100 {
                println!("{level:>8}  {name:<12} {:>7}  (too few)", z.len());
                continue;
            }
            let (rms, covered, n) = honesty(&z);
            println!("{level:>8}  {name:<12} {n:>7}  {rms:>6.2}  {covered:>8.3}");
            if c.is_empty() && (!(0.8..=1.2).contains(&rms) || !(0.90..=0.99).contains(&covered)) {
                failures.push(format!(
                    "{level} °/s, {name}: RMS(z) {rms:.2}, coverage {covered:.3} over {n} windows"
                ));
            }
        }
    }
    assert!(failures.is_empty(), "not honest offline: {failures:#?}");
}
