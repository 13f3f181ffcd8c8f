//! `ratebench simulate`.

use std::path::PathBuf;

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
    let _ = args;
    anyhow::bail!("`ratebench simulate` is not built yet")
}
