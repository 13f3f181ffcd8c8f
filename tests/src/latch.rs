//! The virtual devices' latch trace: each node traces, under [`LATCH_TARGET`], the instant it
//! latched its readings (as `behind_ns` before the event) with the truth they were made from.
//! [`LatchLayer`] is a tracing layer that hands each such event, as a [`LatchEvent`], to a
//! closure of the test's; the measurement tests (`system_encoder_time`, `system_tangential`,
//! `system_gyro_time`) build their own latch records from it. [`TracedRun`] runs the service
//! for them with its questions to the truth traced.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use tracing_subscriber::Layer;
use tracing_subscriber::layer::SubscriberExt as _;
use tracing_subscriber::util::SubscriberInitExt as _;

/// The devices' latch trace target.
pub const LATCH_TARGET: &str = "ratebench_devices::latch";

/// One traced latch.
#[derive(Debug, Clone, Default)]
pub struct LatchEvent {
    /// The latch instant: when the event was seen, less its `behind_ns` (`None` without one,
    /// or before the clock's origin).
    pub at: Option<Instant>,
    ints: HashMap<&'static str, u64>,
    floats: HashMap<&'static str, f64>,
}

impl LatchEvent {
    /// The integer field `name` (a signed one as its bits).
    pub fn int(&self, name: &str) -> Option<u64> {
        self.ints.get(name).copied()
    }

    /// The floating-point field `name`.
    pub fn float(&self, name: &str) -> Option<f64> {
        self.floats.get(name).copied()
    }
}

impl tracing_subscriber::field::Visit for LatchEvent {
    fn record_u64(&mut self, field: &tracing::field::Field, value: u64) {
        self.ints.insert(field.name(), value);
    }
    fn record_i64(&mut self, field: &tracing::field::Field, value: i64) {
        self.record_u64(field, value as u64);
    }
    fn record_f64(&mut self, field: &tracing::field::Field, value: f64) {
        self.floats.insert(field.name(), value);
    }
    fn record_debug(&mut self, _: &tracing::field::Field, _: &dyn std::fmt::Debug) {}
}

/// A layer that passes every event of [`LATCH_TARGET`] to its closure.
pub struct LatchLayer<F>(pub F);

impl<S, F> Layer<S> for LatchLayer<F>
where
    S: tracing::Subscriber,
    F: Fn(LatchEvent) + Send + Sync + 'static,
{
    fn enabled(
        &self,
        metadata: &tracing::Metadata<'_>,
        _: tracing_subscriber::layer::Context<'_, S>,
    ) -> bool {
        metadata.target() == LATCH_TARGET
    }

    fn on_event(&self, event: &tracing::Event<'_>, _: tracing_subscriber::layer::Context<'_, S>) {
        let now = Instant::now();
        let mut e = LatchEvent::default();
        event.record(&mut e);
        e.at = e
            .int("behind_ns")
            .and_then(|b| now.checked_sub(Duration::from_nanos(b)));
        (self.0)(e);
    }
}

/// Installs a global subscriber with a [`LatchLayer`] that keeps, in trace order, the records
/// `of` makes of the latch events (`None`: another node's, left out); returns where they
/// gather. When a global subscriber is already set (another test of the process), none is
/// added and the list stays empty.
pub fn collect_latches<T: Send + 'static>(of: fn(&LatchEvent) -> Option<T>) -> Arc<Mutex<Vec<T>>> {
    let latches = Arc::new(Mutex::new(Vec::new()));
    let sink = latches.clone();
    let _ = tracing_subscriber::registry()
        .with(LatchLayer(move |e: LatchEvent| {
            if let Some(l) = of(&e) {
                sink.lock().unwrap_or_else(|e| e.into_inner()).push(l);
            }
        }))
        .try_init();
    latches
}

