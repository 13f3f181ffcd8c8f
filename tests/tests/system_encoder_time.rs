//! Issue 14's measurement of the encoder's time stamps, live on the virtual bench: each
//! encoder TPDO's SYNC stamp against the instant the node latched its angle.
//!
//! The service runs on the virtual bench (slcan over a pty, as `ratebench run --virtual`),
//! recording, at 1, 10 and 100 °/s. Two things are captured beside the recording:
//! - the node's latch instants, from the devices' trace (`ratebench_devices::latch`: the
//!   instant, the true angle, the reading latched and the position value its TPDO carries);
//! - the service's epoch, exactly: the virtual truth is asked at `epoch + t` for the bounds
//!   `t` of every window in `truth.csv`, so the instant asked less the bound is the epoch.
//!
//! The recorded CAN log is then stamped again by the service's own [`SyncClock`] (the SYNCs
//! sent and the encoder's TPDOs received, in their recorded order, the windows cut before
//! each from `estimates.csv`, as replay does) for several round-trip margins, and for each
//! the test prints, per rate: the fraction rejected, the fraction on a wrong SYNC (the latch
//! came after another SYNC's hand-over than the one stamped; in a burst of SYNCs closer
//! together than the latch's delay, which a stalled control loop sends, a right one counts as
//! wrong too), the latch − stamp delay's percentiles, its
//! per-sample jitter (standard deviation, and robust, of successive differences over √2),
//! the round trip's excess over the least, and the angle error at the stamp over the rate.
//!
//! Ignored: ~1 min in real time; run it with
//! `cargo test -p ratebench-system-tests --test system_encoder_time -- --ignored --nocapture`.

use std::collections::HashMap;
use std::path::Path;
use std::time::{Duration, Instant};

use ratebench_devices::CanBusChoice;
use ratebench_service::samples::{CanStamp, Stamp, SyncClock, SyncStamping, cut_before};
use ratebench_system_tests::{
    DEG_PER_S, LatchEvent, TEST_TIMEOUTS, TracedRun, collect_latches, epoch_from, exclusive,
    load_average, merge, percentile, read_can_log, spread, write_bench_files,
};

/// One latch of the encoder, as traced.
#[derive(Debug, Clone, Copy)]
struct Latch {
    at: Instant,
    theta: Option<f64>,
    omega: Option<f64>,
    angle: Option<f64>,
    position: u32,
}

impl Latch {
    /// The encoder's latch of a traced event (`None` for another node's: it has no position).
    fn of(e: &LatchEvent) -> Option<Latch> {
        Some(Latch {
            at: e.at?,
            theta: e.float("theta"),
            omega: e.float("omega"),
            angle: e.float("angle"),
            position: e.int("position")? as u32,
        })
    }
}

/// Pearson correlation.
fn correlation(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len() as f64;
    let (ma, mb) = (a.iter().sum::<f64>() / n, b.iter().sum::<f64>() / n);
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (x, y) in a.iter().zip(b) {
        sab += (x - ma) * (y - mb);
        saa += (x - ma).powi(2);
        sbb += (y - mb).powi(2);
    }
    sab / (saa * sbb).sqrt()
}

/// Reads a CSV's two first columns (seconds) as µs.
fn bounds_us(path: &Path) -> Vec<(u64, u64)> {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    text.lines()
        .skip(1)
        .filter_map(|l| {
            let mut f = l.split(',');
            let a: f64 = f.next()?.parse().ok()?;
            let b: f64 = f.next()?.parse().ok()?;
            Some(((a * 1e6).round() as u64, (b * 1e6).round() as u64))
        })
        .collect()
}

/// The excess's bins, µs: `[lower, upper)`.
const EXCESS_BINS: [(f64, f64); 5] = [
    (0.0, 50.0),
    (50.0, 150.0),
    (150.0, 400.0),
    (400.0, 1000.0),
    (1000.0, f64::INFINITY),
];

