//! Shared types of ratebench, below every other crate: the four measurement channels, the samples
//! CSV format, the bench configuration and rate profiles.
//!
//! Nothing here does IO beyond reading and writing the project's own files, and nothing here knows
//! a wire format, a clock or a thread.

pub mod angle;
pub mod channel;
pub mod config;
pub mod profile;
pub mod samples;
pub mod utc;

pub use channel::Channel;
pub use config::{BenchConfig, ConfigError};
pub use samples::{SampleRow, SamplesError};
