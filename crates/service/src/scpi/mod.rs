//! The SCPI server (`[service.scpi]`, port 5025 by convention): IEEE 488.2 / SCPI program
//! messages over TCP, one line each, for the test scripts labs already have (pyvisa's
//! `TCPIP::<host>::5025::SOCKET`, LabVIEW, MATLAB). `docs/scpi.md` is its manual.
//!
//! - Each connection is a session of its own: an [`Interpreter`] with its status registers,
//!   error queue and profile under construction ([`commands::Session`]).
//! - Motion goes where the HTTP API's goes: a profile checked by `Profile::validate` and
//!   `controller::check_limits`, then the control loop's request/answer path
//!   (`Shared::request`), so a latched quick stop, shutdown and the limits refuse an SCPI
//!   command exactly as they refuse `POST /profile` (here as -221 / -222 in the error queue).
//! - Authentication: with `service.token` set (required off loopback), a session must send
//!   `SYSTem:AUTHenticate "<token>"` before any command that changes state (-203 until then).
//! - Framing: a message ends at LF (a CR before it is white space). A message longer than
//!   `max_line_bytes` is discarded up to its LF and queued as -363 "Input buffer overrun";
//!   memory per connection stays bounded by that limit. A connection without a complete
//!   message for `idle_timeout_s` is closed, and so is one above `max_clients`.
//! - Metrics: `ratebench_scpi_connections` (open now), `ratebench_scpi_connections_total`,
//!   `ratebench_scpi_messages_total`, `ratebench_scpi_errors_total` (entries queued in any
//!   session's error queue), `ratebench_scpi_rejected_total{reason}` (`too_many_clients`,
//!   `line_too_long`, `idle_timeout`).
//!
//! - Sequences (`SEQuence:...`, [`jobs`]): started through the [`jobs::SequenceJobs`] the
//!   hosting command passed to [`crate::run_with`], their paths resolved by
//!   [`jobs::resolve_paths`] under `sequence_root`, or from loopback clients only.
//!
//! The interpreter is synchronous: each batch of messages runs on tokio's blocking pool, where
//! a motion command waits (at most [`ANSWER_TIMEOUT`]) for the control loop's answer.

mod commands;
pub mod jobs;

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use prometheus::{IntCounter, IntCounterVec, IntGauge, Opts, Registry};
use ratebench_scpi::{Code, Error, Interpreter, Table};
use sha2::{Digest, Sha256};
use subtle::ConstantTimeEq;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::Semaphore;
use tokio::task::JoinSet;
use tokio::time::Instant;
use tokio_util::sync::CancellationToken;

use crate::config::{ControlConfig, ScpiConfig, Settings};
use crate::error::ServiceError;
use crate::runtime::shared::Shared;

use commands::Session;

/// How long a motion command waits for the control loop's answer (it answers within a cycle).
pub(crate) const ANSWER_TIMEOUT: Duration = Duration::from_secs(2);
/// How long a response may take to be written before the connection is dropped.
const WRITE_TIMEOUT: Duration = Duration::from_secs(10);
/// How long the server waits for its sessions to end at shutdown.
const DRAIN_TIMEOUT: Duration = Duration::from_secs(2);

/// The server's metrics.
#[derive(Clone)]
struct ScpiMetrics {
    open: IntGauge,
    accepted: IntCounter,
    messages: IntCounter,
    errors: IntCounter,
    rejected: IntCounterVec,
}

