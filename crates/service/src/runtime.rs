//! The service's tasks and [`run`].
//!
//! - one reader per link: serial links decode KVH frames ([`crate::links::KvhSamples`]); the CAN
//!   link sorts frames into encoder and accelerometer samples, drive feedback, heartbeats and
//!   EMCYs. A link that fails or ends is reopened with exponential back-off (50 ms doubling to
//!   2 s), counted in `ratebench_link_reconnects_total`.
//! - the estimator, on `tokio::time::interval` at its rate (`MissedTickBehavior::Skip`): each
//!   tick takes the window `[now − window_s, now)` of the fresh channels and estimates it on
//!   tokio's blocking pool (so a slow window does not hold up the link readers).
//! - the control loop, at its rate: the supervisor, the controller and the drive writer, one
//!   cycle each period. With `timing = "thread"` (the default) it runs on a dedicated OS thread
//!   that sleeps to absolute deadlines (`std::thread::sleep`, hrtimer-backed on Linux; a cycle
//!   that starts more than a period late is a deadline miss, and the schedule restarts from now
//!   instead of bursting), with its timer slack at 1 ns and, with `realtime_priority` 1 to 99,
//!   in `SCHED_FIFO` (refused at start when the process may not); with `timing = "tokio"` it runs on `tokio::time::interval` with
//!   `MissedTickBehavior::Skip` (tokio's timer has 1 ms resolution: at most 1 kHz; the tests
//!   drive it on the paused clock). Either way the period, the compute time and the misses are
//!   measured into `ratebench_control_loop_period_seconds`, `ratebench_control_compute_seconds`
//!   and `ratebench_control_deadline_misses_total`.
//! - the CAN writer, which sends what the control loop queues (SYNC, RPDOs, NMT).
//! - the HTTP API ([`crate::http`]).
//!
//! Time: every receipt is stamped in µs since the run's epoch on the host's monotonic clock
//! (`tokio::time::Instant`, so the tests' paused clock drives it): a serial read when it
//! returns, a CAN frame when the link read the bytes that completed it (a burst of frames read
//! at once shares that time, rather than each taking the time the reader got round to it). The
//! stamp is taken or bounded while holding the sample store's lock, never before the end of a
//! window already taken ([`SampleStore::stamp`]), so that a window's end splits the samples
//! exactly into those before it and those after it; this is what lets a recording replay bit
//! for bit.
//!
//! A window without a fused rate (every channel missing or rejected) leaves the last fused rate
//! in force; when that is older than `estimate_timeout_s`, the supervisor's "no estimate"
//! trigger commands the quick stop.
//!
//! Start-up: the drive is kept disabled until every safety trigger is clear (a fused estimate
//! within the bounds, the drive's heartbeat, no fault); then the drive writer brings it to
//! operation enabled and the profile runs. After that, any trigger latches a quick stop.
//! Shutdown (the `shutdown` future): the controller ramps to rate 0 under the acceleration
//! limit, the drive is disabled (switch on disabled), and [`run`] returns `Ok`.

use std::future::Future;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc as std_mpsc;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;

use prometheus::Registry;
use ratebench_canopen::NodeId;
use ratebench_canopen::cia402::{DriveFeedback, DriveState, Goal};
use ratebench_canopen::emcy::Emcy;
use ratebench_canopen::heartbeat::{HeartbeatConsumer, HeartbeatEvent};
use ratebench_canopen::nmt::NmtState;
use ratebench_core::Channel;
use ratebench_core::angle::wrap_pi;
use ratebench_core::config::SystematicTable;
use ratebench_core::profile::Profile;
use ratebench_estimator::{ChannelStatus, Fused, RateEstimator};
use ratebench_link::Backoff;
use serde::Serialize;
use socketcan::CanFrame;
use tokio::io::AsyncReadExt;
use tokio::sync::mpsc;
use tokio::time::{Instant, MissedTickBehavior};

use crate::ServiceError;
use crate::config::{Settings, Timing};
use crate::controller::Controller;
use crate::drive::{DriveTarget, DriveWriter, state_label};
use crate::links::{CanDispatch, CanMessage, CanOpener, KvhSamples, Links, SerialLink};
use crate::metrics::Metrics;
use crate::record::{RecordWriter, Recorder};
use crate::safety::{ChannelState, QuickStopReason, SafetyInputs, Supervisor, Verdict};
use crate::samples::{Sample, SampleStore, seconds};
use crate::stats::LoopStats;

/// Options of [`run`] beside the configuration.
#[derive(Default)]
pub struct RunOptions {
    /// A listener already bound (tests bind port 0); else `service.listen` is bound.
    pub listener: Option<tokio::net::TcpListener>,
    /// Record into this folder.
    pub record: Option<RecordOptions>,
}

/// Where and what to record.
#[derive(Debug, Clone)]
pub struct RecordOptions {
    /// The folder.
    pub dir: std::path::PathBuf,
    /// The bench configuration's text, copied into the recording.
    pub config_text: String,
    /// Its path.
    pub config_path: std::path::PathBuf,
}

/// What a run did, returned when it ends.
#[derive(Debug, Clone, PartialEq)]
pub struct RunReport {
    /// Control cycles run.
    pub cycles: u64,
    /// Quick stops commanded.
    pub quick_stops: u64,
    /// Each quick stop: s since the start, and why.
    pub quick_stop_reasons: Vec<(f64, QuickStopReason)>,
    /// Whether the drive was disabled at the end (or there is no drive).
    pub drive_disabled: bool,
    /// Recorder entries dropped.
    pub record_dropped: u64,
    /// The control loop's timing.
    pub loop_stats: LoopStats,
}

/// A request from the HTTP API to the control loop.
#[derive(Debug, Clone)]
pub(crate) enum ControlRequest {
    Profile(Box<Profile>),
    Stop { quick: bool },
}

/// One channel in `/status`.
#[derive(Debug, Clone, Serialize)]
pub struct ChannelStatusView {
    /// ok (used in the fusion), stale, rejected or missing.
    pub state: ChannelState,
    /// Why a channel that is not ok is not used (`null` when ok).
    pub reason: Option<String>,
    /// Latest estimate, rad/s.
    pub rate_rad_s: Option<f64>,
    /// Its uncertainty, rad/s.
    pub uncertainty_rad_s: Option<f64>,
    /// Its weight in the fusion, 0–1.
    pub weight: f64,
}

