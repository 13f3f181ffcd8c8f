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
//! estimation window, in units of the gyro's own `u` (`u_gyro` of `estimates.csv`): the part
//! of the gyro's window rate the stamps account for (the true rate at the instants of the
//! samples the window holds, by stamp, less the true window mean), the part the carried truth
//! accounts for, and the gyro's whole error, with the windows beyond 3 u.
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

/// Per window of one phase (its rows of `estimates.csv` joined with `truth.csv`), the gyro's
/// window rate without its noise, as the estimator takes it (the samples' least-squares line
/// in time at the window's centre) from the physics' rate at the samples' instants: the
/// stamps' part (the line through the samples the window holds by stamp, at their stamps,
/// less the same by their true instants), the sampling's (the latter less the true window
/// mean: what a line through point samples misses of the rate's course), the carried truth's
/// (the same line through the IMU's sampled truth less the physics'), and the gyro's whole
/// error, each over the window's `u_gyro`: RMS and the windows beyond 3.
fn windows_report(name: &str, windows: &[HashMap<String, f64>], samples: &[Stamped]) {
    let (mut zs, mut zc, mut zg, mut zi) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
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
        // The gyro's window rate without its noise, as the estimator takes it: the samples'
        // least-squares line in time at the window's centre.
        let centre = 0.5 * (t0 + t1);
        let at_centre = |t: &dyn Fn(&Stamped) -> f64, v: &dyn Fn(&Stamped) -> Option<f64>| {
            let p: Vec<(f64, f64)> = near
                .iter()
                .filter(|s| (t0..t1).contains(&t(s)))
                .filter_map(|s| Some((t(s), v(s)?)))
                .collect();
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
            Some(my + sxy / sxx * (centre - mx))
        };
        let (Some(st), Some(it)) = (
            at_centre(&|s| s.stamp, &|s| s.real),
            at_centre(&|s| s.instant, &|s| s.real),
        ) else {
            continue;
        };
        let carried = at_centre(&|s| s.stamp, &|s| Some(s.frame.omega? - s.real?)).unwrap_or(0.0);
        zs.push((st - it) / u);
        zi.push((it - truth) / u);
        zc.push(carried / u);
        zg.push((g - truth) / u);
    }
    let rms = |z: &[f64]| (z.iter().map(|v| v * v).sum::<f64>() / z.len().max(1) as f64).sqrt();
    let over = |z: &[f64]| z.iter().filter(|v| v.abs() > 3.0).count();
    println!(
        "  windows {name}: n {}; over u_gyro, RMS / windows beyond 3: stamps {:.2}/{}  sampling {:.2}/{}  carried truth {:.2}/{}  gyro error {:.2}/{}",
        zg.len(),
        rms(&zs),
        over(&zs),
        rms(&zi),
        over(&zi),
        rms(&zc),
        over(&zc),
        rms(&zg),
        over(&zg)
    );
}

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
