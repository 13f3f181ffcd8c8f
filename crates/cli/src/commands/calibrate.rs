//! `ratebench calibrate`: stage-1 calibration from a still and a turns recording.
//!
//! The turns recording is a samples CSV of one run through a sequence of constant rates, with
//! the encoder; the turns are found from the encoder and timed over whole revolutions (see
//! `ratebench_estimator::calibration` for the rule). The result is a calibration TOML: per
//! channel scale, bias, their standard errors and the residual bias range, with the turns
//! (rates, angles, durations) and the time it was computed.

use std::io::Write;
use std::path::PathBuf;

use anyhow::Context;
use ratebench_core::BenchConfig;
use ratebench_core::samples::read_samples;
use ratebench_estimator::calibration::{CalibrationSettings, calibrate};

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
    /// Stop the refinement when every relative change is below this.
    #[arg(long, default_value_t = 1e-10)]
    pub tolerance: f64,
    /// Refinement iteration limit.
    #[arg(long, default_value_t = 50)]
    pub max_iterations: u32,
    /// Blocks slower than this (rad/s) are "not turning".
    #[arg(long, default_value_t = 1e-3)]
    pub min_rate: f64,
    /// Block length for turn detection, s (default: the config's window_s).
    #[arg(long)]
    pub block: Option<f64>,
    /// Relative agreement of block rates within one turn.
    #[arg(long, default_value_t = 1e-3)]
    pub rate_tolerance: f64,
}

