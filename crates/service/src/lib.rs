//! The ratebench service: links, estimator, control loop, drive commands, metrics, safety.
//!
//! Data flows one way: link bytes → frames → timestamped samples → windows → the estimator →
//! the fused rate → the controller and the safety supervisor → the drive's RPDO.
//!
//! [`run`] is the service (mini-redis style): it takes the checked settings, the links, the
//! estimator, a Prometheus registry and a shutdown future, and returns a [`RunReport`] after a
//! controlled stop. The binary (`ratebench run`) only parses flags and calls it; tests call it
//! with in-memory links, a listener on port 0 and tokio's paused clock. The virtual bench
//! (`run --virtual`) is composed with it in `ratebench-virtual`, so this crate does not depend
//! on the simulated devices.
//!
//! - [`config`]: the `[service]` section of the bench configuration, every key with its unit,
//!   checked at start.
//! - [`controller`]: the rate loop (pure).
//! - [`safety`]: the quick-stop supervisor (pure).
//! - [`drive`]: CiA 402 bring-up and the cyclic SYNC + RPDO frames (pure).
//! - [`samples`]: timestamped samples and the estimator's windows (pure; shared with replay).
//! - [`links`]: how links are opened and reopened, and how their frames become samples.
//! - [`metrics`]: the Prometheus metrics (names fixed for the Grafana dashboard).
//! - [`record`]: recording and bit-exact replay.
//! - [`stats`]: the loop's timing statistics in the run report.
//! - the HTTP API (`GET /metrics`, `GET /status`, `POST /profile`, `POST /stop`) is described
//!   in the runtime's docs of [`run`] and served on the metrics listener.
//!
//! # Crate features
//! None.

#![deny(missing_docs)]

pub mod config;
pub mod controller;
pub mod drive;
mod error;
mod http;
pub mod links;
pub mod metrics;
pub mod record;
mod runtime;
pub mod safety;
pub mod samples;
pub mod stats;

pub use error::{ControlError, ServiceError};
pub use prometheus;
pub use runtime::{ChannelStatusView, RecordOptions, RunOptions, RunReport, Status, run};

#[cfg(test)]
mod runtime_tests;
#[cfg(test)]
mod testbench;
