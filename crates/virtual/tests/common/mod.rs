//! What the tests of this crate share: the virtual bench of `devices/virtual-bench.toml` on a
//! memory bus, the service run against it on a loopback listener with a oneshot stop, and
//! `GET /status`.

// Each test target compiles this module and uses only part of it.
#![allow(dead_code)]

use ratebench_service::config::Settings;
use ratebench_service::links::Links;
use ratebench_service::prometheus::Registry;
use ratebench_service::{RunOptions, RunReport, ServiceError, run};
use ratebench_virtual::VirtualRun;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::sync::oneshot;
use tokio::task::JoinHandle;

/// Starts the virtual bench of `devices/virtual-bench.toml` with its CANopen nodes on a
/// memory bus named `bus`, and the service table `service` (`None`: the default one).
pub async fn start_bench(bus: &str, service: Option<toml::Table>) -> VirtualRun {
    let path =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../devices/virtual-bench.toml");
    let bus = ratebench_link::MemoryBus::new(bus, ratebench_devices::MEMORY_BUS_CAPACITY);
    ratebench_virtual::start_virtual(&path, service, ratebench_devices::CanBusChoice::Memory(bus))
        .await
        .unwrap()
}

/// The service running in a task, its API on a loopback port the OS chose.
pub struct Service {
    /// The API's address.
    pub addr: std::net::SocketAddr,
    /// Its metrics.
    pub registry: Registry,
    stop: oneshot::Sender<()>,
    join: JoinHandle<Result<RunReport, ServiceError>>,
}

impl Service {
    /// Runs the service with `settings` over `links`, with the estimator its settings name.
    pub async fn spawn(settings: Settings, links: Links) -> Service {
        let est =
            ratebench_estimator::build(settings.service.estimator.method, &settings.bench).unwrap();
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let registry = Registry::new();
        let (stop, rx) = oneshot::channel::<()>();
        let r = registry.clone();
        let join = tokio::spawn(async move {
            run(
                settings,
                links,
                est,
                r,
                RunOptions {
                    listener: Some(listener),
                    record: None,
                },
                async move {
                    let _ = rx.await;
                },
            )
            .await
        });
        Service {
            addr,
            registry,
            stop,
            join,
        }
    }

    /// `GET /status`: the body.
    pub async fn status(&self) -> String {
        status(self.addr).await
    }

    /// Asks the service to stop; its result once it returned.
    pub async fn stop(self) -> Result<RunReport, ServiceError> {
        let _ = self.stop.send(());
        self.join.await.unwrap()
    }
}

/// `GET /status` on `addr`: the body.
pub async fn status(addr: std::net::SocketAddr) -> String {
    let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
    s.write_all(b"GET /status HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n")
        .await
        .unwrap();
    let mut body = String::new();
    s.read_to_string(&mut body).await.unwrap();
    body
}