impl ScpiMetrics {
    fn new(r: &Registry) -> Result<Self, prometheus::Error> {
        let open = IntGauge::new("ratebench_scpi_connections", "SCPI connections open now.")?;
        let accepted = IntCounter::new(
            "ratebench_scpi_connections_total",
            "SCPI connections accepted (and served).",
        )?;
        let messages = IntCounter::new(
            "ratebench_scpi_messages_total",
            "SCPI program messages (lines) run.",
        )?;
        let errors = IntCounter::new(
            "ratebench_scpi_errors_total",
            "Entries queued in the SCPI sessions' error queues.",
        )?;
        let rejected = IntCounterVec::new(
            Opts::new(
                "ratebench_scpi_rejected_total",
                "SCPI input refused, by reason: too_many_clients, line_too_long, idle_timeout.",
            ),
            &["reason"],
        )?;
        r.register(Box::new(open.clone()))?;
        r.register(Box::new(accepted.clone()))?;
        r.register(Box::new(messages.clone()))?;
        r.register(Box::new(errors.clone()))?;
        r.register(Box::new(rejected.clone()))?;
        for reason in ["too_many_clients", "line_too_long", "idle_timeout"] {
            rejected.with_label_values(&[reason]);
        }
        Ok(ScpiMetrics {
            open,
            accepted,
            messages,
            errors,
            rejected,
        })
    }
}

/// What every session shares.
pub(crate) struct Context {
    shared: Arc<Shared>,
    runtime: tokio::runtime::Handle,
    control: ControlConfig,
    max_segments: usize,
    token_digest: Option<[u8; 32]>,
    model: String,
    serial: String,
    sequences: Option<Arc<dyn jobs::SequenceJobs>>,
    sequence_root: Option<std::path::PathBuf>,
}

impl Context {
    /// Whether `token` is the configured one: their SHA-256 digests compared in constant
    /// time (so the time taken depends neither on where they differ nor on their length).
    fn token_matches(&self, token: &str) -> bool {
        self.token_digest
            .is_some_and(|want| bool::from(digest(token).ct_eq(&want)))
    }
}

fn digest(s: &str) -> [u8; 32] {
    Sha256::digest(s.as_bytes()).into()
}

/// The bound SCPI listener, not yet serving.
struct Bound {
    listener: TcpListener,
    config: ScpiConfig,
    /// Where it listens.
    local_addr: SocketAddr,
}

/// Binds and serves `[service.scpi]` until `done` (see [`bind`] and [`spawn`]); without the
/// section, the task ends at once.
pub(crate) async fn start(
    settings: &Settings,
    shared: &Arc<Shared>,
    sequences: Option<Arc<dyn jobs::SequenceJobs>>,
    done: &CancellationToken,
) -> Result<tokio::task::JoinHandle<()>, ServiceError> {
    match bind(settings).await? {
        Some(b) => spawn(b, settings, shared.clone(), sequences, done.clone()),
        None => Ok(tokio::spawn(async {})),
    }
}

/// Binds `[service.scpi] listen` when the section is present; refuses a non-loopback address
/// without `service.token` (the configuration check refuses it first; this checks the
/// address actually bound).
async fn bind(settings: &Settings) -> Result<Option<Bound>, ServiceError> {
    let Some(config) = settings.service.scpi.clone() else {
        return Ok(None);
    };
    let listen_err = |source| ServiceError::Listen {
        addr: config.listen.clone(),
        source,
    };
    let addr = config.listen_addr().ok_or_else(|| {
        listen_err(std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            "not an IP address and port",
        ))
    })?;
    let listener = TcpListener::bind(addr).await.map_err(listen_err)?;
    let local_addr = listener.local_addr().map_err(listen_err)?;
    if !local_addr.ip().is_loopback() && settings.service.token.is_none() {
        return Err(ServiceError::Config(ratebench_core::ConfigError::Invalid {
            file: settings.bench.file.clone(),
            key: "service.token".into(),
            value: "(absent)".into(),
            allowed: format!("a token: SCPI would listen on {local_addr}, which is not loopback"),
        }));
    }
    Ok(Some(Bound {
        listener,
        config,
        local_addr,
    }))
}

