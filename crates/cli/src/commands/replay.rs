//! `ratebench replay DIR`: re-runs the estimator on a recording of `ratebench run --record DIR`
//! and checks that it gives the estimates the live run gave, bit for bit.

use std::io::Write;
use std::path::PathBuf;

use anyhow::Context;
use ratebench_core::BenchConfig;
use ratebench_estimator::build;
use ratebench_service::config::Settings;
use ratebench_service::record::{ReplayReport, recording_config, replay};

/// Flags of `ratebench replay`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Recording folder written by `ratebench run --record`.
    pub dir: PathBuf,
    /// Write the replayed estimates CSV here (default: `DIR/replayed.csv`).
    #[arg(long)]
    pub output: Option<PathBuf>,
}

/// Runs the command: exit 0 when every window replayed matches, an error naming the first
/// difference otherwise (or, for a cut recording, that no window was complete). A recording that was not finished (a run killed or crashed) is
/// flagged, and replayed up to its cut: the windows whose inputs are complete in every file
/// (see `ratebench_service::record`); a torn last line is dropped with a note.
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
    let lines = summary(&report);
    if report.differing > 0 {
        let (rec, rep) = report.first_difference.unwrap_or_default();
        anyhow::bail!(
            "{}\n{} of {} {}windows differ from the recording; first:\n  recorded: {rec}\n  replayed: {rep}",
            lines.join("\n"),
            report.differing,
            report.windows,
            if report.cut.is_some() {
                "complete "
            } else {
                ""
            },
        );
    }
    if report.windows == 0 && report.skipped_after_cut > 0 {
        anyhow::bail!(
            "{}\nno complete window to compare: all {} recorded windows end after the cut",
            lines.join("\n"),
            report.skipped_after_cut
        );
    }
    crate::out::report(|w| {
        for l in &lines {
            writeln!(w, "{l}")?;
        }
        writeln!(
            w,
            "{}: identical to the recording, bit for bit ({})",
            counts(&report),
            out_path.display()
        )?;
        Ok(())
    })
}

/// "N windows replayed", or for a cut recording "N complete windows replayed, M after the cut
/// skipped".
fn counts(r: &ReplayReport) -> String {
    match &r.cut {
        None => format!("{} windows replayed", r.windows),
        Some(_) => format!(
            "{} complete windows replayed, {} after the cut skipped",
            r.windows, r.skipped_after_cut
        ),
    }
}

/// The lines that tell what was not replayed and why: the notes, and an unfinished recording
/// flagged with its cut.
fn summary(r: &ReplayReport) -> Vec<String> {
    let mut lines: Vec<String> = r.notes.iter().map(|n| format!("note: {n}")).collect();
    if !r.finished {
        let cut = match &r.cut {
            Some(c) => format!(
                "cut at t = {}.{:06} s, where {} ends",
                c.t_us / 1_000_000,
                c.t_us % 1_000_000,
                c.file
            ),
            None => "no input file to cut at".into(),
        };
        lines.push(format!(
            "NOT FINISHED: meta.toml does not say finished = true (the run was killed or crashed \
             before it closed the recording; drops unknown): replayed up to the {cut}"
        ));
    }
    lines
}
