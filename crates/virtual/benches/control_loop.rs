//! The control loop on the virtual bench (in this process: its KVH IMU on a pty, its CANopen
//! nodes on a memory bus, the real `ml` estimator), at 1 kHz and 10 kHz, for
//! `RATEBENCH_LOOP_SECONDS` (default 60) each, holding a 0.5 Hz sinusoid of 0.2 rad/s:
//! compute time p50/p99/max, period p50/p99/max and jitter, deadline misses, and the latency
//! from a frame's receipt to the command that follows it, and the tracking error: the RMS of
//! the table's true rate (the bench's physics) less the controller's reference rate (the
//! `ratebench_rate_setpoint_radians_per_second` gauge, fitted to take out its age: see
//! `track`), after the first 2 s.
//!
//! `RATEBENCH_LOOP_RATES` (default `1000,10000`) lists the loop rates to run, Hz;
//! `RATEBENCH_LOOP_DUMP` names a folder to write each run's tracking points to
//! (`loop-<rate>.csv`: host and true times, true rate, reference, angle, whether the fresh rate
//! was in force).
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
    let rates: Vec<f64> = std::env::var("RATEBENCH_LOOP_RATES")
        .unwrap_or_else(|_| "1000,10000".into())
        .split(',')
        .map(|r| {
            r.trim()
                .parse()
                .expect("RATEBENCH_LOOP_RATES: comma-separated rates, Hz")
        })
        .collect();
    for rate in rates {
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
    let [on_true, on_host] = tracking.await.expect("the tracking sampler");
    v.bench.shutdown().await;
    format!(
        "{}\n{}\n{}\nquick stops        {:?}",
        report.loop_stats,
        on_true.show("on the bench's true time"),
        on_host.show("on the host's clock"),
        report.quick_stop_reasons
    )
}

/// The tracking error from 2 s to `secs` − 0.5 s, on two clocks, with its parts.
///
/// Every 5 ms the latest true state (rate, angle, its true time and the host instant it is
/// scheduled for) is taken with the reference gauge. The gauge is as old as the last control
/// cycle (0 to a period, `period_s / 2` on average) and the true state as the last physics step
/// (`PHYSICS_STEP_S / 2`), which read directly would add up to a period times the reference's
/// slope (6e-4 rad/s at 1 kHz) of noise to what is measured: so the reference is fitted as
/// `a·sin(2πft) + b·cos(2πft)` (its frequency known, its phase against the clock not), and each
/// true rate compared with the fitted reference at its own time.
/// - On the bench's true time (the figure before the error's parts were shown): the fit moved
///   by the difference of the mean ages. When the physics thread falls behind and resyncs
///   (`TrueState::resyncs`, under load), the true time slips against the host's clock the
///   service's reference runs on. In ordinary runs the fitted amplitude is the profile's
///   (0.2000 rad/s) on either clock; it comes out smaller only in runs with stalls of tens of
///   ms (0.197 and less seen at load 10 to 13), which the printed amplitude shows.
/// - On the host's clock: the gauge read at `host_s − period_s / 2` against the true state at
///   the host instant its physics step was scheduled for.
///
/// The parts (see [`decompose`]): the error at 0.5 Hz, in phase with the reference (gain) and
/// with its derivative (lag), the part at the ripple's angle harmonics, and the rest.
/// The bench's physics step (`devices/bench.toml`: 1 kHz), s.
const PHYSICS_STEP_S: f64 = 1e-3;