/// Serves `bound` until `done`; then closes every session (waiting up to [`DRAIN_TIMEOUT`]).
fn spawn(
    bound: Bound,
    settings: &Settings,
    shared: Arc<Shared>,
    sequences: Option<Arc<dyn jobs::SequenceJobs>>,
    done: CancellationToken,
) -> Result<tokio::task::JoinHandle<()>, ServiceError> {
    let metrics = ScpiMetrics::new(&shared.registry)?;
    let ctx = Arc::new(Context {
        shared,
        runtime: tokio::runtime::Handle::current(),
        control: settings.service.control,
        max_segments: settings.service.max_profile_segments,
        token_digest: settings.service.token.as_deref().map(digest),
        model: bound.config.model.clone(),
        serial: bound.config.serial.clone(),
        sequences,
        sequence_root: bound.config.sequence_root.clone(),
    });
    tracing::info!(
        listen = %bound.local_addr,
        authentication = ctx.token_digest.is_some(),
        "SCPI server listening"
    );
    Ok(tokio::spawn(serve(bound, ctx, metrics, done)))
}

async fn serve(bound: Bound, ctx: Arc<Context>, metrics: ScpiMetrics, done: CancellationToken) {
    let table = Arc::new(commands::table());
    let slots = Arc::new(Semaphore::new(bound.config.max_clients));
    let limits = Limits {
        max_line: bound.config.max_line_bytes,
        idle: Duration::from_secs_f64(bound.config.idle_timeout_s),
    };
    let mut sessions = JoinSet::new();
    loop {
        tokio::select! {
            () = done.cancelled() => break,
            Some(_) = sessions.join_next(), if !sessions.is_empty() => {}
            accepted = bound.listener.accept() => match accepted {
                Ok((stream, peer)) => {
                    let Ok(slot) = slots.clone().try_acquire_owned() else {
                        metrics.rejected.with_label_values(&["too_many_clients"]).inc();
                        tracing::warn!(
                            %peer,
                            max_clients = bound.config.max_clients,
                            "SCPI connection refused: service.scpi.max_clients reached"
                        );
                        drop(stream);
                        continue;
                    };
                    metrics.accepted.inc();
                    let conn = Connection {
                        interp: Some(new_interpreter(&table, &ctx, peer)),
                        metrics: metrics.clone(),
                        limits,
                        peer,
                    };
                    let done = done.clone();
                    sessions.spawn(async move {
                        conn.run(stream, done).await;
                        drop(slot);
                    });
                }
                Err(e) => {
                    // Out of file descriptors, or a connection reset before it was taken:
                    // wait a little rather than spin.
                    tracing::warn!("SCPI accept failed: {e}");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                }
            },
        }
    }
    let _ = tokio::time::timeout(DRAIN_TIMEOUT, async {
        while sessions.join_next().await.is_some() {}
    })
    .await;
    sessions.abort_all();
}

fn new_interpreter(
    table: &Arc<Table<Session>>,
    ctx: &Arc<Context>,
    peer: SocketAddr,
) -> Interpreter<Session> {
    let loopback = peer.ip().to_canonical().is_loopback();
    let mut interp = Interpreter::new(table.clone(), Session::new(ctx.clone(), loopback));
    interp.require_authentication(ctx.token_digest.is_some());
    interp
}

#[derive(Debug, Clone, Copy)]
struct Limits {
    max_line: usize,
    idle: Duration,
}

/// One client connection.
struct Connection {
    /// `None` only while a batch runs on the blocking pool.
    interp: Option<Interpreter<Session>>,
    metrics: ScpiMetrics,
    limits: Limits,
    peer: SocketAddr,
}

