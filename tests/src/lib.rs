//! Whole-system tests of ratebench live in `tests/tests/`; this library holds their shared
//! helpers.
//!
//! The harness ([`System::start`]) runs the service the way `ratebench run --virtual` does
//! (`crates/cli/src/commands/run.rs`): the virtual bench of `ratebench-devices` started in this
//! process with [`ratebench_virtual::start_virtual`] (its KVH IMU on a pty, its
//! CANopen nodes behind the virtual slcan adapter on a pty, or on a SocketCAN interface), the
//! configured estimator built with [`ratebench_estimator::build`], and
//! [`ratebench_service::run`] with a fresh registry. The only differences from the command are
//! the listener (bound to port 0, so tests do not collide), the shutdown future (a channel
//! instead of SIGTERM) and the seed of the bench (set per test). Everything a test then looks
//! at comes from the outside: HTTP (`/metrics`, `/status`, `/profile`), the bench's truth and
//! its bus, and the recording folder.
//!
//! The bench profile (`devices/virtual-bench.toml`, `devices/bench.toml` and its encoder table)
//! is compiled into the test binaries ([`BENCH_FILES`]) and written to a temporary folder per
//! run, so a test binary needs no file of the source tree (the vcan VM runs it alone).
//!
//! Every run holds [`exclusive`]: the virtual bench runs in real time (a physics thread, the
//! IMU thread, the control thread), and two of them at once on a 2-core machine would test the
//! scheduler rather than ratebench.
//!
//! Tools: a test that needs an external tool ([`find_tool`]) prints `SKIPPED: ...` and returns
//! when it is missing, unless `RATEBENCH_REQUIRE_TOOLS=1`, which makes that a failure.

#![deny(missing_docs)]

use std::collections::{BTreeMap, BTreeSet};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use embedded_can::Frame as _;
use prometheus::Registry;
use ratebench_devices::{CanBusChoice, CanEndpoint, TrueState, VirtualBench};
use ratebench_link::{CanEvent, CanRx};
use ratebench_service::{RecordOptions, RunOptions, RunReport, ServiceError};
use socketcan::CanFrame;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::sync::oneshot;
use tokio::task::JoinHandle;