async fn track(
    registry: Registry,
    truth: tokio::sync::watch::Receiver<ratebench_devices::TrueState>,
    secs: u64,
    period_s: f64,
) -> [Tracking; 2] {
    let gauge = |r: &Registry, name: &str| {
        r.gather()
            .iter()
            .find(|f| f.name() == name)
            .and_then(|f| f.get_metric().first().map(|m| m.get_gauge().get_value()))
    };
    let reference = |r: &Registry| gauge(r, "ratebench_rate_setpoint_radians_per_second");
    let mut iv = tokio::time::interval(Duration::from_millis(5));
    let t0 = tokio::time::Instant::now();
    let host0 = std::time::Instant::now();
    let host = |i: std::time::Instant| {
        i.checked_duration_since(host0)
            .map_or_else(|| -(host0 - i).as_secs_f64(), |d| d.as_secs_f64())
    };
    let mut points: Vec<Point> = Vec::new();
    while t0.elapsed().as_secs_f64() < secs as f64 - 0.5 {
        iv.tick().await;
        if t0.elapsed().as_secs_f64() < 2.0 {
            continue;
        }
        let now = std::time::Instant::now();
        let st = *truth.borrow();
        if let (Some(r), Some(at)) = (reference(&registry), st.at) {
            points.push(Point {
                true_time_s: st.true_time_s,
                host_s: host(now),
                at_s: host(at),
                omega: st.omega_rad_s,
                reference: r,
                theta: st.theta_rad,
                fresh: gauge(&registry, "ratebench_fresh_rate_radians_per_second")
                    .is_some_and(f64::is_finite),
            });
        }
    }
    // On the bench's true time (the former figure): the reference's fit moved by the
    // difference of the mean ages.
    let on_true = decompose(
        &points,
        |p| p.true_time_s,
        |p| p.true_time_s + (period_s - PHYSICS_STEP_S) / 2.0,
    );
    // On the host's clock, which the service's reference runs on: the gauge read at `host_s`
    // is half a period old on average, the true state is the one scheduled for `at_s`.
    let on_host = decompose(&points, |p| p.host_s - period_s / 2.0, |p| p.at_s);
    if let Ok(dir) = std::env::var("RATEBENCH_LOOP_DUMP") {
        let path = Path::new(&dir).join(format!("loop-{}.csv", (1.0 / period_s).round()));
        let mut text = String::from("host_s,at_s,true_time_s,omega,reference,theta,fresh\n");
        for p in &points {
            text += &format!(
                "{},{},{},{},{},{},{}\n",
                p.host_s, p.at_s, p.true_time_s, p.omega, p.reference, p.theta, p.fresh as u8
            );
        }
        std::fs::write(&path, text).expect("RATEBENCH_LOOP_DUMP: a writable folder");
    }
    [on_true, on_host]
}

/// One reading of the tracking sampler.
#[derive(Debug, Clone, Copy)]
struct Point {
    /// The bench's true time, s.
    true_time_s: f64,
    /// When the sampler read the gauge, host s.
    host_s: f64,
    /// The host instant the true state is scheduled for, host s.
    at_s: f64,
    /// True rate, rad/s.
    omega: f64,
    /// The reference gauge, rad/s.
    reference: f64,
    /// True angle, rad.
    theta: f64,
    /// Whether the controller acted on the fresh rate then.
    fresh: bool,
}

/// The error of the true rates against the reference fitted as `a·sin(2πft) + b·cos(2πft)` of
/// `fit_t` (its frequency known, its phase against that clock not), evaluated at `eval_t`, and
/// its parts: at 0.5 Hz (in phase with the reference: gain; with its derivative: lag), at the
/// ripple's angle harmonics, and the rest.
fn decompose(
    points: &[Point],
    fit_t: impl Fn(&Point) -> f64,
    eval_t: impl Fn(&Point) -> f64,
) -> Tracking {
    let w = 2.0 * std::f64::consts::PI * 0.5;
    let wave = |t: f64| {
        let (s, c) = (w * t).sin_cos();
        vec![s, c]
    };
    let fit_rows: Vec<Vec<f64>> = points.iter().map(|p| wave(fit_t(p))).collect();
    let r: Vec<f64> = points.iter().map(|p| p.reference).collect();
    let ab = least_squares(&fit_rows, &r).unwrap_or_else(|| vec![0.0, 0.0]);
    let (a, b) = (ab[0], ab[1]);
    let rows: Vec<Vec<f64>> = points.iter().map(|p| wave(eval_t(p))).collect();
    let errors: Vec<f64> = points
        .iter()
        .zip(&rows)
        .map(|(p, x)| p.omega - (a * x[0] + b * x[1]))
        .collect();
    let n = errors.len();
    let rms = |v: &[f64]| (v.iter().map(|e| e * e).sum::<f64>() / v.len().max(1) as f64).sqrt();
    // The error's part at the reference's frequency: its component along the reference (a gain
    // error) and along its derivative (a lag: the table's lag in s is that component over the
    // reference's slope amplitude `A·2πf`).
    let g = least_squares(&rows, &errors).unwrap_or_else(|| vec![0.0, 0.0]);
    let amp = a.hypot(b);
    let (ua, ub) = (a / amp, b / amp);
    let in_phase = g[0] * ua + g[1] * ub;
    let quadrature = g[0] * ub - g[1] * ua;
    let after_wave: Vec<f64> = errors
        .iter()
        .zip(&rows)
        .map(|(e, x)| e - g[0] * x[0] - g[1] * x[1])
        .collect();
    // The torque ripple and cogging of `devices/bench.toml` (harmonics 1, 32, 64 of the angle).
    let ripple_rows: Vec<Vec<f64>> = points
        .iter()
        .map(|p| {
            RIPPLE_HARMONICS
                .iter()
                .flat_map(|&h| {
                    let (s, c) = (h * p.theta).sin_cos();
                    [s, c]
                })
                .collect()
        })
        .collect();
    let rc = least_squares(&ripple_rows, &after_wave)
        .unwrap_or_else(|| vec![0.0; 2 * RIPPLE_HARMONICS.len()]);
    let ripple: Vec<f64> = ripple_rows
        .iter()
        .map(|x| x.iter().zip(&rc).map(|(x, c)| x * c).sum())
        .collect();
    let rest: Vec<f64> = after_wave.iter().zip(&ripple).map(|(e, r)| e - r).collect();
    let fresh: Vec<f64> = errors
        .iter()
        .zip(points)
        .filter(|(_, p)| p.fresh)
        .map(|(e, _)| *e)
        .collect();
    Tracking {
        fresh_fraction: fresh.len() as f64 / n.max(1) as f64,
        fresh_rms: rms(&fresh),
        rms: rms(&errors),
        n: n as u64,
        amplitude: amp,
        wave_rms: in_phase.hypot(quadrature) / std::f64::consts::SQRT_2,
        in_phase,
        lag_s: -quadrature / (amp * w),
        ripple_rms: rms(&ripple),
        rest_rms: rms(&rest),
    }
}

