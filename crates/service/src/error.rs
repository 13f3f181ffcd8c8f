//! The service's error type.

use ratebench_core::ConfigError;

/// What stopped the service from starting, or ended it with an error.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ServiceError {
    /// The configuration is not valid (names the key, the value and what is allowed).
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// The listen address could not be bound.
    #[error("cannot listen on {addr}: {source}")]
    Listen {
        /// The address.
        addr: String,
        /// The OS error.
        source: std::io::Error,
    },
    /// A link could not be opened at start.
    #[error(transparent)]
    Link(#[from] ratebench_link::LinkError),
    /// A metric could not be registered (e.g. twice in one registry).
    #[error("metrics: {0}")]
    Metrics(#[from] prometheus::Error),
    /// The recording folder could not be written, or a recording could not be read.
    #[error("recording {path}: {message}")]
    Record {
        /// The file.
        path: String,
        /// What went wrong.
        message: String,
    },
    /// A CANopen value could not be encoded (a configuration that the drive cannot take).
    #[error("CANopen: {0}")]
    CanOpen(#[from] ratebench_canopen::Error),
    /// A task of the service failed.
    #[error("{0}")]
    Task(String),
}