/// RMS and the fraction within ±1.96 of `z`.
fn rms_cov(z: &[f64]) -> (f64, f64) {
    let n = z.len().max(1) as f64;
    let rms = (z.iter().map(|v| v * v).sum::<f64>() / n).sqrt();
    let cov = z.iter().filter(|v| v.abs() <= 1.96).count() as f64 / n;
    (rms, cov)
}

/// What a rate over two or three successive angles sees of the learned law (the service's
/// windows are 10 ms, 2-3 encoder TPDOs at 250 Hz): the lag-1 correlation of the stamps'
/// normalised errors `z` under it, and the RMS and coverage of each successive difference
/// of errors against its own `√(u_i² + u_{i−1}²)`. With errors independent from one TPDO to
/// the next both are what `z` alone gives; correlated errors (a delay that drifts) make the
/// differences smaller than the law says, and a rate over them over-cautious.
fn successive_honesty(rows: &[Row], mean: f64) {
    let err = |r: &Row| r.delay - r.shift_learned - mean;
    let z: Vec<f64> = rows.iter().map(|r| err(r) / r.u_learned).collect();
    let (a, b) = (&z[..z.len() - 1], &z[1..]);
    let d: Vec<f64> = rows
        .windows(2)
        .map(|w| (err(&w[1]) - err(&w[0])) / w[0].u_learned.hypot(w[1].u_learned))
        .collect();
    let (rms_d, cov_d) = rms_cov(&d);
    let (rms_z, cov_z) = rms_cov(&z);
    println!(
        "  learned, successive: corr(z_i, z_i-1) {:.2}; RMS/cov of z {rms_z:.2}/{cov_z:.3}, of the differences {rms_d:.2}/{cov_d:.3}",
        correlation(a, b)
    );
}

/// One SYNC-stamped encoder TPDO, µs: its latch − stamp, its round trip's excess over the
/// floor, the fixed model's shift of its stamp and u without `time_jitter_s`
/// ([`SyncClock::round_trip_time`]), and the learned law's shift and whole u
/// ([`SyncClock::encoder_time`], `encoder_time_u = "learned"`).
#[derive(Debug, Clone, Copy)]
struct Row {
    delay: f64,
    excess: f64,
    shift: f64,
    u: f64,
    shift_learned: f64,
    u_learned: f64,
    /// Its receipt less its latch: the TPDO's way back.
    back: f64,
    /// Whether the node latched it after the SYNC it was stamped with (not a period off).
    own_sync: bool,
}

/// The time jitter of the bench's encoder (`time_jitter_s`), µs.
const TJ: f64 = 120.0;
/// The least `time_jitter_s` tried with the service's round-trip model, µs (the part of the
/// latch's delay the excess does not explain, fitted at load 2.7: 35-50 µs).
const TJ_ROUND_TRIP: f64 = 45.0;

