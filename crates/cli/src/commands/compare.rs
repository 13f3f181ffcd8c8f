//! `ratebench compare`.

use std::path::PathBuf;

/// Flags of `ratebench compare`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Bench configuration (TOML).
    #[arg(long)]
    pub config: PathBuf,
    /// Samples CSV to read.
    #[arg(long)]
    pub input: PathBuf,
    /// PNG to draw (channel estimates and fused error per method).
    #[arg(long)]
    pub plot: Option<PathBuf>,
}

/// Runs the command.
pub fn run(args: Args) -> anyhow::Result<()> {
    let _ = args;
    anyhow::bail!("`ratebench compare` is not built yet")
}
