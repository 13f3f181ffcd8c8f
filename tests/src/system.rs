//! The service under test: the virtual bench and `ratebench_service::run` in this process, as
//! `ratebench run --virtual` runs them (see the crate docs).

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use prometheus::Registry;
use ratebench_devices::{CanBusChoice, CanEndpoint, TrueState, VirtualBench};
use ratebench_service::{RecordOptions, RunOptions, RunReport, ServiceError};
use tokio::sync::oneshot;
use tokio::task::JoinHandle;

use crate::bench::{TEST_TIMEOUTS, merge, write_bench_files};
use crate::error::{HarnessError, io};
use crate::http::{HttpResponse, http};
use crate::observe::{BusFrame, BusLog, TruthLog, TruthSample};
use crate::scrape::Scrape;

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
    /// A tap on the service's CAN link for a device under test (`ratebench_service::dut_tap`).
    pub can_tap: Option<ratebench_service::dut_tap::CanTap>,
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
            can_tap: None,
        }
    }

    /// Adds a TOML document to the `[service]` overrides (its keys win over earlier ones).
    pub fn service(mut self, toml: &str) -> Self {
        self.service.push(toml.to_string());
        self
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
        let mut links = v.links;
        links.can_tap = options.can_tap;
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

    /// Asks the service to stop (as SIGTERM does) without waiting: the HTTP API stays up
    /// during the controlled stop. [`System::stop`] then waits for the end.
    pub fn request_stop(&mut self) {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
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

/// `/proc/loadavg`'s three load averages (empty where there is none), for the measurements'
/// reports.
pub fn load_average() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|l| l.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_default()
}