impl Connection {
    async fn run(mut self, mut stream: TcpStream, done: CancellationToken) {
        self.metrics.open.inc();
        tracing::info!(peer = %self.peer, "SCPI session opened");
        let mut framer = Framer::new(self.limits.max_line);
        let mut buf = vec![0u8; 4096];
        let mut deadline = Instant::now() + self.limits.idle;
        let why = loop {
            let n = tokio::select! {
                () = done.cancelled() => break "the service is stopping",
                () = tokio::time::sleep_until(deadline) => {
                    self.metrics.rejected.with_label_values(&["idle_timeout"]).inc();
                    break "no complete message within service.scpi.idle_timeout_s";
                }
                r = stream.read(&mut buf) => match r {
                    Ok(0) => break "closed by the client",
                    Ok(n) => n,
                    Err(_) => break "read error",
                },
            };
            let frames = framer.push(buf.get(..n).unwrap_or(&[]));
            if frames.is_empty() {
                continue;
            }
            deadline = Instant::now() + self.limits.idle;
            let Some(out) = self.execute(frames).await else {
                break "the session's task failed";
            };
            if out.is_empty() {
                continue;
            }
            match tokio::time::timeout(WRITE_TIMEOUT, stream.write_all(out.as_bytes())).await {
                Ok(Ok(())) => {}
                Ok(Err(_)) => break "write error",
                Err(_) => break "the client did not read its responses",
            }
        };
        self.metrics.open.dec();
        tracing::info!(peer = %self.peer, "SCPI session closed: {why}");
    }

    /// Runs `frames` in order on the blocking pool (a motion command waits there for the
    /// control loop); the responses, or `None` if the task failed.
    async fn execute(&mut self, frames: Vec<Frame>) -> Option<String> {
        let mut interp = self.interp.take()?;
        let max_line = self.limits.max_line;
        let before = interp.status().errors_total();
        let messages = frames
            .iter()
            .filter(|f| matches!(f, Frame::Message(_)))
            .count();
        let overruns = frames.len() - messages;
        let joined = tokio::task::spawn_blocking(move || {
            let mut out = String::new();
            for f in frames {
                match f {
                    Frame::Message(m) => out.push_str(&interp.execute_bytes(&m)),
                    Frame::Overrun => interp.status_mut().push_error(Error::new(
                        Code::INPUT_BUFFER_OVERRUN,
                        format!(
                            "a message longer than service.scpi.max_line_bytes = {max_line} bytes was discarded"
                        ),
                    )),
                }
            }
            (interp, out)
        })
        .await;
        let (interp, out) = joined.ok()?;
        self.metrics.messages.inc_by(messages as u64);
        self.metrics
            .errors
            .inc_by(interp.status().errors_total().saturating_sub(before));
        if overruns > 0 {
            self.metrics
                .rejected
                .with_label_values(&["line_too_long"])
                .inc_by(overruns as u64);
            tracing::warn!(peer = %self.peer, max_line, "SCPI message too long: discarded");
        }
        self.interp = Some(interp);
        Some(out)
    }
}

/// What the framer found in the bytes received.
#[derive(Debug, Clone, PartialEq, Eq)]
enum Frame {
    /// A complete message, its LF included.
    Message(Vec<u8>),
    /// A message over the limit began (it is discarded up to its LF).
    Overrun,
}

/// Splits the byte stream into messages at LF, with at most `max` bytes held.
#[derive(Debug)]
struct Framer {
    max: usize,
    pending: Vec<u8>,
    /// Inside an overlong message: discarding up to the next LF.
    discarding: bool,
}

impl Framer {
    fn new(max: usize) -> Self {
        Framer {
            max,
            pending: Vec::new(),
            discarding: false,
        }
    }

    fn push(&mut self, mut bytes: &[u8]) -> Vec<Frame> {
        let mut frames = Vec::new();
        while !bytes.is_empty() {
            let lf = bytes.iter().position(|&b| b == b'\n');
            let (chunk, rest) = match lf {
                Some(i) => bytes.split_at(i + 1),
                None => (bytes, &[][..]),
            };
            bytes = rest;
            let complete = lf.is_some();
            if self.discarding {
                self.discarding = !complete;
                continue;
            }
            if self.pending.len() + chunk.len() > self.max {
                self.pending.clear();
                self.discarding = !complete;
                frames.push(Frame::Overrun);
                continue;
            }
            self.pending.extend_from_slice(chunk);
            if complete {
                frames.push(Frame::Message(std::mem::take(&mut self.pending)));
            }
        }
        frames
    }
}

#[cfg(test)]
mod tests;
