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

/// One uncertainty split in its two parts (GUM: what a run's repeated windows show, and what
/// they cannot), rad/s: `u² = random² + systematic²` exactly.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Split {
    /// The part that scatters from window to window: the window's noise (and, for the
    /// tangential channel, the previous fused rate's noise it re-anchors to). A run's windows
    /// show it (type A).
    pub random: f64,
    /// The part that is constant over a run: the per-run biases' `d_res/√3` times the rate's
    /// sensitivity to them (the scale factors and mounts are taken as known, see the method
    /// docs). One run shows one draw of it; only many runs (or a calibration) show its spread
    /// (type B).
    pub systematic: f64,
}

impl Split {
    /// `√(random² + systematic²)`, the standard uncertainty.
    pub fn total(&self) -> f64 {
        self.random.hypot(self.systematic)
    }
}

/// The splits of a window's uncertainties: `None` where the channel is not used, the window
/// has no fused rate, or the method does not split its uncertainty (`kalman`, whose bias
/// states are estimated with the rate).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Splits {
    /// Of the fused rate's `u`.
    pub fused: Option<Split>,
    /// Of each used channel's `u` (indexed by [`Channel::index`]).
    pub channels: [Option<Split>; 4],
}

impl Splits {
    /// The split of `channel`'s `u`, if there is one.
    pub fn channel(&self, channel: Channel) -> Option<Split> {
        self.channels[channel.index()]
    }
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
    /// The uncertainties' random and systematic parts (empty where not split).
    pub split: Splits,
}

impl WindowEstimate {
    /// The result of `channel`, if it is configured.
    pub fn channel(&self, channel: Channel) -> Option<&ChannelResult> {
        self.channels[channel.index()].as_ref()
    }
}

/// What an estimator refused since it was built, per channel (indexed by
/// [`Channel::index`]): samples refused at input or as outliers, and channel-windows left out
/// of the fusion as inconsistent with the other channels. For metrics: each field is a
/// counter that only grows.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Rejections {
    /// Samples not finite or beyond the channel's `range`.
    pub out_of_range: [u64; 4],
    /// Samples in a stuck run (identical values), after the run's first.
    pub stuck: [u64; 4],
    /// Samples refused as isolated spikes.
    pub spikes: [u64; 4],
    /// Channel-windows left out because a window's first or last sample looked like a spike
    /// (there it cannot be told from a change of acceleration).
    pub edge_suspect: [u64; 4],
    /// Channel-windows left out by the consistency gate.
    pub inconsistent: [u64; 4],
}

impl Rejections {
    /// Samples refused in `channel` (range, stuck and spikes).
    pub fn samples(&self, channel: Channel) -> u64 {
        let i = channel.index();
        self.out_of_range[i] + self.stuck[i] + self.spikes[i]
    }

    /// Everything refused in `channel`: samples and channel-windows.
    pub fn total(&self, channel: Channel) -> u64 {
        let i = channel.index();
        self.samples(channel) + self.edge_suspect[i] + self.inconsistent[i]
    }

    /// The counts since `earlier`, per field.
    pub fn since(&self, earlier: &Rejections) -> Rejections {
        let d = |a: [u64; 4], b: [u64; 4]| std::array::from_fn(|i| a[i].saturating_sub(b[i]));
        Rejections {
            out_of_range: d(self.out_of_range, earlier.out_of_range),
            stuck: d(self.stuck, earlier.stuck),
            spikes: d(self.spikes, earlier.spikes),
            edge_suspect: d(self.edge_suspect, earlier.edge_suspect),
            inconsistent: d(self.inconsistent, earlier.inconsistent),
        }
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

    /// What the method refused since it was built (zeros for a method that refuses nothing
    /// of its own).
    fn rejections(&self) -> Rejections {
        Rejections::default()
    }
}
