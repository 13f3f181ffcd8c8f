//! Tests of [`crate::run`] against the fake bench of [`crate::testbench`]: on tokio's paused
//! clock where only the loop matters, in real time where HTTP is involved.

use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use prometheus::Registry;
use ratebench_core::profile::Profile;
use ratebench_core::{Channel, SampleRow};
use ratebench_estimator::{RateEstimator, Rejections, WindowEstimate};
use sha2::Digest as _;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::sync::oneshot;
use tokio::task::JoinHandle;
use tokio::time::{Instant, sleep};

use crate::config::Settings;
use crate::testbench::{Bench, settings};
use crate::{RecordOptions, RunOptions, RunReport, ServiceError, run};

struct Running {
    join: JoinHandle<Result<RunReport, ServiceError>>,
    stop: oneshot::Sender<()>,
    registry: Registry,
    addr: std::net::SocketAddr,
}

async fn start_with(
    settings: Settings,
    bench: &Bench,
    bind: &str,
    record: Option<RecordOptions>,
) -> Running {
    start_with_estimator(settings, bench, bind, record, bench.estimator()).await
}

async fn start_with_estimator(
    settings: Settings,
    bench: &Bench,
    bind: &str,
    record: Option<RecordOptions>,
    est: Box<dyn RateEstimator>,
) -> Running {
    let registry = Registry::new();
    let listener = tokio::net::TcpListener::bind(bind).await.unwrap();
    let addr = listener.local_addr().unwrap();
    let (stop, rx) = oneshot::channel::<()>();
    let links = bench.links(&settings);
    let r = registry.clone();
    let join = tokio::spawn(async move {
        run(
            settings,
            links,
            est,
            r,
            RunOptions {
                listener: Some(listener),
                record,
            },
            async move {
                let _ = rx.await;
            },
        )
        .await
    });
    Running {
        join,
        stop,
        registry,
        addr,
    }
}

async fn start(profile: Profile, bench: &Bench) -> Running {
    start_on(profile, bench, &[]).await
}

/// For tests in real time, where a loaded machine may delay a task by tens of ms.
const RELAXED: [(&str, &str); 3] = [
    ("estimate_timeout_s = 0.02", "estimate_timeout_s = 0.5"),
    ("window_s = 0.01", "window_s = 0.1"),
    (
        "heartbeat_timeout_s = 0.2",
        "heartbeat_timeout_s = 1.0\n[service.channel_timeout_s]\ngyro = 0.5\nencoder = 0.5",
    ),
];

async fn start_on(profile: Profile, bench: &Bench, replace: &[(&str, &str)]) -> Running {
    let mut s = settings(replace);
    s.profile = profile;
    start_with(s, bench, "127.0.0.1:0", None).await
}

/// The test bench's settings with `profile`.
fn settings_with(profile: Profile) -> Settings {
    let mut s = settings(&[]);
    s.profile = profile;
    s
}

/// The bench started, and the service on it holding `rate` rad/s.
async fn running(rate: f64) -> (Bench, Running) {
    let bench = Bench::new();
    bench.start();
    let svc = start(Profile::constant(rate), &bench).await;
    (bench, svc)
}

/// As [`running`], with the controlwords and drive statuswords seen on the bus from before
/// the service started.
async fn watched(rate: f64) -> (Bench, Words, Running) {
    let bench = Bench::new();
    bench.start();
    let words = bench.watch();
    let svc = start(Profile::constant(rate), &bench).await;
    (bench, words, svc)
}

/// The service on `bench` holding 0.3 rad/s, recording to `dir` (with the bench's
/// configuration text); its settings.
async fn start_recording(bench: &Bench, dir: &std::path::Path) -> (Settings, Running) {
    let s = settings_with(Profile::constant(0.3));
    let record = RecordOptions {
        dir: dir.to_path_buf(),
        config_text: crate::testbench::BENCH.to_string(),
        config_path: "test.toml".into(),
    };
    let svc = start_with(s.clone(), bench, "127.0.0.1:0", Some(record)).await;
    (s, svc)
}

/// Replays the recording in `dir` with the bench's estimator: more than 1000 windows, none
/// differing, and the replayed CSV the recorded one, byte for byte. The replay's report.
fn assert_replays_bit_for_bit(
    dir: &std::path::Path,
    s: &Settings,
    bench: &Bench,
) -> crate::record::ReplayReport {
    let mut out = Vec::new();
    let r = crate::record::replay(dir, s, bench.estimator(), &mut out).unwrap();
    assert!(r.windows > 1000, "{r:?}");
    assert_eq!(r.differing, 0, "{r:?}");
    let recorded = std::fs::read(dir.join("estimates.csv")).unwrap();
    assert_eq!(
        out, recorded,
        "the replayed CSV is the recorded one, byte for byte"
    );
    r
}

impl Running {
    async fn shutdown(self) -> RunReport {
        let _ = self.stop.send(());
        self.join.await.unwrap().unwrap()
    }

    /// The drive is operation enabled, by the metrics.
    #[track_caller]
    fn assert_enabled(&self) {
        assert_eq!(
            self.metric("ratebench_drive_state{state=\"operation_enabled\"}"),
            1.0
        );
    }

    /// The value of one series, e.g. `ratebench_channel_state{channel="gyro",state="stale"}`.
    fn metric(&self, series: &str) -> f64 {
        crate::metrics::test_support::value(&crate::metrics::encode(&self.registry), series)
    }
}

#[tokio::test(start_paused = true)]
async fn closed_loop_holds_the_rate_then_stops_under_the_accel_limit() {
    let (bench, words, svc) = watched(1.0).await;
    sleep(Duration::from_secs(3)).await;
    let w = bench.plant.lock().unwrap().w;
    assert!((w - 1.0).abs() < 1e-3, "rate {w}");
    svc.assert_enabled();
    assert!((svc.metric("ratebench_rate_radians_per_second") - 1.0).abs() < 1e-3);
    assert_eq!(
        svc.metric("ratebench_channel_state{channel=\"gyro\",state=\"ok\"}"),
        1.0
    );
    assert_eq!(
        svc.metric("ratebench_channel_state{channel=\"encoder\",state=\"ok\"}"),
        1.0
    );
    assert!(svc.metric("ratebench_channel_weight_ratio{channel=\"gyro\"}") > 0.99);
    let t_stop = Instant::now();
    let report = svc.shutdown().await;
    let stop_s = t_stop.elapsed().as_secs_f64();
    assert_eq!(report.quick_stops, 0);
    assert!(report.drive_disabled);
    // 1 rad/s at 2 rad/s² takes 0.5 s; the loop settles below 2 mrad/s a little later.
    assert!((0.5..2.0).contains(&stop_s), "stop took {stop_s} s");
    let p = *bench.plant.lock().unwrap();
    assert!(p.w.abs() < 0.01, "still turning at {}", p.w);
    // The platform never accelerated beyond the limit (1 ms differences, 10 % for the loop).
    let a = *bench.max_accel.lock().unwrap();
    assert!(a <= 2.2, "max |dω/dt| = {a} rad/s²");
    // The last controlword disabled the drive, and the drive says so.
    let words = words.lock().unwrap();
    let last_cw = words.iter().rev().find(|w| w.1 == 0x201).unwrap().2;
    assert_eq!(last_cw, 0x00, "disable voltage");
    assert!(
        !words.iter().any(|w| w.1 == 0x201 && w.2 == 0x02),
        "no quick stop"
    );
}