/// The body of `GET /status`.
#[derive(Debug, Clone, Serialize)]
pub struct Status {
    /// The fused rate in force (the last window that had one), rad/s.
    pub rate_rad_s: Option<f64>,
    /// Its uncertainty, rad/s.
    pub uncertainty_rad_s: Option<f64>,
    /// Its age (from the end of its window), s.
    pub estimate_age_s: Option<f64>,
    /// The controller's reference rate, rad/s.
    pub reference_rad_s: f64,
    /// Per channel.
    pub channels: std::collections::BTreeMap<&'static str, ChannelStatusView>,
    /// Drive state label.
    pub drive_state: &'static str,
    /// Commanded torque, N·m.
    pub torque_commanded_nm: f64,
    /// The profile being run.
    pub profile: Profile,
    /// Index of the running segment, `None` once finished.
    pub profile_segment: Option<usize>,
    /// The latched quick stop, if any.
    pub quick_stop: Option<QuickStopReason>,
    /// Waiting for every trigger to clear before enabling the drive.
    pub armed: bool,
    /// Shutting down.
    pub stopping: bool,
}

struct Published {
    t_start_us: u64,
    t_end_us: u64,
    newest_frame_us: Option<u64>,
    fused: Option<Fused>,
    seq: u64,
}

struct Live {
    estimate: Option<Published>,
    feedback: Option<DriveFeedback>,
    heartbeat: HeartbeatConsumer,
    /// NMT state of each node on the bus that sent a heartbeat (drive, encoder, accelerometer).
    nmt: std::collections::BTreeMap<u8, NmtState>,
    emcy: Vec<Emcy>,
    status: Status,
}

/// State shared by the tasks.
pub(crate) struct Shared {
    epoch: Instant,
    store: Mutex<SampleStore>,
    live: Mutex<Live>,
    pub(crate) metrics: Metrics,
    pub(crate) registry: Registry,
    recorder: Option<Recorder>,
    requests: Mutex<Option<std_mpsc::Sender<ControlRequest>>>,
    shutdown: AtomicBool,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // A panicking task must not take the safety logic down with it.
    m.lock().unwrap_or_else(|e| e.into_inner())
}

impl Shared {
    fn now_us(&self) -> u64 {
        self.us_since_epoch(Instant::now())
    }

    fn us_since_epoch(&self, at: Instant) -> u64 {
        at.saturating_duration_since(self.epoch).as_micros() as u64
    }

    pub(crate) fn status(&self) -> Status {
        lock(&self.live).status.clone()
    }

    pub(crate) fn request(&self, r: ControlRequest) -> Result<(), ()> {
        match &*lock(&self.requests) {
            Some(tx) => tx.send(r).map_err(|_| ()),
            None => Err(()),
        }
    }
}

/// Per-channel timeouts in µs.
pub(crate) fn timeouts_us(settings: &Settings) -> [u64; 4] {
    Channel::ALL.map(|c| (settings.service.channel_timeout_s.get(c) * 1e6).round() as u64)
}

/// The node-IDs of the configured CAN nodes.
fn bus_nodes(settings: &Settings) -> Vec<u8> {
    let mut n = vec![settings.drive_node.get()];
    if let Some(c) = &settings.service.can {
        n.extend(c.encoder.as_ref().map(|e| e.node.get()));
        n.extend(c.accelerometer.as_ref().map(|a| a.node().get()));
    }
    n
}

/// The CAN dispatcher of a configuration.
pub(crate) fn can_dispatch(settings: &Settings) -> Result<CanDispatch, ServiceError> {
    let can = settings.service.can.as_ref();
    Ok(CanDispatch::new(
        can.and_then(|c| c.encoder.clone()),
        can.and_then(|c| c.accelerometer),
        settings.drive_node,
        settings.drive_pdos[2].clone(),
        settings.drive_pdos[3].clone(),
    )?)
}

