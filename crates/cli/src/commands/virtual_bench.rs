//! `ratebench virtual-bench`.

use std::path::PathBuf;

/// Flags of `ratebench virtual-bench`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Virtual bench profile (TOML).
    #[arg(long, default_value = "devices/virtual-bench.toml")]
    pub config: PathBuf,
}

/// Runs the command.
pub fn run(args: Args) -> anyhow::Result<()> {
    let _ = args;
    anyhow::bail!("`ratebench virtual-bench` is not built yet")
}
