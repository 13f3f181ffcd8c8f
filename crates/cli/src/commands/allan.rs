//! `ratebench allan`.

use std::path::PathBuf;

/// Flags of `ratebench allan`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Samples CSV to read.
    #[arg(long)]
    pub input: PathBuf,
    /// Channel: gyro, tangential, centripetal, encoder.
    #[arg(long, default_value = "gyro")]
    pub channel: String,
    /// Bench configuration, for the channel's unit and scale (optional).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// PNG of the Allan deviation to draw.
    #[arg(long)]
    pub plot: Option<PathBuf>,
}

/// Runs the command.
pub fn run(args: Args) -> anyhow::Result<()> {
    let _ = args;
    anyhow::bail!("`ratebench allan` is not built yet")
}