/// The angle harmonics of the bench's torque ripple (`devices/bench.toml`).
const RIPPLE_HARMONICS: [f64; 3] = [1.0, 32.0, 64.0];

/// The tracking error and its parts.
struct Tracking {
    /// RMS of the true rate less the reference, rad/s.
    rms: f64,
    /// The fraction of the points at which the controller acted on the fresh rate.
    fresh_fraction: f64,
    /// The error's RMS at those points, rad/s.
    fresh_rms: f64,
    /// Points.
    n: u64,
    /// The fitted reference's amplitude, rad/s (the profile's: 0.2).
    amplitude: f64,
    /// RMS of its part at the reference's frequency, rad/s.
    wave_rms: f64,
    /// That part's amplitude along the reference (gain error), rad/s.
    in_phase: f64,
    /// That part as a time lag of the table behind the reference, s.
    lag_s: f64,
    /// RMS of its part at the ripple's angle harmonics, rad/s.
    ripple_rms: f64,
    /// RMS of the rest (noise, disturbance, transients), rad/s.
    rest_rms: f64,
}

impl Tracking {
    fn show(&self, clock: &str) -> String {
        format!(
            "tracking error     RMS={:.3e} rad/s over n={} samples (true rate − reference, {clock}; \
             reference amplitude {:.5} rad/s)\n\
             \x20 at 0.5 Hz        RMS={:.3e} rad/s (gain {:+.3e} rad/s, lag {:+.1} µs)\n\
             \x20 ripple 1,32,64/turn RMS={:.3e} rad/s\n\
             \x20 rest             RMS={:.3e} rad/s\n\
             \x20 on the fresh rate {:.1} % of the time, RMS={:.3e} rad/s then",
            self.rms,
            self.n,
            self.amplitude,
            self.wave_rms,
            self.in_phase,
            self.lag_s * 1e6,
            self.ripple_rms,
            self.rest_rms,
            100.0 * self.fresh_fraction,
            self.fresh_rms,
        )
    }
}

/// The least-squares coefficients of `y` on the rows `x` (normal equations, Gaussian
/// elimination with partial pivoting); `None` when singular or empty.
fn least_squares(x: &[Vec<f64>], y: &[f64]) -> Option<Vec<f64>> {
    let k = x.first()?.len();
    let mut m = vec![vec![0.0; k + 1]; k];
    for (row, &yi) in x.iter().zip(y) {
        for i in 0..k {
            for j in 0..k {
                m[i][j] += row[i] * row[j];
            }
            m[i][k] += row[i] * yi;
        }
    }
    for c in 0..k {
        let p = (c..k).max_by(|&a, &b| m[a][c].abs().total_cmp(&m[b][c].abs()))?;
        if m[p][c].abs() < 1e-300 {
            return None;
        }
        m.swap(c, p);
        let pivot = m[c].clone();
        for (r, row) in m.iter_mut().enumerate() {
            if r != c {
                let f = row[c] / pivot[c];
                for (x, p) in row.iter_mut().zip(&pivot).skip(c) {
                    *x -= f * p;
                }
            }
        }
    }
    Some((0..k).map(|i| m[i][k] / m[i][i]).collect())
}