/// What can go wrong in the harness (the tests turn these into failures).
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum HarnessError {
    /// The service refused to start or failed.
    #[error("service: {0}")]
    Service(#[from] ServiceError),
    /// A file or socket operation failed.
    #[error("{what}: {source}")]
    Io {
        /// What was being done.
        what: String,
        /// The OS error.
        source: std::io::Error,
    },
    /// The bench configuration could not be prepared.
    #[error("bench configuration: {0}")]
    Config(String),
    /// An HTTP exchange went wrong (no answer, not HTTP).
    #[error("HTTP {request}: {why}")]
    Http {
        /// The request line.
        request: String,
        /// What was wrong.
        why: String,
    },
    /// A `/metrics` line does not parse.
    #[error("/metrics line {line_no} {line:?}: {why}")]
    Metrics {
        /// Line number, from 1.
        line_no: usize,
        /// The line.
        line: String,
        /// What was wrong.
        why: &'static str,
    },
    /// A recording file does not parse.
    #[error("{path} line {line_no}: {why}")]
    Recording {
        /// The file.
        path: String,
        /// Line number, from 1.
        line_no: usize,
        /// What was wrong.
        why: String,
    },
    /// The service task ended abnormally (panicked or was cancelled).
    #[error("the service task: {0}")]
    Join(String),
}

fn io(what: impl Into<String>) -> impl FnOnce(std::io::Error) -> HarnessError {
    let what = what.into();
    move |source| HarnessError::Io { what, source }
}

// --- the bench files ------------------------------------------------------------------------

/// The virtual bench's files, compiled in: (file name, contents). `virtual-bench.toml` names
/// `bench.toml`, which names `encoder_sys.csv`, all relative to their folder.
pub const BENCH_FILES: [(&str, &str); 3] = [
    (
        "virtual-bench.toml",
        include_str!("../../devices/virtual-bench.toml"),
    ),
    ("bench.toml", include_str!("../../devices/bench.toml")),
    (
        "encoder_sys.csv",
        include_str!("../../devices/encoder_sys.csv"),
    ),
];

/// Writes [`BENCH_FILES`] into `dir` with the profile's `seed` replaced, and returns the path
/// of `virtual-bench.toml`.
pub fn write_bench_files(dir: &Path, seed: u64) -> Result<PathBuf, HarnessError> {
    for (name, text) in BENCH_FILES {
        let text = if name == "virtual-bench.toml" {
            let mut t: toml::Table = text
                .parse()
                .map_err(|e| HarnessError::Config(format!("{name}: {e}")))?;
            let seed = i64::try_from(seed)
                .map_err(|_| HarnessError::Config(format!("seed {seed} is not a TOML integer")))?;
            t.insert("seed".into(), seed.into());
            toml::to_string(&t).map_err(|e| HarnessError::Config(format!("{name}: {e}")))?
        } else {
            text.to_string()
        };
        let p = dir.join(name);
        std::fs::write(&p, text).map_err(io(format!("writing {}", p.display())))?;
    }
    Ok(dir.join("virtual-bench.toml"))
}

/// Merges `over` into `base`, tables key by key, other values replaced.
pub fn merge(base: &mut toml::Table, over: &toml::Table) {
    for (k, v) in over {
        match (base.get_mut(k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge(b, o),
            _ => {
                base.insert(k.clone(), v.clone());
            }
        }
    }
}

/// The timeouts the tests run with, on top of
/// [`ratebench_virtual::DEFAULT_SERVICE`].
///
/// The defaults (50 ms channel and estimate timeouts, 0.5 s heartbeat) are right for a release
/// build on a quiet host. Here the whole bench and the service run in one debug-build process,
/// and with both cores busy elsewhere (two CPU hogs beside the test) that process was seen to
/// go 0.25 s, once 0.5 s, without taking a sample from any link (the drive's heartbeat silent
/// 1.5 s): with 0.25 s and then 0.5 s timeouts that stopped the table in 1 of 4 and 1 of 3
/// runs, in the middle of a tracking test. 1 s (and 2 s for the heartbeat) is still under every
/// fault the tests inject (≥ 2.5 s), so each is still seen as one, and the timing checks
/// measure from the timeout actually configured.
pub const TEST_TIMEOUTS: &str = r#"
heartbeat_timeout_s = 2.0
[channel_timeout_s]
gyro = 1.0
tangential = 1.0
centripetal = 1.0
encoder = 1.0
[control]
estimate_timeout_s = 1.0
"#;

// --- the service under test -----------------------------------------------------------------

/// How to run the service.
#[derive(Debug, Clone)]
pub struct SystemOptions {
    /// Seed of the virtual bench (its simulated run and its random faults).
    pub seed: u64,
    /// Where the CANopen nodes go (default: as the profile says: slcan over a pty).
    pub can: CanBusChoice,
    /// TOML documents merged into the `[service]` table, in order (on top of `DEFAULT_SERVICE`).
    pub service: Vec<String>,
    /// Record into this folder.
    pub record: Option<PathBuf>,
    /// The address to bind the API to (port 0: any free port).
    pub bind: SocketAddr,
}

impl SystemOptions {
    /// The defaults with `seed`: slcan over a pty (as the profile says), [`TEST_TIMEOUTS`],
    /// loopback.
    ///
    /// `RATEBENCH_SYSTEM_CAN=memory` puts the nodes on an in-memory bus instead (no slcan
    /// adapter, no pty): a diagnostic, to tell a fault of the slcan path from one of the rest.
    pub fn new(seed: u64) -> Self {
        let can = match std::env::var("RATEBENCH_SYSTEM_CAN").as_deref() {
            Ok("memory") => CanBusChoice::Memory(ratebench_link::MemoryBus::new(
                "system-test",
                ratebench_devices::MEMORY_BUS_CAPACITY,
            )),
            _ => CanBusChoice::FromConfig,
        };
        SystemOptions {
            seed,
            can,
            service: vec![TEST_TIMEOUTS.to_string()],
            record: None,
            bind: SocketAddr::from(([127, 0, 0, 1], 0)),
        }
    }

    /// Adds a TOML document to the `[service]` overrides (its keys win over earlier ones).
    pub fn service(mut self, toml: &str) -> Self {
        self.service.push(toml.to_string());
        self
    }
}

/// One sample of the bench's truth, stamped with the host's clock at receipt.
#[derive(Debug, Clone, Copy)]
pub struct TruthSample {
    /// When the test saw it.
    pub at: Instant,
    /// The state.
    pub state: TrueState,
}

/// Every true state the bench published (one per physics step), collected by a task.
#[derive(Debug, Clone, Default)]
pub struct TruthLog(Arc<Mutex<Vec<TruthSample>>>);

impl TruthLog {
    fn start(bench: &VirtualBench) -> (TruthLog, JoinHandle<()>) {
        let log = TruthLog::default();
        let mut rx = bench.subscribe();
        let l = log.clone();
        let task = tokio::spawn(async move {
            while rx.changed().await.is_ok() {
                let state = *rx.borrow_and_update();
                let at = Instant::now();
                l.lock().push(TruthSample { at, state });
            }
        });
        (log, task)
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Vec<TruthSample>> {
        self.0.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// The samples seen in `[from, to)`.
    pub fn between(&self, from: Instant, to: Instant) -> Vec<TruthSample> {
        self.lock()
            .iter()
            .filter(|s| s.at >= from && s.at < to)
            .copied()
            .collect()
    }

    /// Every sample so far.
    pub fn all(&self) -> Vec<TruthSample> {
        self.lock().clone()
    }

    /// The samples of `[from, to)`, checked to be a fair picture of that span: the physics
    /// advanced in real time over it (its own clock covered at least 90 % of the wall-clock
    /// span: the bench resyncs, skipping time, when it falls 200 ms behind) and the test saw at
    /// least `min` steps of it (a starved test task sees only some of the 1 kHz steps; the
    /// others are lost to it, not to the bench).
    pub fn measured(
        &self,
        from: Instant,
        to: Instant,
        min: usize,
    ) -> Result<Vec<TruthSample>, String> {
        let got = self.between(from, to);
        let wall = to.duration_since(from).as_secs_f64();
        let span = match (got.first(), got.last()) {
            (Some(a), Some(b)) => b.state.true_time_s - a.state.true_time_s,
            _ => 0.0,
        };
        if got.len() < min || span < 0.9 * wall - 0.01 {
            return Err(format!(
                "the truth over {wall:.3} s: {} steps seen (need {min}), spanning {span:.3} s of the physics' time: the bench did not run in real time, or the test was starved",
                got.len()
            ));
        }
        Ok(got)
    }
}

/// A frame seen on the bench's CAN bus by a monitor, stamped at receipt.
#[derive(Debug, Clone, Copy)]
pub struct BusFrame {
    /// When the monitor got it.
    pub at: Instant,
    /// The frame.
    pub frame: CanFrame,
}

/// Every frame on the bench's bus (the memory bus behind the slcan adapter), collected by a
/// task: what the nodes send, and what the service's frames become once the adapter has put
/// them on the bus (what the drive receives).
#[derive(Debug, Clone, Default)]
pub struct BusLog(Arc<Mutex<Vec<BusFrame>>>);

impl BusLog {
    fn start(mut rx: CanRx) -> (BusLog, JoinHandle<()>) {
        let log = BusLog::default();
        let l = log.clone();
        let task = tokio::spawn(async move {
            while let Ok(ev) = rx.recv().await {
                if let CanEvent::Frame { frame, at } = ev {
                    l.0.lock()
                        .unwrap_or_else(|e| e.into_inner())
                        .push(BusFrame {
                            at: at.into_std(),
                            frame,
                        });
                }
            }
        });
        (log, task)
    }

    /// Every frame so far.
    pub fn all(&self) -> Vec<BusFrame> {
        self.0.lock().unwrap_or_else(|e| e.into_inner()).clone()
    }
}

/// The service running against the virtual bench.
pub struct System {
    /// The bench (its truth, its fault handles, its bus).
    pub bench: VirtualBench,
    /// Where the API listens.
    pub addr: SocketAddr,
    /// The registry the service's metrics are in.
    pub registry: Registry,
    /// The truth, as the bench published it.
    pub truth: TruthLog,
    /// The bench's bus (`None` when the nodes are on SocketCAN).
    pub bus: Option<BusLog>,
    /// The effective configuration text (bench + service).
    pub config_text: String,
    /// When the service was started.
    pub started: Instant,
    stop: Option<oneshot::Sender<()>>,
    join: JoinHandle<Result<RunReport, ServiceError>>,
    helpers: Vec<JoinHandle<()>>,
    _files: tempfile::TempDir,
}

/// What [`System::stop`] returns.
#[derive(Debug)]
pub struct Stopped {
    /// The service's report.
    pub report: RunReport,
    /// The truth over the whole run.
    pub truth: Vec<TruthSample>,
    /// The bench's bus over the whole run.
    pub bus: Vec<BusFrame>,
    /// The true state after the service returned.
    pub last: TrueState,
    /// The folder of the bench's configuration files (a recording names it as its source):
    /// removed when this is dropped.
    pub config_dir: tempfile::TempDir,
}

static EXCLUSIVE: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

/// Held by a test for as long as it runs a virtual bench (see the crate docs).
pub async fn exclusive() -> tokio::sync::MutexGuard<'static, ()> {
    init_logs();
    EXCLUSIVE.lock().await
}

/// Logs to the test's output with `RUST_LOG` (e.g. `RUST_LOG=ratebench_service=info`).
pub fn init_logs() {
    if std::env::var_os("RUST_LOG").is_some() {
        let _ = tracing_subscriber::fmt()
            .with_env_filter(tracing_subscriber::EnvFilter::from_default_env())
            .with_test_writer()
            .try_init();
    }
}

impl System {
    /// Starts the virtual bench and the service on it, as `ratebench run --virtual` does.
    pub async fn start(options: SystemOptions) -> Result<System, HarnessError> {
        let files = tempfile::Builder::new()
            .prefix("ratebench-system-")
            .tempdir()
            .map_err(io("creating a temporary folder"))?;
        let path = write_bench_files(files.path(), options.seed)?;
        let mut service: toml::Table = ratebench_virtual::DEFAULT_SERVICE
            .parse()
            .map_err(|e| HarnessError::Config(format!("DEFAULT_SERVICE: {e}")))?;
        for text in &options.service {
            let over: toml::Table = text
                .parse()
                .map_err(|e| HarnessError::Config(format!("service overrides {text:?}: {e}")))?;
            merge(&mut service, &over);
        }
        let v = ratebench_virtual::start_virtual(&path, Some(service), options.can).await?;
        let settings = v.settings;
        let method = settings.service.estimator.method;
        let estimator = ratebench_estimator::build(method, &settings.bench)
            .map_err(|e| HarnessError::Config(format!("estimator: {e}")))?;
        let listener = tokio::net::TcpListener::bind(options.bind)
            .await
            .map_err(io(format!("binding {}", options.bind)))?;
        let mut addr = listener
            .local_addr()
            .map_err(io("the listener's address"))?;
        if addr.ip().is_unspecified() {
            addr.set_ip(std::net::Ipv4Addr::LOCALHOST.into());
        }
        let record = options.record.map(|dir| RecordOptions {
            dir,
            config_text: v.config_text.clone(),
            config_path: v.config_path.clone(),
        });
        let (truth, truth_task) = TruthLog::start(&v.bench);
        let mut helpers = vec![truth_task];
        let bus = match v.bench.can() {
            Some(CanEndpoint::Slcan { bus, .. }) | Some(CanEndpoint::Memory(bus)) => {
                let (log, task) = BusLog::start(bus.monitor());
                helpers.push(task);
                Some(log)
            }
            _ => None,
        };
        let registry = Registry::new();
        let (stop, stop_rx) = oneshot::channel::<()>();
        let r = registry.clone();
        let links = v.links;
        let started = Instant::now();
        let join = tokio::spawn(async move {
            ratebench_service::run(
                settings,
                links,
                estimator,
                r,
                RunOptions {
                    listener: Some(listener),
                    record,
                },
                async move {
                    let _ = stop_rx.await;
                },
            )
            .await
        });
        Ok(System {
            bench: v.bench,
            addr,
            registry,
            truth,
            bus,
            config_text: v.config_text,
            started,
            stop: Some(stop),
            join,
            helpers,
            _files: files,
        })
    }

    /// Whether the service has returned already (it should not, before [`System::stop`]).
    pub fn service_ended(&self) -> bool {
        self.join.is_finished()
    }

    /// Asks the service to stop (as SIGTERM does), waits for it (at most `timeout`), then
    /// shuts the bench down.
    pub async fn stop(mut self, timeout: Duration) -> Result<Stopped, HarnessError> {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
        let joined = tokio::time::timeout(timeout, &mut self.join).await;
        let last = self.bench.true_state();
        let truth = self.truth.all();
        let bus = self.bus.as_ref().map(BusLog::all).unwrap_or_default();
        for h in &self.helpers {
            h.abort();
        }
        self.bench.shutdown().await;
        let report = match joined {
            Err(_) => {
                self.join.abort();
                return Err(HarnessError::Join(format!(
                    "the service did not return within {timeout:?} of the stop request"
                )));
            }
            Ok(Err(e)) => return Err(HarnessError::Join(e.to_string())),
            Ok(Ok(r)) => r?,
        };
        Ok(Stopped {
            report,
            truth,
            bus,
            last,
            config_dir: self._files,
        })
    }

    /// `GET path`.
    pub async fn get(&self, path: &str) -> Result<HttpResponse, HarnessError> {
        http(self.addr, "GET", path, None, None).await
    }

    /// `POST path` with a JSON body.
    pub async fn post(&self, path: &str, body: &str) -> Result<HttpResponse, HarnessError> {
        http(self.addr, "POST", path, None, Some(body)).await
    }

    /// `GET /metrics`, parsed.
    pub async fn scrape(&self) -> Result<Scrape, HarnessError> {
        let r = self.get("/metrics").await?;
        r.expect_status(200, "GET /metrics")?;
        Scrape::parse(&r.body)
    }

    /// `GET /status`, parsed.
    pub async fn status(&self) -> Result<serde_json::Value, HarnessError> {
        let r = self.get("/status").await?;
        r.expect_status(200, "GET /status")?;
        r.json()
    }

    /// Posts a profile (JSON, the structure of a profile file) and checks it is accepted;
    /// returns the host's time half-way through the exchange (when the service took it, to
    /// within half the round trip) and the round trip.
    pub async fn post_profile(&self, json: &str) -> Result<(Instant, Duration), HarnessError> {
        let t0 = Instant::now();
        let r = self.post("/profile", json).await?;
        let rtt = t0.elapsed();
        r.expect_status(202, "POST /profile")?;
        Ok((t0 + rtt / 2, rtt))
    }

    /// Polls `/status` (every 20 ms) until `pred` holds, or `timeout` passes (`None`).
    pub async fn wait_status(
        &self,
        timeout: Duration,
        mut pred: impl FnMut(&serde_json::Value) -> bool,
    ) -> Result<Option<serde_json::Value>, HarnessError> {
        let end = Instant::now() + timeout;
        loop {
            let s = self.status().await?;
            if pred(&s) {
                return Ok(Some(s));
            }
            if Instant::now() >= end {
                return Ok(None);
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }

    /// Waits until the service has armed (every safety check clear, the drive enabled) and the
    /// drive reports "operation enabled", or `timeout` passes; returns the last `/status`.
    pub async fn wait_running(
        &self,
        timeout: Duration,
    ) -> Result<Result<serde_json::Value, serde_json::Value>, HarnessError> {
        let ok = |s: &serde_json::Value| {
            s["armed"] == true
                && s["drive_state"] == "operation_enabled"
                && s["quick_stop"].is_null()
        };
        match self.wait_status(timeout, ok).await? {
            Some(s) => Ok(Ok(s)),
            None => Ok(Err(self.status().await?)),
        }
    }

    /// For tests: [`System::start`], then [`System::wait_running`] for up to 15 s.
    ///
    /// # Panics
    /// If the system does not start, `/status` cannot be read, or the drive is not running by
    /// then (the message carries the last `/status`).
    pub async fn start_running(options: SystemOptions) -> System {
        let sys = System::start(options)
            .await
            .expect("start the service on the virtual bench");
        let running = sys
            .wait_running(Duration::from_secs(15))
            .await
            .expect("GET /status");
        assert!(
            running.is_ok(),
            "the service never enabled the drive: {running:?}"
        );
        sys
    }
}

// --- HTTP -------------------------------------------------------------------------------------

/// An HTTP response.
#[derive(Debug, Clone)]
pub struct HttpResponse {
    /// Status code.
    pub status: u16,
    /// Headers, names lower-cased.
    pub headers: Vec<(String, String)>,
    /// Body (UTF-8, lossy).
    pub body: String,
}

impl HttpResponse {
    /// The first header `name` (lower case).
    pub fn header(&self, name: &str) -> Option<&str> {
        self.headers
            .iter()
            .find(|(k, _)| k == name)
            .map(|(_, v)| v.as_str())
    }

    /// An error unless the status is `want`.
    pub fn expect_status(&self, want: u16, what: &str) -> Result<(), HarnessError> {
        if self.status == want {
            Ok(())
        } else {
            Err(HarnessError::Http {
                request: what.to_string(),
                why: format!("status {} (expected {want}): {}", self.status, self.body),
            })
        }
    }

    /// The body as JSON.
    pub fn json(&self) -> Result<serde_json::Value, HarnessError> {
        serde_json::from_str(&self.body).map_err(|e| HarnessError::Http {
            request: "JSON body".into(),
            why: format!("{e}: {:?}", self.body),
        })
    }
}

/// One HTTP/1.1 exchange over a new connection (`Connection: close`), with an optional bearer
/// token and JSON body; at most 10 s.
pub async fn http(
    addr: SocketAddr,
    method: &str,
    path: &str,
    token: Option<&str>,
    body: Option<&str>,
) -> Result<HttpResponse, HarnessError> {
    let request = format!("{method} {path}");
    let err = |why: String| HarnessError::Http {
        request: request.clone(),
        why,
    };
    let mut req =
        format!("{method} {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\nAccept: */*\r\n");
    if let Some(t) = token {
        req.push_str(&format!("Authorization: Bearer {t}\r\n"));
    }
    let body = body.unwrap_or("");
    if method != "GET" {
        req.push_str(&format!(
            "Content-Type: application/json\r\nContent-Length: {}\r\n",
            body.len()
        ));
    }
    req.push_str("\r\n");
    req.push_str(body);
    let exchange = async {
        let mut s = tokio::net::TcpStream::connect(addr)
            .await
            .map_err(|e| err(format!("connect: {e}")))?;
        s.write_all(req.as_bytes())
            .await
            .map_err(|e| err(format!("write: {e}")))?;
        let mut raw = Vec::new();
        s.read_to_end(&mut raw)
            .await
            .map_err(|e| err(format!("read: {e}")))?;
        Ok::<_, HarnessError>(raw)
    };
    let raw = tokio::time::timeout(Duration::from_secs(10), exchange)
        .await
        .map_err(|_| err("no complete answer within 10 s".into()))??;
    let split = raw
        .windows(4)
        .position(|w| w == b"\r\n\r\n")
        .ok_or_else(|| err(format!("no end of headers in {} bytes", raw.len())))?;
    let head = String::from_utf8_lossy(&raw[..split]).into_owned();
    let mut lines = head.split("\r\n");
    let status_line = lines.next().unwrap_or_default();
    let status: u16 = status_line
        .strip_prefix("HTTP/1.1 ")
        .and_then(|r| r.get(..3))
        .and_then(|c| c.parse().ok())
        .ok_or_else(|| err(format!("bad status line {status_line:?}")))?;
    let headers: Vec<(String, String)> = lines
        .filter_map(|l| l.split_once(':'))
        .map(|(k, v)| (k.trim().to_ascii_lowercase(), v.trim().to_string()))
        .collect();
    let mut body = raw[split + 4..].to_vec();
    let chunked = headers
        .iter()
        .any(|(k, v)| k == "transfer-encoding" && v.eq_ignore_ascii_case("chunked"));
    if chunked {
        body = dechunk(&body).ok_or_else(|| err("bad chunked body".into()))?;
    }
    Ok(HttpResponse {
        status,
        headers,
        body: String::from_utf8_lossy(&body).into_owned(),
    })
}

fn dechunk(mut b: &[u8]) -> Option<Vec<u8>> {
    let mut out = Vec::new();
    loop {
        let eol = b.windows(2).position(|w| w == b"\r\n")?;
        let size_text = std::str::from_utf8(&b[..eol]).ok()?;
        let size = usize::from_str_radix(size_text.split(';').next()?.trim(), 16).ok()?;
        b = &b[eol + 2..];
        if size == 0 {
            return Some(out);
        }
        out.extend_from_slice(b.get(..size)?);
        b = b.get(size + 2..)?;
    }
}

// --- /metrics ---------------------------------------------------------------------------------

/// One sample of a scrape.
#[derive(Debug, Clone, PartialEq)]
pub struct MetricSample {
    /// Metric name (with `_bucket`, `_sum`, `_count` for histograms).
    pub name: String,
    /// Labels.
    pub labels: BTreeMap<String, String>,
    /// Value.
    pub value: f64,
}

/// A parsed `/metrics` text (the Prometheus text format 0.0.4).
#[derive(Debug, Clone, Default)]
pub struct Scrape {
    /// The samples, in order.
    pub samples: Vec<MetricSample>,
    /// `# TYPE` of each family.
    pub types: BTreeMap<String, String>,
    /// The text.
    pub text: String,
}

impl Scrape {
    /// Parses the text format.
    pub fn parse(text: &str) -> Result<Scrape, HarnessError> {
        let mut s = Scrape {
            text: text.to_string(),
            ..Scrape::default()
        };
        for (i, line) in text.lines().enumerate() {
            let bad = |why: &'static str| HarnessError::Metrics {
                line_no: i + 1,
                line: line.to_string(),
                why,
            };
            if line.trim().is_empty() {
                continue;
            }
            if let Some(rest) = line.strip_prefix("# TYPE ") {
                let (name, kind) = rest
                    .split_once(' ')
                    .ok_or_else(|| bad("TYPE without a type"))?;
                s.types.insert(name.to_string(), kind.trim().to_string());
                continue;
            }
            if line.starts_with('#') {
                continue;
            }
            let (series, value) = line.rsplit_once(' ').ok_or_else(|| bad("no value"))?;
            let value: f64 = match value {
                "+Inf" => f64::INFINITY,
                "-Inf" => f64::NEG_INFINITY,
                v => v.parse().map_err(|_| bad("the value is not a number"))?,
            };
            let (name, labels) = match series.split_once('{') {
                None => (series.to_string(), BTreeMap::new()),
                Some((name, rest)) => {
                    let inner = rest
                        .strip_suffix('}')
                        .ok_or_else(|| bad("no closing brace"))?;
                    (
                        name.to_string(),
                        parse_labels(inner).ok_or_else(|| bad("bad labels"))?,
                    )
                }
            };
            s.samples.push(MetricSample {
                name,
                labels,
                value,
            });
        }
        Ok(s)
    }

    /// The value of the series `name{labels}` (labels given must match; others may exist).
    pub fn get(&self, name: &str, labels: &[(&str, &str)]) -> Option<f64> {
        self.samples
            .iter()
            .find(|m| {
                m.name == name
                    && labels
                        .iter()
                        .all(|(k, v)| m.labels.get(*k).map(String::as_str) == Some(*v))
            })
            .map(|m| m.value)
    }

    /// The sum over every series of `name` matching `labels`.
    pub fn sum(&self, name: &str, labels: &[(&str, &str)]) -> f64 {
        self.samples
            .iter()
            .filter(|m| {
                m.name == name
                    && labels
                        .iter()
                        .all(|(k, v)| m.labels.get(*k).map(String::as_str) == Some(*v))
            })
            .map(|m| m.value)
            .sum()
    }

    /// Every sample name in the scrape.
    pub fn names(&self) -> BTreeSet<String> {
        self.samples.iter().map(|m| m.name.clone()).collect()
    }
}

fn parse_labels(mut s: &str) -> Option<BTreeMap<String, String>> {
    let mut out = BTreeMap::new();
    loop {
        s = s.trim_start_matches(',').trim_start();
        if s.is_empty() {
            return Some(out);
        }
        let (k, rest) = s.split_once("=\"")?;
        let mut v = String::new();
        let mut chars = rest.char_indices();
        let end = loop {
            let (i, c) = chars.next()?;
            match c {
                '\\' => match chars.next()?.1 {
                    'n' => v.push('\n'),
                    o => v.push(o),
                },
                '"' => break i,
                o => v.push(o),
            }
        };
        out.insert(k.trim().to_string(), v);
        s = &rest[end + 1..];
    }
}

// --- tools ------------------------------------------------------------------------------------

/// Whether a missing prerequisite is a failure (`RATEBENCH_REQUIRE_TOOLS=1`) rather than a skip.
pub fn tools_required() -> bool {
    std::env::var("RATEBENCH_REQUIRE_TOOLS").is_ok_and(|v| v == "1")
}

/// Prints a skip notice, or panics when `RATEBENCH_REQUIRE_TOOLS=1`.
pub fn skip_or_fail(test: &str, why: &str) {
    if tools_required() {
        panic!("{test}: {why}, and RATEBENCH_REQUIRE_TOOLS=1 makes that a failure");
    }
    println!("SKIPPED: {test}: {why}");
}

/// Finds an executable on the `PATH`; `None` (after [`skip_or_fail`] with `install`) when it
/// is missing.
pub fn find_tool(test: &str, name: &str, install: &str) -> Option<PathBuf> {
    let found = std::env::var_os("PATH").and_then(|path| {
        std::env::split_paths(&path)
            .map(|dir| dir.join(name))
            .find(|candidate| candidate.is_file())
    });
    if found.is_none() {
        skip_or_fail(test, &format!("{name} not installed ({install})"));
    }
    found
}

// --- the recording ----------------------------------------------------------------------------

/// One line of a recording's `can-<link>.log`.
#[derive(Debug, Clone, Copy)]
pub struct LoggedFrame {
    /// µs since the run's epoch (the service's clock).
    pub t_us: u64,
    /// The frame.
    pub frame: CanFrame,
    /// Sent by the service (`T`) rather than received (`R`).
    pub sent: bool,
}

/// Reads a recording's CAN log.
pub fn read_can_log(path: &Path) -> Result<Vec<LoggedFrame>, HarnessError> {
    let text = std::fs::read_to_string(path).map_err(io(format!("reading {}", path.display())))?;
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let e: ratebench_candump::Entry<CanFrame> =
            ratebench_candump::parse_line(line, i as u64 + 1).map_err(|e| {
                HarnessError::Recording {
                    path: path.display().to_string(),
                    line_no: i + 1,
                    why: e.to_string(),
                }
            })?;
        if let ratebench_candump::Record::Frame(frame) = e.record {
            out.push(LoggedFrame {
                t_us: e.timestamp_us,
                frame,
                sent: e.direction == Some(ratebench_candump::Direction::Tx),
            });
        }
    }
    Ok(out)
}

/// One row of a recording's `estimates.csv`: the window and the fused rate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EstimateRow {
    /// Window start, s (the service's clock).
    pub t_start: f64,
    /// Window end, s.
    pub t_end: f64,
    /// Fused rate, rad/s (`None`: no estimate for this window).
    pub omega: Option<f64>,
}

/// Reads the time and fused columns of an estimates CSV.
pub fn read_estimates(path: &Path) -> Result<Vec<EstimateRow>, HarnessError> {
    let text = std::fs::read_to_string(path).map_err(io(format!("reading {}", path.display())))?;
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate().skip(1) {
        let bad = |why: &str| HarnessError::Recording {
            path: path.display().to_string(),
            line_no: i + 1,
            why: why.to_string(),
        };
        let f: Vec<&str> = line.split(',').collect();
        if f.len() < 4 {
            return Err(bad("fewer than 4 fields"));
        }
        let num = |s: &str| s.parse::<f64>().map_err(|_| bad("a field is not a number"));
        out.push(EstimateRow {
            t_start: num(f[0])?,
            t_end: num(f[1])?,
            omega: if f[2].is_empty() {
                None
            } else {
                Some(num(f[2])?)
            },
        });
    }
    Ok(out)
}

// --- CANopen on the wire ----------------------------------------------------------------------

/// The drive's node-ID in the virtual bench's profile.
pub const DRIVE_NODE: u32 = 1;

/// The controlword of an RPDO1 frame of the drive (COB-ID 0x200 + node; the controlword is its
/// first mapped object, 16 bits little-endian, in every mapping the profile uses).
pub fn controlword(frame: &CanFrame) -> Option<u16> {
    let id = match frame.id() {
        embedded_can::Id::Standard(s) => u32::from(s.as_raw()),
        embedded_can::Id::Extended(_) => return None,
    };
    if id != 0x200 + DRIVE_NODE || frame.data().len() < 2 {
        return None;
    }
    Some(u16::from_le_bytes([frame.data()[0], frame.data()[1]]))
}

/// Whether a controlword is the CiA 402 "quick stop" command (bit 1 set, bit 2 clear: xxxx x01x
/// without the fault-reset bit), e.g. 0x0002.
pub fn is_quick_stop(cw: u16) -> bool {
    cw & 0x0086 == 0x0002
}

/// The 11-bit identifier of a standard frame.
pub fn std_id(frame: &CanFrame) -> Option<u16> {
    match frame.id() {
        embedded_can::Id::Standard(s) => Some(s.as_raw()),
        embedded_can::Id::Extended(_) => None,
    }
}

// --- statistics -------------------------------------------------------------------------------

/// Mean and root-mean-square deviation of `e` from `target`.
pub fn mean_rms(values: &[f64], target: f64) -> (f64, f64) {
    let n = values.len().max(1) as f64;
    let mean = values.iter().sum::<f64>() / n;
    let rms = (values.iter().map(|v| (v - target).powi(2)).sum::<f64>() / n).sqrt();
    (mean, rms)
}

/// Least-squares fit of `y ≈ a·sin(ω t) + b·cos(ω t) + c`: returns (amplitude, phase, offset,
/// rms residual), with `y ≈ A·sin(ω t + φ) + c`.
pub fn fit_sinusoid(t: &[f64], y: &[f64], omega: f64) -> (f64, f64, f64, f64) {
    let mut m = [[0.0f64; 3]; 3];
    let mut v = [0.0f64; 3];
    for (&ti, &yi) in t.iter().zip(y) {
        let x = [(omega * ti).sin(), (omega * ti).cos(), 1.0];
        for ((row, vr), xr) in m.iter_mut().zip(v.iter_mut()).zip(x) {
            *vr += xr * yi;
            for (mc, xc) in row.iter_mut().zip(x) {
                *mc += xr * xc;
            }
        }
    }
    let p = solve3(m, v);
    let (a, b, c) = (p[0], p[1], p[2]);
    let n = t.len().max(1) as f64;
    let rss: f64 = t
        .iter()
        .zip(y)
        .map(|(&ti, &yi)| (yi - a * (omega * ti).sin() - b * (omega * ti).cos() - c).powi(2))
        .sum();
    (a.hypot(b), b.atan2(a), c, (rss / n).sqrt())
}

fn solve3(mut m: [[f64; 3]; 3], mut v: [f64; 3]) -> [f64; 3] {
    for col in 0..3 {
        let piv = (col..3)
            .max_by(|&a, &b| m[a][col].abs().total_cmp(&m[b][col].abs()))
            .unwrap_or(col);
        m.swap(col, piv);
        v.swap(col, piv);
        let pivot = m[col];
        let pv = v[col];
        for (r, (row, vr)) in m.iter_mut().zip(v.iter_mut()).enumerate() {
            if r != col && pivot[col] != 0.0 {
                let f = row[col] / pivot[col];
                for (x, p) in row.iter_mut().zip(pivot) {
                    *x -= f * p;
                }
                *vr -= f * pv;
            }
        }
    }
    [0, 1, 2].map(|i| {
        if m[i][i] != 0.0 {
            v[i] / m[i][i]
        } else {
            f64::NAN
        }
    })
}

/// Degrees per second in rad/s.
pub const DEG_PER_S: f64 = std::f64::consts::PI / 180.0;

// --- the ratebench executable -----------------------------------------------------------------

/// The `ratebench` executable, for the tests that run the command itself.
///
/// `RATEBENCH_BIN` names it, if set. Otherwise `cargo build -p ratebench --bin ratebench
/// --message-format=json` (with the `cargo` that runs the tests, `$CARGO`) builds it, or finds
/// it up to date in about a second, and its artifact message gives its path: whatever the
/// target folder and the profile, the test never runs a stale binary. Only when `$CARGO` is not
/// set (a test binary run by hand) does it fall back to `ratebench` beside the test executable's
/// folder (`target/<profile>/ratebench` next to `target/<profile>/deps/<test>`), if it is there.
pub fn ratebench_binary() -> Result<PathBuf, HarnessError> {
    if let Some(p) = std::env::var_os("RATEBENCH_BIN") {
        return Ok(PathBuf::from(p));
    }
    let Some(cargo) = std::env::var_os("CARGO") else {
        let beside = std::env::current_exe()
            .ok()
            .and_then(|e| Some(e.parent()?.parent()?.join("ratebench")))
            .filter(|p| p.is_file());
        return beside.ok_or_else(|| {
            HarnessError::Config(
                "no ratebench executable: set RATEBENCH_BIN, or run the tests with cargo".into(),
            )
        });
    };
    let out = std::process::Command::new(cargo)
        .args([
            "build",
            "-p",
            "ratebench",
            "--bin",
            "ratebench",
            "--message-format=json",
        ])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .map_err(io("running cargo build -p ratebench"))?;
    if !out.status.success() {
        return Err(HarnessError::Config(format!(
            "cargo build -p ratebench failed ({}): {}",
            out.status,
            String::from_utf8_lossy(&out.stderr)
        )));
    }
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|m| m["reason"] == "compiler-artifact" && m["target"]["name"] == "ratebench")
        .find_map(|m| m["executable"].as_str().map(PathBuf::from))
        .ok_or_else(|| {
            HarnessError::Config("cargo build -p ratebench reported no executable".into())
        })
}

/// A free TCP port on loopback (bound and released: another process could take it in between,
/// which on a test machine it does not).
pub fn free_port() -> Result<u16, HarnessError> {
    let l = std::net::TcpListener::bind("127.0.0.1:0").map_err(io("binding 127.0.0.1:0"))?;
    Ok(l.local_addr().map_err(io("the listener's address"))?.port())
}

/// The `[service]` table the harness runs with ([`ratebench_virtual::DEFAULT_SERVICE`]
/// with `overrides` merged in), as TOML text under a `[service]` header, for a `--config` file.
pub fn service_section(overrides: &str) -> Result<String, HarnessError> {
    let mut service: toml::Table = ratebench_virtual::DEFAULT_SERVICE
        .parse()
        .map_err(|e| HarnessError::Config(format!("DEFAULT_SERVICE: {e}")))?;
    let over: toml::Table = overrides
        .parse()
        .map_err(|e| HarnessError::Config(format!("service overrides: {e}")))?;
    merge(&mut service, &over);
    let mut top = toml::Table::new();
    top.insert("service".into(), service.into());
    toml::to_string(&top).map_err(|e| HarnessError::Config(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fit_sinusoid_recovers_amplitude_phase_and_offset() {
        let w = std::f64::consts::TAU * 0.5;
        let t: Vec<f64> = (0..2000).map(|i| f64::from(i) * 1e-3).collect();
        let y: Vec<f64> = t
            .iter()
            .map(|&t| 0.2 * (w * t + 0.1).sin() + 0.01)
            .collect();
        let (a, p, c, r) = fit_sinusoid(&t, &y, w);
        assert!((a - 0.2).abs() < 1e-12, "{a}");
        assert!((p - 0.1).abs() < 1e-12, "{p}");
        assert!((c - 0.01).abs() < 1e-12, "{c}");
        assert!(r < 1e-12, "{r}");
    }

    #[test]
    fn scrape_parses_labels_types_and_special_values() {
        let s = Scrape::parse(
            "# HELP a_total x\n# TYPE a_total counter\na_total{l=\"x\\\"y\",m=\"z\"} 3\nb +Inf\nc_bucket{le=\"0.5\"} 1e-3\n",
        )
        .unwrap();
        assert_eq!(s.types.get("a_total").map(String::as_str), Some("counter"));
        assert_eq!(s.get("a_total", &[("l", "x\"y"), ("m", "z")]), Some(3.0));
        assert_eq!(s.get("a_total", &[("m", "other")]), None);
        assert_eq!(s.get("b", &[]), Some(f64::INFINITY));
        assert_eq!(s.get("c_bucket", &[("le", "0.5")]), Some(1e-3));
        assert!(Scrape::parse("novalue\n").is_err());
        assert!(Scrape::parse("x{l=\"1\" 2\n").is_err());
    }

    #[test]
    fn dechunk_joins_chunks_and_refuses_a_short_one() {
        assert_eq!(
            dechunk(b"3\r\nabc\r\n2;ext\r\nde\r\n0\r\n\r\n").as_deref(),
            Some(&b"abcde"[..])
        );
        assert_eq!(dechunk(b"5\r\nabc"), None);
    }

    #[test]
    fn quick_stop_controlwords() {
        assert!(is_quick_stop(0x0002));
        assert!(is_quick_stop(0x000A));
        for cw in [0x0000, 0x0006, 0x0007, 0x000F, 0x0080, 0x0082] {
            assert!(!is_quick_stop(cw), "{cw:#06x}");
        }
    }
}
