//! What can go wrong in the harness.

use ratebench_service::ServiceError;

/// What can go wrong in the harness (the tests turn these into failures).
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum HarnessError {
    /// The service refused to start or failed.
    #[error("service: {0}")]
    Service(#[from] ServiceError),
    /// A file or socket operation failed.
    #[error("{what}: {source}")]
    Io {
        /// What was being done.
        what: String,
        /// The OS error.
        source: std::io::Error,
    },
    /// The bench configuration could not be prepared.
    #[error("bench configuration: {0}")]
    Config(String),
    /// An HTTP exchange went wrong (no answer, not HTTP).
    #[error("HTTP {request}: {why}")]
    Http {
        /// The request line.
        request: String,
        /// What was wrong.
        why: String,
    },
    /// A `/metrics` line does not parse.
    #[error("/metrics line {line_no} {line:?}: {why}")]
    Metrics {
        /// Line number, from 1.
        line_no: usize,
        /// The line.
        line: String,
        /// What was wrong.
        why: &'static str,
    },
    /// A recording file does not parse.
    #[error("{path} line {line_no}: {why}")]
    Recording {
        /// The file.
        path: String,
        /// Line number, from 1.
        line_no: usize,
        /// What was wrong.
        why: String,
    },
    /// The service task ended abnormally (panicked or was cancelled).
    #[error("the service task: {0}")]
    Join(String),
}

pub(crate) fn io(what: impl Into<String>) -> impl FnOnce(std::io::Error) -> HarnessError {
    let what = what.into();
    move |source| HarnessError::Io { what, source }
}