/// Runs the service until `shutdown` completes, then stops the table under the acceleration
/// limit, disables the drive and returns. `estimator` is the configured method, built by the
/// caller (`ratebench_estimator::build`).
///
/// The HTTP API on the listener (see the `http` module's rules on tokens): `GET /metrics` (the
/// registry, text format), `GET /status` ([`Status`] as JSON), `POST /profile` (a
/// `ratebench_core::profile::Profile` as JSON; 202, or 400 naming what is wrong),
/// `POST /stop` (to rate 0 under the acceleration limit; `?quick=true`: quick stop). When a
/// token is configured every request needs `Authorization: Bearer <token>` (else 401,
/// counted); off loopback a token is required, or `run` refuses to start.
///
/// Errors: a listen address that cannot be bound, a non-loopback listener without a token, a
/// recording folder that cannot be written, links that do not match the configuration.
pub async fn run(
    settings: Settings,
    links: Links,
    estimator: Box<dyn RateEstimator>,
    registry: Registry,
    options: RunOptions,
    shutdown: impl Future<Output = ()> + Send,
) -> Result<RunReport, ServiceError> {
    let settings = Arc::new(settings);
    let svc = &settings.service;
    let can_name = svc.can.as_ref().map(|c| c.name.clone());
    let serial_names: Vec<&str> = svc.serial.iter().map(|s| s.name.as_str()).collect();
    let can_names: Vec<&str> = can_name.iter().map(String::as_str).collect();
    let metrics = Metrics::new(&registry, &serial_names, &can_names)?;
    if links.can.is_none() && svc.can.is_some() {
        return Err(ServiceError::Task(
            "[service.can] is configured but no CAN link was given (set service.can.link)".into(),
        ));
    }
    if links.serial.len() != svc.serial.len() {
        return Err(ServiceError::Task(format!(
            "{} serial links configured, {} given",
            svc.serial.len(),
            links.serial.len()
        )));
    }

    let listener = match options.listener {
        Some(l) => l,
        None => tokio::net::TcpListener::bind(settings.listen)
            .await
            .map_err(|source| ServiceError::Listen {
                addr: settings.listen.to_string(),
                source,
            })?,
    };
    let addr: SocketAddr = listener
        .local_addr()
        .map_err(|source| ServiceError::Listen {
            addr: settings.listen.to_string(),
            source,
        })?;
    if !addr.ip().is_loopback() && svc.token.is_none() {
        return Err(ServiceError::Config(ratebench_core::ConfigError::Invalid {
            file: settings.bench.file.clone(),
            key: "service.token".into(),
            value: "(absent)".into(),
            allowed: format!("a token: the API would listen on {addr}, which is not loopback"),
        }));
    }

    let (recorder, record_writer): (Option<Recorder>, Option<RecordWriter>) = match &options.record
    {
        Some(r) => {
            let (rec, w) = Recorder::create(
                &r.dir,
                &settings,
                &r.config_text,
                &r.config_path,
                can_name.as_deref(),
                svc.record_queue,
                metrics.record_dropped.clone(),
            )?;
            (Some(rec), Some(w))
        }
        None => (None, None),
    };

    let window_us = (settings.bench.window_s * 1e6).round() as u64;
    let timeouts = timeouts_us(&settings);
    let keep_us = window_us + timeouts.iter().copied().max().unwrap_or(0) + 1_000_000;
    let (req_tx, req_rx) = std_mpsc::channel();
    let epoch = Instant::now();
    let mut heartbeat = HeartbeatConsumer::new();
    let has_drive = svc.can.is_some();
    if has_drive {
        heartbeat.watch(
            settings.drive_node,
            Duration::from_secs_f64(svc.heartbeat_timeout_s),
            Duration::ZERO,
        );
    }
    let shared = Arc::new(Shared {
        epoch,
        store: Mutex::new(SampleStore::new(timeouts, keep_us)),
        live: Mutex::new(Live {
            estimate: None,
            feedback: None,
            heartbeat,
            nmt: std::collections::BTreeMap::new(),
            emcy: Vec::new(),
            status: Status {
                rate_rad_s: None,
                uncertainty_rad_s: None,
                estimate_age_s: None,
                reference_rad_s: 0.0,
                channels: Channel::ALL
                    .into_iter()
                    .map(|c| {
                        (
                            c.name(),
                            ChannelStatusView {
                                state: ChannelState::Missing,
                                reason: Some("no sample yet".into()),
                                rate_rad_s: None,
                                uncertainty_rad_s: None,
                                weight: 0.0,
                            },
                        )
                    })
                    .collect(),
                drive_state: "unknown",
                torque_commanded_nm: 0.0,
                profile: settings.profile.clone(),
                profile_segment: Some(0),
                quick_stop: None,
                armed: false,
                stopping: false,
            },
        }),
        metrics,
        registry,
        recorder,
        requests: Mutex::new(Some(req_tx)),
        shutdown: AtomicBool::new(false),
    });

    // The start-up line: which links were opened, and how.
    let mut described: Vec<String> = links
        .serial
        .iter()
        .map(|l| {
            format!(
                "{} ({}, KVH {:?})",
                l.config.name,
                l.opener.describe(),
                l.config.format
            )
        })
        .collect();
    if let (Some(c), Some(n)) = (&links.can, &can_name) {
        described.push(format!("{n} ({})", c.describe()));
    }
    tracing::info!(
        links = %described.join(", "),
        listen = %addr,
        method = %svc.estimator.method,
        control_hz = svc.control.rate_hz,
        timing = ?svc.control.timing,
        "ratebench service starting"
    );

    let mut tasks = tokio::task::JoinSet::new();
    let (out_tx, out_rx) = mpsc::channel::<CanFrame>(4096);
    for (i, link) in links.serial.into_iter().enumerate() {
        tasks.spawn(serial_task(shared.clone(), settings.clone(), i, link));
    }
    if let Some(opener) = links.can {
        let dispatch = can_dispatch(&settings)?;
        let name = can_name.clone().unwrap_or_default();
        tasks.spawn(can_task(
            shared.clone(),
            opener,
            name,
            dispatch,
            out_rx,
            bus_nodes(&settings),
        ));
    }
    tasks.spawn(estimator_task(shared.clone(), settings.clone(), estimator));
    let http_shutdown = Arc::new(tokio::sync::Notify::new());
    let http = {
        let router = crate::http::router(shared.clone(), svc.token.clone());
        let notify = http_shutdown.clone();
        tokio::spawn(async move {
            axum::serve(listener, router)
                .with_graceful_shutdown(async move { notify.notified().await })
                .await
        })
    };

    let core = ControlCore::new(&settings, shared.clone(), req_rx, out_tx, has_drive)?;
    let control = start_control(
        core,
        settings.service.control.timing,
        settings.service.control.period_s(),
        settings.service.control.realtime_priority,
    );

    tokio::pin!(shutdown);
    let mut control = control;
    let report = tokio::select! {
        r = &mut control => r,
        () = &mut shutdown => {
            tracing::info!("shutdown requested: decelerating under the acceleration limit");
            shared.shutdown.store(true, Ordering::SeqCst);
            control.await
        }
    };
    let report = report.map_err(|e| ServiceError::Task(format!("control loop: {e}")))?;
    *lock(&shared.requests) = None;
    // Let the last frames (the disable controlword) go out before the links close.
    tokio::time::sleep(Duration::from_millis(20)).await;
    tasks.abort_all();
    while tasks.join_next().await.is_some() {}
    http_shutdown.notify_one();
    let _ = tokio::time::timeout(Duration::from_secs(2), http).await;
    let mut report = report;
    if let Some(w) = record_writer {
        // The recorder's senders live in `shared`: drop it once every task has ended.
        drop(shared);
        report.record_dropped = tokio::task::spawn_blocking(move || w.finish())
            .await
            .map_err(|e| ServiceError::Task(format!("recorder: {e}")))??;
    }
    tracing::info!(
        cycles = report.cycles,
        quick_stops = report.quick_stops,
        "ratebench service stopped, drive disabled"
    );
    Ok(report)
}

type ControlJoin = std::pin::Pin<Box<dyn Future<Output = Result<RunReport, String>> + Send>>;