/// The drive vanishes from the bus (no TPDO, no heartbeat) while it runs: within the
/// heartbeat timeout (0.2 s) `/status` and `ratebench_drive_state` say `lost` (not its last
/// state), a quick stop is counted with reason `drive_lost`, the loss is logged once; at
/// shutdown the drive cannot be confirmed disabled, and the report says so.
#[tokio::test(start_paused = true)]
async fn a_drive_gone_from_the_bus_is_lost_and_not_confirmed_disabled() {
    let (bench, svc) = running(0.5).await;
    sleep(Duration::from_millis(1500)).await;
    svc.assert_enabled();
    assert_eq!(svc.metric("ratebench_drive_state{state=\"lost\"}"), 0.0);
    bench.faults.drive_gone.store(true, Ordering::SeqCst);
    sleep(Duration::from_millis(150)).await;
    assert_eq!(
        svc.metric("ratebench_drive_state{state=\"lost\"}"),
        0.0,
        "not before the timeout"
    );
    sleep(Duration::from_millis(150)).await;
    assert_eq!(svc.metric("ratebench_drive_state{state=\"lost\"}"), 1.0);
    assert_eq!(
        svc.metric("ratebench_drive_state{state=\"operation_enabled\"}"),
        0.0,
        "never the stale state"
    );
    let (_, body) = http(svc.addr, "GET", "/status", None, None).await;
    assert!(body.contains("\"drive_state\":\"lost\""), "{body}");
    assert_eq!(
        svc.metric("ratebench_quick_stops_total{reason=\"drive_lost\"}"),
        1.0
    );
    assert_eq!(
        svc.metric("ratebench_quick_stops_total{reason=\"heartbeat_lost\"}"),
        0.0
    );
    let report = svc.shutdown().await;
    assert!(
        !report.drive_disabled,
        "a lost drive is not confirmed disabled"
    );
    assert_eq!(report.quick_stops, 1);
}

/// The time of the first quick-stop controlword after `after`.
type Words = Arc<Mutex<Vec<(Instant, u16, u16)>>>;

fn first_quick_stop(words: &Words, after: Instant) -> Instant {
    words
        .lock()
        .unwrap()
        .iter()
        .find(|w| w.0 >= after && w.1 == 0x201 && w.2 == 0x02)
        .map(|w| w.0)
        .expect("a quick stop")
}

const TWO_CYCLES: Duration = Duration::from_millis(2);

#[derive(Debug, Clone, Copy)]
enum Trigger {
    Emcy,
    DriveFault,
    Heartbeat,
    AllLinks,
    Uncertainty,
    Trip,
}

async fn quick_stop_case(trigger: Trigger) {
    let (bench, words, svc) = watched(0.5).await;
    sleep(Duration::from_millis(1500)).await;
    svc.assert_enabled();
    let f = &bench.faults;
    let t0 = Instant::now();
    let (reason, since) = match trigger {
        Trigger::Emcy => {
            f.drive_fault.store(true, Ordering::SeqCst);
            sleep(Duration::from_millis(300)).await;
            ("emcy", bench.fault_at.lock().unwrap().unwrap())
        }
        Trigger::DriveFault => {
            f.no_emcy.store(true, Ordering::SeqCst);
            f.drive_fault.store(true, Ordering::SeqCst);
            sleep(Duration::from_millis(300)).await;
            // From the drive's first TPDO that reports the fault.
            let fault = words
                .lock()
                .unwrap()
                .iter()
                .find(|w| w.0 >= t0 && w.1 == 0x181 && w.2 & 0x4F == 0x08)
                .map(|w| w.0)
                .expect("the drive reports its fault");
            ("drive_fault", fault)
        }
        Trigger::Heartbeat => {
            f.heartbeat_off.store(true, Ordering::SeqCst);
            sleep(Duration::from_millis(500)).await;
            let last = bench.last_heartbeat.lock().unwrap().unwrap();
            ("heartbeat_lost", last + Duration::from_millis(200))
        }
        Trigger::AllLinks => {
            f.gyro_stall.store(true, Ordering::SeqCst);
            f.encoder_stall.store(true, Ordering::SeqCst);
            sleep(Duration::from_millis(300)).await;
            // The last fused estimate goes stale after estimate_timeout_s = 20 ms.
            let last = bench.events.lock().unwrap().last_good.unwrap();
            ("no_estimate", last + Duration::from_millis(20))
        }
        Trigger::Uncertainty => {
            f.uncertain.store(true, Ordering::SeqCst);
            sleep(Duration::from_millis(300)).await;
            (
                "uncertainty",
                bench.events.lock().unwrap().uncertain.unwrap(),
            )
        }
        Trigger::Trip => {
            f.disturbance.store(true, Ordering::SeqCst);
            sleep(Duration::from_secs(5)).await;
            ("trip_rate", bench.events.lock().unwrap().trip.unwrap())
        }
    };
    let qs = first_quick_stop(&words, t0);
    // A window too uncertain is passed over, the last one within the bound stays in force
    // until it is older than estimate_timeout_s (20 ms): the quick stop comes then.
    let slack = match trigger {
        Trigger::Uncertainty => Duration::from_millis(20),
        _ => Duration::ZERO,
    };
    assert!(
        qs >= since && qs - since <= TWO_CYCLES + slack,
        "{trigger:?}: quick stop {:?} after the trigger",
        qs.checked_duration_since(since)
    );
    assert_eq!(
        svc.metric(&format!(
            "ratebench_quick_stops_total{{reason=\"{reason}\"}}"
        )),
        1.0,
        "{trigger:?}"
    );
    if matches!(trigger, Trigger::Emcy | Trigger::DriveFault) {
        assert_eq!(svc.metric("ratebench_drive_state{state=\"fault\"}"), 1.0);
    }
    let report = svc.shutdown().await;
    assert_eq!(report.quick_stops, 1);
}

