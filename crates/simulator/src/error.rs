//! The crate's error type.

use ratebench_core::ConfigError;

/// Why a simulation could not be set up or written.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SimError {
    /// A bench, `[simulation]` or profile value is missing or not allowed; the error names the
    /// file, the key, the value and what is allowed.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// Writing the samples CSV failed.
    #[error("writing {target}: {message}")]
    Io {
        /// What was being written.
        target: String,
        /// The OS error.
        message: String,
    },
}
