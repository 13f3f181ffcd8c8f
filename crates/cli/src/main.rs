//! `ratebench`: the command line of the rate-table software. It parses flags and calls the crates;
//! each subcommand lives in its own module under `commands/`.

mod commands;
mod out;

use clap::{Parser, Subcommand};

/// Precision rate-table software: estimate, calibrate, simulate and control.
#[derive(Parser, Debug)]
#[command(name = "ratebench", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Estimate the rate over windows of a samples CSV.
    Estimate(commands::estimate::Args),
    /// Run every estimation method on the same input and compare them.
    Compare(commands::compare::Args),
    /// Compute a calibration file from still and timed-turn recordings.
    Calibrate(commands::calibrate::Args),
    /// Overlapping Allan deviation of one channel.
    Allan(commands::allan::Args),
    /// Simulate the bench and write a samples CSV.
    Simulate(commands::simulate::Args),
    /// Start the virtual bench (devices on ptys and a CAN bus) in real time.
    VirtualBench(commands::virtual_bench::Args),
    /// Run the service: links, estimator, control loop, metrics.
    Run(commands::run::Args),
    /// Re-run the estimator on a recording.
    Replay(commands::replay::Args),
    /// Rate-test sequences of a gyro under test: analyse the saved records.
    Sequence(commands::sequence::Args),
}

fn main() -> std::process::ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        // A log line that cannot be written (stderr closed) is lost; by default the subscriber
        // would report that with `eprintln!`, which panics on the same closed stderr.
        .log_internal_errors(false)
        .init();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Estimate(a) => commands::estimate::run(a),
        Command::Compare(a) => commands::compare::run(a),
        Command::Calibrate(a) => commands::calibrate::run(a),
        Command::Allan(a) => commands::allan::run(a),
        Command::Simulate(a) => commands::simulate::run(a),
        Command::VirtualBench(a) => commands::virtual_bench::run(a),
        Command::Run(a) => commands::run::run(a),
        Command::Replay(a) => commands::replay::run(a),
        Command::Sequence(a) => commands::sequence::run(a),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            out::note!("error: {e:#}");
            if e.downcast_ref::<commands::run::DriveNotDisabled>()
                .is_some()
            {
                std::process::ExitCode::from(commands::run::DriveNotDisabled::EXIT_CODE)
            } else {
                std::process::ExitCode::FAILURE
            }
        }
    }
}
