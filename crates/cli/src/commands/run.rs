//! `ratebench run`: the service (links, estimator, control loop, metrics, HTTP API) until
//! SIGINT or SIGTERM, then a controlled stop (deceleration under the acceleration limit, drive
//! disabled) and exit 0.
//!
//! - `ratebench run --config bench.toml`: the links of the config's `[service]` section.
//! - `ratebench run --virtual [--virtual-config devices/virtual-bench.toml] [--config bench.toml]`:
//!   starts the virtual bench in this process and connects to it over its ptys (the KVH IMU, and
//!   the CAN nodes behind a virtual slcan adapter); `--config` then only supplies the `[service]`
//!   settings (the links come from the bench).

use std::path::PathBuf;

use anyhow::Context;
use ratebench_core::BenchConfig;
use ratebench_devices::CanBusChoice;
use ratebench_estimator::{Method, build};
use ratebench_service::config::Settings;
use ratebench_service::links::Links;
use ratebench_service::prometheus::Registry;
use ratebench_service::{RecordOptions, RunOptions};

/// Flags of `ratebench run`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Bench configuration (TOML) naming the links.
    #[arg(long, required_unless_present = "virtual_bench")]
    pub config: Option<PathBuf>,
    /// Start the virtual bench in this process and run against it.
    #[arg(long = "virtual")]
    pub virtual_bench: bool,
    /// The virtual bench's profile (with `--virtual`).
    #[arg(long, default_value = "devices/virtual-bench.toml")]
    pub virtual_config: PathBuf,
    /// Listen address of /metrics and the HTTP API (overrides the config).
    #[arg(long)]
    pub listen: Option<String>,
    /// Record every raw frame and the estimates into this folder.
    #[arg(long)]
    pub record: Option<PathBuf>,
}

/// Installs the SIGTERM handler now (so no signal is missed while the service starts) and
/// returns a future that completes on SIGINT or SIGTERM.
fn signal() -> impl std::future::Future<Output = ()> + Send {
    use tokio::signal::unix::{SignalKind, signal};
    let term = signal(SignalKind::terminate());
    let int = signal(SignalKind::interrupt());
    async move {
        match (term, int) {
            (Ok(mut term), Ok(mut int)) => {
                tokio::select! {
                    _ = int.recv() => tracing::info!("SIGINT"),
                    _ = term.recv() => tracing::info!("SIGTERM"),
                }
            }
            (Err(e), _) | (_, Err(e)) => {
                tracing::warn!("cannot watch SIGTERM/SIGINT ({e}); falling back to Ctrl-C only");
                let _ = tokio::signal::ctrl_c().await;
            }
        }
    }
}

fn with_listen(settings: Settings, listen: Option<String>) -> anyhow::Result<Settings> {
    match listen {
        None => Ok(settings),
        Some(l) => {
            let mut service = settings.service;
            service.listen = l;
            Ok(Settings::new(settings.bench, service)?)
        }
    }
}

/// Runs the command.
pub fn run(args: Args) -> anyhow::Result<()> {
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    runtime.block_on(async move {
        let stop = signal();
        let (settings, links, bench, config_text, config_path) = if args.virtual_bench {
            let service = match &args.config {
                Some(p) => BenchConfig::load(p)?.service,
                None => None,
            };
            let v = ratebench_service::virtual_bench::start_virtual(
                &args.virtual_config,
                service,
                CanBusChoice::FromConfig,
            )
            .await
            .with_context(|| {
                format!("starting the virtual bench of {}", args.virtual_config.display())
            })?;
            let settings = with_listen(v.settings, args.listen.clone())?;
            (settings, v.links, Some(v.bench), v.config_text, v.config_path)
        } else {
            let path = args
                .config
                .clone()
                .context("--config is required without --virtual")?;
            let text = std::fs::read_to_string(&path)
                .with_context(|| format!("reading {}", path.display()))?;
            let bench = BenchConfig::load(&path)?;
            let settings = with_listen(Settings::from_bench(bench)?, args.listen.clone())?;
            if settings.service.can.as_ref().is_some_and(|c| c.link.is_none()) {
                anyhow::bail!(
                    "{}: [service.can] has no `link`: set link = {{ transport = \"socketcan\", interface = \"can0\" }} or an slcan adapter",
                    path.display()
                );
            }
            let links = Links::from_settings(&settings);
            (settings, links, None, text, path)
        };
        let method: Method = settings
            .service
            .estimator
            .method
            .parse()
            .map_err(|e| anyhow::anyhow!("service.estimator.method: {e}"))?;
        let estimator = build(method, &settings.bench)?;
        let record = args.record.clone().map(|dir| RecordOptions {
            dir,
            config_text,
            config_path,
        });
        let result = ratebench_service::run(
            settings,
            links,
            estimator,
            Registry::new(),
            RunOptions {
                listener: None,
                record,
            },
            stop,
        )
        .await;
        if let Some(b) = bench {
            b.shutdown().await;
        }
        let report = result?;
        if report.record_dropped > 0 {
            tracing::warn!(
                dropped = report.record_dropped,
                "the recorder dropped entries: the recording will not replay bit for bit"
            );
        }
        Ok(())
    })
}