/// One paused-clock test per trigger, each running [`quick_stop_case`].
macro_rules! quick_stop_tests {
    ($($name:ident => $trigger:ident,)*) => {$(
        #[tokio::test(start_paused = true)]
        async fn $name() {
            quick_stop_case(Trigger::$trigger).await;
        }
    )*};
}

quick_stop_tests! {
    quick_stop_within_two_cycles_on_emcy => Emcy,
    quick_stop_within_two_cycles_on_drive_fault => DriveFault,
    quick_stop_within_two_cycles_on_heartbeat_loss => Heartbeat,
    quick_stop_within_two_cycles_when_every_link_dies => AllLinks,
    quick_stop_within_two_cycles_on_uncertainty => Uncertainty,
    quick_stop_within_two_cycles_on_trip_rate => Trip,
}

#[tokio::test(start_paused = true)]
async fn a_few_windows_too_uncertain_are_ridden_through() {
    let (bench, words, svc) = watched(0.5).await;
    sleep(Duration::from_millis(1500)).await;
    let t0 = Instant::now();
    // About 5 windows of 1 ms with u = 1 rad/s (bound 0.01), well inside estimate_timeout_s.
    bench.faults.uncertain.store(true, Ordering::SeqCst);
    sleep(Duration::from_millis(5)).await;
    bench.faults.uncertain.store(false, Ordering::SeqCst);
    sleep(Duration::from_millis(300)).await;
    assert!(
        bench.events.lock().unwrap().uncertain.is_some(),
        "no window was too uncertain"
    );
    assert!(
        words
            .lock()
            .unwrap()
            .iter()
            .all(|w| w.0 < t0 || w.1 != 0x201 || w.2 != 0x02),
        "a quick stop went out"
    );
    svc.assert_enabled();
    // Each window passed over is counted: about 5 windows of 1 ms were too uncertain.
    let passed = svc.metric("ratebench_estimate_windows_passed_over_total");
    println!("windows passed over: {passed}");
    assert!((3.0..=7.0).contains(&passed), "{passed}");
    let report = svc.shutdown().await;
    assert_eq!(report.quick_stops, 0);
}

/// A drive whose heartbeat drops back to pre-operational once enabled takes no PDO: the
/// loop cannot command it, so it is a quick stop (`drive_not_operational`), and the drive is
/// not enabled again while it stays there.
#[tokio::test(start_paused = true)]
async fn a_drive_that_leaves_operational_is_a_quick_stop() {
    let (bench, svc) = running(0.5).await;
    sleep(Duration::from_millis(1500)).await;
    svc.assert_enabled();
    bench.faults.pre_operational.store(true, Ordering::SeqCst);
    sleep(Duration::from_millis(300)).await;
    assert_eq!(
        svc.metric("ratebench_quick_stops_total{reason=\"drive_not_operational\"}"),
        1.0
    );
    let report = svc.shutdown().await;
    assert_eq!(report.quick_stops, 1);
    assert_eq!(
        report
            .quick_stop_reasons
            .iter()
            .map(|r| r.1)
            .collect::<Vec<_>>(),
        vec![crate::QuickStopReason::DriveNotOperational]
    );
}

#[tokio::test(start_paused = true)]
async fn a_stale_gyro_is_dropped_and_used_again() {
    let (bench, svc) = running(0.5).await;
    sleep(Duration::from_millis(1500)).await;
    let gyro = |s: &str| format!("ratebench_channel_state{{channel=\"gyro\",state=\"{s}\"}}");
    assert_eq!(svc.metric(&gyro("ok")), 1.0);
    bench.faults.gyro_stall.store(true, Ordering::SeqCst);
    sleep(Duration::from_millis(300)).await;
    assert_eq!(svc.metric(&gyro("stale")), 1.0);
    assert_eq!(svc.metric(&gyro("ok")), 0.0);
    assert_eq!(
        svc.metric("ratebench_channel_weight_ratio{channel=\"encoder\"}"),
        1.0
    );
    assert_eq!(
        svc.metric("ratebench_channel_rejections_total{channel=\"gyro\",reason=\"stale\"}"),
        1.0
    );
    // Fused on the encoder alone: still within its resolution of the setpoint.
    let w = bench.plant.lock().unwrap().w;
    assert!((w - 0.5).abs() < 0.02, "{w}");
    bench.faults.gyro_stall.store(false, Ordering::SeqCst);
    sleep(Duration::from_millis(100)).await;
    assert_eq!(svc.metric(&gyro("ok")), 1.0);
    assert!(svc.metric("ratebench_channel_weight_ratio{channel=\"gyro\"}") > 0.99);
    // A vanished link is reopened with back-off.
    bench.faults.gyro_vanish.store(true, Ordering::SeqCst);
    sleep(Duration::from_millis(300)).await;
    assert_eq!(svc.metric(&gyro("stale")), 1.0);
    bench.faults.gyro_vanish.store(false, Ordering::SeqCst);
    sleep(Duration::from_secs(3)).await;
    assert_eq!(svc.metric(&gyro("ok")), 1.0);
    assert_eq!(
        svc.metric("ratebench_link_reconnects_total{link=\"kvh\"}"),
        1.0
    );
    let report = svc.shutdown().await;
    assert_eq!(report.quick_stops, 0, "the encoder carried the loop");
}

/// The bench's estimator, reporting refusals that grow with each window: 3 gyro spikes and
/// one inconsistent encoder window per window (`calls` counts the windows).
struct Refusing {
    inner: Box<dyn RateEstimator>,
    calls: Arc<std::sync::atomic::AtomicU64>,
}

impl RateEstimator for Refusing {
    fn name(&self) -> &'static str {
        "refusing"
    }

    fn estimate(&mut self, t_start: f64, t_end: f64, rows: &[SampleRow]) -> WindowEstimate {
        self.calls.fetch_add(1, Ordering::SeqCst);
        self.inner.estimate(t_start, t_end, rows)
    }

    fn rejections(&self) -> Rejections {
        let n = self.calls.load(Ordering::SeqCst);
        let mut r = Rejections::default();
        r.spikes[Channel::Gyro.index()] = 3 * n;
        r.inconsistent[Channel::Encoder.index()] = n;
        r
    }
}

