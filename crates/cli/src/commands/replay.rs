//! `ratebench replay DIR`: re-runs the estimator on a recording of `ratebench run --record DIR`
//! and checks that it gives the estimates the live run gave, bit for bit.

use std::io::Write;
use std::path::PathBuf;

use anyhow::Context;
use ratebench_core::BenchConfig;
use ratebench_estimator::build;
use ratebench_service::config::Settings;
use ratebench_service::record::{recording_config, replay};

/// Flags of `ratebench replay`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Recording folder written by `ratebench run --record`.
    pub dir: PathBuf,
    /// Write the replayed estimates CSV here (default: `DIR/replayed.csv`).
    #[arg(long)]
    pub output: Option<PathBuf>,
}

/// Runs the command: exit 0 when every window matches, an error naming the first difference
/// otherwise.
pub fn run(args: Args) -> anyhow::Result<()> {
    let (text, base) = recording_config(&args.dir)?;
    let file = args.dir.join("bench.toml").display().to_string();
    let bench = BenchConfig::from_toml(&text, &file, &base)?;
    let settings = Settings::from_bench(bench)?;
    let estimator = build(settings.service.estimator.method, &settings.bench)?;
    let out_path = args
        .output
        .clone()
        .unwrap_or_else(|| args.dir.join("replayed.csv"));
    let out = std::fs::File::create(&out_path)
        .with_context(|| format!("creating {}", out_path.display()))?;
    let report = replay(
        &args.dir,
        &settings,
        estimator,
        std::io::BufWriter::new(out),
    )?;
    if let Some(d) = report.dropped.filter(|d| *d > 0) {
        tracing::warn!(dropped = d, "the recorder dropped entries during the run");
    }
    if report.differing > 0 {
        let (rec, rep) = report.first_difference.unwrap_or_default();
        anyhow::bail!(
            "{} of {} windows differ from the recording; first:\n  recorded: {rec}\n  replayed: {rep}",
            report.differing,
            report.windows
        );
    }
    crate::out::report(|w| {
        writeln!(
            w,
            "{} windows replayed: identical to the recording, bit for bit ({})",
            report.windows,
            out_path.display()
        )?;
        Ok(())
    })
}
