//! Issue 14's measurement of the gyro's time stamps, live on the virtual bench: each KVH format
//! B frame's stamp in the service (its device time mapped to host time,
//! [`ratebench_service::clock::SerialStamper`]) against the instant the IMU took its sample.
//!
//! The service runs on the virtual bench (as `ratebench run --virtual`), recording, at rest and
//! then at 10 °/s. Captured beside the recording:
//! - the IMU's frames, from the devices' trace (`ratebench_devices::latch`, "imu frame"): the
//!   frame's instant, its device time, the true rate it sampled and whether that was carried
//!   forward past the newest physics step;
//! - the physics' own truth at each frame's instant, asked of the bench's history once the
//!   physics has surely passed it (what `truth.csv` is made from);
//! - the service's epoch, exactly, as in `system_encoder_time`: the instants the truth was asked
//!   for less the window bounds of `truth.csv`.
//!
//! The recorded serial capture is then stamped again by the service's own stamper (as replay
//! does, the windows cut before each read from `estimates.csv`), and the test prints, at rest
//! and at 10 °/s: the stamp error's distribution (stamp − sampling instant: median, spread,
//! tail), the receipt time's for comparison, the frames dropped as late; the share of frames
//! whose truth was carried forward and that truth's error against the physics'; and, per
//! estimation window, in units of the gyro's own `u` (`u_gyro` of `estimates.csv`), the
//! gyro's error split into parts that add up to it ([`window_parts`]): the stamps' (the
//! samples the window holds, by stamp, fitted at their stamps less at their true instants),
//! the sampling's (the latter less the true window mean), the carried truth's, and the rest,
//! the gyro's noise and per-run bias, which `u` is made for. Each as RMS and windows beyond 3,
//! over all the phase's windows and over its settled ones (as `system_honesty` takes them: from
//! 3 s after the phase's first window to 1 s before its last), and each window beyond 3 in
//! detail: its time in the phase, its parts, the physics' rate course over it and its
//! acceleration.
//!
//! What it showed (2026-12-18, load 3-7): at 10 °/s the settled windows' gyro error is its
//! noise (RMS 1.07, noise 1.06; stamps 0.13, sampling 0.15), as the live honesty test finds;
//! the whole phase's RMS is made by its first two windows, at the end of the ramp up: one holds
//! the step of the acceleration (0.17 rad/s², stamps 60 µs early: the stamps' part 23 u), the
//! next the approach's curvature, which a line through the samples misses (the sampling's part
//! 8 u). Those are the windows where the rate changes, which `system_honesty` leaves out.
//!
//! `RATEBENCH_HOGS=n` runs `n` CPU hogs (`yes > /dev/null`) beside it. Ignored: ~35 s in real
//! time; run it with
//! `cargo test -p ratebench-system-tests --test system_gyro_time -- --ignored --nocapture`.