/// Readies the calling thread for the control loop: its timer slack at the least (1 ns; the
/// kernel's default of 50 µs lets every sleep overrun by up to that, half a period at 10 kHz)
/// and, with `priority` 1 to 99, `SCHED_FIFO` at that priority, so that ordinary threads (the
/// runtime's, the estimator's, a build) no longer delay its wake-ups.
///
/// What it does not fix: stalls from outside the process. In the loop benchmark
/// (`RATEBENCH_LOOP_PRIORITIES=0,50`) the longest period was tens of ms at either priority,
/// in one run or another (82 ms in `SCHED_FIFO` at 10 kHz, 22 ms at ordinary priority at
/// 1 kHz), while the cycle's waits for its locks (the sample store and the live state, shared
/// with ordinary threads and not priority-inheriting) measured at most 0.5 ms: the machine
/// itself (a virtual one, its CPUs shared) stopped the thread, which no priority inside it
/// prevents.
fn ready_control_thread(priority: u8) -> Result<(), String> {
    #[cfg(target_os = "linux")]
    nix::sys::prctl::set_timerslack(1)
        .map_err(|e| format!("cannot set the control thread's timer slack: {e}"))?;
    if priority > 0 {
        use thread_priority::{
            RealtimeThreadSchedulePolicy, ThreadPriority, ThreadPriorityValue,
            ThreadSchedulePolicy, set_thread_priority_and_policy, thread_native_id,
        };
        let value = ThreadPriorityValue::try_from(priority)
            .map_err(|e| format!("realtime_priority {priority}: {e}"))?;
        set_thread_priority_and_policy(
            thread_native_id(),
            ThreadPriority::Crossplatform(value),
            ThreadSchedulePolicy::Realtime(RealtimeThreadSchedulePolicy::Fifo),
        )
        .map_err(|e| {
            format!(
                "cannot run the control thread in SCHED_FIFO at priority {priority} ({e:?}): it needs CAP_SYS_NICE or an RLIMIT_RTPRIO of at least {priority}; set service.control.realtime_priority = 0 for ordinary scheduling"
            )
        })?;
    }
    Ok(())
}

fn start_control(
    mut core: ControlCore,
    timing: Timing,
    period_s: f64,
    priority: u8,
) -> ControlJoin {
    let period = Duration::from_secs_f64(period_s);
    match timing {
        Timing::Tokio => Box::pin(async move {
            let mut iv = tokio::time::interval(period);
            iv.set_missed_tick_behavior(MissedTickBehavior::Skip);
            loop {
                let scheduled = iv.tick().await;
                let start = Instant::now();
                let late = start.saturating_duration_since(scheduled);
                if let Some(r) = core.cycle(start.into_std(), late > period) {
                    return Ok(r);
                }
            }
        }),
        Timing::Thread => {
            let (tx, rx) = tokio::sync::oneshot::channel();
            let spawned = std::thread::Builder::new()
                .name("ratebench-control".into())
                .spawn(move || {
                    if let Err(e) = ready_control_thread(priority) {
                        let _ = tx.send(Err(e));
                        return;
                    }
                    let mut next = std::time::Instant::now();
                    loop {
                        next += period;
                        let now = std::time::Instant::now();
                        if next > now {
                            std::thread::sleep(next - now);
                        }
                        let start = std::time::Instant::now();
                        let late = start.saturating_duration_since(next);
                        let missed = late > period;
                        if missed {
                            next = start;
                        }
                        if let Some(r) = core.cycle(start, missed) {
                            let _ = tx.send(Ok(r));
                            return;
                        }
                    }
                });
            Box::pin(async move {
                spawned.map_err(|e| format!("cannot start the control thread: {e}"))?;
                rx.await
                    .map_err(|_| "the control thread ended without a report".to_string())?
            })
        }
    }
}

/// The control loop's state: one [`ControlCore::cycle`] per period.
struct ControlCore {
    shared: Arc<Shared>,
    controller: Controller,
    supervisor: Supervisor,
    writer: DriveWriter,
    requests: std_mpsc::Receiver<ControlRequest>,
    out: mpsc::Sender<CanFrame>,
    has_drive: bool,
    drive_node: NodeId,
    rated_torque_mnm: u32,
    configured: [bool; 4],
    armed: bool,
    last_start: Option<std::time::Instant>,
    last_seq: u64,
    shutdown_since: Option<u64>,
    disabled_since: Option<u64>,
    cycles: u64,
    quick_stops: u64,
    frames: Vec<CanFrame>,
    out_full_logged: bool,
    stop_timeout_s: f64,
    stopped_since: Option<u64>,
    stats: LoopStats,
    pending_frame_us: Option<u64>,
    reasons: Vec<(f64, QuickStopReason)>,
    /// The encoder's systematic error table, removed from its readings for the angle.
    encoder_systematic: Option<SystematicTable>,
    /// Whether an encoder reading has set the controller's angle (the first one sets the turn).
    angle_seen: bool,
}

impl ControlCore {
    fn new(
        settings: &Settings,
        shared: Arc<Shared>,
        requests: std_mpsc::Receiver<ControlRequest>,
        out: mpsc::Sender<CanFrame>,
        has_drive: bool,
    ) -> Result<Self, ServiceError> {
        let c = settings.service.control;
        let sync_hz = settings
            .service
            .can
            .as_ref()
            .map_or(c.rate_hz, |can| can.sync_rate_hz);
        let pdos = &settings.drive_pdos;
        Ok(ControlCore {
            controller: Controller::new(
                c,
                settings.service.drive.mode,
                settings.profile.clone(),
                0.0,
                0.0,
            ),
            supervisor: Supervisor::new(&c),
            writer: DriveWriter::new(
                settings.drive_node,
                settings.service.drive.mode,
                pdos[0].clone(),
                pdos[1].clone(),
                settings.rated_torque_mnm,
                settings.service.drive.velocity_units_per_rad_s,
                (1e6 / sync_hz).round() as u64,
            ),
            shared,
            requests,
            out,
            has_drive,
            drive_node: settings.drive_node,
            rated_torque_mnm: settings.rated_torque_mnm,
            configured: Channel::ALL.map(|ch| settings.bench.channels.has(ch)),
            armed: false,
            last_start: None,
            last_seq: 0,
            shutdown_since: None,
            disabled_since: None,
            cycles: 0,
            quick_stops: 0,
            frames: Vec::with_capacity(8),
            out_full_logged: false,
            stop_timeout_s: c.stop_timeout_s,
            stopped_since: None,
            pending_frame_us: None,
            reasons: Vec::new(),
            encoder_systematic: settings.bench.encoder_systematic.clone(),
            angle_seen: false,
            stats: LoopStats {
                period_s: c.period_s(),
                ..LoopStats::default()
            },
        })
    }

    /// Sets the controller's angle from the encoder's newest reading `s` (systematic error
    /// removed), brought from its time to `now_us` by the fused rate. The first reading is taken
    /// as it is, in `[0, 2π)`: the move-to angles are the encoder's, turn 0 the one the table
    /// started in. Later ones are unwrapped to the turn nearest the controller's own angle
    /// (the last reading carried forward by the fused rate), which holds while the rate's error
    /// over a gap in the readings stays under half a turn.
    fn observe_angle(&mut self, s: Sample, now_us: u64, rate: Option<f64>) {
        let raw = s.value
            - self
                .encoder_systematic
                .as_ref()
                .map_or(0.0, |t| t.error_at(s.value));
        let ahead = rate.unwrap_or(0.0) * seconds(now_us.saturating_sub(s.t_us));
        let then = if self.angle_seen {
            let predicted = self.controller.angle() - ahead;
            predicted + wrap_pi(raw - predicted)
        } else {
            raw
        };
        self.angle_seen = true;
        self.controller.set_angle(then + ahead);
    }

