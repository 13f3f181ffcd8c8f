//! The service's tasks and [`run`].
//!
//! - one reader per link ([`serial`], [`can`]): serial links decode KVH frames
//!   ([`crate::links::KvhSamples`]); the CAN link sorts frames into encoder and accelerometer
//!   samples, drive feedback, heartbeats and EMCYs. A link that fails or ends is reopened with
//!   exponential back-off (50 ms doubling to 2 s, [`reconnect`]), counted in
//!   `ratebench_link_reconnects_total`.
//! - the estimator ([`estimator`]), on `tokio::time::interval` at its rate
//!   (`MissedTickBehavior::Skip`): each tick takes the window of the fresh channels that
//!   follows the last one and ends `window_lag_s` before now (after a stall it catches up) and
//!   estimates it on tokio's blocking pool (so a slow window does not hold up the link
//!   readers).
//! - the control loop ([`control`], [`decide`], [`timing`]), at its rate: the supervisor, the
//!   controller and the drive writer, one cycle each period. With `timing = "thread"` (the
//!   default) it runs on a dedicated OS thread that sleeps to absolute deadlines
//!   (`std::thread::sleep`, hrtimer-backed on Linux; a cycle that starts more than a period
//!   late is a deadline miss, and the schedule restarts from now instead of bursting), with
//!   its timer slack at 1 ns and, with `realtime_priority` 1 to 99, in `SCHED_FIFO` (refused at
//!   start when the process may not); with `timing = "tokio"` it runs on
//!   `tokio::time::interval` with `MissedTickBehavior::Skip` (tokio's timer has 1 ms
//!   resolution: at most 1 kHz; the tests drive it on the paused clock). Either way the
//!   period, the compute time and the misses are measured into
//!   `ratebench_control_loop_period_seconds`, `ratebench_control_compute_seconds` and
//!   `ratebench_control_deadline_misses_total`.
//! - the CAN writer, which sends what the control loop queues (SYNC, RPDOs, NMT).
//! - which estimate feeds what: the controller acts on the *fresh rate* ([`fresh`]), a
//!   per-sample Kalman filter on the gyro that the control loop runs on every gyro sample
//!   received since its last cycle, when its newest sample is at most 5 ms old; otherwise (no
//!   gyro with a fixed sigma, a silent gyro) on a control window cut at now
//!   ([`control_window`], with a window lag), else on the window estimate. The *window ML estimate*
//!   stays the certified rate: `/status`'s `rate_rad_s` and `uncertainty_rad_s`,
//!   `ratebench_rate_radians_per_second`, the recording, the safety supervisor (no estimate,
//!   uncertainty, trip rate) and the stop's "at rest". The fresh rate and its own u are
//!   exported as `fresh_rate_rad_s` / `fresh_uncertainty_rad_s` and
//!   `ratebench_fresh_rate_radians_per_second` / `..._uncertainty_...`.
//! - [`shared`]: the state the tasks share (the sample store, the live state, the recorder).
//! - the HTTP API ([`crate::http`]), and the SCPI server (`crate::scpi`) when
//!   `[service.scpi]` is configured: both end after the control loop's stop.
//!
//! Time: every receipt is stamped in µs since the run's epoch on the host's monotonic clock
//! (`tokio::time::Instant`, so the tests' paused clock drives it): a serial read when it
//! returns, a CAN frame when the link read the bytes that completed it (a burst of frames read
//! at once shares that time, rather than each taking the time the reader got round to it). The
//! receipt is taken while holding the sample store's lock, strictly after the time the latest
//! window was cut at ([`crate::samples::SampleStore::receipt`]); the samples are stamped at
//! their source's time (see `serial` and `can`), and one stamped before the end of a window
//! already cut is dropped and counted, so that a window's end splits the samples exactly into
//! those before it and those after it; this is what lets a recording replay bit for bit. The
//! windows end `[service.estimator] window_lag_s` before they are cut, to give the samples
//! time to arrive (the trade-off: the estimator's module docs).
//!
//! A window without a fused rate (every channel missing or rejected) leaves the last fused rate
//! in force; when that was cut longer than `estimate_timeout_s` ago, the supervisor's "no
//! estimate" trigger commands the quick stop.
//!
//! Start-up: the drive is kept disabled until every safety trigger is clear (a fused estimate
//! within the bounds, the drive's heartbeat, no fault); then the drive writer brings it to
//! operation enabled and the profile runs. After that, any trigger latches a quick stop.
//! Shutdown (the `shutdown` future): the controller ramps to rate 0 under the acceleration
//! limit, the drive is disabled (switch on disabled); then the link readers and the estimator
//! are cancelled and awaited, the CAN writer first sends what the control loop queued last,
//! the HTTP server ends its requests, the recorder writes what it holds, and [`run`] returns
//! `Ok`.