/// The stamps' normalised errors under candidate models of their uncertainty, all the TPDOs
/// and binned by excess: `z = (delay − shift − mean)/sqrt(tj² + u²)` with
/// - `fixed`: no shift, tj = 120 µs (the bench's `time_jitter_s`), u = 0, as before;
/// - `service`, `service80`, `service120`: the fixed round-trip model's shift and u
///   ([`SyncClock::round_trip_time`]), tj = 45, 80 and 120 µs;
/// - `learned`: the learned law's shift and whole u (tj in it);
/// - `uniform`: no shift, u = excess/√3 (uniform over `[0, excess]`, about the stamp),
///   tj = 120 µs;
/// - `k·e`: no shift, tj = 120 µs, u = k × excess for k = 0.3, 1;
/// - `half`: the stamp moved by excess/2, u = excess/√12, tj = 120 µs;
/// - `fit`, `fit+shift`: tj and k (and the shift, on a grid of 0.1) fitted by maximum
///   likelihood (normal);
///
/// and the least-squares line delay = a + b · excess.
fn honesty_by_excess(margin: &str, level: f64, rows: &[Row]) {
    if rows.len() < 20 {
        return;
    }
    let n = rows.len() as f64;
    let mean_of = |f: &dyn Fn(&Row) -> f64| rows.iter().map(f).sum::<f64>() / n;
    let mean = mean_of(&|r| r.delay);
    let mean_half = mean_of(&|r| r.delay - r.excess / 2.0);
    let mean_service = mean_of(&|r| r.delay - r.shift);
    let mean_learned = mean_of(&|r| r.delay - r.shift_learned);
    let me = mean_of(&|r| r.excess);
    let (mut sxy, mut sxx) = (0.0, 0.0);
    for r in rows {
        sxy += (r.excess - me) * (r.delay - mean);
        sxx += (r.excess - me).powi(2);
    }
    let b = if sxx > 0.0 { sxy / sxx } else { f64::NAN };
    let a = mean - b * me;
    let quiet: Vec<f64> = rows
        .iter()
        .filter(|r| r.excess < 50.0)
        .map(|r| r.delay)
        .collect();
    let (tj_quiet, tj_quiet_robust) = spread(&quiet);
    let (sd_all, robust_all) = spread(&rows.iter().map(|r| r.delay).collect::<Vec<_>>());
    println!(
        "  honesty {margin:>4} {level:>5}: n {} delay = {a:.0} + {b:.3}·excess µs; sd {sd_all:.0} (robust {robust_all:.0}); excess<50 µs: n {} sd {tj_quiet:.0} (robust {tj_quiet_robust:.0}) µs",
        rows.len(),
        quiet.len()
    );
    // The model fitted by maximum likelihood (normal), on a grid: the stamp moved by
    // `shift` × excess, the error's mean m, u² = tj² + (k·excess)².
    let fit = |shifts: &[f64]| {
        let mut best = (f64::INFINITY, 0.0, 0.0, 0.0, 0.0);
        for &sh in shifts {
            let m = mean_of(&|r| r.delay - sh * r.excess);
            for tj in (1..=40).map(|i| 5.0 * i as f64) {
                for k in (0..=50).map(|i| 0.02 * i as f64) {
                    let nll: f64 = rows
                        .iter()
                        .map(|r| {
                            let v = tj * tj + (k * r.excess).powi(2);
                            v.ln() + (r.delay - sh * r.excess - m).powi(2) / v
                        })
                        .sum();
                    if nll < best.0 {
                        best = (nll, sh, m, tj, k);
                    }
                }
            }
        }
        best
    };
    let (_, _, m_fit, tj_fit, k_fit) = fit(&[0.0]);
    let (_, sh_fit2, m_fit2, tj_fit2, k_fit2) = fit(&[0.0, 0.1, 0.2, 0.3, 0.4, 0.5]);
    println!(
        "  fitted: tj {tj_fit:.0} µs, k {k_fit:.2}; with a shift: shift {sh_fit2:.1}·excess, tj {tj_fit2:.0} µs, k {k_fit2:.2}"
    );
    type Model<'a> = (&'a str, Box<dyn Fn(&Row) -> f64 + 'a>);
    let z = |r: &Row, shift: f64, m: f64, tj: f64, u: f64| {
        (r.delay - shift - m) / (tj * tj + u * u).sqrt()
    };
    let models: Vec<Model> = vec![
        ("fixed", Box::new(move |r| z(r, 0.0, mean, TJ, 0.0))),
        (
            "service",
            Box::new(move |r| z(r, r.shift, mean_service, TJ_ROUND_TRIP, r.u)),
        ),
        (
            "service80",
            Box::new(move |r| z(r, r.shift, mean_service, 80.0, r.u)),
        ),
        (
            "service120",
            Box::new(move |r| z(r, r.shift, mean_service, TJ, r.u)),
        ),
        (
            "learned",
            Box::new(move |r| z(r, r.shift_learned, mean_learned, 0.0, r.u_learned)),
        ),
        (
            "uniform",
            Box::new(move |r| z(r, 0.0, mean, TJ, r.excess / 3f64.sqrt())),
        ),
        (
            "0.3·e",
            Box::new(move |r| z(r, 0.0, mean, TJ, 0.3 * r.excess)),
        ),
        ("1.0·e", Box::new(move |r| z(r, 0.0, mean, TJ, r.excess))),
        (
            "half",
            Box::new(move |r| z(r, r.excess / 2.0, mean_half, TJ, r.excess / 12f64.sqrt())),
        ),
        (
            "fit",
            Box::new(move |r| z(r, 0.0, m_fit, tj_fit, k_fit * r.excess)),
        ),
        (
            "fit+shift",
            Box::new(move |r| z(r, sh_fit2 * r.excess, m_fit2, tj_fit2, k_fit2 * r.excess)),
        ),
    ];
    split_by_excess(rows);
    successive_honesty(rows, mean_learned);
    let mut line = format!("  {:>22}", "RMS(z)/cov: all");
    for (lo, hi) in EXCESS_BINS {
        line.push_str(&format!(" | e {lo:.0}-{hi:.0}"));
    }
    println!("{line}");
    let counts: Vec<usize> = EXCESS_BINS
        .iter()
        .map(|(lo, hi)| {
            rows.iter()
                .filter(|r| r.excess >= *lo && r.excess < *hi)
                .count()
        })
        .collect();
    println!("  {:>22} {counts:?}", "n per bin");
    for (name, z) in &models {
        let all: Vec<f64> = rows.iter().map(z).collect();
        let (r, c) = rms_cov(&all);
        let mut line = format!("  {name:>10} {r:>5.2}/{c:.3}");
        for (lo, hi) in EXCESS_BINS {
            let zs: Vec<f64> = rows
                .iter()
                .filter(|r| r.excess >= lo && r.excess < hi)
                .map(z)
                .collect();
            if zs.len() < 10 {
                line.push_str(" |     -    ");
            } else {
                let (r, c) = rms_cov(&zs);
                line.push_str(&format!(" | {r:>5.2}/{c:.3}"));
            }
        }
        println!("{line}");
    }
}

