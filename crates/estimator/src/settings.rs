//! The `[estimator]` section of the bench config.
//!
//! ```toml
//! [estimator]
//! method = "ml"               # ml, ml-paper, mean, switching, ivw, kalman (default ml)
//! min_samples = 2             # a channel with fewer samples in a window is left out (>= 1)
//! centripetal_min_snr = 3.0   # the centripetal channel is used only where its ω² estimate
//!                             # exceeds this many standard uncertainties (> 0)
//! consistency_gate_chi2 = 25  # ml and ivw: with three or more channels, one whose rate differs
//!                             # from the others' fusion by more than this normalised squared
//!                             # difference is left out (>= 0; 0: never)
//! outlier_sigmas = 8          # ml, ivw, mean, switching: a sample this many standard
//!                             # deviations off the line through its neighbours, flanked as a
//!                             # spike is, is refused (>= 3; 0: no spike test)
//! stuck_samples = 5           # that many identical consecutive values are a stuck output:
//!                             # all but the first refused (>= 2; 0: no stuck test)
//! reference = "rows"          # what a window's rate is the mean over: "rows", the rate at
//!                             # the mean time of the window's rows (samples on a common
//!                             # tick, as `ratebench simulate` writes them), or "window", the
//!                             # mean over [t_start, t_end) (live samples with their own
//!                             # stamps, at any phase to the window's bounds)
//!
//! [estimator.ml]
//! max_iterations = 60         # solver iteration limit (>= 1)
//! tolerance = 1e-9            # convergence, relative to the law's standard deviation
//!
//! [estimator.switching]       # Kalikhman's switching method: the first range whose bound
//! ranges = [                  # exceeds |ω| (previous window's) gives the channel
//!   { channel = "gyro", below_rad_s = 0.1 },
//!   { channel = "encoder" },  # the last range has no bound
//! ]
//!
//! [estimator.kalman]          # parsed by the Kalman filter (see its module)
//! ```

use ratebench_core::config::{Checker, parse_section};
use ratebench_core::{BenchConfig, Channel};
use serde::Deserialize;

use crate::EstimatorError;
use crate::methods::Method;
use crate::ml::MlSettings;

/// One rate range of the switching method.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SwitchRange {
    /// The channel used in this range.
    pub channel: Channel,
    /// Upper bound of `|ω|`, rad/s (exclusive); absent on the last range.
    #[serde(default)]
    pub below_rad_s: Option<f64>,
}

/// `[estimator.switching]`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SwitchingSettings {
    /// The ranges, by increasing bound.
    pub ranges: Vec<SwitchRange>,
}

impl Default for SwitchingSettings {
    fn default() -> Self {
        SwitchingSettings {
            ranges: vec![
                SwitchRange {
                    channel: Channel::Gyro,
                    below_rad_s: Some(0.1),
                },
                SwitchRange {
                    channel: Channel::Encoder,
                    below_rad_s: None,
                },
            ],
        }
    }
}

/// What a window's rate is the mean of (`[estimator] reference`).
///
/// The channels sample at their own instants; each one's rate is carried along its fitted
/// trend to the same reference, so that they estimate one quantity. Which one matters where
/// the rate changes within the window: a value `δt` away from the reference differs from it by
/// `ε·δt` (at 100 °/s on the virtual bench the torque ripple gives `ε` ≈ 3e-3 rad/s² rms, and
/// gyro samples at a drifting phase to the window's bounds a `δt` of up to ±0.5 ms, 1e-6 rad/s,
/// more than the gyro's u of 8e-7 rad/s).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Reference {
    /// The rate at the mean time of the window's rows (for rows on a common tick, the mean
    /// over the window shifted back by half a tick, which is the mean of the instantaneous
    /// rates at the rows, the simulator's `omega_true`).
    #[default]
    Rows,
    /// The mean rate over the window `[t_start, t_end)`, whatever the rows' times: what the
    /// live service's windows and a recording's `truth.csv` mean.
    Window,
}