    /// One cycle; `Some(report)` when the service is done.
    fn cycle(&mut self, start: std::time::Instant, missed: bool) -> Option<RunReport> {
        let m = self.shared.metrics.clone();
        if let Some(last) = self.last_start {
            let p = start.saturating_duration_since(last).as_secs_f64();
            m.loop_period.observe(p);
            self.stats.period.observe(p);
        }
        self.last_start = Some(start);
        if missed {
            m.deadline_misses.inc();
            self.stats.deadline_misses += 1;
        }
        self.cycles += 1;
        let now_us = self.shared.now_us();
        let t = seconds(now_us);

        let (any_fresh, encoder) = {
            let store = lock(&self.shared.store);
            let any_fresh = Channel::ALL
                .into_iter()
                .any(|c| self.configured[c.index()] && store.fresh(c, now_us));
            let encoder = store
                .fresh(Channel::Encoder, now_us)
                .then(|| store.latest(Channel::Encoder))
                .flatten();
            (any_fresh, encoder)
        };
        let (fused, age_s, newest, seq, window, feedback, nmt, hb_lost, hb_age, emcy) = {
            let mut live = lock(&self.shared.live);
            let (fused, age_s, newest, seq, window) = match &live.estimate {
                Some(p) => (
                    p.fused,
                    seconds(now_us.saturating_sub(p.t_end_us)),
                    p.newest_frame_us,
                    p.seq,
                    Some((seconds(p.t_start_us), seconds(p.t_end_us))),
                ),
                None => (None, f64::INFINITY, None, 0, None),
            };
            let now_d = Duration::from_micros(now_us);
            for ev in live.heartbeat.poll(now_d) {
                if let HeartbeatEvent::Timeout { node, silent_for } = ev {
                    tracing::error!(%node, silent_s = silent_for.as_secs_f64(), "drive heartbeat lost");
                }
            }
            let st = live.heartbeat.status(self.drive_node).copied();
            let hb_lost = self.has_drive && st.is_none_or(|s| s.timed_out);
            let hb_age = st
                .and_then(|s| s.last_seen)
                .map(|l| now_d.saturating_sub(l).as_secs_f64());
            let emcy = std::mem::take(&mut live.emcy);
            (
                fused,
                age_s,
                newest,
                seq,
                window,
                live.feedback,
                // Operational only when the drive and every other node heard from are.
                live.nmt.get(&self.drive_node.get()).map(|_| {
                    live.nmt
                        .values()
                        .copied()
                        .find(|s| *s != NmtState::Operational)
                        .unwrap_or(NmtState::Operational)
                }),
                hb_lost,
                hb_age,
                emcy,
            )
        };
        let drive_state = feedback.and_then(|f| DriveState::from_statusword(f.statusword).ok());
        let drive_fault = self.has_drive
            && matches!(
                drive_state,
                Some(DriveState::Fault | DriveState::FaultReactionActive)
            );
        let emcy_now = emcy.iter().any(|e| e.error_code != 0);
        for e in &emcy {
            tracing::error!(
                node = %e.node,
                code = format!("{:#06x}", e.error_code),
                what = e.description(),
                register = e.error_register,
                "EMCY"
            );
        }
        let inputs = SafetyInputs {
            fused,
            estimate_age_s: age_s,
            any_channel_fresh: any_fresh,
            drive_fault,
            emcy: emcy_now,
            heartbeat_lost: hb_lost,
        };

        let mut urgent = false;
        while let Ok(r) = self.requests.try_recv() {
            match r {
                ControlRequest::Profile(p) => {
                    if self.supervisor.latched().is_some() {
                        if self.supervisor.clear(&inputs) {
                            tracing::info!("quick stop released by a new profile");
                            self.controller.reset(fused.map(|f| f.omega));
                        } else {
                            tracing::warn!(
                                "new profile taken, but the quick stop stays: a trigger still holds"
                            );
                        }
                    }
                    self.controller.set_profile(*p, t);
                    lock(&self.shared.live).status.profile =
                        self.controller.runner().profile().clone();
                }
                ControlRequest::Stop { quick: true } => {
                    if let Verdict::QuickStop { new: true, .. } =
                        self.supervisor.latch(QuickStopReason::Operator)
                    {
                        self.count_quick_stop(QuickStopReason::Operator);
                        urgent = true;
                    }
                }
                ControlRequest::Stop { quick: false } => {
                    self.controller.set_profile(Profile::hold(), t);
                    lock(&self.shared.live).status.profile = Profile::hold();
                }
            }
        }

        // The drive is enabled only once it has been heard from (heartbeat and TPDO).
        let drive_heard = !self.has_drive || (hb_age.is_some() && drive_state.is_some());
        let verdict = if self.armed {
            self.supervisor.check(&inputs)
        } else if drive_heard && self.supervisor.trigger(&inputs).is_none() {
            self.armed = true;
            tracing::info!("every safety check clear: enabling the drive");
            // The profile starts now, from where the table is (its angle for a move-to), not
            // from the service's start: bring-up took time, and the angle was not known then.
            let profile = self.controller.runner().profile().clone();
            self.controller.set_profile(profile, t);
            Verdict::Run
        } else {
            Verdict::Run
        };
        let quick = match verdict {
            Verdict::QuickStop { reason, new } => {
                if new {
                    self.count_quick_stop(reason);
                    tracing::error!(reason = reason.label(), ?inputs, "QUICK STOP");
                    urgent = true;
                }
                true
            }
            Verdict::Run => false,
        };

        let shutting_down = self.shared.shutdown.load(Ordering::SeqCst);
        if shutting_down && self.shutdown_since.is_none() {
            self.shutdown_since = Some(now_us);
            self.controller.begin_stop();
        }
        let rate = fused.map(|f| f.omega);
        if let Some(s) = encoder {
            self.observe_angle(s, now_us, rate);
        }
        let cmd = self.controller.step_measured(t, rate, window);
        let stop_timeout_us = (self.stop_timeout_s * 1e6).round() as u64;
        let goal = if let Some(since) = self.shutdown_since {
            // Stopped: below the stopped rate for 0.2 s on end (not a zero crossing).
            if self.controller.stop_complete(rate) {
                self.stopped_since.get_or_insert(now_us);
            } else {
                self.stopped_since = None;
            }
            let stopped = self
                .stopped_since
                .is_some_and(|s| now_us.saturating_sub(s) >= 200_000);
            let timed_out = now_us.saturating_sub(since) > stop_timeout_us;
            // The drive is disabled only once the table is stopped, or when the stop timed out,
            // or when there is nothing to stop (never enabled, or no longer in operation).
            let running = self.armed
                && matches!(
                    drive_state,
                    Some(DriveState::OperationEnabled | DriveState::QuickStopActive)
                );
            let done = stopped || timed_out || !running;
            if done && timed_out && !stopped && running {
                tracing::error!(
                    stop_timeout_s = self.stop_timeout_s,
                    rate_rad_s = ?rate,
                    quick_stop = quick,
                    "CONTROLLED STOP TIMED OUT: the table is not stopped; disabling the drive anyway (it may coast)"
                );
            }
            if done {
                Goal::Disabled
            } else if quick {
                // A trigger during the stop (no estimate, a fault, ...): the drive's quick stop
                // brings the table down, and the drive is disabled once it is stopped or the
                // stop timed out; never disabled while it runs (that would let it coast).
                Goal::QuickStop
            } else {
                Goal::OperationEnabled
            }
        } else if quick {
            Goal::QuickStop
        } else if !self.armed {
            Goal::Disabled
        } else {
            Goal::OperationEnabled
        };
        let enabled = drive_state == Some(DriveState::OperationEnabled) || !self.has_drive;
        let (torque, velocity) = if goal == Goal::OperationEnabled && enabled {
            (cmd.torque_nm, cmd.velocity_rad_s)
        } else {
            self.controller.reset(rate);
            (0.0, 0.0)
        };

        self.frames.clear();
        let mut commanded = !self.has_drive;
        if self.has_drive {
            let target = DriveTarget {
                goal,
                torque_nm: torque,
                velocity_rad_s: velocity,
            };
            match self.writer.cycle(
                now_us,
                feedback.as_ref(),
                nmt,
                target,
                urgent,
                &mut self.frames,
            ) {
                Ok(sent) => commanded = sent,
                Err(e) => tracing::error!("drive command not encodable: {e}"),
            }
            for f in &self.frames {
                if let Some(r) = &self.shared.recorder {
                    r.can(now_us, f, true);
                }
                if self.out.try_send(*f).is_err() && !self.out_full_logged {
                    self.out_full_logged = true;
                    tracing::warn!("CAN send queue full or closed: frames dropped");
                }
            }
        }

        // Metrics and status.
        // Frame-to-command: from the newest receipt in an estimate to the first command that
        // goes out after the estimate (the RPDO after the next SYNC).
        if seq != self.last_seq {
            self.last_seq = seq;
            if newest.is_some() {
                self.pending_frame_us = newest;
            }
        }
        if commanded && let Some(n) = self.pending_frame_us.take() {
            let l = seconds(self.shared.now_us().saturating_sub(n));
            m.frame_to_command.observe(l);
            self.stats.frame_to_command.observe(l);
        }
        m.rate_setpoint.set(cmd.reference_rate);
        m.rate_error.set(cmd.error.unwrap_or(0.0));
        m.torque_commanded.set(torque);
        if let Some(f) = feedback {
            m.torque_actual
                .set(ratebench_canopen::cia402::torque_from_permille(
                    f.torque,
                    self.rated_torque_mnm,
                ));
        }
        m.set_drive_state(state_label(drive_state));
        m.drive_heartbeat_age
            .set(hb_age.unwrap_or(f64::INFINITY).min(1e9));
        {
            let mut live = lock(&self.shared.live);
            let s = &mut live.status;
            s.reference_rad_s = cmd.reference_rate;
            s.estimate_age_s = age_s.is_finite().then_some(age_s);
            s.drive_state = state_label(drive_state);
            s.torque_commanded_nm = torque;
            s.profile_segment = self.controller.runner().segment();
            s.quick_stop = self.supervisor.latched();
            s.armed = self.armed;
            s.stopping = self.shutdown_since.is_some();
        }
        let compute = start.elapsed().as_secs_f64();
        m.control_compute.observe(compute);
        self.stats.compute.observe(compute);

        let disabled = !self.has_drive
            || matches!(
                drive_state,
                Some(DriveState::SwitchOnDisabled | DriveState::ReadyToSwitchOn) | None
            );
        if self.shutdown_since.is_some() && goal == Goal::Disabled {
            let since = *self.disabled_since.get_or_insert(now_us);
            // Disabled, or give the drive 1 s to say so (a vanished drive never will).
            if disabled || now_us.saturating_sub(since) > 1_000_000 {
                return Some(RunReport {
                    cycles: self.cycles,
                    quick_stops: self.quick_stops,
                    quick_stop_reasons: std::mem::take(&mut self.reasons),
                    drive_disabled: disabled,
                    record_dropped: 0,
                    loop_stats: std::mem::take(&mut self.stats),
                });
            }
        }
        None
    }

