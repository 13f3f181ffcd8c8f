//! `ratebench calibrate`.

use std::path::PathBuf;

/// Flags of `ratebench calibrate`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Bench configuration (TOML).
    #[arg(long)]
    pub config: PathBuf,
    /// Samples CSV recorded with the platform still.
    #[arg(long)]
    pub still: PathBuf,
    /// Samples CSV of timed turns at preset rates.
    #[arg(long)]
    pub turns: PathBuf,
    /// Calibration file (TOML) to write.
    #[arg(long)]
    pub output: PathBuf,
}

/// Runs the command.
pub fn run(args: Args) -> anyhow::Result<()> {
    let _ = args;
    anyhow::bail!("`ratebench calibrate` is not built yet")
}