use std::collections::HashMap;
use std::io::BufRead;
use std::path::Path;
use std::process::{Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use ratebench_core::Channel;
use ratebench_devices::CanBusChoice;
use ratebench_service::clock::SerialStamper;
use ratebench_service::links::KvhSamples;
use ratebench_service::samples::{Sample, cut_before};
use ratebench_system_tests::{
    DEG_PER_S, Kill, LatchEvent, TEST_TIMEOUTS, TracedRun, collect_latches, epoch_from, exclusive,
    load_average, merge, percentile, spread, write_bench_files,
};

/// One IMU frame, as traced.
#[derive(Debug, Clone, Copy)]
struct Frame {
    /// Its sampling instant.
    at: Instant,
    /// How late it went out after that, µs.
    written_us: f64,
    device_us: u64,
    /// The true rate it sampled, rad/s.
    omega: Option<f64>,
    /// How far its instant was past the newest physics step, µs.
    ahead_us: f64,
}

impl Frame {
    fn of(e: &LatchEvent) -> Option<Frame> {
        Some(Frame {
            at: e.at?,
            written_us: e.int("behind_ns")? as f64 * 1e-3,
            device_us: e.int("imu_device_us")?,
            omega: e.float("omega"),
            ahead_us: e.int("ahead_ns").unwrap_or(0) as f64 * 1e-3,
        })
    }
}

/// A distribution's line: n, median, sd/robust, p0.1/p1/p99/p99.9, max, and the shares
/// beyond 100 µs and 1 ms of the median.
fn describe(name: &str, x: &[f64]) {
    let mut s = x.to_vec();
    s.sort_by(f64::total_cmp);
    let med = percentile(&s, 50.0);
    let (sd, rob) = spread(x);
    let beyond = |d: f64| x.iter().filter(|v| (*v - med).abs() > d).count() as f64 / x.len() as f64;
    println!(
        "  {name:<18} n {:>6}  median {med:>8.1}  sd {sd:>7.1} (robust {rob:>6.1})  p0.1/p1/p99/p99.9 {:.0}/{:.0}/{:.0}/{:.0}  max {:.0}  >100µs {:.4}  >1ms {:.4}",
        x.len(),
        percentile(&s, 0.1),
        percentile(&s, 1.0),
        percentile(&s, 99.0),
        percentile(&s, 99.9),
        s.last().copied().unwrap_or(f64::NAN),
        beyond(100.0),
        beyond(1000.0),
    );
}

/// Reads a CSV with a header into rows of named numbers (empty fields left out).
fn read_csv(path: &Path) -> Vec<HashMap<String, f64>> {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut lines = text.lines();
    let header: Vec<String> = lines
        .next()
        .expect("a header")
        .split(',')
        .map(String::from)
        .collect();
    lines
        .map(|l| {
            header
                .iter()
                .zip(l.split(','))
                .filter_map(|(h, v)| Some((h.clone(), v.parse::<f64>().ok()?)))
                .collect()
        })
        .collect()
}

/// One gyro sample of the recording, stamped again: its stamp and receipt (µs since the
/// epoch), its frame's sampling instant (µs), the true rate there (the physics') and the
/// truth the IMU sampled.
#[derive(Debug, Clone, Copy)]
struct Stamped {
    stamp: f64,
    receipt: f64,
    instant: f64,
    real: Option<f64>,
    frame: Frame,
}

/// The recorded serial capture's gyro samples, stamped by the service's stamper as replay
/// does, and the samples dropped as late; with the stamper's restarts and drift.
fn restamp(
    rec: &Path,
    settings: &ratebench_service::config::Settings,
    ends: &[u64],
) -> (Vec<(Sample, u64)>, u64, SerialStamper) {
    let link = &settings.service.serial[0];
    let path = rec.join(ratebench_service::record::serial_file(&link.name));
    let file = std::fs::File::open(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut kvh = KvhSamples::new(link, settings.gyro_unit());
    let mut stamper = SerialStamper::new((link.latency_s * 1e6).round() as u64);
    let lag = settings.window_lag_us();
    let (mut out, mut samples) = (Vec::new(), Vec::new());
    for line in std::io::BufReader::new(file).lines() {
        let line = line.expect("the capture");
        let Some((t, rest)) = line.split_once(' ') else {
            continue;
        };
        let Ok(t) = t.parse::<u64>() else { continue };
        if rest == "reopen" {
            kvh.reopened();
            continue;
        }
        let bytes: Option<Vec<u8>> = (0..rest.len() / 2)
            .map(|i| u8::from_str_radix(&rest[2 * i..2 * i + 2], 16).ok())
            .collect();
        samples.clear();
        kvh.feed(&bytes.expect("hex"), t, &mut samples);
        stamper.stamp(&mut samples, 0, cut_before(ends, lag, t));
        out.extend(
            samples
                .iter()
                .filter(|s| s.channel == Channel::Gyro)
                .map(|s| (*s, t)),
        );
    }
    let late = stamper.late();
    (out, late, stamper)
}

/// Spawns `n` CPU hogs (`yes > /dev/null`), killed when dropped.
fn hogs(n: usize) -> Vec<Kill> {
    (0..n)
        .map(|_| {
            Kill(
                Command::new("yes")
                    .stdout(Stdio::null())
                    .spawn()
                    .expect("yes"),
            )
        })
        .collect()
}

/// One window's parts of the gyro's error, each over the window's `u_gyro` (see
/// [`windows_report`]), and what shows where they come from.
#[derive(Debug, Clone, Copy)]
struct WindowParts {
    /// The window's bounds, µs since the epoch.
    t0: f64,
    t1: f64,
    u: f64,
    stamps: f64,
    sampling: f64,
    carried: f64,
    gyro: f64,
    /// The sampling part as taken before: the line through the samples whose true instant
    /// lies in the window (not those the window holds by stamp) less the true mean.
    sampling_by_instant: f64,
    /// The physics' rate at the samples' instants less the window's true mean, over `u`:
    /// the first and last sample's, the least and the greatest.
    course: [f64; 4],
    /// The physics' acceleration over the window (its rate's least-squares slope in the
    /// samples' instants), rad/s².
    accel: f64,
    /// The samples the window holds by stamp, and by instant.
    n_stamp: usize,
    n_instant: usize,
}

impl WindowParts {
    /// The gyro's error less the parts: its noise and per-run bias, over `u`.
    fn noise(&self) -> f64 {
        self.gyro - self.stamps - self.sampling - self.carried
    }
}

/// The least-squares line through `p` `(t µs, v)` at `at`, and its slope per s (`None`: fewer
/// than 3 points).
fn line_at(p: &[(f64, f64)], at: f64) -> Option<(f64, f64)> {
    if p.len() < 3 {
        return None;
    }
    let n = p.len() as f64;
    let (mx, my) = (
        p.iter().map(|q| q.0).sum::<f64>() / n,
        p.iter().map(|q| q.1).sum::<f64>() / n,
    );
    let sxx: f64 = p.iter().map(|q| (q.0 - mx).powi(2)).sum();
    let sxy: f64 = p.iter().map(|q| (q.0 - mx) * (q.1 - my)).sum();
    Some((my + sxy / sxx * (at - mx), sxy / sxx * 1e6))
}

/// Per window of one phase (its rows of `estimates.csv` joined with `truth.csv`), the gyro's
/// window rate without its noise, as the estimator takes it (with `reference = "window"`, the
/// virtual bench's: the samples' least-squares line in time at the window's middle) from the
/// physics' rate at the samples' instants: the stamps' part (the line through the samples the
/// window holds by stamp, at their stamps, less the same samples at their true instants), the
/// sampling's (the latter less the true window mean: what a line through point samples misses
/// of the rate's course), the carried truth's (the same line through the IMU's sampled truth
/// less the physics'), and the gyro's whole error, each over the window's `u_gyro`.
fn window_parts(windows: &[HashMap<String, f64>], samples: &[Stamped]) -> Vec<WindowParts> {
    let mut out = Vec::new();
    let mut from = 0;
    for w in windows {
        let (Some(&t0), Some(&t1), Some(&truth), Some(&g), Some(&u)) = (
            w.get("t_start"),
            w.get("t_end"),
            w.get("rate_rad_s"),
            w.get("omega_gyro"),
            w.get("u_gyro"),
        ) else {
            continue;
        };
        let (t0, t1) = (t0 * 1e6, t1 * 1e6);
        // The samples within 20 ms of the window (stamps and instants are that close).
        while from < samples.len() && samples[from].stamp < t0 - 20_000.0 {
            from += 1;
        }
        let near = &samples[from..];
        let near = &near[..near.partition_point(|s| s.stamp < t1 + 20_000.0)];
        let centre = 0.5 * (t0 + t1);
        // Both lines through the samples the window holds by stamp, as the estimator has them:
        // at their stamps, and at their true instants.
        let held: Vec<&Stamped> = near
            .iter()
            .filter(|s| (t0..t1).contains(&s.stamp))
            .collect();
        let points = |t: &dyn Fn(&Stamped) -> f64, v: &dyn Fn(&Stamped) -> Option<f64>| {
            held.iter()
                .filter_map(|s| Some((t(s), v(s)?)))
                .collect::<Vec<_>>()
        };
        let real = points(&|s| s.instant, &|s| s.real);
        let (Some((st, _)), Some((it, accel))) = (
            line_at(&points(&|s| s.stamp, &|s| s.real), centre),
            line_at(&real, centre),
        ) else {
            continue;
        };
        let carried = line_at(
            &points(&|s| s.stamp, &|s| Some(s.frame.omega? - s.real?)),
            centre,
        )
        .map_or(0.0, |c| c.0);
        let by_instant: Vec<(f64, f64)> = near
            .iter()
            .filter(|s| (t0..t1).contains(&s.instant))
            .filter_map(|s| Some((s.instant, s.real?)))
            .collect();
        let sampling_by_instant = line_at(&by_instant, centre).map_or(f64::NAN, |l| l.0);
        let c: Vec<f64> = real.iter().map(|p| (p.1 - truth) / u).collect();
        out.push(WindowParts {
            t0,
            t1,
            u,
            stamps: (st - it) / u,
            sampling: (it - truth) / u,
            carried: carried / u,
            gyro: (g - truth) / u,
            sampling_by_instant: (sampling_by_instant - truth) / u,
            course: [
                c[0],
                c[c.len() - 1],
                c.iter().copied().fold(f64::INFINITY, f64::min),
                c.iter().copied().fold(f64::NEG_INFINITY, f64::max),
            ],
            accel,
            n_stamp: held.len(),
            n_instant: by_instant.len(),
        });
    }
    out
}

/// Prints the RMS and the count beyond 3 of each part over `parts`, as one line.
fn summary(name: &str, parts: &[&WindowParts]) {
    // Over the windows where the part is known (the sampling by instant needs 3 samples).
    let rms = |f: &dyn Fn(&WindowParts) -> f64| {
        let z: Vec<f64> = parts
            .iter()
            .map(|p| f(p))
            .filter(|z| z.is_finite())
            .collect();
        (z.iter().map(|z| z * z).sum::<f64>() / z.len().max(1) as f64).sqrt()
    };
    let over = |f: &dyn Fn(&WindowParts) -> f64| parts.iter().filter(|p| f(p).abs() > 3.0).count();
    println!(
        "  windows {name}: n {}; over u_gyro, RMS / windows beyond 3: stamps {:.2}/{}  sampling {:.2}/{} (by instant {:.2}/{})  carried truth {:.2}/{}  gyro error {:.2}/{}  its noise (the rest) {:.2}/{}, mean {:+.2}",
        parts.len(),
        rms(&|p| p.stamps),
        over(&|p| p.stamps),
        rms(&|p| p.sampling),
        over(&|p| p.sampling),
        rms(&|p| p.sampling_by_instant),
        over(&|p| p.sampling_by_instant),
        rms(&|p| p.carried),
        over(&|p| p.carried),
        rms(&|p| p.gyro),
        over(&|p| p.gyro),
        rms(&|p| p.noise()),
        over(&|p| p.noise()),
        parts.iter().map(|p| p.noise()).sum::<f64>() / parts.len().max(1) as f64,
    );
}

/// The windows of one phase ([`window_parts`]): the parts' RMS and the windows beyond 3 over
/// all of the phase's windows and over its settled ones (as `system_honesty` takes them:
/// from [`SETTLE_S`] after the phase's first window to 1 s before its last), and each window
/// whose gyro error or sampling part is beyond 3, in detail: its time in the phase, its
/// parts, the physics' rate course over it and its acceleration.
fn windows_report(name: &str, windows: &[HashMap<String, f64>], samples: &[Stamped]) {
    let parts = window_parts(windows, samples);
    let (Some(first), Some(last)) = (parts.first(), parts.last()) else {
        println!("  windows {name}: none");
        return;
    };
    let (first, last) = (first.t0, last.t1);
    let all: Vec<&WindowParts> = parts.iter().collect();
    summary(&format!("{name}, all"), &all);
    let settled: Vec<&WindowParts> = parts
        .iter()
        .filter(|p| p.t0 > first + SETTLE_S * 1e6 && p.t1 < last - 1e6)
        .collect();
    summary(&format!("{name}, settled"), &settled);
    println!(
        "    beyond 3 (gyro error or sampling): s after the phase's first window / before its last; u rad/s; parts over u: stamps, sampling, carried, gyro, noise; the rate at the samples' instants less the window mean, over u: first, last, least, greatest; the acceleration, rad/s²; samples by stamp/by instant"
    );
    for p in parts
        .iter()
        .filter(|p| p.gyro.abs() > 3.0 || p.sampling.abs() > 3.0)
    {
        println!(
            "    {:>7.3} / {:>7.3}  u {:.2e}  {:+6.2} {:+6.2} {:+6.2} {:+6.2} {:+6.2}  course {:+.1} {:+.1} {:+.1} {:+.1}  accel {:+.2e}  n {}/{}",
            (p.t0 - first) * 1e-6,
            (last - p.t1) * 1e-6,
            p.u,
            p.stamps,
            p.sampling,
            p.carried,
            p.gyro,
            p.noise(),
            p.course[0],
            p.course[1],
            p.course[2],
            p.course[3],
            p.accel,
            p.n_stamp,
            p.n_instant,
        );
    }
}

/// What `system_honesty` leaves out after a rate is reached, s.
const SETTLE_S: f64 = 3.0;

/// The physics' true rate at each traced frame's instant (`None`: not known there).
type RealTruth = Arc<Mutex<Vec<Option<f64>>>>;

/// The truth the physics had at the traced frames' instants, resolved by a task once the
/// physics is surely past them (300 ms), in trace order.
fn resolve_truth(
    frames: Arc<Mutex<Vec<Frame>>>,
    truth: ratebench_service::truth::TruthFn,
) -> (RealTruth, tokio::task::JoinHandle<()>) {
    let real = Arc::new(Mutex::new(Vec::<Option<f64>>::new()));
    let out = real.clone();
    let task = tokio::spawn(async move {
        loop {
            tokio::time::sleep(Duration::from_millis(100)).await;
            let now = Instant::now();
            let f = frames.lock().unwrap_or_else(|e| e.into_inner()).clone();
            let mut r = out.lock().unwrap_or_else(|e| e.into_inner());
            while let Some(frame) = f.get(r.len()) {
                if frame.at + Duration::from_millis(300) > now {
                    break;
                }
                r.push(truth(frame.at).map(|t| t.rate_rad_s));
            }
        }
    });
    (real, task)
}

#[ignore = "a measurement (~35 s in real time): run with --ignored --nocapture"]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn gyro_stamps_against_the_imus_sampling_instants() {
    let frames = collect_latches(Frame::of);
    let _x = exclusive().await;
    let n_hogs: usize = std::env::var("RATEBENCH_HOGS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(0);
    let _hogs = hogs(n_hogs);
    let files = tempfile::tempdir().expect("temp dir");
    let path = write_bench_files(files.path(), 65).expect("bench files");
    let mut service: toml::Table = ratebench_virtual::DEFAULT_SERVICE.parse().unwrap();
    merge(&mut service, &TEST_TIMEOUTS.parse().unwrap());
    let v = ratebench_virtual::start_virtual(&path, Some(service), CanBusChoice::FromConfig)
        .await
        .expect("the virtual bench");
    let settings = v.settings;
    let rec_dir = tempfile::tempdir().expect("temp dir");
    let rec = rec_dir.path().join("rec");
    let record = ratebench_service::RecordOptions {
        dir: rec.clone(),
        config_text: v.config_text.clone(),
        config_path: v.config_path.clone(),
    };
    let truth = v.links.truth.clone().expect("the virtual truth");
    let (real, resolver) = resolve_truth(frames.clone(), truth);
    let run_settings = settings.clone();
    let run = TracedRun::start(run_settings, v.links, record).await;
    println!("hogs {n_hogs}; load at start {}", load_average());
    const REST_S: f64 = 12.0;
    const RATE_S: f64 = 16.0;
    let profile = format!(
        r#"{{"unit":"deg","segment":[{{"kind":"hold","duration":{REST_S}}},{{"kind":"ramp","rate":10,"accel":10,"duration":{RATE_S}}},{{"kind":"ramp","rate":0,"accel":100}}]}}"#
    );
    run.post_profile(&profile).await;
    tokio::time::sleep(Duration::from_secs_f64(REST_S + RATE_S + 2.0)).await;
    let asked = run.asked.clone();
    let report = run.stop().await;
    // The last frames' truth resolved.
    tokio::time::sleep(Duration::from_millis(500)).await;
    resolver.abort();
    // The physics' resyncs: each skips time (it fell more than its lag bound behind), and
    // the truth across the skip is an interpolation no sensor saw.
    let resyncs = v.bench.subscribe().borrow().resyncs;
    v.bench.shutdown().await;
    println!(
        "load at end {}; quick stops {}; physics resyncs {resyncs}",
        load_average(),
        report.quick_stops
    );
    drop(_hogs);

    let windows = {
        let est = read_csv(&rec.join("estimates.csv"));
        let truth = read_csv(&rec.join("truth.csv"));
        assert_eq!(est.len(), truth.len(), "a truth row per estimate");
        est.into_iter()
            .zip(truth)
            .map(|(mut e, t)| {
                if let Some(w) = t.get("rate_rad_s") {
                    e.insert("rate_rad_s".into(), *w);
                }
                e
            })
            .collect::<Vec<_>>()
    };
    let bounds: Vec<(u64, u64)> = windows
        .iter()
        .map(|w| {
            let us = |k: &str| (w[k] * 1e6).round() as u64;
            (us("t_start"), us("t_end"))
        })
        .collect();
    let epoch = epoch_from(&asked.lock().unwrap(), &bounds);
    let us = |at: Instant| at.saturating_duration_since(epoch).as_secs_f64() * 1e6;
    let ends: Vec<u64> = windows
        .iter()
        .map(|w| (w["t_end"] * 1e6).round() as u64)
        .collect();
    let frames = frames.lock().unwrap().clone();
    let real = real.lock().unwrap().clone();
    let by_device: HashMap<u32, usize> = frames
        .iter()
        .enumerate()
        .map(|(i, f)| (f.device_us as u32, i))
        .collect();
    let (gyro, late, stamper) = restamp(&rec, &settings, &ends);
    println!(
        "{} frames traced ({} with the physics' truth), {} gyro samples kept, {late} dropped as late; clock restarts {}, drift {:?}",
        frames.len(),
        real.len(),
        gyro.len(),
        stamper.restarts(),
        stamper.drift()
    );
    let stamped: Vec<Stamped> = gyro
        .iter()
        .filter_map(|(s, receipt)| {
            let i = *by_device.get(&(s.device_us? as u32))?;
            Some(Stamped {
                stamp: s.t_us as f64,
                receipt: *receipt as f64,
                instant: us(frames[i].at),
                real: real.get(i).copied().flatten(),
                frame: frames[i],
            })
        })
        .collect();
    assert!(
        stamped.len() > 10_000,
        "{} gyro samples matched",
        stamped.len()
    );
    let want = 10.0 * DEG_PER_S;
    type Phase<'a> = (&'a str, Box<dyn Fn(f64) -> bool>);
    let phases: [Phase; 2] = [
        ("rest", Box::new(|w: f64| w.abs() < 1e-4)),
        (
            "10 °/s",
            Box::new(move |w: f64| (w - want).abs() < 0.01 * want),
        ),
    ];
    for (name, is) in &phases {
        let s: Vec<Stamped> = stamped
            .iter()
            .filter(|s| s.real.is_some_and(is))
            .copied()
            .collect();
        println!("{name} ({} samples), µs:", s.len());
        describe(
            "stamp − instant",
            &s.iter().map(|s| s.stamp - s.instant).collect::<Vec<_>>(),
        );
        describe(
            "receipt − instant",
            &s.iter().map(|s| s.receipt - s.instant).collect::<Vec<_>>(),
        );
        describe(
            "written − instant",
            &s.iter().map(|s| s.frame.written_us).collect::<Vec<_>>(),
        );
        let carried: Vec<&Stamped> = s.iter().filter(|s| s.frame.ahead_us > 2_000.0).collect();
        let err: Vec<f64> = s
            .iter()
            .filter_map(|s| Some(s.frame.omega? - s.real?))
            .collect();
        let (sd, _) = spread(&err);
        let worst = err.iter().fold(0.0f64, |m, e| m.max(e.abs()));
        println!(
            "  truth carried past 2 ms: {} of {} frames; the sampled truth's error sd {sd:.2e}, worst {worst:.2e} rad/s",
            carried.len(),
            s.len()
        );
        let w: Vec<HashMap<String, f64>> = windows
            .iter()
            .filter(|w| w.get("rate_rad_s").is_some_and(|r| is(*r)))
            .cloned()
            .collect();
        windows_report(name, &w, &stamped);
    }
}