/// The estimator's refusals reach the metrics once each, per channel and reason: the
/// counters follow the estimator's totals (adding increments, not totals again).
#[tokio::test(start_paused = true)]
async fn the_estimators_rejections_are_counted_in_the_metrics() {
    let bench = Bench::new();
    bench.start();
    let calls = Arc::new(std::sync::atomic::AtomicU64::new(0));
    let est = Box::new(Refusing {
        inner: bench.estimator(),
        calls: calls.clone(),
    });
    let s = settings_with(Profile::constant(0.5));
    let svc = start_with_estimator(s, &bench, "127.0.0.1:0", None, est).await;
    sleep(Duration::from_millis(500)).await;
    let spikes =
        svc.metric("ratebench_channel_rejected_samples_total{channel=\"gyro\",reason=\"spike\"}");
    let inconsistent = svc.metric(
        "ratebench_channel_rejected_windows_total{channel=\"encoder\",reason=\"inconsistent\"}",
    );
    let n = calls.load(Ordering::SeqCst) as f64;
    assert!(n >= 100.0, "{n} windows");
    // Every window but the one in flight is counted, and no total is added twice.
    assert_eq!(spikes, 3.0 * inconsistent);
    assert!(
        inconsistent <= n && n <= inconsistent + 2.0,
        "{inconsistent} of {n}"
    );
    for (series, reason) in [
        ("samples", "spike"),
        ("samples", "out_of_range"),
        ("windows", "inconsistent"),
    ] {
        let s = format!(
            "ratebench_channel_rejected_{series}_total{{channel=\"tangential\",reason=\"{reason}\"}}"
        );
        assert_eq!(svc.metric(&s), 0.0, "{s}");
    }
    svc.shutdown().await;
}

/// A move-to ends on the encoder's angle, not on an angle counted from where the service
/// started: the table starts at 1 rad, the profile asks for 0.5 rad.
#[tokio::test(start_paused = true)]
async fn a_move_to_ends_on_the_encoders_angle() {
    let bench = Bench::new();
    bench.plant.lock().unwrap().angle = 1.0;
    bench.start();
    let profile = Profile::move_to(0.5, 0.5, 1.0);
    let svc = start(profile, &bench).await;
    sleep(Duration::from_secs(5)).await;
    let (angle, w) = {
        let p = bench.plant.lock().unwrap();
        (p.angle, p.w)
    };
    let report = svc.shutdown().await;
    assert!((angle - 0.5).abs() < 2e-3, "the move ended at {angle} rad");
    assert!(w.abs() < 1e-3, "still moving at {w} rad/s");
    assert_eq!(report.quick_stops, 0);
}

/// CAN input that does not decode is counted per link and logged, and the rest goes on: a
/// drive TPDO one byte long and a heartbeat without its state byte.
#[tokio::test(start_paused = true)]
async fn a_can_frame_that_does_not_decode_is_counted() {
    let (bench, svc) = running(0.5).await;
    sleep(Duration::from_millis(500)).await;
    let rejected = "ratebench_can_rejected_frames_total{link=\"can0\"}";
    assert_eq!(svc.metric(rejected), 0.0);
    let (tx, _rx) = bench.bus.open();
    for (id, data) in [(0x181u16, &[0x27u8][..]), (0x701, &[][..])] {
        let f: ratebench_link::CanFrame = ratebench_canopen::build_frame(id, data).unwrap();
        tx.send(f).await.unwrap();
    }
    sleep(Duration::from_millis(100)).await;
    assert_eq!(svc.metric(rejected), 2.0);
    assert_eq!(
        svc.metric("ratebench_channel_state{channel=\"encoder\",state=\"ok\"}"),
        1.0
    );
    let report = svc.shutdown().await;
    assert_eq!(report.quick_stops, 0);
}

#[tokio::test(start_paused = true)]
async fn a_recording_replays_bit_for_bit() {
    let dir = tempfile::tempdir().unwrap();
    let bench = Bench::new();
    bench.start();
    let (s, svc) = start_recording(&bench, dir.path()).await;
    sleep(Duration::from_millis(800)).await;
    bench.faults.gyro_stall.store(true, Ordering::SeqCst);
    sleep(Duration::from_millis(100)).await;
    bench.faults.gyro_stall.store(false, Ordering::SeqCst);
    sleep(Duration::from_millis(300)).await;
    let report = svc.shutdown().await;
    assert_eq!(report.record_dropped, 0);
    let r = assert_replays_bit_for_bit(dir.path(), &s, &bench);
    assert_eq!(r.dropped, Some(0));
    // The CAN log is a candump log: frames both ways.
    let log = std::fs::read_to_string(dir.path().join("can-can0.log")).unwrap();
    assert!(
        log.lines()
            .any(|l| l.ends_with(" T") && l.contains(" can0 201#"))
    );
    assert!(
        log.lines()
            .any(|l| l.ends_with(" R") && l.contains(" can0 185#"))
    );
}

/// Format B frames (device time stamps, read up to 2 ms late, in bursts): live, their samples
/// are stamped at their device time mapped to host time, some after a window already cut;
/// replay recomputes the same stamps from the recorded reads and window ends, bit for bit.
#[tokio::test(start_paused = true)]
async fn a_recording_of_format_b_frames_replays_bit_for_bit() {
    let dir = tempfile::tempdir().unwrap();
    let bench = Bench::new();
    bench.faults.gyro_device_time.store(true, Ordering::SeqCst);
    bench.start();
    let (s, svc) = start_recording(&bench, dir.path()).await;
    sleep(Duration::from_millis(1500)).await;
    let report = svc.shutdown().await;
    assert_eq!(report.record_dropped, 0);
    let cap = std::fs::read_to_string(dir.path().join("serial-kvh.cap")).unwrap();
    // Format B frames (header FE81FF56), three to a read.
    assert!(cap.lines().filter(|l| l.contains("fe81ff56")).count() > 300);
    assert_replays_bit_for_bit(dir.path(), &s, &bench);
}

/// Once the clock's mapping spans [`crate::clock::DeviceClock::MATURE`] blocks (1.6 s at
/// 1 kHz), one format B frame whose device time is absurd is dropped and counted, and the
/// mapping is kept; a step of the device clock is a restart, counted. The gyro stays in use.
#[tokio::test(start_paused = true)]
async fn the_imus_clock_rejections_and_restarts_are_counted() {
    let bench = Bench::new();
    bench.faults.gyro_device_time.store(true, Ordering::SeqCst);
    bench.start();
    let svc = start(Profile::constant(0.5), &bench).await;
    sleep(Duration::from_millis(2500)).await;
    let rejected = "ratebench_link_clock_rejected_frames_total{link=\"kvh\"}";
    let restarts = "ratebench_link_clock_restarts_total{link=\"kvh\"}";
    let gyro_ok = "ratebench_channel_state{channel=\"gyro\",state=\"ok\"}";
    assert_eq!(svc.metric(rejected), 0.0);
    assert_eq!(svc.metric(restarts), 0.0);
    bench.faults.gyro_time_glitch.store(true, Ordering::SeqCst);
    sleep(Duration::from_millis(500)).await;
    assert_eq!(
        svc.metric(rejected),
        1.0,
        "one frame 0.5 s ahead of its receipt"
    );
    assert_eq!(
        svc.metric(restarts),
        0.0,
        "one absurd time is no step of the clock"
    );
    assert_eq!(svc.metric(gyro_ok), 1.0);
    bench.faults.gyro_time_step.store(true, Ordering::SeqCst);
    sleep(Duration::from_millis(1500)).await;
    assert_eq!(svc.metric(restarts), 1.0, "a step of the device clock");
    let after_glitch = svc.metric(rejected) - 1.0;
    assert!(
        (1.0..=10.0).contains(&after_glitch),
        "frames rejected before the step was taken as one: {after_glitch}"
    );
    assert_eq!(svc.metric(gyro_ok), 1.0);
    let report = svc.shutdown().await;
    assert_eq!(report.quick_stops, 0);
}

