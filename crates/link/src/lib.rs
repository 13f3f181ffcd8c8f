//! Async transports of ratebench: the links between the service (or a virtual device) and the
//! bench electronics.
//!
//! - CAN, carrying [`socketcan::CanFrame`] (an [`embedded_can::Frame`]), over three
//!   interchangeable transports: SocketCAN (`vcan0`, `can0`) through socketcan's tokio socket,
//!   slcan (Lawicel) on a serial port or pty (served by a thread of its own), and an in-memory bus
//!   ([`MemoryBus`]) for tests and the in-process virtual bench. [`open_can`] gives a sending
//!   half ([`CanTx`], cheap to clone) and a receiving half ([`CanRx`]).
//! - Serial ports ([`open_serial`]), and ports served by a thread of their own
//!   ([`open_serial_thread`]: a tty can hold the thread that reads or polls it in the kernel, so
//!   that thread must not be a runtime's).
//! - [`Backoff`]: the delays between attempts to reopen a link that vanished.
//!
//! Received frames carry the host's monotonic time of receipt.

mod backoff;
mod can;
mod memory;
mod slcan;
mod tty;

pub use backoff::Backoff;
pub use can::{CanEvent, CanLinkConfig, CanRx, CanTx, open_can};
pub use memory::MemoryBus;
pub use socketcan::CanFrame;
pub use tty::{TtyPort, open_serial_thread};

use std::time::Duration;

/// A link could not be opened, or failed.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum LinkError {
    /// Opening a device failed.
    #[error("cannot open {what}: {source}")]
    Open {
        /// What was being opened (interface or path).
        what: String,
        /// The OS error.
        source: std::io::Error,
    },
    /// A read or write failed.
    #[error("{what}: {source}")]
    Io {
        /// The link.
        what: String,
        /// The OS error.
        source: std::io::Error,
    },
    /// The link ended (EOF, device gone, bus dropped).
    #[error("{0}: link closed")]
    Closed(String),
    /// A configuration value is not usable.
    #[error("{0}")]
    Config(String),
    /// The peer sent something that is not the protocol (names what and where).
    #[error("{what}: {message}")]
    Protocol {
        /// The link.
        what: String,
        /// What was wrong.
        message: String,
    },
}

/// Opens a serial port (or pty) at `path` with `baud` (8N1, no flow control).
pub fn open_serial(path: &str, baud: u32) -> Result<tokio_serial::SerialStream, LinkError> {
    use tokio_serial::SerialPortBuilderExt;
    tokio_serial::new(path, baud)
        .timeout(Duration::from_millis(100))
        .open_native_async()
        .map_err(|e| LinkError::Open {
            what: path.to_string(),
            source: e.into(),
        })
}
