//! The crate's error type.

use ratebench_core::ConfigError;
use ratebench_link::LinkError;
use ratebench_sim::SimError;

/// Why the virtual bench could not start, or a fault could not be injected.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum DeviceError {
    /// A profile or bench-config value is missing or not allowed; the error names the file, the
    /// key, the value and what is allowed.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// The simulator refused the bench config.
    #[error(transparent)]
    Sim(#[from] SimError),
    /// A pty, a link folder or a thread could not be set up.
    #[error("{what}: {source}")]
    Io {
        /// What was being done.
        what: String,
        /// The OS error.
        source: std::io::Error,
    },
    /// A CAN link could not be opened.
    #[error(transparent)]
    Link(#[from] LinkError),
    /// A CANopen object could not be built from the profile (names the device and why).
    #[error("{device}: {message}")]
    Protocol {
        /// The device.
        device: String,
        /// What was wrong.
        message: String,
    },
    /// The device cannot inject this fault.
    #[error("{device} cannot inject `{fault}`: {why}")]
    Unsupported {
        /// The device.
        device: String,
        /// The fault asked for.
        fault: &'static str,
        /// Why not.
        why: &'static str,
    },
}

impl DeviceError {
    pub(crate) fn io(what: impl Into<String>, source: std::io::Error) -> Self {
        DeviceError::Io {
            what: what.into(),
            source,
        }
    }

    pub(crate) fn protocol(device: &str, e: impl std::fmt::Display) -> Self {
        DeviceError::Protocol {
            device: device.to_string(),
            message: e.to_string(),
        }
    }
}