    fn count_quick_stop(&mut self, reason: QuickStopReason) {
        self.quick_stops += 1;
        self.reasons.push((seconds(self.shared.now_us()), reason));
        self.shared
            .metrics
            .quick_stops
            .with_label_values(&[reason.label()])
            .inc();
    }
}

async fn serial_task(shared: Arc<Shared>, settings: Arc<Settings>, index: usize, link: SerialLink) {
    let name = link.config.name.clone();
    let m = shared.metrics.clone();
    let gyro_unit = settings
        .bench
        .channels
        .gyro
        .as_ref()
        .map(|g| g.unit())
        .unwrap_or_default();
    let mut kvh = KvhSamples::new(&link.config, gyro_unit);
    let mut backoff = Backoff::new(Duration::from_millis(50), Duration::from_secs(2));
    let mut opened_before = false;
    let mut buf = vec![0u8; 4096];
    let mut samples = Vec::with_capacity(64);
    let mut last = *kvh.stats();
    loop {
        let mut stream = match link.opener.open().await {
            Ok(s) => s,
            Err(e) => {
                let d = backoff.next_delay();
                tracing::warn!(link = %name, "cannot open: {e}; retrying in {d:?}");
                tokio::time::sleep(d).await;
                continue;
            }
        };
        if !opened_before {
            tracing::info!(link = %name, how = %link.opener.describe(), "link opened");
        } else {
            m.link_reconnects.with_label_values(&[&name]).inc();
            kvh.reopened();
            if let Some(r) = &shared.recorder {
                r.reopen(index, shared.now_us());
            }
            tracing::info!(link = %name, "link reopened");
        }
        opened_before = true;
        backoff.reset();
        loop {
            let n = match stream.read(&mut buf).await {
                Ok(0) => {
                    tracing::warn!(link = %name, "link closed");
                    break;
                }
                Ok(n) => n,
                Err(e) => {
                    tracing::warn!(link = %name, "read failed: {e}");
                    break;
                }
            };
            let t_us = {
                let mut store = lock(&shared.store);
                let t_us = shared.now_us();
                samples.clear();
                kvh.feed(&buf[..n], t_us, &mut samples);
                for s in &samples {
                    store.push(*s);
                }
                t_us
            };
            if let Some(r) = &shared.recorder {
                r.serial(index, t_us, &buf[..n]);
            }
            let s = kvh.stats();
            let l = &[name.as_str()];
            m.link_frames
                .with_label_values(l)
                .inc_by(s.frames - last.frames);
            m.link_crc_errors
                .with_label_values(l)
                .inc_by(s.crc_errors - last.crc_errors);
            m.link_bytes_skipped
                .with_label_values(l)
                .inc_by(s.bytes_skipped - last.bytes_skipped);
            m.link_sequence_gaps
                .with_label_values(l)
                .inc_by(s.sequence_gaps - last.sequence_gaps);
            if s.crc_errors > last.crc_errors {
                tracing::debug!(link = %name, total = s.crc_errors, "KVH CRC errors");
            }
            last = *s;
        }
        let d = backoff.next_delay();
        tokio::time::sleep(d).await;
    }
}

