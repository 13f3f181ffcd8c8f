//! `ratebench run`.

use std::path::PathBuf;

/// Flags of `ratebench run`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Bench configuration (TOML) naming the links.
    #[arg(long, required_unless_present = "virtual_bench")]
    pub config: Option<PathBuf>,
    /// Start the virtual bench in this process and run against it.
    #[arg(long = "virtual")]
    pub virtual_bench: bool,
    /// Listen address of /metrics and the HTTP API (overrides the config).
    #[arg(long)]
    pub listen: Option<String>,
    /// Record every raw frame and the estimates into this folder.
    #[arg(long)]
    pub record: Option<PathBuf>,
}

/// Runs the command.
pub fn run(args: Args) -> anyhow::Result<()> {
    let _ = args;
    anyhow::bail!("`ratebench run` is not built yet")
}
