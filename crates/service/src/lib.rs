//! The ratebench service: links, estimator, control loop, drive commands, metrics, safety.
//!
//! Data flows one way: link bytes → frames → timestamped samples → windows → the estimator →
//! the fused rate → the controller and the safety supervisor → the drive's RPDO.
//!
//! - [`config`]: the `[service]` section of the bench configuration, checked at start.
//! - [`controller`]: the rate loop (pure).
//! - [`safety`]: the quick-stop supervisor and the channel timeouts (pure).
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
pub mod virtual_bench;

pub use error::ServiceError;
pub use prometheus;
pub use runtime::{ChannelStatusView, RecordOptions, RunOptions, RunReport, Status, run};

#[cfg(test)]
mod runtime_tests;
#[cfg(test)]
mod testbench;