/// Where each bin's excess went, µs: the round trip is the SYNC's way out (stamp to latch: the
/// node latches at the SYNC's bus instant, so this is the service's stamp against when the
/// SYNC really reached the bus) and the TPDO's way back (latch to receipt). Per bin of excess:
/// the mean and sd of each way over its least-excess bin's median, the share of the excess
/// on the way out (least squares over the bin), the fraction whose way out holds more than
/// half the excess, and the learned law's RMS(z) about the shifted stamp (the mean over all).
fn split_by_excess(rows: &[Row]) {
    let med = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        percentile(v, 50.0)
    };
    let base: Vec<&Row> = rows.iter().filter(|r| r.excess < 50.0).collect();
    if base.len() < 10 {
        return;
    }
    let out0 = med(&mut base.iter().map(|r| r.delay).collect());
    let back0 = med(&mut base.iter().map(|r| r.back).collect());
    let n = rows.len() as f64;
    let mean_l = rows.iter().map(|r| r.delay - r.shift_learned).sum::<f64>() / n;
    println!(
        "  split   bin_us     n   excess  out mean/sd  back mean/sd  out_share  out>e/2  learned z rms/cov  u_learned"
    );
    for (lo, hi) in EXCESS_BINS {
        let b: Vec<&Row> = rows
            .iter()
            .filter(|r| r.excess >= lo && r.excess < hi)
            .collect();
        if b.len() < 10 {
            continue;
        }
        let out: Vec<f64> = b.iter().map(|r| r.delay - out0).collect();
        let back: Vec<f64> = b.iter().map(|r| r.back - back0).collect();
        let ex: Vec<f64> = b.iter().map(|r| r.excess).collect();
        let m = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
        let (so, _) = spread(&out);
        let (sb, _) = spread(&back);
        let share = out.iter().zip(&ex).map(|(o, e)| o * e).sum::<f64>()
            / ex.iter().map(|e| e * e).sum::<f64>();
        let half =
            out.iter().zip(&ex).filter(|(o, e)| **o > **e / 2.0).count() as f64 / b.len() as f64;
        let z: Vec<f64> = b
            .iter()
            .map(|r| (r.delay - r.shift_learned - mean_l) / r.u_learned)
            .collect();
        let (zr, zc) = rms_cov(&z);
        let u = m(&b.iter().map(|r| r.u_learned).collect::<Vec<_>>());
        println!(
            "  split {lo:>4.0}-{hi:<5.0} {:>5} {:>7.0}  {:>5.0}/{so:<5.0}  {:>6.0}/{sb:<5.0}  {share:>9.2}  {half:>7.3}  {zr:>9.2}/{zc:.3}  {u:>9.0}",
            b.len(),
            m(&ex),
            m(&out),
            m(&back),
        );
    }
}

