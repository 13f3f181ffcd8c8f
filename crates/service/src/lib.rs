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
//! # Public API
//!
//! What the binary, the virtual bench and the system tests use:
//!
//! - [`run`] (or [`run_with`] and the [`SequenceJobs`] SCPI starts), with [`RunOptions`] and
//!   [`RecordOptions`]; it returns a [`RunReport`] (its
//!   [`QuickStopReason`]s and [`LoopStats`] of [`FineHistogram`]s) or a [`ServiceError`]
//!   (a [`ControlError`] when the control loop could not run).
//! - [`Status`], [`ChannelStatusView`] (with [`ChannelState`]), [`ProfileSummary`] and
//!   [`DriveErrorView`]: the body of `GET /status`.
//! - [`config`]: the `[service]` section of the bench configuration, every key with its unit,
//!   checked at start: [`config::Settings`] and the sections it holds.
//! - [`links`]: the links [`run`] reads: [`links::Links`] of [`links::SerialLink`]s and a CAN
//!   bus, opened by a [`links::SerialOpener`] or a [`links::CanOpener`] (a real port, a pty,
//!   or the in-memory [`links::CanMemory`]).
//! - [`record`]: bit-exact replay of a recording ([`record::replay`],
//!   [`record::recording_config`], [`record::ReplayReport`]).
//! - [`prometheus`], re-exported for the registry [`run`] takes.
//!
//! The HTTP API (`GET /metrics`, `GET /status`, `GET /profile`, `POST /profile`, `POST /stop`,
//! `POST /reset`)
//! is described in the docs of [`run`] and served on the metrics listener.
//!
//! # Inside
//!
//! The rate loop (`controller`), the quick-stop supervisor (`safety`), CiA 402 bring-up and the
//! cyclic frames (`drive`), the samples and windows (`samples`, shared with replay), the
//! Prometheus metrics (`metrics`, names fixed for the Grafana dashboard) and the loop's timing
//! statistics (`stats`) are pure and private; `runtime` composes them into tasks.
//!
//! # Crate features
//! None.

#![deny(missing_docs)]

pub mod clock;
pub mod config;
pub(crate) mod controller;
pub(crate) mod drive;
pub mod dut_tap;
mod error;
mod http;
pub mod links;
pub(crate) mod metrics;
pub mod record;
mod runtime;
pub(crate) mod safety;
pub mod samples;
mod scpi;
pub(crate) mod stats;
pub mod truth;

pub use error::{ControlError, ServiceError};
pub use prometheus;
pub use runtime::{
    BootView, ChannelStatusView, DriveErrorView, NodeBootView, ProfileSummary, RecordOptions,
    RunOptions, RunReport, Status, run, run_with,
};
pub use safety::{ChannelState, QuickStopReason};
pub use scpi::jobs::{
    JobError, JobErrorKind, JobResults, JobState, JobStatus, SequenceJobs, resolve_paths,
};
pub use stats::{FineHistogram, LoopStats};

#[cfg(test)]
mod runtime_tests;
#[cfg(test)]
mod testbench;
