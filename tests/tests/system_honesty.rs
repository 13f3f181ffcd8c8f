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
/// Ignored: it fails, for reasons measured and not all fixed (issue 14). Before source time
/// stamps the gyro's RMS(z) was 2.0, 2.0, 4.8 and 4.5 at 0.01, 1, 10 and 100 °/s (load 1–8 on
/// this 2-core machine): its samples were stamped at receipt, 1–3 ms after they were taken,
/// and the virtual IMU sent the latest physics step (sample and hold). Now the virtual devices
/// sample the truth at their own instants (the IMU at its frame's, the CANopen nodes at the
/// SYNC's), and the gyro's format B samples are stamped at their device time mapped to host
/// time; at load 6–8 the gyro's RMS(z) was 1.44, 1.29 and 1.42 at 0.01, 1 and 10 °/s (robust
/// standard deviation of z 1.16–1.32, 0.5–1.4 % of windows beyond 4σ), lowest with the truth
/// unshifted (±0.5 ms raises it), and the tangential 0.79–0.81, the encoder 1.03, 1.67, 1.18.
/// At load 3–4 (a whole run): gyro 1.26, 1.20, 1.51, 2.63 at 0.01, 1, 10, 100 °/s, and 1.23,
/// 1.16, 1.15, 1.88 with the truth 0.5 ms earlier (the least IMU-to-service latency, which the
/// device clock's envelope cannot tell from its offset); tangential 0.76–0.78, centripetal
/// 0.70–0.72, encoder 0.97–1.17. Left: the CAN channels are stamped at receipt (their SYNC stamping is the other half of the
/// issue), the host's load (the physics thread falls tens of ms behind at load 12), and a
/// quick stop by EMCY that ended 4 of the 7 runs at 10 °/s or before (not yet explained).
/// Run it with `--ignored`.
#[ignore = "fails until the CAN samples carry SYNC stamps and on a loaded host: see the doc"]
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
    println!("rate °/s  channel      windows  RMS(z)  coverage");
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
            println!("{level:>8}  {name:<12} {n:>7}  {rms:>6.2}  {covered:>8.3}");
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
