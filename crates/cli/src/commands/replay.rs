//! `ratebench replay`.

use std::path::PathBuf;

/// Flags of `ratebench replay`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Recording folder written by `ratebench run --record`.
    pub dir: PathBuf,
}

/// Runs the command.
pub fn run(args: Args) -> anyhow::Result<()> {
    let _ = args;
    anyhow::bail!("`ratebench replay` is not built yet")
}
