//! `ratebench virtual-bench`.

use std::io::Write;
use std::path::PathBuf;

use anyhow::Context;
use ratebench_devices::{CanBusChoice, VirtualBench, VirtualBenchConfig};

/// Flags of `ratebench virtual-bench`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Virtual bench profile (TOML); default: the one embedded in the binary.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Write the embedded virtual bench (`virtual-bench.toml`, `bench.toml`,
    /// `encoder_sys.csv`, `virtual-service.toml`) into this folder, for editing, and exit;
    /// refuses to overwrite existing files. Run the edited bench with `--config
    /// DIR/virtual-bench.toml` (or `ratebench run --virtual --virtual-config ...`).
    #[arg(long, value_name = "DIR", conflicts_with_all = ["config", "service_config"])]
    pub print_config: Option<PathBuf>,
    /// Write a ready `ratebench run --config` file for the links this bench opened (its pty
    /// and its slcan pty or SocketCAN interface) to this path, with the default service
    /// settings (boot-up by SDO and the master heartbeat on). With the embedded bench, its
    /// files (the encoder table the configuration names) are written beside it, into
    /// `<PATH without extension>-bench/`, so the configuration stays whole after the bench
    /// has stopped.
    #[arg(long)]
    pub service_config: Option<PathBuf>,
    /// Offer a second slcan adapter on the bench's CAN bus, at `<links>/slcan-tap`, for a
    /// third-party host beside the service: python-can (`interface="slcan",
    /// channel=<path>`), a python `canopen` node or master. Needs `bus = "slcan-pty"`.
    #[arg(long, conflicts_with = "print_config")]
    pub slcan_tap: bool,
}

/// Runs the command: starts the bench in real time, prints what to connect to, and runs until
/// SIGINT or SIGTERM, then stops every device and exits 0.
pub fn run(args: Args) -> anyhow::Result<()> {
    if let Some(dir) = &args.print_config {
        let written = ratebench_virtual::embedded::write_files(dir).with_context(|| {
            format!("writing the embedded virtual bench into {}", dir.display())
        })?;
        return crate::out::report(|w| {
            for p in &written {
                writeln!(w, "{}", p.display())?;
            }
            Ok(())
        });
    }
    // The embedded bench's files: kept while the bench runs, or, when a service configuration
    // is written, beside it (that file names them, and outlives this bench).
    let (path, _embedded) = match (&args.config, &args.service_config) {
        (Some(p), _) => (p.clone(), None),
        (None, Some(out)) => {
            let dir = ratebench_virtual::embedded::beside(out);
            let profile =
                ratebench_virtual::embedded::write_files_over(&dir).with_context(|| {
                    format!("writing the embedded virtual bench into {}", dir.display())
                })?;
            (profile, None)
        }
        (None, None) => {
            let files = ratebench_virtual::embedded::Materialized::new()
                .context("writing the embedded virtual bench")?;
            (files.profile(), Some(files))
        }
    };
    let shown = match &args.config {
        Some(p) => p.display().to_string(),
        None => "(embedded)".to_string(),
    };
    let config = VirtualBenchConfig::load(&path)?;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    runtime.block_on(async move {
        let bench = VirtualBench::start(config, CanBusChoice::FromConfig)
            .await
            .with_context(|| format!("starting the virtual bench of {shown}"))?;
        if let Some(out) = &args.service_config {
            let text = ratebench_virtual::service_config(&path, &bench, None)
                .context("composing the service configuration")?;
            std::fs::write(out, text).with_context(|| format!("writing {}", out.display()))?;
            tracing::info!(
                "wrote {}: run `ratebench run --config {}`",
                out.display(),
                out.display()
            );
        }
        let tap = if args.slcan_tap {
            let Some(ratebench_devices::CanEndpoint::Slcan { bus, .. }) = bench.can() else {
                anyhow::bail!(
                    "--slcan-tap needs the bench's CAN bus behind an slcan pty (can.bus = \"slcan-pty\" in {shown})"
                );
            };
            let tap = ratebench_devices::SlcanTap::open(bus, bench.link_dir().join("slcan-tap"))
                .context("opening the slcan tap")?;
            tracing::info!(path = %tap.path().display(), "slcan tap open");
            Some(tap)
        } else {
            None
        };
        crate::out::report(|w| {
            writeln!(w, "{}", bench.describe().trim_end())?;
            if let Some(t) = &tap {
                writeln!(
                    w,
                    "slcan tap (a second adapter on the same bus): serial {}",
                    t.path().display()
                )?;
            }
            writeln!(w, "running; Ctrl-C or SIGTERM stops it")?;
            Ok(())
        })?;
        let states = tokio::spawn(log_states(bench.subscribe()));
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
        states.abort();
        drop(tap);
        bench.shutdown().await;
        crate::out::report(|w| Ok(writeln!(w, "stopped")?))?;
        Ok(())
    })
}

/// Logs the bench's drive state when it changes, and when the table comes to rest (|rate|
/// below 1 mrad/s after it was above 10 mrad/s): what a test or an operator watches when the
/// service is in another process (a kill -9 of it, a lost link).
async fn log_states(mut rx: tokio::sync::watch::Receiver<ratebench_devices::TrueState>) {
    let mut last = None;
    let mut moving = false;
    while rx.changed().await.is_ok() {
        let t = *rx.borrow_and_update();
        if t.drive_state != last {
            tracing::info!(
                state = ?t.drive_state,
                rate_rad_s = t.omega_rad_s,
                motor_torque_nm = t.motor_torque_nm,
                "bench: drive state"
            );
            last = t.drive_state;
        }
        if t.omega_rad_s.abs() > 0.01 {
            moving = true;
        } else if moving && t.omega_rad_s.abs() < 1e-3 {
            moving = false;
            tracing::info!(rate_rad_s = t.omega_rad_s, "bench: table at rest");
        }
    }
}