/// A service run on the virtual bench for a latch measurement: every instant the service asks
/// the truth of is traced ([`TracedRun::asked`]; the measurements take the run's clock origin
/// from them), and it records. Started by [`TracedRun::start`], which returns once the
/// service is armed and its drive enabled.
pub struct TracedRun {
    /// The service's HTTP address.
    pub addr: std::net::SocketAddr,
    /// The instants the service asked the truth of, in order.
    pub asked: Arc<Mutex<Vec<Instant>>>,
    stop: tokio::sync::oneshot::Sender<()>,
    join: tokio::task::JoinHandle<
        Result<ratebench_service::RunReport, ratebench_service::ServiceError>,
    >,
}

impl TracedRun {
    /// Runs the service with `settings` on `links` (the virtual bench's; its truth traced),
    /// its configured estimator and `record`, on a free port.
    pub async fn start(
        settings: ratebench_service::config::Settings,
        mut links: ratebench_service::links::Links,
        record: ratebench_service::RecordOptions,
    ) -> TracedRun {
        let truth = links.truth.clone().expect("the virtual truth");
        let asked = Arc::new(Mutex::new(Vec::<Instant>::new()));
        let a = asked.clone();
        links.truth = Some(Arc::new(move |at| {
            a.lock().unwrap_or_else(|e| e.into_inner()).push(at);
            truth(at)
        }));
        let estimator =
            ratebench_estimator::build(settings.service.estimator.method, &settings.bench)
                .expect("the estimator");
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
            .await
            .expect("a local port");
        let addr = listener.local_addr().expect("its address");
        let (stop, stop_rx) = tokio::sync::oneshot::channel::<()>();
        let join = tokio::spawn(async move {
            ratebench_service::run(
                settings,
                links,
                estimator,
                prometheus::Registry::new(),
                ratebench_service::RunOptions {
                    listener: Some(listener),
                    record: Some(record),
                },
                async move {
                    let _ = stop_rx.await;
                },
            )
            .await
        });
        // Running: armed, the drive enabled.
        let t0 = Instant::now();
        loop {
            let r = crate::http(addr, "GET", "/status", None, None)
                .await
                .expect("GET /status");
            let s: serde_json::Value = r.json().expect("JSON");
            if s["armed"] == true && s["drive_state"] == "operation_enabled" {
                break;
            }
            assert!(t0.elapsed() < Duration::from_secs(15), "not running: {s}");
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        TracedRun {
            addr,
            asked,
            stop,
            join,
        }
    }

    /// POSTs `profile` (JSON) and checks it was taken.
    pub async fn post_profile(&self, profile: &str) {
        let r = crate::http(self.addr, "POST", "/profile", None, Some(profile))
            .await
            .expect("POST /profile");
        assert_eq!(r.status, 202, "{}", r.body);
    }

    /// Stops the service (30 s at most) and returns its report.
    pub async fn stop(self) -> ratebench_service::RunReport {
        let _ = self.stop.send(());
        tokio::time::timeout(Duration::from_secs(30), self.join)
            .await
            .expect("the service stops")
            .expect("the service's task")
            .expect("the service's run")
    }
}

/// The service's epoch in a [`TracedRun`]: the instant most often found as an instant the
/// truth was asked for ([`TracedRun::asked`]) less a window bound of `truth.csv` (µs since
/// the epoch; the first 300 of each are enough).
pub fn epoch_from(asked: &[Instant], bounds_us: &[(u64, u64)]) -> Instant {
    let mut count: HashMap<Instant, usize> = HashMap::new();
    let b: Vec<u64> = bounds_us
        .iter()
        .take(300)
        .flat_map(|(a, b)| [*a, *b])
        .collect();
    for a in asked.iter().take(300) {
        for t in &b {
            if let Some(e) = a.checked_sub(Duration::from_micros(*t)) {
                *count.entry(e).or_default() += 1;
            }
        }
    }
    let (epoch, n) = count
        .into_iter()
        .max_by_key(|(_, n)| *n)
        .expect("the truth was asked for");
    assert!(n >= 100, "the epoch found only {n} times");
    epoch
}
