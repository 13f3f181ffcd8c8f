//! Rate tests of a gyro under test (DUT) against the table, after the scale-factor procedure of
//! IEEE Std 952 (FOGs) and IEEE Std 1431 (Coriolis vibratory gyros), with the table's own rate
//! uncertainty carried into the results.
//!
//! Pure parts only, no IO of links, no clock:
//! - [`config`]: the sequence file ([`Sequence`]), its validation, the profile it runs
//!   ([`Sequence::to_profile`]) and its expected duration;
//! - [`ascii`]: the parser of a DUT's plain ASCII line stream;
//! - [`analysis`]: per-step means and their uncertainties, the errors-in-variables (York) fit,
//!   nonlinearity, asymmetry and repeatability ([`analyse`]);
//! - [`report`]: `results.json`, `report.md` and the PNG plots ([`write_outputs`]).
//!
//! The seam with the service: the service opens [`DutLink`], runs [`Sequence::to_profile`]
//! through its profile machinery, and records per step and run a [`StepRecord`] (the DUT's
//! samples and the table's fused windows on one time base, with the dwell's bounds from
//! [`StepTiming`] shifted to the run's start). [`analyse`] takes those records; [`write_outputs`]
//! writes the directory. `docs/sequence.md` describes the method.

#![deny(missing_docs)]

pub mod analysis;
pub mod ascii;
pub mod config;
pub mod report;

pub use analysis::{
    AnalysisError, DutMean, FitPoint, LineFit, Results, StepRecord, StepResult, WindowRate,
    analyse, york_fit,
};
pub use ascii::{AsciiDecoder, AsciiRecord, LineError};
pub use config::{Dut, DutLink, DutNoise, Dwell, SeqUnit, Sequence, Step, StepTiming};
pub use report::{ReportError, write_outputs};

/// A sequence file that could not be read or is not valid.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum SequenceError {
    /// The file could not be read.
    #[error("{file}: {message}")]
    Io {
        /// The file.
        file: String,
        /// The OS error.
        message: String,
    },
    /// Malformed TOML, an unknown key or a wrong type (the parser names line, column and key).
    #[error("{file}: {message}")]
    Parse {
        /// The file.
        file: String,
        /// The parser's message.
        message: String,
    },
    /// A top-level or `dut` value is out of range.
    #[error("{file}: sequence: {key} = {value}: must be {allowed}")]
    Invalid {
        /// The file.
        file: String,
        /// The dotted key.
        key: String,
        /// The value found.
        value: String,
        /// What is allowed.
        allowed: String,
    },
    /// A step's value is out of range.
    #[error("{file}: sequence step {step}: {key} = {value}: must be {allowed}")]
    Step {
        /// The file.
        file: String,
        /// The step, 1-based.
        step: usize,
        /// The key within the step.
        key: String,
        /// The value found.
        value: String,
        /// What is allowed.
        allowed: String,
    },
}
