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
use ratebench_sim::control::sample_count;
use ratebench_sim::{SimConfig, Simulator, run_profile};

/// Flags of `ratebench simulate`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Bench configuration (TOML) with a `[simulation]` section.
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
    // Refuse bad settings before the output file is created.
    sample_count(&bench, args.duration)?;
    Simulator::new(&bench, &sim, args.seed)?;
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

#[cfg(test)]
mod tests {
    use super::*;

    fn args(output: PathBuf, seed: u64, duration: f64) -> Args {
        let examples =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../simulator/examples");
        Args {
            config: examples.join("bench.toml"),
            profile: examples.join("profile.toml"),
            duration,
            seed,
            output,
        }
    }

    #[test]
    fn writes_the_same_bytes_for_the_same_seed() {
        let dir = tempfile::tempdir().unwrap();
        let (a, b, c) = (
            dir.path().join("a.csv"),
            dir.path().join("b.csv"),
            dir.path().join("c.csv"),
        );
        run(args(a.clone(), 7, 0.5)).unwrap();
        run(args(b.clone(), 7, 0.5)).unwrap();
        run(args(c.clone(), 8, 0.5)).unwrap();
        let (a, b, c) = (
            std::fs::read(a).unwrap(),
            std::fs::read(b).unwrap(),
            std::fs::read(c).unwrap(),
        );
        assert_eq!(a, b);
        assert_ne!(a, c);
        let text = String::from_utf8(a).unwrap();
        let mut lines = text.lines();
        assert_eq!(
            lines.next(),
            Some("t,gyro,accel_tangential,accel_centripetal,encoder,omega_true")
        );
        assert_eq!(lines.count(), 500);
    }

    #[test]
    fn refuses_a_bad_duration_without_creating_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("x.csv");
        let e = run(args(out.clone(), 7, f64::NAN)).unwrap_err();
        assert!(e.to_string().contains("`duration`"), "{e}");
        assert!(!out.exists());
    }
}