async fn http(
    addr: std::net::SocketAddr,
    method: &str,
    path: &str,
    body: Option<&str>,
    token: Option<&str>,
) -> (u16, String) {
    let (code, _, body) = http_with_head(addr, method, path, body, token).await;
    (code, body)
}

/// As [`http`], with the response's header block (status line and headers) too.
async fn http_with_head(
    addr: std::net::SocketAddr,
    method: &str,
    path: &str,
    body: Option<&str>,
    token: Option<&str>,
) -> (u16, String, String) {
    let mut s = tokio::net::TcpStream::connect(("127.0.0.1", addr.port()))
        .await
        .unwrap();
    let body = body.unwrap_or("");
    let auth = token
        .map(|t| format!("Authorization: Bearer {t}\r\n"))
        .unwrap_or_default();
    let req = format!(
        "{method} {path} HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n{auth}Content-Type: application/json\r\nContent-Length: {}\r\n\r\n{body}",
        body.len()
    );
    s.write_all(req.as_bytes()).await.unwrap();
    let mut resp = String::new();
    s.read_to_string(&mut resp).await.unwrap();
    let code = resp[9..12].parse().unwrap();
    let (head, body) = resp.split_once("\r\n\r\n").unwrap_or((&resp, ""));
    (code, head.to_string(), body.to_string())
}

/// `GET /status` on `addr`, its body as JSON.
async fn status_of(addr: std::net::SocketAddr) -> serde_json::Value {
    let (_, body) = http(addr, "GET", "/status", None, None).await;
    serde_json::from_str(&body).unwrap()
}

/// The value of header `name` (case-insensitive) in a response's header block.
fn header_value<'a>(head: &'a str, name: &str) -> Option<&'a str> {
    head.lines().find_map(|l| {
        l.split_once(':')
            .filter(|(k, _)| k.trim().eq_ignore_ascii_case(name))
            .map(|(_, v)| v.trim())
    })
}

/// Sends `raw` (a whole HTTP/1.1 request) to `addr`; the status code and the body.
async fn raw_http(addr: std::net::SocketAddr, raw: &str) -> (u16, String) {
    let mut s = tokio::net::TcpStream::connect(("127.0.0.1", addr.port()))
        .await
        .unwrap();
    s.write_all(raw.as_bytes()).await.unwrap();
    let mut resp = String::new();
    s.read_to_string(&mut resp).await.unwrap();
    let code = resp[9..12].parse().unwrap();
    let body = resp.split_once("\r\n\r\n").map_or("", |x| x.1).to_string();
    (code, body)
}

