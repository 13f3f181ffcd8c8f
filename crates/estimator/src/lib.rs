//! Rate estimation for rotary test tables: samples in, rate estimates with honest uncertainty out.
//!
//! This crate knows no wire format, does no IO beyond the project's own files, and has no clock:
//! time comes in with the samples. The method follows `shared/design/method.md` (the 2019 paper's
//! maximum-likelihood fusion, corrected where the paper is wrong), beside the baselines the paper
//! compares against and a Kalman filter.

pub mod allan;
pub mod calibration;
pub mod channels;
pub mod error;
pub mod estimate;
pub mod kalman;
pub mod laws;
pub mod methods;
pub mod ml;
pub mod output;
pub mod screen;
pub mod settings;
pub mod window;

pub use error::EstimatorError;
pub use estimate::{
    ChannelResult, ChannelStatus, Fused, RateEstimator, Rejections, WindowEstimate,
};
pub use laws::ErrorLaw;
pub use methods::{Method, build};
pub use output::EstimatesWriter;
pub use settings::EstimatorSettings;
pub use window::{Window, run_windows, windows};

/// Reads the bench config at `path` and applies the calibration files its channels name
/// (`channels.<ch>.calibration`): the config every estimator, offline or in the service, runs
/// with.
pub fn load_config(path: &std::path::Path) -> Result<ratebench_core::BenchConfig, EstimatorError> {
    let mut config = ratebench_core::BenchConfig::load(path)?;
    calibration::Calibration::apply_configured(&mut config)?;
    Ok(config)
}