/// One encoder TPDO of the recording, with its latch.
#[derive(Debug, Clone, Copy)]
struct Tpdo {
    /// Receipt, µs since the epoch.
    rx_us: u64,
    /// The position value it carries.
    position: u32,
    /// Its latch (by the position value, the latest before the receipt).
    latch: Option<Latch>,
}

/// A TPDO's stamp, the TPDO, and the learned law's shift (µs) and u (s) for it.
type Decided = (Stamp, Tpdo, Option<(u64, f64)>);

/// Writes, for the analysis of the learned law off line, one CSV row per SYNC-stamped encoder
/// TPDO matched to its latch (µs, rad, rad/s): its SYNC stamp, excess, receipt, the angle its
/// TPDO carries, its latch − stamp delay, the true angle and rate at the latch, whether it was
/// latched on the SYNC it was stamped with, and the learned law's shift and u (µs).
fn dump_tpdos(
    path: &Path,
    decided: &[Decided],
    sent: &[u64],
    us: &dyn Fn(Instant) -> i64,
    upr: u32,
) {
    let mut out = String::from(
        "sync_us,excess_us,rx_us,angle_rad,delay_us,theta_rad,omega_rad_s,own_sync,shift_us,u_us\n",
    );
    for (s, t, learned) in decided {
        let (Stamp::Sync { t_us, excess_us }, Some(l), Some((shift, u))) = (s, t.latch, learned)
        else {
            continue;
        };
        let l_us = us(l.at);
        let k = sent.partition_point(|s| (*s as i64) <= l_us);
        let own = k.checked_sub(1).map(|i| sent[i]) == Some(*t_us);
        let angle = ratebench_canopen::cia406::position_to_angle(i64::from(t.position), upr);
        out.push_str(&format!(
            "{t_us},{excess_us},{},{angle:.12e},{},{:.12e},{:.12e},{},{shift},{:.3}\n",
            t.rx_us,
            l_us - *t_us as i64,
            l.theta.unwrap_or(f64::NAN),
            l.omega.unwrap_or(f64::NAN),
            u8::from(own),
            u * 1e6,
        ));
    }
    std::fs::write(path, out).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    println!("dumped the TPDOs to {}", path.display());
}

