//! `ratebench estimate`.

use std::path::PathBuf;

/// Flags of `ratebench estimate`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Bench configuration (TOML).
    #[arg(long)]
    pub config: PathBuf,
    /// Samples CSV to read.
    #[arg(long)]
    pub input: PathBuf,
    /// Estimates CSV to write.
    #[arg(long)]
    pub output: PathBuf,
    /// Estimation method: ml, ml-paper, mean, switching, ivw, kalman.
    #[arg(long, default_value = "ml")]
    pub method: String,
}

/// Runs the command.
pub fn run(args: Args) -> anyhow::Result<()> {
    let _ = args;
    anyhow::bail!("`ratebench estimate` is not built yet")
}
