//! The control loop on the virtual bench (in this process: its KVH IMU on a pty, its CANopen
//! nodes on a memory bus, the real `ml` estimator), at 1 kHz and 10 kHz, for
//! `RATEBENCH_LOOP_SECONDS` (default 60) each, holding a 0.5 Hz sinusoid of 0.2 rad/s:
//! compute time p50/p99/max, period p50/p99/max and jitter, deadline misses, and the latency
//! from a frame's receipt to the command that follows it, and the tracking error: the RMS of
//! the table's true rate (the bench's physics) less the controller's reference rate (the
//! `ratebench_rate_setpoint_radians_per_second` gauge, fitted to take out its age: see
//! `track`), after the first 2 s.
//!
//! `RATEBENCH_LOOP_PRIORITIES` (default `0`) lists the control thread's
//! `service.control.realtime_priority` values to run each rate with, comma-separated: `0,50`
//! compares ordinary scheduling with `SCHED_FIFO` at 50 in one run (that needs root or
//! `CAP_SYS_NICE`).
//!
//! `cargo bench -p ratebench-virtual --bench control_loop`

use std::path::Path;
use std::time::Duration;

use ratebench_core::profile::{Profile, Segment};
use ratebench_service::prometheus::Registry;
use ratebench_service::{RunOptions, run};
use ratebench_virtual::{DEFAULT_SERVICE, start_virtual};

fn main() {
    let secs: u64 = std::env::var("RATEBENCH_LOOP_SECONDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(60);
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .expect("a tokio runtime");
    let priorities: Vec<u8> = std::env::var("RATEBENCH_LOOP_PRIORITIES")
        .unwrap_or_else(|_| "0".into())
        .split(',')
        .map(|p| {
            p.trim()
                .parse()
                .expect("RATEBENCH_LOOP_PRIORITIES: comma-separated priorities 0 to 99")
        })
        .collect();
    for rate in [1000.0, 10_000.0] {
        for &priority in &priorities {
            let stats = rt.block_on(one(rate, priority, secs));
            println!(
                "control loop at {rate} Hz, realtime_priority {priority}, for {secs} s on the virtual bench:\n{stats}\n"
            );
        }
    }
}

async fn one(rate: f64, priority: u8, secs: u64) -> String {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../devices/virtual-bench.toml");
    let mut service: toml::Table = DEFAULT_SERVICE.parse().expect("DEFAULT_SERVICE");
    service["control"]
        .as_table_mut()
        .expect("[control]")
        .insert("rate_hz".into(), rate.into());
    service["control"]
        .as_table_mut()
        .expect("[control]")
        .insert("realtime_priority".into(), i64::from(priority).into());
    let bus = ratebench_link::MemoryBus::new("bench", ratebench_devices::MEMORY_BUS_CAPACITY);
    let v = start_virtual(
        &path,
        Some(service),
        ratebench_devices::CanBusChoice::Memory(bus),
    )
    .await
    .expect("the virtual bench");
    let mut s = v.settings;
    s.profile = Profile {
        unit: Default::default(),
        repeat: false,
        segments: vec![Segment::Sinusoid {
            amplitude: 0.2,
            frequency_hz: 0.5,
            phase: 0.0,
            offset: 0.0,
            duration: None,
        }],
    };
    let method = s.service.estimator.method;
    let est = ratebench_estimator::build(method, &s.bench).expect("estimator");
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
        .await
        .expect("a port");
    let registry = Registry::new();
    let tracking = tokio::spawn(track(
        registry.clone(),
        v.bench.subscribe(),
        secs,
        1.0 / rate,
    ));
    let report = run(
        s,
        v.links,
        est,
        registry,
        RunOptions {
            listener: Some(listener),
            record: None,
        },
        tokio::time::sleep(Duration::from_secs(secs)),
    )
    .await
    .expect("the run");
    let (rms, n) = tracking.await.expect("the tracking sampler");
    v.bench.shutdown().await;
    format!(
        "{}\ntracking error     RMS={:.3e} rad/s over n={n} samples (true rate − reference)\nquick stops        {:?}",
        report.loop_stats, rms, report.quick_stop_reasons
    )
}

/// The RMS of the true rate less the reference rate from 2 s to `secs` − 0.5 s.
///
/// Every 5 ms the latest true state (rate, and its true time) is taken with the reference
/// gauge. The gauge is as old as the last control cycle (0 to a period, `period_s / 2` on
/// average) and the true state as the last physics step (`PHYSICS_STEP_S / 2`), which read
/// directly would add up to a period times the reference's slope (6e-4 rad/s at 1 kHz) of
/// noise to what is measured: so the reference is fitted as `a·sin(2πft) + b·cos(2πft)` of the
/// true time (its frequency known, its phase against the bench's clock not), the fit moved by
/// the difference of the mean ages, and each true rate compared with the fitted reference at
/// its true time.
/// The bench's physics step (`devices/bench.toml`: 1 kHz), s.
const PHYSICS_STEP_S: f64 = 1e-3;

async fn track(
    registry: Registry,
    truth: tokio::sync::watch::Receiver<ratebench_devices::TrueState>,
    secs: u64,
    period_s: f64,
) -> (f64, u64) {
    let reference = |r: &Registry| {
        r.gather()
            .iter()
            .find(|f| f.name() == "ratebench_rate_setpoint_radians_per_second")
            .and_then(|f| f.get_metric().first().map(|m| m.get_gauge().get_value()))
    };
    let mut iv = tokio::time::interval(Duration::from_millis(5));
    let t0 = tokio::time::Instant::now();
    let mut points = Vec::new();
    while t0.elapsed().as_secs_f64() < secs as f64 - 0.5 {
        iv.tick().await;
        if t0.elapsed().as_secs_f64() < 2.0 {
            continue;
        }
        let st = *truth.borrow();
        if let Some(r) = reference(&registry) {
            points.push((st.true_time_s, st.omega_rad_s, r));
        }
    }
    let w = 2.0 * std::f64::consts::PI * 0.5;
    // Least squares of r on (sin wt, cos wt).
    let (mut ss, mut sc, mut cc, mut sr, mut cr) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for &(t, _, r) in &points {
        let (s, c) = (w * t).sin_cos();
        ss += s * s;
        sc += s * c;
        cc += c * c;
        sr += s * r;
        cr += c * r;
    }
    let det = ss * cc - sc * sc;
    let a = (sr * cc - cr * sc) / det;
    let b = (cr * ss - sr * sc) / det;
    let sum: f64 = points
        .iter()
        .map(|&(t, omega, _)| {
            let tr = t + (period_s - PHYSICS_STEP_S) / 2.0;
            let e = omega - (a * (w * tr).sin() + b * (w * tr).cos());
            e * e
        })
        .sum();
    let n = points.len() as u64;
    ((sum / n.max(1) as f64).sqrt(), n)
}