async fn can_task(
    shared: Arc<Shared>,
    opener: Box<dyn CanOpener>,
    name: String,
    mut dispatch: CanDispatch,
    out: mpsc::Receiver<CanFrame>,
    nodes: Vec<u8>,
) {
    let m = shared.metrics.clone();
    let l = [name.as_str()];
    let out = Arc::new(tokio::sync::Mutex::new(out));
    let mut backoff = Backoff::new(Duration::from_millis(50), Duration::from_secs(2));
    let mut opened_before = false;
    loop {
        let (tx, mut rx) = match opener.open().await {
            Ok(p) => p,
            Err(e) => {
                let d = backoff.next_delay();
                tracing::warn!(link = %name, "cannot open: {e}; retrying in {d:?}");
                tokio::time::sleep(d).await;
                continue;
            }
        };
        if opened_before {
            m.link_reconnects.with_label_values(&l).inc();
            tracing::info!(link = %name, "link reopened");
        } else {
            tracing::info!(link = %name, how = %opener.describe(), "link opened");
        }
        opened_before = true;
        backoff.reset();
        let writer = {
            let out = out.clone();
            let name = name.clone();
            tokio::spawn(async move {
                let mut out = out.lock().await;
                while let Some(f) = out.recv().await {
                    if let Err(e) = tx.send(f).await {
                        tracing::warn!(link = %name, "send failed: {e}");
                        return;
                    }
                }
            })
        };
        loop {
            let ev = match rx.recv().await {
                Ok(ev) => ev,
                Err(e) => {
                    tracing::warn!(link = %name, "receive failed: {e}");
                    break;
                }
            };
            match ev {
                ratebench_link::CanEvent::Frame { frame, at } => {
                    let (t_us, msg) = {
                        let mut store = lock(&shared.store);
                        let t_us = store.stamp(shared.us_since_epoch(at));
                        let msg = dispatch.dispatch(&frame, t_us);
                        if let CanMessage::Samples(s) = &msg {
                            for s in s {
                                store.push(*s);
                            }
                        }
                        (t_us, msg)
                    };
                    if let Some(r) = &shared.recorder {
                        r.can(t_us, &frame, false);
                    }
                    m.link_frames.with_label_values(&l).inc();
                    match msg {
                        CanMessage::Drive => lock(&shared.live).feedback = dispatch.feedback,
                        CanMessage::Heartbeat(hb) => {
                            let mut live = lock(&shared.live);
                            let ev = live
                                .heartbeat
                                .on_heartbeat(&hb, Duration::from_micros(t_us));
                            if nodes.contains(&hb.node.get()) {
                                live.nmt.insert(hb.node.get(), hb.state);
                            }
                            drop(live);
                            for e in ev {
                                tracing::info!(link = %name, "heartbeat: {e:?}");
                            }
                        }
                        CanMessage::Emcy(e) => lock(&shared.live).emcy.push(e),
                        CanMessage::Bad(why) => {
                            m.can_rejected_frames.with_label_values(&l).inc();
                            tracing::warn!(link = %name, "bad frame: {why}");
                        }
                        CanMessage::Samples(_) | CanMessage::Other => {}
                    }
                }
                ratebench_link::CanEvent::BusError { description, .. } => {
                    m.can_error_frames.with_label_values(&l).inc();
                    tracing::warn!(link = %name, "bus error: {description}");
                }
                ratebench_link::CanEvent::Rejected(why) => {
                    m.can_rejected_frames.with_label_values(&l).inc();
                    tracing::warn!(link = %name, "rejected input: {why}");
                }
                ratebench_link::CanEvent::Lost(n) => {
                    m.can_frames_lost.with_label_values(&l).inc_by(n);
                    tracing::warn!(link = %name, lost = n, "frames lost (receiver fell behind)");
                }
            }
        }
        writer.abort();
        let _ = writer.await;
        let d = backoff.next_delay();
        tokio::time::sleep(d).await;
    }
}

/// Where the estimation window ending at `t_end` starts (µs). When the estimator runs once per
/// window (`estimator.rate_hz` = 1 / `window_s`), windows follow each other: the next starts at
/// the previous one's end (half a window to two windows back), so tick jitter neither skips nor
/// repeats a sample. Otherwise (sliding windows at a faster rate, the first window, or after a
/// stall) it is the last `window_us`.
pub(crate) fn next_window_start(last_end: Option<u64>, t_end: u64, window_us: u64) -> u64 {
    match last_end {
        Some(e) if e <= t_end && (window_us / 2..=2 * window_us).contains(&(t_end - e)) => e,
        _ => t_end.saturating_sub(window_us),
    }
}

