//! `ratebench sequence analyse DIR`: the analysis of a rate-test sequence from its saved records;
//! `ratebench sequence run` ([`mod@run`]): the sequence run on the table, recorded, then analysed.
//!
//! The records in `DIR` (described in `docs/sequence.md`, "The records directory"):
//! - `sequence.toml`: the sequence file that was run;
//! - `steps.csv`: `run,step,dwell_start_s,dwell_end_s`, one line per step and run (0-based);
//! - `dut.csv`: `t,output`, the DUT's samples, output in the DUT's unit;
//! - `reference.csv`: `t,window_s,rate,u`, the table's fused windows (end of window, length,
//!   rate and its u in rad/s);
//!
//! all on one time base, s. The outputs (`results.json`, `report.md`, the PNGs) are written into
//! `DIR`, or into `--output`.

mod client;
pub mod job;
pub mod run;

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use ratebench_sequence::{Sequence, StepRecord, WindowRate, analyse, write_outputs};

/// Flags of `ratebench sequence`.
#[derive(clap::Args, Debug)]
pub struct Args {
    #[command(subcommand)]
    pub command: SequenceCommand,
}

/// What to do with a sequence.
#[derive(clap::Subcommand, Debug)]
pub enum SequenceCommand {
    /// Run a sequence on the table (or the virtual bench with `--virtual`), record the DUT
    /// and the table's fused rate, and analyse them.
    Run(run::RunArgs),
    /// Analyse the records saved in DIR: results.json, report.md and the plots.
    Analyse(AnalyseArgs),
}

/// Flags of `ratebench sequence analyse`.
#[derive(clap::Args, Debug)]
pub struct AnalyseArgs {
    /// Directory with sequence.toml, steps.csv, dut.csv and reference.csv.
    pub dir: PathBuf,
    /// Where to write the outputs (default: DIR).
    #[arg(long)]
    pub output: Option<PathBuf>,
}

/// Runs the command.
pub fn run(args: Args) -> anyhow::Result<()> {
    match args.command {
        SequenceCommand::Analyse(a) => analyse_dir(&a.dir, a.output.as_deref().unwrap_or(&a.dir)),
        SequenceCommand::Run(a) => run::run(a),
    }
}

#[derive(serde::Deserialize)]
struct StepRow {
    run: u32,
    step: usize,
    dwell_start_s: f64,
    dwell_end_s: f64,
}

#[derive(serde::Deserialize)]
struct DutRow {
    t: f64,
    output: f64,
}

#[derive(serde::Deserialize)]
struct RefRow {
    t: f64,
    window_s: f64,
    rate: f64,
    u: f64,
}

/// Reads every row of a CSV with a header; a bad row is an error naming the file and line.
fn read_csv<T: serde::de::DeserializeOwned>(path: &Path) -> anyhow::Result<Vec<T>> {
    let mut r = csv::ReaderBuilder::new()
        .trim(csv::Trim::All)
        .from_path(path)
        .with_context(|| format!("reading {}", path.display()))?;
    let mut out = Vec::new();
    for (i, row) in r.deserialize().enumerate() {
        // Line 1 is the header.
        out.push(row.with_context(|| format!("{}: line {}", path.display(), i + 2))?);
    }
    Ok(out)
}

/// Checks that every number read is finite, naming the file, line and column otherwise.
fn finite(path: &Path, line: usize, name: &str, v: f64) -> anyhow::Result<()> {
    if !v.is_finite() {
        bail!(
            "{}: line {line}: {name} = {v} is not a finite number",
            path.display()
        );
    }
    Ok(())
}

/// Builds the step records from the directory's files.
pub fn load_records(dir: &Path) -> anyhow::Result<(Sequence, Vec<StepRecord>)> {
    let seq = Sequence::load(&dir.join("sequence.toml"))?;
    let steps_path = dir.join("steps.csv");
    let steps: Vec<StepRow> = read_csv(&steps_path)?;
    let dut_path = dir.join("dut.csv");
    let dut: Vec<DutRow> = read_csv(&dut_path)?;
    let ref_path = dir.join("reference.csv");
    let reference: Vec<RefRow> = read_csv(&ref_path)?;
    for (i, s) in steps.iter().enumerate() {
        finite(&steps_path, i + 2, "dwell_start_s", s.dwell_start_s)?;
        finite(&steps_path, i + 2, "dwell_end_s", s.dwell_end_s)?;
        if s.dwell_end_s <= s.dwell_start_s {
            bail!(
                "{}: line {}: dwell_end_s = {} is not after dwell_start_s = {}",
                steps_path.display(),
                i + 2,
                s.dwell_end_s,
                s.dwell_start_s
            );
        }
        if s.step >= seq.steps.len() {
            bail!(
                "{}: line {}: step = {} is outside the sequence's steps 0..{}",
                steps_path.display(),
                i + 2,
                s.step,
                seq.steps.len()
            );
        }
        if s.run >= seq.runs {
            bail!(
                "{}: line {}: run = {} is outside the sequence's runs 0..{}",
                steps_path.display(),
                i + 2,
                s.run,
                seq.runs
            );
        }
    }
    for (i, d) in dut.iter().enumerate() {
        finite(&dut_path, i + 2, "t", d.t)?;
        finite(&dut_path, i + 2, "output", d.output)?;
    }
    for (i, w) in reference.iter().enumerate() {
        for (name, v) in [
            ("t", w.t),
            ("window_s", w.window_s),
            ("rate", w.rate),
            ("u", w.u),
        ] {
            finite(&ref_path, i + 2, name, v)?;
        }
    }
    let records = steps
        .iter()
        .map(|s| {
            let inside = |t: f64| t >= s.dwell_start_s && t <= s.dwell_end_s;
            StepRecord {
                run: s.run,
                step: s.step,
                dwell_start_s: s.dwell_start_s,
                dwell_end_s: s.dwell_end_s,
                dut: dut
                    .iter()
                    .filter(|d| inside(d.t))
                    .map(|d| (d.t, d.output))
                    .collect(),
                // The analysis keeps the windows that lie wholly inside the dwell; a window
                // ending inside it is passed on and judged there.
                reference: reference
                    .iter()
                    .filter(|w| inside(w.t))
                    .map(|w| WindowRate {
                        t: w.t,
                        window_s: w.window_s,
                        rate: w.rate,
                        u: w.u,
                    })
                    .collect(),
            }
        })
        .collect();
    Ok((seq, records))
}

fn analyse_dir(dir: &Path, out: &Path) -> anyhow::Result<()> {
    let (seq, records) = load_records(dir)?;
    let results =
        analyse(&seq, &records).with_context(|| format!("analysing {}", dir.display()))?;
    let files = write_outputs(&results, out)?;
    crate::out::report(|w| {
        writeln!(
            w,
            "{}: scale factor {:.9} ± {:.3e} {} per {} ({} steps)",
            results.dut,
            results.scale_factor,
            results.scale_factor_u,
            results.output_unit,
            results.input_unit,
            records.len()
        )?;
        for f in &files {
            writeln!(w, "wrote {}", f.display())?;
        }
        Ok(())
    })?;
    Ok(())
}
