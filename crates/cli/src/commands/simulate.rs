//! `ratebench simulate`: follows a rate profile on the simulated bench and writes the samples CSV.
//!
//! The table follows the profile under a built-in PI rate loop with acceleration feedforward that
//! acts on the simulator's TRUE state (gains in `[simulation.controller]`); the bench's real
//! controller, acting on estimated rates, is the service's. The same seed gives the same bytes.

use std::io::BufWriter;
use std::path::PathBuf;

use anyhow::Context;
use ratebench_core::BenchConfig;
use ratebench_core::profile::Profile;
use ratebench_sim::{SimConfig, run_profile};

/// Flags of `ratebench simulate`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Bench configuration (TOML) with a [simulation] section.
    #[arg(long)]
    pub config: PathBuf,
    /// Rate profile (TOML).
    #[arg(long)]
    pub profile: PathBuf,
    /// Simulated time, s.
    #[arg(long, default_value_t = 60.0)]
    pub duration: f64,
    /// Seed of every random draw.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Samples CSV to write.
    #[arg(long)]
    pub output: PathBuf,
}

/// Runs the command.
pub fn run(args: Args) -> anyhow::Result<()> {
    let bench = BenchConfig::load(&args.config)?;
    let sim = SimConfig::from_section(&bench.file, bench.simulation.as_ref())?;
    let profile = Profile::load(&args.profile)?;
    let target = args.output.display().to_string();
    let file =
        std::fs::File::create(&args.output).with_context(|| format!("cannot create {target}"))?;
    let summary = run_profile(
        &bench,
        &sim,
        profile,
        args.duration,
        args.seed,
        BufWriter::new(file),
        &target,
    )?;
    tracing::info!(
        samples = summary.samples,
        rms_rate_error_rad_s = summary.rms_rate_error,
        max_motor_torque_nm = summary.max_motor_torque,
        saturated_samples = summary.saturated,
        "wrote {target}"
    );
    Ok(())
}