/// A channel's state after a window, and why it is not used: missing (not configured, or never
/// heard from), stale (no sample within its timeout), rejected (fresh, but the estimator gave no
/// usable estimate: its reason, or too few samples in the window), else ok, which is used in
/// the fusion. A fresh channel without an estimate is never shown ok (with weight 0).
pub(crate) fn channel_state(
    configured: bool,
    seen: bool,
    fresh: bool,
    r: Option<&ratebench_estimator::ChannelResult>,
) -> (ChannelState, Option<String>) {
    if !configured {
        return (ChannelState::Missing, Some("not configured".into()));
    }
    if !seen {
        return (ChannelState::Missing, Some("no sample yet".into()));
    }
    if !fresh {
        return (
            ChannelState::Stale,
            Some("no sample within its timeout".into()),
        );
    }
    match r.map(|r| (&r.status, r.n)) {
        Some((ChannelStatus::Used, _)) => (ChannelState::Ok, None),
        Some((ChannelStatus::Rejected(why), _)) => (ChannelState::Rejected, Some(why.clone())),
        Some((ChannelStatus::Missing, n)) => (
            ChannelState::Rejected,
            Some(format!(
                "no estimate in the window: {n} sample(s), too few for its fit"
            )),
        ),
        None => (
            ChannelState::Rejected,
            Some("the estimator does not report it".into()),
        ),
    }
}

async fn estimator_task(
    shared: Arc<Shared>,
    settings: Arc<Settings>,
    mut estimator: Box<dyn RateEstimator>,
) {
    let m = shared.metrics.clone();
    let window_us = (settings.bench.window_s * 1e6).round() as u64;
    let configured = Channel::ALL.map(|c| settings.bench.channels.has(c));
    let mut iv = tokio::time::interval(Duration::from_secs_f64(
        1.0 / settings.service.estimator.rate_hz,
    ));
    iv.set_missed_tick_behavior(MissedTickBehavior::Skip);
    let mut prev = [ChannelState::Missing; 4];
    let mut seq = 0u64;
    // Back-to-back windows start where the last ended (see `next_window_start`): the tangential
    // channel re-anchors its integral to the previous fused rate only across contiguous windows.
    let mut last_end: Option<u64> = None;
    loop {
        iv.tick().await;
        let (t_start, t_end, rows, newest, fresh, seen) = {
            let mut store = lock(&shared.store);
            let t_end = shared.now_us();
            let t_start = next_window_start(last_end, t_end, window_us);
            let (rows, newest) = store.window(t_start, t_end);
            let fresh = Channel::ALL.map(|c| store.fresh(c, t_end));
            let seen = Channel::ALL.map(|c| store.last_before(c, t_end).is_some());
            (t_start, t_end, rows, newest, fresh, seen)
        };
        if t_end < window_us || t_end <= t_start {
            continue;
        }
        last_end = Some(t_end);
        // On the blocking pool, so a slow window never holds up the link readers; a panicking
        // estimator ends the estimates, and the supervisor stops the drive.
        let job = tokio::task::spawn_blocking(move || {
            let t0 = std::time::Instant::now();
            let est = estimator.estimate(seconds(t_start), seconds(t_end), &rows);
            (estimator, est, t0.elapsed().as_secs_f64())
        });
        let est = match job.await {
            Ok((back, est, compute)) => {
                estimator = back;
                m.estimator_compute.observe(compute);
                est
            }
            Err(e) => {
                tracing::error!("the estimator failed: {e}; no more estimates");
                return;
            }
        };
        seq += 1;
        let mut views: [Option<ChannelStatusView>; 4] = Default::default();
        for c in Channel::ALL {
            let i = c.index();
            let r = est.channel(c);
            let (state, reason) = channel_state(configured[i], seen[i], fresh[i], r);
            if state != prev[i] {
                match state {
                    ChannelState::Stale => {
                        m.channel_rejections
                            .with_label_values(&[c.name(), "stale"])
                            .inc();
                        tracing::warn!(channel = c.name(), "channel stale: left out of the fusion");
                    }
                    ChannelState::Rejected => {
                        let label = match r.map(|r| &r.status) {
                            Some(ChannelStatus::Rejected(_)) => "estimator",
                            _ => "too_few_samples",
                        };
                        m.channel_rejections
                            .with_label_values(&[c.name(), label])
                            .inc();
                        tracing::warn!(
                            channel = c.name(),
                            "channel rejected: {}",
                            reason.as_deref().unwrap_or("")
                        );
                    }
                    ChannelState::Ok if prev[i] == ChannelState::Stale => {
                        tracing::info!(channel = c.name(), "channel back: fused again");
                    }
                    _ => {}
                }
                prev[i] = state;
            }
            m.set_channel_state(c, state);
            let used = r.filter(|r| r.status == ChannelStatus::Used);
            let n = [c.name()];
            m.channel_rate
                .with_label_values(&n)
                .set(used.map_or(0.0, |r| r.omega));
            m.channel_uncertainty
                .with_label_values(&n)
                .set(used.map_or(0.0, |r| r.u));
            m.channel_weight
                .with_label_values(&n)
                .set(used.map_or(0.0, |r| r.weight));
            views[i] = Some(ChannelStatusView {
                state,
                reason,
                rate_rad_s: used.map(|r| r.omega),
                uncertainty_rad_s: used.map(|r| r.u),
                weight: used.map_or(0.0, |r| r.weight),
            });
        }
        if let Some(f) = est.fused {
            m.rate.set(f.omega);
            m.rate_uncertainty.set(f.u);
        }
        if let Some(r) = &shared.recorder {
            r.estimate(&est);
        }
        let mut live = lock(&shared.live);
        // A window without a fused rate leaves the last good one in force until it is older
        // than `estimate_timeout_s`: then the supervisor stops the drive.
        if est.fused.is_some() {
            live.estimate = Some(Published {
                t_start_us: t_start,
                t_end_us: t_end,
                newest_frame_us: newest,
                fused: est.fused,
                seq,
            });
        }
        if let Some(f) = est.fused {
            live.status.rate_rad_s = Some(f.omega);
            live.status.uncertainty_rad_s = Some(f.u);
        }
        for (c, v) in Channel::ALL.into_iter().zip(views) {
            if let Some(v) = v {
                live.status.channels.insert(c.name(), v);
            }
        }
    }
}
