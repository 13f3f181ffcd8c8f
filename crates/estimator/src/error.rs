//! The estimator's error type.

/// Everything that can go wrong in the estimator crate.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum EstimatorError {
    /// A configuration problem (names the file, key, value and what is allowed).
    #[error(transparent)]
    Config(#[from] ratebench_core::ConfigError),
    /// A samples file problem (names the file, line and column).
    #[error(transparent)]
    Samples(#[from] ratebench_core::SamplesError),
    /// A file could not be written or read.
    #[error("{file}: {message}")]
    Io {
        /// The file.
        file: String,
        /// What went wrong.
        message: String,
    },
    /// The input cannot give what was asked (e.g. too few samples for calibration).
    #[error("{0}")]
    Input(String),
}
