//! `ratebench virtual-bench`.

use std::io::Write;
use std::path::PathBuf;

use anyhow::Context;
use ratebench_devices::{CanBusChoice, VirtualBench, VirtualBenchConfig};

/// Flags of `ratebench virtual-bench`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Virtual bench profile (TOML).
    #[arg(long, default_value = "devices/virtual-bench.toml")]
    pub config: PathBuf,
}

/// Runs the command: starts the bench in real time, prints what to connect to, and runs until
/// SIGINT or SIGTERM, then stops every device and exits 0.
pub fn run(args: Args) -> anyhow::Result<()> {
    let config = VirtualBenchConfig::load(&args.config)?;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    runtime.block_on(async move {
        let bench = VirtualBench::start(config, CanBusChoice::FromConfig)
            .await
            .with_context(|| format!("starting the virtual bench of {}", args.config.display()))?;
        crate::out::report(|w| {
            writeln!(w, "{}", bench.describe().trim_end())?;
            writeln!(w, "running; Ctrl-C or SIGTERM stops it")?;
            Ok(())
        })?;
        let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
            .context("installing the SIGTERM handler")?;
        let which = tokio::select! {
            r = tokio::signal::ctrl_c() => {
                r.context("waiting for SIGINT")?;
                "SIGINT"
            }
            _ = term.recv() => "SIGTERM",
        };
        tracing::info!("{which}: stopping the virtual bench");
        bench.shutdown().await;
        crate::out::report(|w| Ok(writeln!(w, "stopped")?))?;
        Ok(())
    })
}