/// Runs the command.
pub fn run(args: Args) -> anyhow::Result<()> {
    let config = BenchConfig::load(&args.config)?;
    let still = read_samples(&args.still)?;
    let turns = read_samples(&args.turns)?;
    let settings = CalibrationSettings {
        tolerance: args.tolerance,
        max_iterations: args.max_iterations,
        min_rate_rad_s: args.min_rate,
        block_s: args.block,
        rate_tolerance: args.rate_tolerance,
    };
    let names = (
        args.config.display().to_string(),
        args.still.display().to_string(),
        args.turns.display().to_string(),
    );
    let cal = calibrate(
        &config,
        &still,
        &turns,
        &settings,
        (&names.0, &names.1, &names.2),
    )?;
    cal.save(&args.output)
        .with_context(|| format!("writing {}", args.output.display()))?;
    crate::out::report(|w| {
        writeln!(
            w,
            "{} turns, {} refinement iterations, chi²/dof {:.3}{}",
            cal.turns.len(),
            cal.iterations,
            cal.chi2_per_dof,
            if cal.skipped_segments > 0 {
                format!(
                    ", {} segments under one revolution skipped",
                    cal.skipped_segments
                )
            } else {
                String::new()
            }
        )?;
        writeln!(
            w,
            "{:>8} {:>10} {:>14} {:>11} {:>12}",
            "turn", "revs", "rate rad/s", "angle rad", "duration s"
        )?;
        for (i, t) in cal.turns.iter().enumerate() {
            writeln!(
                w,
                "{:>8} {:>10} {:>14.9} {:>11.6} {:>12.4}",
                i + 1,
                t.revolutions,
                t.refined_rate_rad_s,
                t.angle_rad,
                t.duration_s
            )?;
        }
        writeln!(
            w,
            "{:>12} {:>16} {:>11} {:>16} {:>11} {:>11}",
            "channel", "scale", "± SE", "bias", "± SE", "d_res"
        )?;
        for ch in [
            ratebench_core::Channel::Gyro,
            ratebench_core::Channel::Tangential,
            ratebench_core::Channel::Centripetal,
        ] {
            if let Some(c) = cal.channels.get(ch) {
                writeln!(
                    w,
                    "{:>12} {:>16.10} {:>11.3e} {:>16.8e} {:>11.3e} {:>11.3e}",
                    ch.name(),
                    c.scale,
                    c.scale_se,
                    c.bias,
                    c.bias_se,
                    c.residual_bias_range
                )?;
            }
        }
        writeln!(w, "written to {}", args.output.display())?;
        Ok(())
    })?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use ratebench_core::SampleRow;
    use ratebench_core::samples::{Column, SamplesWriter};
    use ratebench_estimator::calibration::Calibration;

    /// Uniform pseudo-noise in [-1, 1) (the CLI has no rand dev-dependency).
    struct Lcg(u64);
    impl Lcg {
        fn next(&mut self) -> f64 {
            self.0 = self
                .0
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (self.0 >> 11) as f64 / (1u64 << 52) as f64 - 1.0
        }
    }

    /// A bench of a gyro and an encoder, the gyro's bias range stated.
    const BENCH: &str = "[bench]\nradius_m = 0.1\nsample_rate_hz = 100\nwindow_s = 0.5\n\
        [channels.gyro]\nbias_range = 0.01\nsigma = 5.8e-5\n\
        [channels.encoder]\nsigma = 1.2e-6\n";

    /// The command's arguments for these files, the rest at the command line's defaults.
    fn args(
        config: std::path::PathBuf,
        still: std::path::PathBuf,
        turns: std::path::PathBuf,
        output: std::path::PathBuf,
    ) -> Args {
        Args {
            config,
            still,
            turns,
            output,
            tolerance: 1e-10,
            max_iterations: 50,
            min_rate: 1e-3,
            block: None,
            rate_tolerance: 1e-3,
        }
    }

    fn write(path: &std::path::Path, rows: &[SampleRow]) {
        let f = std::fs::File::create(path).unwrap();
        let cols = [
            Column::Channel(ratebench_core::Channel::Gyro),
            Column::Channel(ratebench_core::Channel::Encoder),
        ];
        let mut w = SamplesWriter::new(f, &cols).unwrap();
        for r in rows {
            w.write(r).unwrap();
        }
        w.finish().unwrap();
    }

    fn record(profile: &[(f64, f64)], rng: &mut Lcg, t_start: f64) -> Vec<SampleRow> {
        let dt = 0.01;
        let (scale, bias) = (1.002, 0.003);
        let (mut alpha, mut omega, mut t) = (0.5f64, 0.0f64, t_start);
        let mut rows = Vec::new();
        for &(target, hold) in profile {
            let mut held = 0.0;
            while held < hold {
                let eps = ((target - omega) / dt).clamp(-2.0, 2.0);
                rows.push(SampleRow {
                    t,
                    gyro: Some(scale * omega + bias + 1e-4 * rng.next()),
                    encoder: Some((alpha + 2e-6 * rng.next()).rem_euclid(std::f64::consts::TAU)),
                    ..Default::default()
                });
                alpha += omega * dt + 0.5 * eps * dt * dt;
                omega += eps * dt;
                if (omega - target).abs() < 1e-12 {
                    omega = target;
                    held += dt;
                }
                t += dt;
            }
        }
        rows
    }

    #[test]
    fn writes_a_calibration_file_that_recovers_the_gyro() {
        let dir = tempfile::tempdir().unwrap();
        let config = dir.path().join("bench.toml");
        std::fs::write(&config, BENCH).unwrap();
        let mut rng = Lcg(3);
        let still = dir.path().join("still.csv");
        write(&still, &record(&[(0.0, 5.0)], &mut rng, 0.0));
        let turns = dir.path().join("turns.csv");
        let tau = std::f64::consts::TAU;
        write(
            &turns,
            &record(
                &[(1.0, 2.5 * tau + 2.0), (-2.0, 2.5 * tau / 2.0 + 2.0)],
                &mut rng,
                0.0,
            ),
        );
        let output = dir.path().join("cal.toml");
        run(args(config, still, turns, output.clone())).unwrap();
        let cal = Calibration::load(&output).unwrap();
        assert_eq!(cal.turns.len(), 2);
        let g = cal.channels.gyro.as_ref().unwrap();
        assert!((g.scale - 1.002).abs() < 5.0 * g.scale_se, "{g:?}");
        assert!((g.bias - 0.003).abs() < 5.0 * g.bias_se, "{g:?}");
        assert!(cal.channels.tangential.is_none());
    }

    /// A "still" file with motion in it: an error (the binary exits 1) with the figure and
    /// what was expected, and no calibration written.
    #[test]
    fn a_still_file_that_moves_is_refused_with_the_figure() {
        let dir = tempfile::tempdir().unwrap();
        let config = dir.path().join("bench.toml");
        std::fs::write(&config, BENCH).unwrap();
        let mut rng = Lcg(4);
        let tau = std::f64::consts::TAU;
        let turning = record(&[(0.2, 3.0)], &mut rng, 0.0);
        let still = dir.path().join("still.csv");
        write(&still, &turning);
        let turns = dir.path().join("turns.csv");
        write(&turns, &record(&[(1.0, 2.5 * tau + 2.0)], &mut rng, 0.0));
        let output = dir.path().join("cal.toml");
        let e = run(args(config, still, turns, output.clone())).unwrap_err();
        let e = format!("{e:#}");
        for want in ["still.csv", "moves", "χ²/dof = ", "was expected"] {
            assert!(e.contains(want), "`{want}` missing from {e}");
        }
        assert!(!output.exists());
    }

    #[test]
    fn a_bad_samples_file_is_an_error_naming_it() {
        let dir = tempfile::tempdir().unwrap();
        let config = dir.path().join("bench.toml");
        std::fs::write(
            &config,
            "[bench]\nradius_m = 0.1\nsample_rate_hz = 100\nwindow_s = 0.5\n\
             [channels.gyro]\nsigma = 1e-4\n[channels.encoder]\nsigma = 1e-6\n",
        )
        .unwrap();
        let still = dir.path().join("still.csv");
        std::fs::write(&still, "t,gyro\n0.0,1\n0.01,x\n").unwrap();
        let e = run(args(
            config,
            still.clone(),
            still,
            dir.path().join("cal.toml"),
        ))
        .unwrap_err();
        let msg = format!("{e:#}");
        assert!(msg.contains("still.csv:3") && msg.contains("`x`"), "{msg}");
    }
}