#[ignore = "a measurement (~1 min in real time): run with --ignored --nocapture"]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn encoder_stamps_against_the_latch_instants() {
    let latches = collect_latches(Latch::of);
    let _x = exclusive().await;
    let files = tempfile::tempdir().expect("temp dir");
    let path = write_bench_files(files.path(), 63).expect("bench files");
    let mut service: toml::Table = ratebench_virtual::DEFAULT_SERVICE.parse().unwrap();
    merge(&mut service, &TEST_TIMEOUTS.parse().unwrap());
    // The encoder's own time uncertainty: the virtual bench's ("learned"), or the one
    // RATEBENCH_ENCODER_TIME_U names, through the virtual bench's pass-through (checked below).
    let mode = std::env::var("RATEBENCH_ENCODER_TIME_U").unwrap_or_else(|_| "learned".into());
    merge(
        &mut service,
        &format!("[can]\nencoder_time_u = \"{mode}\"\n")
            .parse()
            .unwrap(),
    );
    if let Ok(m) = std::env::var("RATEBENCH_ROUND_TRIP_MARGIN_S") {
        let over = format!("[can]\nround_trip_margin_s = {m}\n");
        merge(&mut service, &over.parse().unwrap());
    }
    let v = ratebench_virtual::start_virtual(&path, Some(service), CanBusChoice::FromConfig)
        .await
        .expect("the virtual bench");
    let settings = v.settings;
    let can = settings.service.can.clone().expect("a CAN link");
    let enc_cob = 0x180 + u16::from(can.encoder.as_ref().expect("an encoder").node.get());
    // The virtual bench passes its encoder's time uncertainty through to the service.
    assert_eq!(can.encoder_time_u.name(), mode);
    let prior = ratebench_service::links::latch_prior(&settings).expect("the learned law's prior");
    let upr = can
        .encoder
        .as_ref()
        .expect("an encoder")
        .units_per_revolution;
    let rec_dir = tempfile::tempdir().expect("temp dir");
    let rec = rec_dir.path().join("rec");
    let record = ratebench_service::RecordOptions {
        dir: rec.clone(),
        config_text: v.config_text.clone(),
        config_path: v.config_path.clone(),
    };
    let lag_us = settings.window_lag_us();
    let run = TracedRun::start(settings, v.links, record).await;
    const LEVELS: [f64; 3] = [1.0, 10.0, 100.0];
    const HOLD_S: f64 = 15.0;
    let segments: Vec<String> = LEVELS
        .iter()
        .map(|r| format!(r#"{{"kind":"ramp","rate":{r},"accel":{r},"duration":{HOLD_S}}}"#))
        .collect();
    let profile = format!(
        r#"{{"unit":"deg","segment":[{},{{"kind":"ramp","rate":0,"accel":100}}]}}"#,
        segments.join(",")
    );
    run.post_profile(&profile).await;
    tokio::time::sleep(Duration::from_secs_f64(HOLD_S * LEVELS.len() as f64 + 3.0)).await;
    let asked = run.asked.clone();
    let report = run.stop().await;
    v.bench.shutdown().await;
    assert_eq!(report.quick_stops, 0, "a quick stop");
    if std::env::var_os("RATEBENCH_ENCODER_TIME_KEEP").is_some() {
        println!("the recording: {}", rec_dir.keep().join("rec").display());
    }

    let meta = std::fs::read_to_string(rec.join("meta.toml")).expect("meta.toml");
    assert!(
        meta.contains(&format!("encoder_time_u = \"{mode}\"")),
        "the recording says the u was on: {meta}"
    );
    // The epoch, the latches, the recorded frames.
    let windows = bounds_us(&rec.join("truth.csv"));
    let epoch = epoch_from(&asked.lock().unwrap(), &windows);
    let ends: Vec<u64> = bounds_us(&rec.join("estimates.csv"))
        .iter()
        .map(|w| w.1)
        .collect();
    let us = |at: Instant| at.saturating_duration_since(epoch).as_micros() as i64;
    let latches = latches.lock().unwrap().clone();
    println!(
        "{} latches traced, {} windows; load {}",
        latches.len(),
        windows.len(),
        load_average()
    );
    let log = read_can_log(&rec.join(format!("can-{}.log", can.name))).expect("CAN log");
    // Latches by position value, to find each TPDO's.
    let mut by_position: HashMap<u32, Vec<Latch>> = HashMap::new();
    for l in &latches {
        by_position.entry(l.position).or_default().push(*l);
    }
    // Margins, µs (None: no check).
    let margins: [Option<u64>; 4] = [None, Some(2000), Some(1000), Some(500)];
    println!(
        "margin_us rate  n_tpdo  rejected  wrong_sync  delay_us p1/p50/p99/p99.9  sd(delay)  jitter sd/robust_us  corr(delay,rtt)  excess_us p50/p99  angle_err/ω sd/robust_us"
    );
    for margin in margins {
        let mut clock = SyncClock::new(SyncStamping {
            mode: CanStamp::Sync,
            counter_overflow: can.sync_counter,
            tpdos: can.tpdo_sync.clone(),
            period_us: (1e6 / can.sync_rate_hz).round() as u64,
            latency_us: (can.latency_s * 1e6).round() as u64,
            round_trip_margin_us: margin,
            tpdo_margins_us: Vec::new(),
            time_u_cob_id: Some(enc_cob),
            // The fixed model without `time_jitter_s` (the models below add their own), and the
            // learned law fed from the recorded angles in stamp order, as replay does.
            time_jitter_s: 0.0,
            learn: Some(prior),
        });
        let mut sent: Vec<u64> = Vec::new();
        // Per rate: (stamp, tpdo, the learned law's shift and u).
        let mut decided: Vec<Decided> = Vec::new();
        for f in &log {
            let id = ratebench_canopen::standard_data_id(&f.frame);
            if f.sent {
                if id == Some(ratebench_canopen::sync::SYNC_COB_ID) {
                    clock.replayed(f.t_us, embedded_can::Frame::data(&f.frame).first().copied());
                    sent.push(f.t_us);
                }
                continue;
            }
            if id != Some(enc_cob) {
                continue;
            }
            let data = embedded_can::Frame::data(&f.frame);
            if data.len() < 4 {
                continue;
            }
            let position = u32::from_le_bytes([data[0], data[1], data[2], data[3]]);
            let cut = cut_before(&ends, lag_us, f.t_us);
            let stamp = clock.stamp(enc_cob, f.t_us, cut);
            let learned = match stamp {
                Stamp::Sync { t_us, excess_us } => clock.encoder_time(
                    enc_cob,
                    t_us,
                    excess_us,
                    Some(ratebench_canopen::cia406::position_to_angle(
                        i64::from(position),
                        upr,
                    )),
                ),
                _ => None,
            };
            let latch = by_position.get(&position).and_then(|ls| {
                ls.iter()
                    .filter(|l| us(l.at) <= f.t_us as i64 + 50)
                    .max_by_key(|l| l.at)
                    .copied()
            });
            decided.push((
                stamp,
                Tpdo {
                    rx_us: f.t_us,
                    position,
                    latch,
                },
                learned,
            ));
        }
        if margin == Some(1000)
            && let Some(path) = std::env::var_os("RATEBENCH_ENCODER_TIME_DUMP")
        {
            dump_tpdos(Path::new(&path), &decided, &sent, &us, upr);
        }
        if let Some((law, counts)) = clock.time_law() {
            println!(
                "{margin:?}: learned a {:.3} ± {:.3}, s {:.1} µs, k {:.3}; blocks {counts:?}",
                law.a,
                law.a_var.sqrt(),
                law.s_us,
                law.k
            );
            let bins = ratebench_service::samples::latch::bin_names();
            let per_bin: Vec<String> = (0..bins.len())
                .map(|i| {
                    format!(
                        "{} {:.2} ({:.0})",
                        bins[i], law.scale[i], law.bin_samples[i]
                    )
                })
                .collect();
            println!("  scales (samples): {}", per_bin.join(", "));
        }
        if margin.is_none() {
            let matched = decided.iter().filter(|(_, t, _)| t.latch.is_some()).count();
            println!(
                "{} encoder TPDOs, {matched} matched to a latch",
                decided.len()
            );
        }
        for level in LEVELS {
            let want = level * DEG_PER_S;
            let at_level: Vec<&Decided> = decided
                .iter()
                .filter(|(_, t, _)| {
                    t.latch
                        .and_then(|l| l.omega)
                        .is_some_and(|w| (w - want).abs() < 0.1 * want)
                })
                .collect();
            let n = at_level.len();
            if n < 100 {
                println!("{margin:?} {level}: {n} TPDOs (too few)");
                continue;
            }
            let rejected = at_level
                .iter()
                .filter(|(s, _, _)| matches!(s, Stamp::SlowRoundTrip { .. }))
                .count();
            let (mut delay, mut rtt, mut err, mut wrong) = (Vec::new(), Vec::new(), Vec::new(), 0);
            let mut least = u64::MAX;
            let mut by_excess: Vec<Row> = Vec::new();
            // The least round trip of the TPDOs on their own SYNC, and of those on a wrong one.
            let (mut least_right, mut least_wrong) = (u64::MAX, u64::MAX);
            for (s, t, learned) in &at_level {
                let Stamp::Sync {
                    t_us: st,
                    excess_us,
                } = s
                else {
                    continue;
                };
                let l = t.latch.unwrap();
                let l_us = us(l.at);
                // The SYNC the node latched on: the last one sent before its latch.
                let k = sent.partition_point(|s| (*s as i64) <= l_us);
                let latched_on = k.checked_sub(1).map(|i| sent[i]);
                let r = t.rx_us - st;
                if latched_on == Some(*st) {
                    least_right = least_right.min(r);
                } else {
                    least_wrong = least_wrong.min(r);
                }
                if latched_on != Some(*st) {
                    wrong += 1;
                    if margin == Some(1000) && wrong <= 12 {
                        let around: Vec<i64> = sent[k.saturating_sub(3)..(k + 3).min(sent.len())]
                            .iter()
                            .map(|s| *s as i64 - *st as i64)
                            .collect();
                        println!(
                            "  wrong SYNC: stamp {st}, latch {:+}, rx {:+}, SYNCs around {around:?}",
                            l_us - *st as i64,
                            t.rx_us as i64 - *st as i64
                        );
                    }
                }
                delay.push((l_us - *st as i64) as f64);
                let (shift_us, u_s) = clock
                    .round_trip_time(enc_cob, *excess_us)
                    .expect("the encoder's round-trip time");
                let (shift_l, u_l) = learned.expect("the learned law's time");
                by_excess.push(Row {
                    delay: (l_us - *st as i64) as f64,
                    excess: *excess_us as f64,
                    shift: shift_us as f64,
                    u: u_s * 1e6,
                    shift_learned: shift_l as f64,
                    u_learned: u_l * 1e6,
                    back: (t.rx_us as i64 - l_us) as f64,
                    own_sync: latched_on == Some(*st),
                });
                least = least.min(r);
                rtt.push(r as f64);
                // The reading's error at the stamp, as time: its error at the latch over the
                // rate, plus the latch's delay after the stamp.
                if let (Some(a), Some(th), Some(w)) = (l.angle, l.theta, l.omega) {
                    err.push((a - th) / w * 1e6 + (l_us - *st as i64) as f64);
                }
                let _ = t.position;
            }
            let kept = delay.len().max(1);
            let mut sorted = delay.clone();
            sorted.sort_by(f64::total_cmp);
            let diffs: Vec<f64> = delay
                .windows(2)
                .map(|w| (w[1] - w[0]) / std::f64::consts::SQRT_2)
                .collect();
            let (jsd, jrob) = spread(&diffs);
            let (dsd, _) = spread(&delay);
            let mut excess: Vec<f64> = rtt.iter().map(|r| r - least as f64).collect();
            excess.sort_by(f64::total_cmp);
            let (esd, erob) = spread(&err);
            println!(
                "{:>9} {level:>5} {n:>7}  {:>8.4}  {:>10.4}  {:.0}/{:.0}/{:.0}/{:.0}  {dsd:>9.0}  {jsd:.0}/{jrob:.0}  {:>15.2}  {:.0}/{:.0}  {esd:.0}/{erob:.0}",
                margin.map_or("off".to_string(), |m| m.to_string()),
                rejected as f64 / n as f64,
                wrong as f64 / kept as f64,
                percentile(&sorted, 1.0),
                percentile(&sorted, 50.0),
                percentile(&sorted, 99.0),
                percentile(&sorted, 99.9),
                correlation(&delay, &rtt),
                percentile(&excess, 50.0),
                percentile(&excess, 99.0),
            );
            let name = margin.map_or("off".to_string(), |m| m.to_string());
            honesty_by_excess(&name, level, &by_excess);
            if by_excess.iter().any(|r| !r.own_sync) {
                // The TPDOs on a wrong SYNC are a period or more off whatever their excess: the
                // same without them, to tell the two apart.
                let own: Vec<Row> = by_excess.iter().filter(|r| r.own_sync).copied().collect();
                honesty_by_excess(&format!("{name}, own SYNC only"), level, &own);
            }
            println!(
                "{:>9} {level:>5} least round trip {least} µs: on their own SYNC {least_right} µs, \
                 on a wrong one {}",
                "",
                if least_wrong == u64::MAX {
                    "none".to_string()
                } else {
                    format!("{least_wrong} µs")
                }
            );
        }
    }
}