pub(crate) mod boot;
mod can;
mod control;
mod control_window;
mod decide;
mod drive_error;
mod estimator;
mod fresh;
pub(crate) mod history;
mod reconnect;
mod serial;
pub(crate) mod shared;
mod timing;

#[cfg(test)]
mod decide_tests;

use std::future::Future;
use std::net::SocketAddr;
use std::sync::Arc;
use std::sync::mpsc as std_mpsc;
use std::time::Duration;

use prometheus::Registry;
use ratebench_canopen::boot::BootSet;
use ratebench_canopen::heartbeat::HeartbeatConsumer;
use ratebench_canopen::master::MasterHeartbeat;
use ratebench_estimator::RateEstimator;
use socketcan::CanFrame;
use tokio::net::TcpListener;
use tokio::sync::mpsc;
use tokio::task::JoinSet;
use tokio_util::sync::CancellationToken;

use crate::config::Settings;
use crate::error::ServiceError;
use crate::links::{CanDispatch, Links};
use crate::metrics::Metrics;
use crate::record::{RecordWriter, Recorder};
use crate::samples::SampleStore;

pub use boot::{BootView, NodeBootView};
pub use control::RunReport;
#[cfg(test)]
pub(crate) use estimator::{channel_state, next_window_start};
pub use shared::{ChannelStatusView, DriveErrorView, ProfileSummary, Status};
use shared::{Shared, lock};

/// Frames the control loop may queue for the CAN writer before it drops (and logs) them.
const CAN_QUEUE: usize = 4096;
/// How long the HTTP server may take to end its requests at shutdown.
const HTTP_DRAIN_TIMEOUT: Duration = Duration::from_secs(2);

