//! What every estimation method produces, and the trait they share.

use ratebench_core::{Channel, SampleRow};

/// Why a channel did or did not contribute to a window's fused rate.
#[derive(Debug, Clone, PartialEq)]
pub enum ChannelStatus {
    /// Used in the fusion.
    Used,
    /// Not configured, or no / too few samples in the window.
    Missing,
    /// Had samples but was rejected (did not converge, failed a gate, ...): the reason says why.
    Rejected(String),
}

/// One channel's rate estimate over a window.
#[derive(Debug, Clone, PartialEq)]
pub struct ChannelResult {
    /// The channel.
    pub channel: Channel,
    /// Rate estimate, rad/s (`NaN` never appears: a channel without an estimate is `Missing`).
    pub omega: f64,
    /// One standard uncertainty of `omega`, rad/s, as used for its weight.
    pub u: f64,
    /// Weight in the fused rate, 0–1 (0 when not used); the used channels' weights sum to 1.
    pub weight: f64,
    /// Samples used.
    pub n: usize,
    /// Solver iterations (0 for closed-form methods).
    pub iterations: u32,
    /// Whether the solver converged (true for closed-form methods).
    pub converged: bool,
    /// Whether the channel went into the fusion, and if not why.
    pub status: ChannelStatus,
}

/// The fused rate of a window.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Fused {
    /// Rate, rad/s.
    pub omega: f64,
    /// One standard uncertainty, rad/s.
    pub u: f64,
}

/// A method's result for one window `[t_start, t_end)`.
#[derive(Debug, Clone, PartialEq)]
pub struct WindowEstimate {
    /// Window start, s.
    pub t_start: f64,
    /// Window end, s.
    pub t_end: f64,
    /// The fused rate; `None` is an explicit "no estimate" (no channel left), never a NaN.
    pub fused: Option<Fused>,
    /// Per channel (indexed by [`Channel::index`]): `None` when the channel is not configured.
    pub channels: [Option<ChannelResult>; 4],
}

impl WindowEstimate {
    /// The result of `channel`, if it is configured.
    pub fn channel(&self, channel: Channel) -> Option<&ChannelResult> {
        self.channels[channel.index()].as_ref()
    }
}

/// An estimation method. Methods keep state between windows (the tangential channel re-anchors
/// to the previous fused rate, the encoder differences across window edges, the Kalman filter
/// carries its state), so windows must be given in time order.
pub trait RateEstimator: Send {
    /// The method's name as selected on the command line (`ml`, `kalman`, ...).
    fn name(&self) -> &'static str;

    /// Estimates the rate over `[t_start, t_end)` from the rows in it, sorted by `t`. Rows carry
    /// raw channel outputs (config units); a channel absent from every row is `Missing`.
    fn estimate(&mut self, t_start: f64, t_end: f64, rows: &[SampleRow]) -> WindowEstimate;
}
