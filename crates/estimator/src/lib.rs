//! Rate estimation for rotary test tables: samples in, rate estimates with honest uncertainty out.
//!
//! This crate knows no wire format, does no IO beyond the project's own files, and has no clock:
//! time comes in with the samples. The method follows `shared/design/method.md` (the 2019 paper's
//! maximum-likelihood fusion, corrected where the paper is wrong), beside the baselines the paper
//! compares against and a Kalman filter.
//!
//! # The window model of the fusion methods
//! Every channel estimates the same quantity, the mean rate over the window's rows (a channel
//! missing some rows gives its value at their mean time), from samples screened first
//! ([`screen`]: out of range, stuck runs, spikes; every refusal counted in [`Rejections`]).
//! - Gyro and centripetal: a location fit of the detrended samples.
//! - Tangential: the previous fused rate plus the integral of `ε` since (module
//!   [`channels`]).
//! - Encoder, the joint model: the angles are fitted by a polynomial in time (a cubic when
//!   the window has 8 samples or more) by ML with the encoder's error law, and the cubic's
//!   third derivative, the rate's curvature, has a Gaussian prior from the tangential
//!   accelerometer of the same window: the least-squares slope of its `ε`, `α''' = k·â'/M_osc`,
//!   with that slope's variance `σ_a²/Σ(t − t̄)²` (a per-run accelerometer bias does not enter
//!   a slope). In a steady window the prior holds the cubic term near zero, and the rate costs
//!   what a straight line's does (the constant-rate bound, 1.02× in `tests/joint.rs`, against
//!   1.83× with a free cubic); where the acceleration changes, the tangential slope follows
//!   it. When the residuals still do not fit (a step in acceleration inside the window), the
//!   rate's variance is widened by their `χ²/dof` (above `1 + 3·√(2/dof)`).
//! - The consistency gate ([`methods`]) may leave out any one channel that the others agree
//!   against, the most precise included; the fusion is inverse-variance with the per-run
//!   biases' sensitivities tracked.
//! - Every used channel's `u` and the fused rate's are split ([`Splits`]) into the part that
//!   scatters from window to window (the noise) and the part that is constant over a run
//!   (the per-run biases through the rate's sensitivity to them), `u² = random² + systematic²`:
//!   one run judges the first by its windows' scatter about the run's mean error, and the
//!   second only by that mean error, one draw of the bias law.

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
    ChannelResult, ChannelStatus, Fused, RateEstimator, Rejections, Split, Splits, WindowEstimate,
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