/// Options of [`run`] beside the configuration.
#[derive(Default)]
pub struct RunOptions {
    /// A listener already bound (tests bind port 0); else `service.listen` is bound.
    pub listener: Option<TcpListener>,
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

/// The recorder of `record`, if any, and its writer (finished at the end of `run`).
fn open_recorder(
    settings: &Settings,
    record: Option<&RecordOptions>,
    metrics: &Metrics,
) -> Result<(Option<Recorder>, Option<RecordWriter>), ServiceError> {
    let Some(r) = record else {
        return Ok((None, None));
    };
    let (rec, w) = Recorder::create(
        &r.dir,
        settings,
        &r.config_text,
        &r.config_path,
        settings.service.can.as_ref().map(|c| c.name.as_str()),
        settings.service.record_queue,
        metrics.record_dropped.clone(),
    )?;
    Ok((Some(rec), Some(w)))
}

/// The virtual bench's truth, tracked per window (and written to `truth.csv` when recording).
fn truth_track(
    links: &Links,
    record: Option<&RecordOptions>,
) -> Result<Option<crate::truth::TruthTrack>, ServiceError> {
    match links.truth.clone() {
        Some(f) => Ok(Some(crate::truth::TruthTrack::new(
            f,
            record.map(|r| r.dir.as_path()),
        )?)),
        None => Ok(None),
    }
}

/// Runs the service until `shutdown` completes, then stops the table under the acceleration
/// limit, disables the drive and returns. `estimator` is the configured method, built by the
/// caller (`ratebench_estimator::build`).
///
/// The HTTP API on the listener (see the `http` module's rules on tokens): `GET /metrics` (the
/// registry, text format), `GET /status` ([`Status`] as JSON, with a [`ProfileSummary`]),
/// `GET /profile` (the profile in force as JSON), `POST /profile` (a
/// `ratebench_core::profile::Profile` as JSON; 202, or 400 naming what is wrong, or 409
/// during shutdown, while a quick stop is latched and while the drive is in fault), `POST
/// /stop` (to rate 0 under the acceleration limit; `?quick=true`: quick stop), `POST /reset`
/// (clears a latched quick stop when no trigger holds and the table is at rest, after the
/// drive's fault reset when it is in fault; else 409 naming what holds). State-changing
/// requests need `Content-Type: application/json`, an allowed `Origin` if any and a `Host`
/// naming this service (else 415/403, counted); preflights are refused. When a
/// token is configured every request needs `Authorization: Bearer <token>` (else 401,
/// counted); off loopback a token is required, or `run` refuses to start.
///
/// Errors: a listen address that cannot be bound, a non-loopback listener without a token, a
/// recording folder that cannot be written, links that do not match the configuration, a
/// control thread that cannot start or take its `realtime_priority`.
pub async fn run(
    settings: Settings,
    links: Links,
    estimator: Box<dyn RateEstimator>,
    registry: Registry,
    options: RunOptions,
    shutdown: impl Future<Output = ()> + Send,
) -> Result<RunReport, ServiceError> {
    run_with(
        settings, links, estimator, registry, options, None, shutdown,
    )
    .await
}

/// [`run`], with the runner of the sequences that SCPI's `SEQuence:RUN` starts
/// ([`crate::SequenceJobs`]; `ratebench run` passes the one of `ratebench sequence run`).
pub async fn run_with(
    settings: Settings,
    links: Links,
    estimator: Box<dyn RateEstimator>,
    registry: Registry,
    options: RunOptions,
    sequences: Option<Arc<dyn crate::SequenceJobs>>,
    shutdown: impl Future<Output = ()> + Send,
) -> Result<RunReport, ServiceError> {
    let settings = Arc::new(settings);
    let metrics = new_metrics(&settings, &registry)?;
    check_links(&settings, &links)?;
    let listener = listen(&settings, options.listener).await?;
    let (recorder, record_writer) = open_recorder(&settings, options.record.as_ref(), &metrics)?;
    let (req_tx, req_rx) = std_mpsc::channel();
    let shared = Arc::new(Shared::new(
        SampleStore::new(settings.timeouts_us(), keep_us(&settings))
            .with_lag(settings.window_lag_us()),
        shared::Live::new(heartbeat(&settings), settings.profile.clone()),
        metrics,
        registry,
        recorder,
        req_tx,
    ));
    log_start(&settings, &links, &listener.local_addr);

    // Cancelled in this order at shutdown: the control loop's stop, then the tasks that feed
    // it, then the HTTP server. Dropped early (an error), the guards cancel the last two.
    let stop = CancellationToken::new();
    let tasks_done = CancellationToken::new();
    let http_done = CancellationToken::new();
    let tasks_guard = tasks_done.clone().drop_guard();
    let http_guard = http_done.clone().drop_guard();

    let scpi = crate::scpi::start(&settings, &shared, sequences, &http_done).await?;
    let (out_tx, out_rx) = mpsc::channel::<CanFrame>(CAN_QUEUE);
    let boot = boot_setup(&settings)?;
    let truth = truth_track(&links, options.record.as_ref())?;
    let mut tasks = spawn_tasks(
        &shared,
        &settings,
        links,
        (estimator, truth),
        (out_rx, out_tx.clone()),
        boot,
        &tasks_done,
    )?;
    let router = crate::http::router(shared.clone(), http_access(&settings, listener.local_addr));
    let addr = listener.local_addr.to_string();
    let http = crate::http::spawn(
        listener.listener,
        router,
        shared.clone(),
        http_read_timeout(&settings),
        http_done,
    )
    .map_err(|source| ServiceError::Listen { addr, source })?;
    let has_drive = settings.service.can.is_some();
    let core = control::ControlCore::new(
        &settings,
        shared.clone(),
        req_rx,
        out_tx,
        has_drive,
        stop.clone(),
    )?;
    let c = &settings.service.control;
    let mut control = timing::start_control(core, c.timing, c.period_s(), c.realtime_priority);

    tokio::pin!(shutdown);
    let report = tokio::select! {
        r = &mut control => r,
        () = &mut shutdown => {
            tracing::info!("shutdown requested: decelerating under the acceleration limit");
            stop.cancel();
            control.await
        }
    };
    let mut report = report?;
    shared.close_requests();
    // The control loop has ended, so its frame queue is closed: the CAN writer sends what is
    // left in it, then the links and the estimator end.
    drop(tasks_guard);
    while let Some(r) = tasks.join_next().await {
        if let Err(source) = r
            && source.is_panic()
        {
            tracing::error!("a task of the service panicked: {source}");
        }
    }
    drop(http_guard);
    let _ = tokio::time::timeout(HTTP_DRAIN_TIMEOUT, http).await;
    let _ = tokio::time::timeout(HTTP_DRAIN_TIMEOUT, scpi).await;
    if let Some(w) = record_writer {
        // The recorder's senders live in `shared`: drop it once every task has ended.
        drop(shared);
        report.record_dropped = tokio::task::spawn_blocking(move || w.finish())
            .await
            .map_err(|source| ServiceError::Join {
                task: "recorder",
                source,
            })??;
    }
    log_stopped(&report);
    Ok(report)
}

/// Who may use the HTTP API and what it accepts, from the settings.
fn http_access(settings: &Settings, local_addr: SocketAddr) -> crate::http::Access {
    crate::http::Access {
        token: settings.service.token.clone(),
        allowed_origins: settings.service.allowed_origins.clone(),
        allowed_hosts: settings.service.allowed_hosts.clone(),
        local_addr: Some(local_addr),
        control: settings.service.control,
        max_segments: settings.service.max_profile_segments,
        max_bytes: settings.service.max_profile_bytes,
        read_timeout: http_read_timeout(settings),
    }
}

fn http_read_timeout(settings: &Settings) -> std::time::Duration {
    std::time::Duration::from_millis(settings.service.http_read_timeout_ms)
}

/// The last line: stopped, and whether the drive was confirmed disabled.
fn log_stopped(report: &RunReport) {
    if report.drive_disabled {
        tracing::info!(
            cycles = report.cycles,
            quick_stops = report.quick_stops,
            "ratebench service stopped, drive disabled"
        );
    } else {
        tracing::error!(
            cycles = report.cycles,
            quick_stops = report.quick_stops,
            "ratebench service stopped, but the drive could NOT be confirmed disabled (lost, or \
             it did not report switch on disabled): check the drive before approaching the table"
        );
    }
}

/// The metrics of the configured links, registered in `registry`.
fn new_metrics(settings: &Settings, registry: &Registry) -> Result<Metrics, ServiceError> {
    let svc = &settings.service;
    let serial: Vec<&str> = svc.serial.iter().map(|s| s.name.as_str()).collect();
    let can: Vec<&str> = svc.can.iter().map(|c| c.name.as_str()).collect();
    Ok(Metrics::new(registry, &serial, &can)?)
}

/// Refuses links that do not match the configuration.
fn check_links(settings: &Settings, links: &Links) -> Result<(), ServiceError> {
    let svc = &settings.service;
    if links.can.is_none() && svc.can.is_some() {
        return Err(ServiceError::Links(
            "[service.can] is configured but no CAN link was given (set service.can.link)".into(),
        ));
    }
    if links.serial.len() != svc.serial.len() {
        return Err(ServiceError::Links(format!(
            "{} serial links configured, {} given",
            svc.serial.len(),
            links.serial.len()
        )));
    }
    Ok(())
}

/// The API's listener and its address.
struct Listening {
    listener: TcpListener,
    local_addr: SocketAddr,
}

/// Binds `service.listen` unless a listener is given; refuses a non-loopback address without
/// a token.
async fn listen(
    settings: &Settings,
    given: Option<TcpListener>,
) -> Result<Listening, ServiceError> {
    let listen_err = |source| ServiceError::Listen {
        addr: settings.listen.to_string(),
        source,
    };
    let listener = match given {
        Some(l) => l,
        None => TcpListener::bind(settings.listen)
            .await
            .map_err(listen_err)?,
    };
    let local_addr = listener.local_addr().map_err(listen_err)?;
    token_off_loopback(settings, "the API", local_addr)?;
    Ok(Listening {
        listener,
        local_addr,
    })
}

/// Refuses `local_addr`, the address `what` (the API, SCPI) is bound to, when it is not
/// loopback and `service.token` is not set: the check of the address actually bound, which a
/// configured `0.0.0.0` or a host name only shows once bound.
pub(crate) fn token_off_loopback(
    settings: &Settings,
    what: &str,
    local_addr: std::net::SocketAddr,
) -> Result<(), ServiceError> {
    if local_addr.ip().is_loopback() || settings.service.token.is_some() {
        return Ok(());
    }
    Err(ServiceError::Config(ratebench_core::ConfigError::Invalid {
        file: settings.bench.file.clone(),
        key: "service.token".into(),
        value: "(absent)".into(),
        allowed: format!("a token: {what} would listen on {local_addr}, which is not loopback"),
    }))
}

/// How long the sample store keeps samples, µs: a window, the longest channel timeout and 1 s.
fn keep_us(settings: &Settings) -> u64 {
    let timeouts = settings.timeouts_us();
    settings.window_us()
        + settings.window_lag_us()
        + timeouts.iter().copied().max().unwrap_or(0)
        + 1_000_000
}

/// The heartbeat consumer, watching the drive when there is one.
fn heartbeat(settings: &Settings) -> HeartbeatConsumer {
    let mut heartbeat = HeartbeatConsumer::new();
    if settings.service.can.is_some() {
        heartbeat.watch(
            settings.drive_node,
            Duration::from_secs_f64(settings.service.heartbeat_timeout_s),
            Duration::ZERO,
        );
    }
    heartbeat
}

/// The start-up line: which links were opened, and how.
fn log_start(settings: &Settings, links: &Links, addr: &SocketAddr) {
    let svc = &settings.service;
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
    if let (Some(c), Some(can)) = (&links.can, &svc.can) {
        described.push(format!("{} ({})", can.name, c.describe()));
    }
    tracing::info!(
        links = %described.join(", "),
        listen = %addr,
        method = %svc.estimator.method,
        control_hz = svc.control.rate_hz,
        timing = ?svc.control.timing,
        "ratebench service starting"
    );
}

/// The boot-up of `[[service.can.node]]` and the master heartbeat of `service.can.master`,
/// when configured.
fn boot_setup(
    settings: &Settings,
) -> Result<Option<(BootSet, Option<MasterHeartbeat>)>, ServiceError> {
    let Some(can) = &settings.service.can else {
        return Ok(None);
    };
    let Some(master) = &can.master else {
        return Ok(None);
    };
    let bad = |e: ratebench_canopen::Error| {
        ServiceError::Config(ratebench_core::ConfigError::Invalid {
            file: settings.bench.file.clone(),
            key: "service.can.node".into(),
            value: "(set)".into(),
            allowed: e.to_string(),
        })
    };
    let set = BootSet::new(&can.node, master, can.boot_options(), Duration::ZERO).map_err(bad)?;
    let hb = MasterHeartbeat::new(master).map_err(bad)?;
    Ok(Some((set, Some(hb))))
}

/// Spawns a reader per link, the boot-up and the estimator, each ending at `done`. `out` is
/// the CAN writer's queue (its receiver, and a sender for the boot-up).
fn spawn_tasks(
    shared: &Arc<Shared>,
    settings: &Arc<Settings>,
    links: Links,
    (estimator, truth): (Box<dyn RateEstimator>, Option<crate::truth::TruthTrack>),
    (out, out_tx): (mpsc::Receiver<CanFrame>, mpsc::Sender<CanFrame>),
    boot: Option<(BootSet, Option<MasterHeartbeat>)>,
    done: &CancellationToken,
) -> Result<JoinSet<()>, ServiceError> {
    let mut tasks = JoinSet::new();
    for (i, link) in links.serial.into_iter().enumerate() {
        tasks.spawn(serial::serial_task(
            shared.clone(),
            settings.clone(),
            i,
            link,
            done.clone(),
        ));
    }
    if let Some(opener) = links.can {
        let name = settings.service.can.as_ref().map(|c| c.name.clone());
        let boot_tx = boot.map(|(set, hb)| {
            let nodes: Vec<u8> = set.nodes().iter().map(|b| b.node().get()).collect();
            lock(&shared.live).status.boot = boot::BootView::initial(&nodes);
            let (tx, rx) = mpsc::unbounded_channel();
            let sdo_timeout = settings
                .service
                .can
                .as_ref()
                .map_or(Duration::from_millis(500), |c| c.boot_options().sdo_timeout);
            tasks.spawn(boot::boot_task(
                shared.clone(),
                (set, hb),
                Some((settings.drive_node, sdo_timeout)),
                rx,
                out_tx,
                done.clone(),
            ));
            tx
        });
        tasks.spawn(can::can_task(
            shared.clone(),
            opener,
            name.unwrap_or_default(),
            CanDispatch::from_settings(settings)?,
            out,
            can::BusNodes {
                nodes: settings.bus_nodes(),
                boot: boot_tx,
                tap: links.can_tap,
            },
            done.clone(),
        ));
    }
    tasks.spawn(estimator::estimator_task(
        shared.clone(),
        settings.clone(),
        (estimator, truth),
        done.clone(),
    ));
    Ok(tasks)
}