/// The parsed, validated `[estimator]` section.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EstimatorSettings {
    /// The default method.
    pub method: Method,
    /// Fewest samples of a channel in a window for it to be used.
    pub min_samples: usize,
    /// The centripetal channel's significance threshold on `ω²`.
    pub centripetal_min_snr: f64,
    /// The consistency gate of `ml` and `ivw` on a channel's normalised squared difference
    /// from the fusion of the others (0: off).
    pub consistency_gate_chi2: f64,
    /// The spike test's threshold, standard deviations (0: off), see [`crate::screen`].
    pub outlier_sigmas: f64,
    /// The shortest stuck run (0: off), see [`crate::screen`].
    pub stuck_samples: usize,
    /// What a window's rate is the mean of.
    pub reference: Reference,
    /// ML solver settings.
    pub ml: MlSettings,
    /// Switching method settings.
    pub switching: SwitchingSettings,
    /// The raw `[estimator.kalman]` table, parsed by the Kalman filter.
    pub kalman: Option<toml::Table>,
}

impl Default for EstimatorSettings {
    fn default() -> Self {
        EstimatorSettings {
            method: Method::Ml,
            min_samples: 2,
            centripetal_min_snr: 3.0,
            consistency_gate_chi2: 25.0,
            outlier_sigmas: 8.0,
            stuck_samples: 5,
            reference: Reference::Rows,
            ml: MlSettings::default(),
            switching: SwitchingSettings::default(),
            kalman: None,
        }
    }
}

impl EstimatorSettings {
    /// Parses and validates the `[estimator]` section of `config` (defaults when absent).
    pub fn from_config(config: &BenchConfig) -> Result<Self, EstimatorError> {
        let s: EstimatorSettings =
            parse_section(&config.file, "estimator", config.estimator.as_ref())?;
        let c = Checker::new(&config.file, "estimator");
        c.check(
            s.min_samples >= 1,
            "min_samples",
            s.min_samples,
            "at least 1",
        )?;
        c.positive("centripetal_min_snr", s.centripetal_min_snr)?;
        c.check(
            s.consistency_gate_chi2.is_finite() && s.consistency_gate_chi2 >= 0.0,
            "consistency_gate_chi2",
            s.consistency_gate_chi2,
            "a number >= 0 (0: no gate)",
        )?;
        c.check(
            s.outlier_sigmas == 0.0 || (s.outlier_sigmas.is_finite() && s.outlier_sigmas >= 3.0),
            "outlier_sigmas",
            s.outlier_sigmas,
            "0 (no spike test) or a finite number >= 3",
        )?;
        c.check(
            s.stuck_samples != 1,
            "stuck_samples",
            s.stuck_samples,
            "0 (no stuck test) or at least 2",
        )?;
        c.check(
            s.ml.max_iterations >= 1,
            "ml.max_iterations",
            s.ml.max_iterations,
            "at least 1",
        )?;
        c.check(
            s.ml.tolerance.is_finite() && s.ml.tolerance > 0.0 && s.ml.tolerance < 0.1,
            "ml.tolerance",
            s.ml.tolerance,
            "a number in (0, 0.1)",
        )?;
        let r = &s.switching.ranges;
        c.check(
            !r.is_empty(),
            "switching.ranges",
            "[]",
            "at least one range",
        )?;
        let mut last = 0.0;
        for (i, range) in r.iter().enumerate() {
            let key = format!("switching.ranges[{i}].below_rad_s");
            match range.below_rad_s {
                Some(b) => {
                    c.check(
                        b.is_finite() && b > last,
                        &key,
                        b,
                        "a finite bound > 0 and above the previous range's",
                    )?;
                    last = b;
                }
                None => c.check(
                    i + 1 == r.len(),
                    &key,
                    "(absent)",
                    "a bound on every range but the last",
                )?,
            }
        }
        Ok(s)
    }
}