/// The requests a hostile page makes a browser send: a "simple" cross-origin POST
/// (`text/plain`, no preflight), the same with JSON (which the browser would preflight: the
/// preflight itself), and a DNS-rebinding page's request (same-origin to the browser, so no
/// `Origin`, but a foreign `Host`). Each is refused and counted; the profile is unchanged and
/// a latched quick stop stays latched.
#[tokio::test]
async fn requests_a_browser_sends_for_a_hostile_page_are_refused() {
    let bench = Bench::new();
    bench.start();
    let svc = start_on(Profile::constant(0.2), &bench, &RELAXED).await;
    sleep(Duration::from_millis(400)).await;
    let (code, _) = http(svc.addr, "POST", "/stop?quick=true", None, None).await;
    assert_eq!(code, 202);
    sleep(Duration::from_millis(50)).await;
    let port = svc.addr.port();
    let profile = r#"{"segment":[{"kind":"constant","rate":1.5}]}"#;
    let len = profile.len();
    let cases = [
        (
            format!(
                "POST /profile HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nOrigin: http://evil.example\r\nContent-Type: text/plain\r\nContent-Length: {len}\r\nConnection: close\r\n\r\n{profile}"
            ),
            403,
            "origin",
        ),
        (
            format!(
                "POST /reset HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nOrigin: http://evil.example\r\nContent-Type: text/plain\r\nContent-Length: 0\r\nConnection: close\r\n\r\n"
            ),
            403,
            "origin",
        ),
        (
            format!(
                "OPTIONS /profile HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nOrigin: http://evil.example\r\nAccess-Control-Request-Method: POST\r\nAccess-Control-Request-Headers: content-type\r\nConnection: close\r\n\r\n"
            ),
            403,
            "preflight",
        ),
        (
            format!(
                "POST /profile HTTP/1.1\r\nHost: evil.example:{port}\r\nContent-Type: application/json\r\nContent-Length: {len}\r\nConnection: close\r\n\r\n{profile}"
            ),
            403,
            "host",
        ),
        (
            format!(
                "POST /reset HTTP/1.1\r\nHost: evil.example:{port}\r\nContent-Type: application/json\r\nContent-Length: 0\r\nConnection: close\r\n\r\n"
            ),
            403,
            "host",
        ),
        (
            format!(
                "POST /profile HTTP/1.1\r\nHost: localhost:{port}\r\nContent-Type: text/plain\r\nContent-Length: {len}\r\nConnection: close\r\n\r\n{profile}"
            ),
            415,
            "content_type",
        ),
    ];
    for (raw, want, reason) in &cases {
        let (code, body) = raw_http(svc.addr, raw).await;
        assert_eq!(code, *want, "{reason}: {raw}\n=> {body}");
        assert!(!body.is_empty(), "{raw}: no reason given");
    }
    for reason in ["origin", "preflight", "host", "content_type"] {
        let want = cases.iter().filter(|c| c.2 == reason).count() as f64;
        assert_eq!(
            svc.metric(&format!(
                "ratebench_http_requests_rejected_total{{reason=\"{reason}\"}}"
            )),
            want,
            "{reason}"
        );
    }
    sleep(Duration::from_millis(50)).await;
    let v = status_of(svc.addr).await;
    assert_eq!(v["quick_stop"], "operator", "{v}");
    assert_eq!(v["profile"]["kind"], "constant", "{v}");
    let (_, body) = http(svc.addr, "GET", "/profile", None, None).await;
    let v: serde_json::Value = serde_json::from_str(&body).unwrap();
    assert_eq!(v["segment"][0]["kind"], "constant", "{v}");
    assert_eq!(v["segment"][0]["rate"], 0.2, "{v}");
    // The same request from the service's own address, as JSON and without an Origin: taken
    // (refused only for the latched quick stop, by the control loop).
    let ok = format!(
        "POST /profile HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nContent-Type: application/json; charset=utf-8\r\nContent-Length: {len}\r\nConnection: close\r\n\r\n{profile}"
    );
    let (code, body) = raw_http(svc.addr, &ok).await;
    assert_eq!(code, 409, "{body}");
    // Beyond the limits (this bench: 2 rad/s): refused with 400 naming limit and value, not
    // clamped.
    for (bad, names) in [
        (
            r#"{"segment":[{"kind":"constant","rate":100.0}]}"#,
            ["rate = 100", "max_rate_rad_s = 2"],
        ),
        (
            r#"{"segment":[{"kind":"move-to","angle":1e300,"max_rate":1.0,"accel":1.0}]}"#,
            ["|angle| = 1e300", "max_angle_rad"],
        ),
    ] {
        let (code, body) = http(svc.addr, "POST", "/profile", Some(bad), None).await;
        assert_eq!(code, 400, "{bad}: {body}");
        for n in names {
            assert!(body.contains(n), "{bad}: {body} lacks {n}");
        }
    }
    assert_eq!(
        svc.metric("ratebench_http_requests_rejected_total{reason=\"limit\"}"),
        2.0
    );
    // Too large: one segment over service.max_profile_segments (65 536), and a body over
    // service.max_profile_bytes (2 MiB): 413 naming the limit.
    let seg = r#"{"kind":"hold","duration":1}"#;
    let many = format!(r#"{{"segment":[{}]}}"#, vec![seg; 65_537].join(","));
    assert!(many.len() < 2 << 20, "{} bytes", many.len());
    let (code, body) = http(svc.addr, "POST", "/profile", Some(&many), None).await;
    assert_eq!(code, 413, "{body}");
    assert!(
        body.contains("65537 segments") && body.contains("max_profile_segments = 65536"),
        "{body}"
    );
    let big = format!(r#"{{"segment":[{seg}]{}}}"#, " ".repeat(2 << 20));
    let (code, body) = http(svc.addr, "POST", "/profile", Some(&big), None).await;
    assert_eq!(code, 413, "{body}");
    assert!(body.contains("max_profile_bytes = 2097152"), "{body}");
    assert_eq!(
        svc.metric("ratebench_http_requests_rejected_total{reason=\"too_large\"}"),
        2.0
    );
    let (_, body) = http(svc.addr, "GET", "/profile", None, None).await;
    let v: serde_json::Value = serde_json::from_str(&body).unwrap();
    assert_eq!(v["segment"][0]["rate"], 0.2, "{v}");
    svc.shutdown().await;
}

fn promtool_check(text: &str) {
    let require = std::env::var("RATEBENCH_REQUIRE_TOOLS").as_deref() == Ok("1");
    let child = std::process::Command::new("promtool")
        .args(["check", "metrics"])
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn();
    let mut child = match child {
        Ok(c) => c,
        Err(_) if !require => {
            eprintln!("SKIPPED: promtool not installed");
            return;
        }
        Err(e) => panic!("promtool is required (RATEBENCH_REQUIRE_TOOLS=1): {e}"),
    };
    use std::io::Write as _;
    child
        .stdin
        .take()
        .unwrap()
        .write_all(text.as_bytes())
        .unwrap();
    let out = child.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "promtool check metrics failed:\n{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

#[tokio::test]
async fn http_api_metrics_status_profile_stop() {
    let bench = Bench::new();
    bench.start();
    let svc = start_on(Profile::constant(0.2), &bench, &RELAXED).await;
    sleep(Duration::from_millis(400)).await;
    let (code, text) = http(svc.addr, "GET", "/metrics", None, None).await;
    assert_eq!(code, 200);
    assert!(text.contains("ratebench_control_loop_period_seconds_bucket"));
    promtool_check(&text);

    // In real time a starved window can lack the gyro's samples (then it is "rejected" for
    // that window, with its reason): take the first of a few snapshots where it is ok.
    let mut v = serde_json::Value::Null;
    for _ in 0..20 {
        let (code, body) = http(svc.addr, "GET", "/status", None, None).await;
        assert_eq!(code, 200, "{body}");
        v = serde_json::from_str(&body).unwrap();
        if v["channels"]["gyro"]["state"] == "ok" {
            break;
        }
        assert_eq!(v["channels"]["gyro"]["state"], "rejected", "{v}");
        assert!(v["channels"]["gyro"]["reason"].is_string(), "{v}");
        sleep(Duration::from_millis(20)).await;
    }
    assert!(v["rate_rad_s"].is_number(), "{v}");
    assert!(v["uncertainty_rad_s"].is_number());
    assert_eq!(v["channels"]["gyro"]["state"], "ok", "{v}");
    assert!(v["channels"]["gyro"]["reason"].is_null(), "{v}");
    assert_eq!(v["channels"]["tangential"]["state"], "missing");
    assert_eq!(v["drive_state"], "operation_enabled");
    assert_eq!(v["profile"]["kind"], "constant", "{v}");
    assert_eq!(v["profile"]["segments"], 1, "{v}");

    let profile = r#"{"unit":"deg","segment":[{"kind":"ramp","rate":5.0,"accel":10.0}]}"#;
    let (code, head, body) =
        http_with_head(svc.addr, "POST", "/profile", Some(profile), None).await;
    assert_eq!(code, 202, "{body}");
    // The answer names the accepted profile by its SHA-256: in the body and as ETag.
    let answer: serde_json::Value = serde_json::from_str(&body).unwrap();
    let posted = answer["sha256"].as_str().unwrap().to_string();
    assert_eq!(posted.len(), 64, "{answer}");
    assert_eq!(answer["segments"], 1, "{answer}");
    let etag = format!("\"{posted}\"");
    assert_eq!(header_value(&head, "etag"), Some(etag.as_str()), "{head}");
    sleep(Duration::from_millis(50)).await;
    let v = status_of(svc.addr).await;
    assert_eq!(v["profile"]["kind"], "ramp", "{v}");
    assert_eq!(v["profile"]["segment"], 0, "{v}");
    // A ramp without a duration runs until the next profile.
    assert!(v["profile"]["segment_time_left_s"].is_null(), "{v}");
    let summary = v["profile"].clone();
    assert_eq!(summary["sha256"], posted, "{summary}");
    let (code, head, body) = http_with_head(svc.addr, "GET", "/profile", None, None).await;
    assert_eq!(code, 200, "{body}");
    assert_eq!(header_value(&head, "etag"), Some(etag.as_str()), "{head}");
    assert_eq!(answer["bytes"], body.len(), "{answer}");
    // The summary describes the bytes served: their length and their SHA-256.
    assert_eq!(summary["bytes"], body.len(), "{summary}");
    let digest: String = sha2::Sha256::digest(body.as_bytes())
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect();
    assert_eq!(summary["sha256"], digest, "{summary}");
    let v: serde_json::Value = serde_json::from_str(&body).unwrap();
    assert_eq!(v["segment"][0]["kind"], "ramp");
    // Converted to rad at validation.
    let rate = v["segment"][0]["rate"].as_f64().unwrap();
    assert!((rate - 5f64.to_radians()).abs() < 1e-12);

    for bad in [
        "{not json",
        r#"{"segment":[]}"#,
        r#"{"segment":[{"kind":"ramp","rate":1.0,"accel":-1.0}]}"#,
    ] {
        let (code, body) = http(svc.addr, "POST", "/profile", Some(bad), None).await;
        assert_eq!(code, 400, "{bad}: {body}");
    }
    assert_eq!(
        svc.metric("ratebench_http_requests_rejected_total{reason=\"bad_request\"}"),
        3.0
    );
    let (code, _) = http(svc.addr, "POST", "/stop", None, None).await;
    assert_eq!(code, 202);
    sleep(Duration::from_millis(50)).await;
    let v = status_of(svc.addr).await;
    assert_eq!(v["profile"]["kind"], "hold", "{v}");
    // The controlled stop brings the table to rest (the quick stop below then finds it there:
    // this bench's drive lets the table coast after a quick stop). At rest is the service's
    // own test (`controller.at_rest`: |fused rate| < control.stopped_rate_rad_s, which the
    // reset below requires too), and the true rate of the bench must be there as well: the
    // table stopped, not only its estimate. Under load, the hold settles with a jitter of
    // about ±1.5e-3 rad/s on both (a fixed 1e-3 bound made this test flaky); a table still
    // turning at the ramp's 5 °/s (0.087 rad/s), or coasting, stays far outside.
    let rest = settings(&RELAXED).service.control.stopped_rate_rad_s;
    let mut still = 0;
    let mut worst = (0.0f64, 0.0f64);
    for _ in 0..300 {
        let v = status_of(svc.addr).await;
        let truth = bench.plant.lock().unwrap().w;
        let rate = v["rate_rad_s"].as_f64();
        if truth.abs() < rest && rate.is_some_and(|r| r.abs() < rest) {
            still += 1;
            worst = (
                worst.0.max(rate.unwrap_or(0.0).abs()),
                worst.1.max(truth.abs()),
            );
            if still == 10 {
                break;
            }
        } else {
            still = 0;
            worst = (0.0, 0.0);
        }
        sleep(Duration::from_millis(20)).await;
    }
    assert_eq!(
        still,
        10,
        "the controlled stop never brought the table to rest (|rate| and |truth| < {rest}): {}",
        http(svc.addr, "GET", "/status", None, None).await.1
    );
    println!(
        "at rest: largest |rate| {:.2e}, |truth| {:.2e} rad/s over 10 polls",
        worst.0, worst.1
    );
    let (code, _) = http(svc.addr, "POST", "/stop?quick=true", None, None).await;
    assert_eq!(code, 202);
    sleep(Duration::from_millis(50)).await;
    assert_eq!(
        svc.metric("ratebench_quick_stops_total{reason=\"operator\"}"),
        1.0
    );
    let v = status_of(svc.addr).await;
    assert_eq!(v["quick_stop"], "operator");
    // A new profile is refused while it is latched (409, naming it), the quick stop stays;
    // the operator's reset clears it (no trigger holds, the table at rest), then the profile
    // runs and the drive comes back.
    let (code, body) = http(svc.addr, "POST", "/profile", Some(profile), None).await;
    assert_eq!(code, 409, "{body}");
    assert!(body.contains("quick stop (operator) is latched"), "{body}");
    sleep(Duration::from_millis(50)).await;
    let v = status_of(svc.addr).await;
    assert_eq!(v["quick_stop"], "operator", "{v}");
    let mut last = String::new();
    for _ in 0..100 {
        let (code, body) = http(svc.addr, "POST", "/reset", None, None).await;
        if code == 202 {
            last.clear();
            break;
        }
        assert!(code == 409 && body.contains("not at rest"), "{code} {body}");
        last = body;
        sleep(Duration::from_millis(50)).await;
    }
    assert!(last.is_empty(), "the quick stop never cleared: {last}");
    let (code, body) = http(svc.addr, "POST", "/profile", Some(profile), None).await;
    assert_eq!(code, 202, "{body}");
    sleep(Duration::from_millis(300)).await;
    let v = status_of(svc.addr).await;
    assert!(v["quick_stop"].is_null(), "{v}");
    assert_eq!(v["drive_state"], "operation_enabled", "{v}");
    let report = svc.shutdown().await;
    assert!(report.drive_disabled);
}

/// A drive fault whose EMCY never comes: with the CANopen master configured, the service
/// reads the drive's 0x603F when the fault bit rises, so `/status` names the error; after
/// the fault reset, 0x603F reads 0 and the error is gone (no EMCY 0x0000 either).
#[tokio::test]
async fn a_fault_without_emcy_is_named_from_0x603f() {
    let bench = Bench::new();
    bench.start();
    let mut replace = RELAXED.to_vec();
    replace.push((
        "encoder = { node = 5 }",
        "encoder = { node = 5 }\nmaster = { node_id = 127, period_ms = 100 }",
    ));
    let svc = start_on(Profile::hold(), &bench, &replace).await;
    // `/status` (200 each time) every 20 ms, at most `n` times, until `done`: the last one.
    let poll = async |n: usize, done: fn(&serde_json::Value) -> bool| {
        let mut v = serde_json::Value::Null;
        for _ in 0..n {
            let (code, body) = http(svc.addr, "GET", "/status", None, None).await;
            assert_eq!(code, 200, "{body}");
            v = serde_json::from_str::<serde_json::Value>(&body).unwrap();
            if done(&v) {
                break;
            }
            sleep(Duration::from_millis(20)).await;
        }
        v
    };
    let v = poll(100, |v| v["drive_state"] == "operation_enabled").await;
    assert_eq!(v["drive_state"], "operation_enabled", "{v}");
    bench.faults.no_emcy.store(true, Ordering::SeqCst);
    bench.faults.drive_fault.store(true, Ordering::SeqCst);
    let v = poll(100, |v| v["drive_error"].is_object()).await;
    assert_eq!(v["drive_state"], "fault", "{v}");
    assert_eq!(v["drive_error"]["code"], "0x2310", "{v}");
    assert_eq!(v["drive_error"]["source"], "0x603F", "{v}");
    assert!(v["drive_error"]["register"].is_null(), "{v}");
    assert_eq!(v["quick_stop"], "drive_fault", "{v}");
    // A profile is refused naming the error read.
    let ramp = r#"{"segment":[{"kind":"constant","rate":0.1}]}"#;
    let (code, body) = http(svc.addr, "POST", "/profile", Some(ramp), None).await;
    assert_eq!(code, 409, "{body}");
    assert!(body.contains("0x2310") && body.contains("0x603F"), "{body}");
    // The cause removed; the fault reset (the table at rest) takes the drive out of fault.
    bench.faults.drive_fault.store(false, Ordering::SeqCst);
    let mut answer = (0, String::new());
    for _ in 0..50 {
        answer = http(svc.addr, "POST", "/reset", None, None).await;
        if answer.0 == 202 {
            break;
        }
        sleep(Duration::from_millis(50)).await;
    }
    assert_eq!(answer.0, 202, "{}", answer.1);
    let v = poll(50, |v| v["drive_error"].is_null()).await;
    assert!(v["drive_error"].is_null(), "{v}");
    assert_ne!(v["drive_state"], "fault", "{v}");
    assert_eq!(
        svc.metric("ratebench_quick_stops_total{reason=\"emcy\"}"),
        0.0
    );
    svc.shutdown().await;
}

#[tokio::test]
async fn off_loopback_requests_need_the_token() {
    let bench = Bench::new();
    bench.start();
    let s = settings(&[
        RELAXED[0],
        RELAXED[1],
        (
            "heartbeat_timeout_s = 0.2",
            "heartbeat_timeout_s = 1.0\nlisten = \"0.0.0.0:0\"\ntoken = \"s3cret-token\"",
        ),
    ]);
    let svc = start_with(s, &bench, "0.0.0.0:0", None).await;
    sleep(Duration::from_millis(100)).await;
    for path in ["/metrics", "/status"] {
        let (code, _) = http(svc.addr, "GET", path, None, None).await;
        assert_eq!(code, 401, "{path}");
        let (code, _) = http(svc.addr, "GET", path, None, Some("wrong-token")).await;
        assert_eq!(code, 401, "{path}");
    }
    let (code, _) = http(svc.addr, "POST", "/stop", None, None).await;
    assert_eq!(code, 401);
    let (code, _) = http(svc.addr, "GET", "/status", None, Some("s3cret-token")).await;
    assert_eq!(code, 200);
    // RFC 7235: the scheme is case-insensitive; a prefix of the token is not the token.
    let port = svc.addr.port();
    for (auth, want) in [
        ("bearer s3cret-token", 200),
        ("BEARER s3cret-token", 200),
        ("Bearer s3cret", 401),
        ("Bearer s3cret-token-and-more", 401),
        ("Basic s3cret-token", 401),
    ] {
        let raw = format!(
            "GET /status HTTP/1.1\r\nHost: localhost\r\nAuthorization: {auth}\r\nConnection: close\r\n\r\n"
        );
        let (code, _) = raw_http(svc.addr, &raw).await;
        assert_eq!(code, want, "{auth} on port {port}");
    }
    assert_eq!(
        svc.metric("ratebench_http_requests_rejected_total{reason=\"unauthorized\"}"),
        8.0
    );
    svc.shutdown().await;
}

#[tokio::test]
async fn off_loopback_without_a_token_does_not_start() {
    let bench = Bench::new();
    let s = settings(&[]);
    let listener = tokio::net::TcpListener::bind("0.0.0.0:0").await.unwrap();
    let r = run(
        s.clone(),
        bench.links(&s),
        bench.estimator(),
        Registry::new(),
        RunOptions {
            listener: Some(listener),
            record: None,
        },
        async {},
    )
    .await;
    match r {
        Err(ServiceError::Config(e)) => {
            let m = e.to_string();
            assert!(
                m.contains("service.token") && m.contains("not loopback"),
                "{m}"
            );
        }
        other => panic!("expected a refusal, got {other:?}"),
    }
}

#[test]
fn back_to_back_estimation_windows_are_contiguous() {
    use crate::runtime::next_window_start;
    // First window: one window back.
    assert_eq!(next_window_start(None, 50_000, 10_000), 40_000);
    // Once per window, a late tick: the window stretches back to the last end (no sample
    // skipped); an early one starts at the last end (no sample used twice).
    assert_eq!(next_window_start(Some(40_000), 52_500, 10_000), 40_000);
    assert_eq!(next_window_start(Some(40_000), 47_000, 10_000), 40_000);
    // Sliding windows (the estimator runs faster than once per window): the last window.
    assert_eq!(next_window_start(Some(40_000), 41_000, 10_000), 31_000);
    // After a stall of more than two windows: one window back, as at the start.
    assert_eq!(next_window_start(Some(40_000), 70_000, 10_000), 60_000);
    // A clock that went back (never on a monotonic clock): one window back.
    assert_eq!(next_window_start(Some(40_000), 30_000, 10_000), 20_000);
}

/// A fresh channel without an estimate (too few samples for its fit, as the encoder was at
/// 10 ms windows) is rejected with a reason, never "ok" with weight 0; ok means used.
#[test]
fn a_fresh_channel_without_an_estimate_is_rejected_with_a_reason() {
    use crate::runtime::channel_state;
    use crate::safety::ChannelState;
    use ratebench_core::Channel;
    use ratebench_estimator::{ChannelResult, ChannelStatus};
    let result = |status: ChannelStatus, n: usize| ChannelResult {
        channel: Channel::Encoder,
        omega: 0.0,
        u: f64::INFINITY,
        weight: 0.0,
        n,
        iterations: 0,
        converged: true,
        status,
    };
    let missing = result(ChannelStatus::Missing, 1);
    let (state, reason) = channel_state(true, true, true, Some(&missing));
    assert_eq!(state, ChannelState::Rejected);
    let reason = reason.unwrap();
    assert!(
        reason.contains("1 sample") && reason.contains("too few"),
        "{reason}"
    );
    let rejected = result(ChannelStatus::Rejected("did not converge".into()), 9);
    assert_eq!(
        channel_state(true, true, true, Some(&rejected)),
        (ChannelState::Rejected, Some("did not converge".into()))
    );
    assert_eq!(
        channel_state(true, true, true, Some(&result(ChannelStatus::Used, 4))),
        (ChannelState::Ok, None)
    );
    assert_eq!(
        channel_state(true, true, false, Some(&missing)).0,
        ChannelState::Stale
    );
    assert_eq!(
        channel_state(true, false, false, None).0,
        ChannelState::Missing
    );
    assert_eq!(
        channel_state(false, false, false, None).0,
        ChannelState::Missing
    );
}
