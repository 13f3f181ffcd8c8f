//! The estimation methods, selectable by name, and the fusion estimator behind all but `kalman`.
//!
//! | method      | per-channel estimate                       | channel variance                 | fusion |
//! |-------------|--------------------------------------------|----------------------------------|--------|
//! | `ml`        | ML with the law the bias model implies     | `1/I_obs` + `d_res²/3` (per-run) | least variance, biases shared (module `weights`) |
//! | `ml-paper`  | erf-law ML, bias drawn per sample (eq. 29) | `σ̂²/N` (the noise's)            | inverse variance |
//! | `mean`      | Gaussian least squares                     | plain + `d_res²/3` (per-run)     | arithmetic mean (Fig. 7) |
//! | `switching` | Gaussian least squares                     | plain + `d_res²/3` (per-run)     | one channel by rate range (Fig. 8) |
//! | `ivw`       | Gaussian least squares                     | plain + `d_res²/3` (per-run)     | as `ml` |
//! | `kalman`    | state-space filter (its own module)        | its covariance                   | — |
//!
//! Consistency (`ml`, `ivw`): with three or more channels in a window, a channel whose rate
//! differs from the fusion of the others by more than `consistency_gate_chi2` (normalised
//! squared difference, default 25: 5 σ) is left out and named, when it is the one channel
//! whose leaving out makes the rest agree (two precise channels at odds, the rest too coarse to
//! side with either, leave the window as it is): a timing glitch, a slipping encoder or a
//! faulty sensor then does not carry the fused rate,
//! nor, through the tangential channel's re-anchoring, the windows after it. Two channels that
//! disagree so are both left out, and the window has no fused rate: which is wrong cannot be
//! told, and their fusion would claim an uncertainty its error does not have.
//!
//! Bias models (per channel): with `per-run` (one bias for the whole run, the default) the
//! window's samples share one bias, so the within-window law is the noise's (Gaussian) and the
//! residual bias adds `d_res²/3` to the channel's variance; with `per-sample` (the paper's
//! reading) the bias is i.i.d. per sample, the within-window law is the erf law with `d = d_res`
//! and nothing is added.
//!
//! The fused uncertainty is that of the linear combination actually formed: the weighted noise
//! variances plus, for each per-run bias, the square of the fused rate's total sensitivity to it
//! times its variance. The sensitivities are tracked through the tangential channel's re-anchoring
//! (its estimate carries the previous fused rate's bias errors), so the correlation this creates
//! with the gyro's and the accelerometers' persistent biases is counted, not assumed away. (The
//! weak negative correlation between consecutive windows' encoder rates, through the shared angle
//! noise, is not modelled.) `ml-paper` reports the paper's `(Σ p_k)^(-1/2)`.

use std::fmt;
use std::str::FromStr;

use ratebench_core::{BenchConfig, Channel, SampleRow};

#[cfg(test)]
use crate::channels::RateEst;
use crate::channels::{EncoderChannel, Flavour, SensorChannel};
use crate::screen::{Screen, Screened};
use crate::settings::{EstimatorSettings, Reference};
use crate::{
    ChannelStatus, EstimatorError, Fused, RateEstimator, Rejections, Split, Splits, WindowEstimate,
};

mod gate;
mod per_channel;
mod tangential;
mod weights;

#[cfg(test)]
use gate::inconsistent;
use per_channel::{Channels, WindowSpan};

/// An estimation method.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Method {
    /// Per-channel ML, least-variance fusion under the shared biases, honest channel variances.
    Ml,
    /// The paper read literally (over-confident with a per-run bias).
    MlPaper,
    /// Arithmetic mean of the channel estimates.
    Mean,
    /// One channel chosen by rate range.
    Switching,
    /// Gaussian inverse-variance least squares.
    Ivw,
    /// The Kalman filter.
    Kalman,
}

impl Method {
    /// Every method, in the order `compare` reports them.
    pub const ALL: [Method; 6] = [
        Method::Ml,
        Method::MlPaper,
        Method::Mean,
        Method::Switching,
        Method::Ivw,
        Method::Kalman,
    ];

    /// The method's name on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Method::Ml => "ml",
            Method::MlPaper => "ml-paper",
            Method::Mean => "mean",
            Method::Switching => "switching",
            Method::Ivw => "ivw",
            Method::Kalman => "kalman",
        }
    }
}

impl fmt::Display for Method {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// An unknown method name.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown method `{0}`: expected one of ml, ml-paper, mean, switching, ivw, kalman")]
pub struct UnknownMethod(pub String);

impl FromStr for Method {
    type Err = UnknownMethod;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Method::ALL
            .into_iter()
            .find(|m| m.name() == s)
            .ok_or_else(|| UnknownMethod(s.to_string()))
    }
}

impl<'de> serde::Deserialize<'de> for Method {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        s.parse().map_err(serde::de::Error::custom)
    }
}

/// Builds `method` for the bench `config` (its `[estimator]` section included).
pub fn build(
    method: Method,
    config: &BenchConfig,
) -> Result<Box<dyn RateEstimator>, EstimatorError> {
    match method {
        Method::Kalman => crate::kalman::build(config),
        m => Ok(Box::new(FusionEstimator::new(m, config)?)),
    }
}

#[derive(Debug, Clone, Copy)]
struct Anchor {
    t_end: f64,
    mid: f64,
    omega: f64,
    v_noise: f64,
    beta: [f64; 3],
}

/// The estimator behind `ml`, `ml-paper`, `mean`, `switching` and `ivw`.
#[derive(Debug, Clone)]
pub struct FusionEstimator {
    method: Method,
    flavour: Flavour,
    settings: EstimatorSettings,
    /// (model, rad/s per channel unit)
    gyro: Option<(SensorChannel, f64)>,
    /// (model, rad/s per (g·s): g/(M·K·r)/M_osc)
    tangential: Option<(SensorChannel, f64)>,
    /// (model, rad²/s² per g: g/(M·K·r))
    centripetal: Option<(SensorChannel, f64)>,
    encoder: Option<EncoderChannel>,
    osc: f64,
    bias_var: [f64; 3],
    anchor: Option<Anchor>,
    /// The tangential integral's state across windows (`tangential::TangentialState`; boxed,
    /// its statistics being some 18 kB, and taken out while a window uses it).
    tan: Option<Box<tangential::TangentialState>>,
    /// The tangential channel's weight in the previous fused rate.
    prev_tangential_weight: f64,
    /// The previous window's end and its last encoder sample `(t, angle as read, its own
    /// time uncertainty)`: the start point of the next window's encoder fit when the windows
    /// are contiguous.
    encoder_carry: Option<(f64, f64, f64, Option<f64>)>,
    /// Half the nominal sample period, s.
    half_period: f64,
    span_t: Vec<f64>,
    span_y: Vec<f64>,
    scratch: Vec<f64>,
    buf_t: Vec<f64>,
    buf_y: Vec<f64>,
    /// Each channel's sample screening (indexed by [`Channel::index`]).
    screens: [Option<Screen>; 4],
    /// The centripetal channel's largest `|ω|`, from its accelerometer's range, rad/s.
    centripetal_full_scale: Option<f64>,
    /// What was refused so far.
    rejections: Rejections,
}

impl FusionEstimator {
    /// The estimator for `method` (any but `kalman`) on `config`.
    pub fn new(method: Method, config: &BenchConfig) -> Result<Self, EstimatorError> {
        let flavour = match method {
            Method::Ml => Flavour::Ml,
            Method::MlPaper => Flavour::Paper,
            Method::Mean | Method::Switching | Method::Ivw => Flavour::LeastSquares,
            Method::Kalman => {
                return Err(EstimatorError::Input(
                    "the fusion estimator does not implement `kalman`".into(),
                ));
            }
        };
        let settings = EstimatorSettings::from_config(config)?;
        let ch = &config.channels;
        let gr = config.g_m_s2 / config.radius_m;
        let osc = config.oscillator_scale;
        let gyro = ch.gyro.as_ref().map(|m| {
            let c = SensorChannel::from_model(m);
            let k = m.unit().to_rad_per_s() / c.scale;
            (c, k)
        });
        let tangential = ch.tangential.as_ref().map(|m| {
            let c = SensorChannel::from_model(m);
            let k = gr / (c.scale * m.mount_factor()) / osc;
            (c, k)
        });
        let centripetal = ch.centripetal.as_ref().map(|m| {
            let c = SensorChannel::from_model(m);
            let k = gr / (c.scale * m.mount_factor());
            (c, k)
        });
        let encoder = match ch.encoder.as_ref() {
            None => None,
            Some(m) => Some(
                EncoderChannel::from_model(m, config.encoder_systematic.as_ref())
                    .ok_or_else(|| {
                        EstimatorError::Input(format!(
                            "{}: `channels.encoder` has neither a valid mixture nor a sigma",
                            config.file
                        ))
                    })?
                    .with_gate(settings.consistency_gate_chi2),
            ),
        };
        let bv = |c: &Option<(SensorChannel, f64)>| {
            c.as_ref().map_or(0.0, |(c, _)| c.bias_variance(flavour))
        };
        let bias_var = [bv(&gyro), bv(&tangential), bv(&centripetal)];
        let screens = screens(config, &settings, encoder.as_ref());
        let window_reference = settings.reference == Reference::Window;
        let centripetal_full_scale = ch.centripetal.as_ref().and_then(|m| {
            let k = centripetal.map_or(0.0, |c| c.1);
            m.range.map(|r| (k.abs() * (r + m.bias.abs())).sqrt())
        });
        Ok(FusionEstimator {
            method,
            flavour,
            settings,
            gyro,
            tangential,
            centripetal,
            encoder,
            osc,
            bias_var,
            anchor: None,
            tan: Some(Box::default()),
            prev_tangential_weight: 0.0,
            encoder_carry: None,
            // With the window's mean as the reference, a sample's weight is read at its own
            // time: the window's bounds are not shifted to the rows' tick.
            half_period: if window_reference {
                0.0
            } else {
                0.5 * config.sample_period_s()
            },
            span_t: Vec::new(),
            span_y: Vec::new(),
            scratch: Vec::new(),
            buf_t: Vec::new(),
            buf_y: Vec::new(),
            screens,
            centripetal_full_scale,
            rejections: Rejections::default(),
        })
    }

    /// The per-run bias variances in force, channel unit² (gyro, tangential, centripetal).
    pub fn bias_variances(&self) -> [f64; 3] {
        self.bias_var
    }

    fn min_n(&self, at_least: usize) -> usize {
        self.settings.min_samples.max(at_least)
    }

    /// The window's samples of `c` into `buf_t`, `buf_y`, those out of range refused and,
    /// with `outliers` (the sensors; the encoder's are screened once corrected), stuck runs
    /// and spikes too. Returns the normalised residual of an edge sample that looks like a
    /// spike, if one does.
    fn collect(&mut self, rows: &[SampleRow], c: Channel, outliers: bool) -> Option<f64> {
        self.buf_t.clear();
        self.buf_y.clear();
        for r in rows {
            if let Some(v) = r.get(c) {
                self.buf_t.push(r.t);
                self.buf_y.push(v);
            }
        }
        let mut out = Screened::default();
        if let Some(s) = self.screens[c.index()] {
            s.range(&mut self.buf_t, &mut self.buf_y, &mut out);
            if outliers {
                s.outliers(&mut self.buf_t, &mut self.buf_y, &mut out);
            }
        }
        self.count(c, &out);
        out.edge_suspect
    }

    /// [`collect`](Self::collect) of the encoder's readings, with each kept reading's own
    /// `encoder_time_u` into `time_u`, aligned with `buf_t`. A reading whose `encoder_time_u`
    /// is not finite or is negative is refused and counted as out of range: its time stamp's
    /// spread is unknown, so its angle cannot be weighed (taking it as `None` would take it
    /// for as good as the channel's `time_jitter_s`, which a source that failed to measure it
    /// does not say). The outliers are left to the caller (screened once corrected).
    fn collect_with_time_u(&mut self, rows: &[SampleRow], time_u: &mut Vec<Option<f64>>) {
        let c = Channel::Encoder;
        self.buf_t.clear();
        self.buf_y.clear();
        let mut out = Screened::default();
        for (k, r) in rows.iter().enumerate() {
            let Some(v) = r.get(c) else { continue };
            if r.encoder_time_u
                .is_some_and(|u| !(u.is_finite() && u >= 0.0))
            {
                out.out_of_range += 1;
                continue;
            }
            // The row's index in place of its time through the range test, so that each kept
            // reading's row (its time, its time uncertainty) is found again.
            self.buf_t.push(k as f64);
            self.buf_y.push(v);
        }
        if let Some(s) = self.screens[c.index()] {
            s.range(&mut self.buf_t, &mut self.buf_y, &mut out);
        }
        time_u.clear();
        time_u.extend(self.buf_t.iter().map(|&k| rows[k as usize].encoder_time_u));
        for t in &mut self.buf_t {
            *t = rows[*t as usize].t;
        }
        self.count(c, &out);
    }

    /// Adds a screening's refusals of `c` to the counts.
    fn count(&mut self, c: Channel, out: &Screened) {
        let i = c.index();
        let r = &mut self.rejections;
        r.out_of_range[i] += out.out_of_range;
        r.stuck[i] += out.stuck;
        r.spikes[i] += out.spikes;
        r.edge_suspect[i] += u64::from(out.edge_suspect.is_some());
    }
}

/// Each configured channel's screening (module [`crate::screen`]).
fn screens(
    config: &BenchConfig,
    settings: &EstimatorSettings,
    encoder: Option<&EncoderChannel>,
) -> [Option<Screen>; 4] {
    let ch = &config.channels;
    let base = Screen {
        range: f64::MAX,
        sigma: None,
        extra: 0.0,
        resolution: 0.0,
        outlier_sigmas: settings.outlier_sigmas,
        stuck_samples: settings.stuck_samples,
        stuck_needs_motion: false,
        edges: false,
    };
    // Edge samples are left to the range, the stuck test and the consistency gate: at a
    // window's edge a spike and a change of acceleration look the same, and a precise gyro
    // sees every such change.
    let sensor = |m: &ratebench_core::config::SensorModel| {
        let c = SensorChannel::from_model(m);
        let per_sample = m.bias_model == ratebench_core::config::BiasModel::PerSample;
        Screen {
            range: m.range.unwrap_or(f64::MAX),
            sigma: c.sigma,
            extra: if per_sample { c.d_res } else { 0.0 },
            ..base
        }
    };
    let mut out = [None; 4];
    out[Channel::Gyro.index()] = ch.gyro.as_ref().map(sensor);
    out[Channel::Tangential.index()] = ch.tangential.as_ref().map(sensor);
    out[Channel::Centripetal.index()] = ch.centripetal.as_ref().map(sensor);
    out[Channel::Encoder.index()] = ch.encoder.as_ref().zip(encoder).map(|(m, e)| Screen {
        range: m.range(),
        sigma: e.random_sigma(),
        resolution: m
            .counts_per_turn
            .map_or(0.0, |n| std::f64::consts::TAU / n as f64),
        stuck_needs_motion: true,
        ..base
    });
    out
}

impl FusionEstimator {
    /// The fusion weights of the channels in `ch` (the switching method leaves out those it
    /// does not select).
    fn weights(&self, ch: &mut Channels, anchor: Option<Anchor>) -> [f64; 4] {
        let bias_var = self.bias_var;
        let mut w = [0.0; 4];
        match self.method {
            Method::Mean => {
                let k = ch.ests.iter().flatten().count() as f64;
                for c in Channel::ALL {
                    if ch.ests[c.index()].is_some() {
                        w[c.index()] = 1.0 / k;
                    }
                }
            }
            Method::Switching => {
                let rate = anchor.map(|a| a.omega.abs()).or_else(|| {
                    let (mut sp, mut spw) = (0.0, 0.0);
                    for e in ch.ests.iter().flatten() {
                        let p = 1.0 / e.total_variance(&bias_var);
                        sp += p;
                        spw += p * e.omega;
                    }
                    (sp > 0.0).then(|| (spw / sp).abs())
                });
                if let Some(rate) = rate {
                    let ranges = &self.settings.switching.ranges;
                    let i = ranges
                        .iter()
                        .position(|r| r.below_rad_s.is_none_or(|b| rate < b))
                        .unwrap_or(ranges.len().saturating_sub(1));
                    let mut order: Vec<usize> = (0..ranges.len()).collect();
                    order.sort_by_key(|&j| (j.abs_diff(i), j));
                    if let Some(c) = order
                        .into_iter()
                        .map(|j| ranges[j].channel)
                        .find(|c| ch.ests[c.index()].is_some())
                    {
                        w[c.index()] = 1.0;
                    }
                }
                for c in Channel::ALL {
                    if ch.ests[c.index()].is_some() && w[c.index()] == 0.0 {
                        ch.leave_out(
                            c,
                            ChannelStatus::Rejected(
                                "not the channel the switching method selects at this rate".into(),
                            ),
                        );
                    }
                }
            }
            Method::Ml | Method::Ivw => {
                // The least-variance non-negative weights under the channels' covariance,
                // biases shared (module `weights`); inverse variance when no set of channels
                // has a usable covariance.
                if let Some(gls) = weights::least_variance(&ch.ests, &bias_var) {
                    return gls;
                }
                w = inverse_variance(ch, &bias_var);
            }
            _ => w = inverse_variance(ch, &bias_var),
        }
        w
    }
}

/// Weights `∝ 1/(v_k + Σ_b s_kb²·V_b)` of the channels in `ch` (eq. 42).
fn inverse_variance(ch: &Channels, bias_var: &[f64; 3]) -> [f64; 4] {
    let mut w = [0.0; 4];
    let mut sp = 0.0;
    for c in Channel::ALL {
        if let Some(e) = ch.ests[c.index()] {
            let p = 1.0 / e.total_variance(bias_var);
            w[c.index()] = p;
            sp += p;
        }
    }
    for x in w.iter_mut() {
        *x /= sp;
    }
    w
}

impl FusionEstimator {
    /// The fused rate of the channels left in `ch` with weights `w`, its uncertainty that of
    /// the linear combination formed, split in its noise and its per-run biases' parts; it
    /// becomes the next window's anchor.
    fn fuse(
        &mut self,
        ch: &mut Channels,
        w: &[f64; 4],
        span: &WindowSpan,
    ) -> (Option<Fused>, Option<Split>) {
        let (mut fused, mut split) = (None, None);
        if ch.ests.iter().any(Option::is_some) {
            let (mut omega, mut v, mut beta) = (0.0, 0.0, [0.0; 3]);
            for c in Channel::ALL {
                if let Some(e) = ch.ests[c.index()] {
                    let wc = w[c.index()];
                    omega += wc * e.omega;
                    v += wc * wc * e.v_noise;
                    for (b, s) in beta.iter_mut().zip(e.sens) {
                        *b += wc * s;
                    }
                    if let Some(r) = ch.out[c.index()].as_mut() {
                        r.weight = wc;
                    }
                }
            }
            let v_sys = beta
                .iter()
                .zip(self.bias_var)
                .map(|(b, bv)| b * b * bv)
                .sum::<f64>();
            let u2 = v + v_sys;
            if ch.ests[Channel::Tangential.index()].is_some() {
                self.prev_tangential_weight = w[Channel::Tangential.index()];
            }
            if omega.is_finite() && u2.is_finite() {
                fused = Some(Fused {
                    omega,
                    u: u2.sqrt(),
                });
                split = Some(Split {
                    random: v.sqrt(),
                    systematic: v_sys.sqrt(),
                });
                self.anchor = Some(Anchor {
                    t_end: span.t_end,
                    mid: span.mid,
                    omega,
                    v_noise: v,
                    beta,
                });
            }
        }
        if fused.is_none() {
            self.anchor = None;
        }
        (fused, split)
    }
}

impl RateEstimator for FusionEstimator {
    fn name(&self) -> &'static str {
        self.method.name()
    }

    fn estimate(&mut self, t_start: f64, t_end: f64, rows: &[SampleRow]) -> WindowEstimate {
        let mid = 0.5 * (t_start + t_end);
        let width = (t_end - t_start).abs().max(f64::MIN_POSITIVE);
        let anchor = self
            .anchor
            .filter(|a| (t_start - a.t_end).abs() <= 1e-6 * width && mid > a.mid);
        let window_mean = self.settings.reference == Reference::Window;
        let t_ref = if rows.is_empty() || window_mean {
            mid
        } else {
            rows.iter().map(|r| r.t).sum::<f64>() / rows.len() as f64
        };
        let span = WindowSpan {
            t_start,
            t_end,
            mid,
            width,
            anchor,
            t_ref,
            n_rows: rows.len(),
            window_mean,
        };
        let mut ch = Channels::default();
        let (gyro, gyro_slope) = self.gyro_rate(rows, &span);
        ch.put(gyro);
        ch.put(self.encoder_rate(rows, &span));
        ch.put(self.tangential_rate(rows, &span));
        let centripetal = self.centripetal_rate(rows, &span, gyro_slope, &ch.ests);
        ch.put(centripetal);
        self.reject_unusable(&mut ch);
        self.reject_inconsistent(&mut ch);
        let w = self.weights(&mut ch, anchor);
        let (fused, fused_split) = self.fuse(&mut ch, &w, &span);
        let mut split = Splits {
            fused: fused_split,
            ..Splits::default()
        };
        for c in Channel::ALL {
            let used = ch.out[c.index()]
                .as_ref()
                .is_some_and(|r| r.status == ChannelStatus::Used);
            if let (true, Some(e)) = (used, ch.ests[c.index()]) {
                split.channels[c.index()] = Some(Split {
                    random: e.v_noise.sqrt(),
                    systematic: (e.total_variance(&self.bias_var) - e.v_noise)
                        .max(0.0)
                        .sqrt(),
                });
            }
        }
        WindowEstimate {
            t_start,
            t_end,
            fused,
            channels: ch.out,
            split,
        }
    }

    fn rejections(&self) -> Rejections {
        self.rejections
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal};

    /// The `ml` estimator of a bench with the encoder alone (1 kHz, 10 ms windows), its random
    /// error `sigma` (rad), its stamps' jitter `time_jitter_s` (s).
    fn encoder_only(sigma: f64, time_jitter_s: f64) -> FusionEstimator {
        let text = format!(
            "[bench]\nradius_m = 0.15\nsample_rate_hz = 1000\nwindow_s = 0.01\n[channels.encoder]\nsigma = {sigma:e}\ntime_jitter_s = {time_jitter_s:e}\n"
        );
        let cfg = BenchConfig::from_toml(&text, "test.toml", std::path::Path::new(".")).unwrap();
        FusionEstimator::new(Method::Ml, &cfg).unwrap()
    }

    /// Gyro samples bunched at the end of a window (one read delivered them after a stall)
    /// while the encoder's readings spread over it: the gyro's value cannot be carried to the
    /// window's mean time, and it is left out, naming why, instead of being fused with an
    /// uncertainty of ~1e4 rad/s (which the service's uncertainty bound turned into a quick
    /// stop). Spread over the window, the same samples are used.
    #[test]
    fn a_bunched_gyro_is_left_out_rather_than_carried_far() {
        let text = "[bench]\nradius_m = 0.15\nsample_rate_hz = 1000\nwindow_s = 0.01\n\
                    [channels.gyro]\nunit = \"rad/s\"\nsigma = 1e-6\n\
                    [channels.encoder]\nsigma = 1.5e-6\n";
        let cfg = BenchConfig::from_toml(text, "test.toml", std::path::Path::new(".")).unwrap();
        let mut est = FusionEstimator::new(Method::Ml, &cfg).unwrap();
        let w = 0.2;
        let gyro = |t: f64, g: f64| SampleRow {
            t,
            gyro: Some(g),
            ..SampleRow::default()
        };
        let mut rows = vec![
            encoder_row(0.001, w * 0.001),
            encoder_row(0.005, w * 0.005),
            encoder_row(0.009, w * 0.009),
        ];
        rows.extend(
            (0..5).map(|i| gyro(0.0099 + 1e-8 * f64::from(i), w + 1e-6 * f64::from(i % 2))),
        );
        rows.sort_by(|a, b| a.t.total_cmp(&b.t));
        let e = est.estimate(0.0, 0.01, &rows);
        let g = e.channel(Channel::Gyro).unwrap();
        assert!(
            matches!(&g.status, ChannelStatus::Rejected(why) if why.contains("too bunched")),
            "{g:?}"
        );
        let f = e.fused.expect("the encoder still gives a rate");
        assert!(f.u < 1e-2, "{f:?}");

        let mut est = FusionEstimator::new(Method::Ml, &cfg).unwrap();
        let mut rows = vec![encoder_row(0.001, w * 0.001), encoder_row(0.009, w * 0.009)];
        rows.extend(
            (0..10).map(|i| gyro(0.0005 + 0.001 * f64::from(i), w + 1e-6 * f64::from(i % 2))),
        );
        rows.sort_by(|a, b| a.t.total_cmp(&b.t));
        let e = est.estimate(0.0, 0.01, &rows);
        assert_eq!(
            e.channel(Channel::Gyro).unwrap().status,
            ChannelStatus::Used
        );
    }

    /// `reference = "window"`: the gyro's rate is the mean over `[t_start, t_end)` whatever
    /// the phase of its samples to the window's bounds; with the default `"rows"` it is the
    /// rate at the rows' mean time. The truth is known: a rate `ω0 + ε·t`, noise-free samples,
    /// whose mean over the window is the rate at the window's middle.
    #[test]
    fn the_window_reference_is_the_mean_over_the_window_at_any_sample_phase() {
        let text = |reference: &str| {
            format!(
                "[bench]\nradius_m = 0.15\nsample_rate_hz = 1000\nwindow_s = 0.01\n\
                 [channels.gyro]\nunit = \"rad/s\"\nsigma = 1e-6\n\
                 [estimator]\nreference = \"{reference}\"\n"
            )
        };
        let (w0, eps) = (1.7, 3e-2);
        let rate = |t: f64| w0 + eps * t;
        for reference in ["rows", "window"] {
            let cfg =
                BenchConfig::from_toml(&text(reference), "test.toml", std::path::Path::new("."))
                    .unwrap();
            let mut est = FusionEstimator::new(Method::Ml, &cfg).unwrap();
            for (k, phase) in [0.0, 0.2e-3, 0.5e-3, 0.9e-3].into_iter().enumerate() {
                let t_start = 0.01 * k as f64;
                let rows: Vec<SampleRow> = (0..10)
                    .map(|i| {
                        let t = t_start + phase + 1e-3 * f64::from(i);
                        SampleRow {
                            t,
                            gyro: Some(rate(t)),
                            ..SampleRow::default()
                        }
                    })
                    .collect();
                let e = est.estimate(t_start, t_start + 0.01, &rows);
                let f = e.fused.expect("a fused rate");
                let mean_t = rows.iter().map(|r| r.t).sum::<f64>() / rows.len() as f64;
                let want = if reference == "window" {
                    rate(t_start + 0.005)
                } else {
                    rate(mean_t)
                };
                assert!(
                    (f.omega - want).abs() < 1e-3 * f.u,
                    "{reference}, phase {phase}: {} against {want} (u {})",
                    f.omega,
                    f.u
                );
                // The carry costs the variance of the slope times the shift²: at most
                // (0.5 ms)²/mean(τ²) = 3 % of the mean's variance here (1.5 % on u).
                let u0 = 1e-6 / 10f64.sqrt();
                assert!(
                    f.u >= u0 * (1.0 - 1e-9) && f.u < u0 * 1.016,
                    "{reference}: u {}",
                    f.u
                );
            }
        }
        // The shift the two references differ by is real: at phase 0 the rows' mean time is
        // 0.5 ms before the middle, ε·0.5 ms = 1.5e-5 rad/s, 50 times the u of 3.2e-7.
        assert!(eps * 0.5e-3 > 40.0 * 1e-6 / 10f64.sqrt());
    }

    /// A row with an encoder reading `a` (rad) at `t` (s) and nothing else.
    fn encoder_row(t: f64, a: f64) -> SampleRow {
        SampleRow {
            t,
            encoder: Some(a),
            ..SampleRow::default()
        }
    }

    /// The encoder at 10 °/s in 10 ms windows, a sample every 4 ms (SYNC at 250 Hz, offset
    /// 1 ms: 3, 2, 3, 2, ... per window), its random error σ = 1.5e-6 rad, each sample stamped
    /// `jitter_true` s (standard deviation, Gaussian) off the instant it was latched, and the
    /// channel told `time_jitter_s = jitter_model`. Returns the RMS of the normalised errors of
    /// the used encoder rates, and their least and greatest uncertainty, rad/s.
    fn short_window_encoder(jitter_true: f64, jitter_model: f64) -> (f64, f64, f64) {
        let mut est = encoder_only(1.5e-6, jitter_model);
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let noise = Normal::new(0.0, 1.5e-6).unwrap();
        let (w0, eps) = (0.1745, 0.3);
        let angle = |t: f64| w0 * t + 0.5 * eps * t * t;
        let windows = 400;
        // (stamped time, reading): latched at 1 + 4k ms.
        let samples: Vec<(f64, f64)> = (0..windows * 10 / 4 + 1)
            .map(|i| {
                let t = 0.001 + 0.004 * i as f64;
                let stamp = t + jitter_true * noise.sample(&mut rng) / 1.5e-6;
                (stamp, (angle(t) + noise.sample(&mut rng)).rem_euclid(TAU_))
            })
            .collect();
        let (mut z2, mut used, mut u_max, mut u_min) = (0.0, 0usize, 0.0f64, f64::INFINITY);
        for k in 0..windows {
            let (t0, t1) = (k as f64 * 0.01, (k + 1) as f64 * 0.01);
            let inside: Vec<(f64, f64)> = samples
                .iter()
                .copied()
                .filter(|&(t, _)| t >= t0 && t < t1)
                .collect();
            let rows: Vec<SampleRow> = inside.iter().map(|&(t, a)| encoder_row(t, a)).collect();
            assert!(rows.len() == 2 || rows.len() == 3, "{} samples", rows.len());
            let w = est.estimate(t0, t1, &rows);
            let r = w.channel(Channel::Encoder).unwrap();
            if k == 0 {
                // Nothing before the first window: a quadratic on 3 samples or a line on 2.
                continue;
            }
            assert_eq!(r.status, ChannelStatus::Used, "window {k}: {r:?}");
            assert_eq!(
                r.n,
                rows.len() + 1,
                "window {k}: the carried sample is counted"
            );
            // The mean of the derivative over the fitted samples (the carried one included),
            // at the instants they were latched: the true rate the fit estimates.
            let carried = samples.iter().rev().find(|&&(t, _)| t < t0).unwrap().0;
            let ts: Vec<f64> = std::iter::once(carried)
                .chain(inside.iter().map(|&(t, _)| t))
                .map(|stamp| 0.001 + 0.004 * ((stamp - 0.001) / 0.004).round())
                .collect();
            let tbar = ts.iter().sum::<f64>() / ts.len() as f64;
            let truth = w0 + eps * tbar;
            let fused = w.fused.unwrap();
            assert_eq!(fused.omega, r.omega);
            assert!((r.weight - 1.0).abs() < 1e-12);
            z2 += ((r.omega - truth) / r.u).powi(2);
            u_max = u_max.max(r.u);
            u_min = u_min.min(r.u);
            used += 1;
        }
        assert_eq!(used, windows - 1);
        ((z2 / used as f64).sqrt(), u_min, u_max)
    }

    /// The virtual bench's case with exact times: two or three samples per window, fewer than
    /// the cubic's four. Every contiguous window after the first gives a used encoder rate (the
    /// previous window's last sample starts its fit), its uncertainty honest: normalised errors
    /// of RMS ≈ 1 and the figure the law gives for a line over 3 or 4 samples 4 ms apart
    /// (1.7e-4 to 2.7e-4 rad/s at σ = 1.5e-6 rad).
    #[test]
    fn a_short_window_with_few_encoder_samples_still_gives_an_honest_rate() {
        let (rms_z, u_min, u_max) = short_window_encoder(0.0, 0.0);
        // 399 windows: RMS(z) of an honest estimate is 1 ± ~0.05 (≈ 1/√(2N)); the shared
        // samples correlate neighbours, so allow ±0.15.
        assert!((rms_z - 1.0).abs() < 0.15, "RMS(z) = {rms_z}");
        assert!(
            (1.6e-4..1.8e-4).contains(&u_min) && (2.6e-4..2.8e-4).contains(&u_max),
            "u from {u_min:.3e} to {u_max:.3e} rad/s"
        );
    }

    /// Stamps 100 µs off the latching instants (what the virtual bench's slcan link gives) are
    /// 1.7e-5 rad of angle at 10 °/s, eleven times the encoder's random error: told nothing of
    /// them, the channel reports an uncertainty many times too small; told `time_jitter_s`, it
    /// is honest again, with the larger uncertainty the jitter implies (√(σ² + (ω·σ_t)²) in
    /// place of σ: 11.7 times the exact-time figures at 10 °/s).
    #[test]
    fn time_stamp_jitter_is_counted_in_the_encoder_uncertainty() {
        let (blind, _, _) = short_window_encoder(1e-4, 0.0);
        assert!(
            blind > 5.0,
            "RMS(z) = {blind} without the jitter in the model"
        );
        let (rms_z, u_min, u_max) = short_window_encoder(1e-4, 1e-4);
        assert!((rms_z - 1.0).abs() < 0.15, "RMS(z) = {rms_z}");
        // The rate grows from 0.1745 to 1.3745 rad/s over the 4 s (ε = 0.3 rad/s²), and the
        // widening with it.
        let k = |w: f64| (1.0 + (w * 1e-4 / 1.5e-6).powi(2)).sqrt();
        let (k0, k1) = (k(0.1745), k(1.3745));
        assert!(
            (1.6e-4 * k0..1.8e-4 * k0).contains(&u_min)
                && (2.6e-4 * k1..2.8e-4 * k1).contains(&u_max),
            "u from {u_min:.3e} to {u_max:.3e} rad/s, expected ×{k0:.2} to ×{k1:.2} the exact-time figures"
        );
    }

    /// Windows that are not contiguous do not borrow a sample; two samples give the line, one
    /// none (Missing, with its count).
    #[test]
    fn the_encoder_fit_falls_back_to_a_line_and_needs_two_samples() {
        let mut est = encoder_only(1e-6, 0.0);
        let row = encoder_row;
        let w = est.estimate(0.0, 0.01, &[row(0.002, 0.0), row(0.006, 0.004)]);
        let r = w.channel(Channel::Encoder).unwrap();
        assert_eq!(r.status, ChannelStatus::Used);
        assert!((r.omega - 1.0).abs() < 1e-9, "{r:?}");
        // σ√2 / 4 ms.
        assert!((r.u - 1e-6 * 2f64.sqrt() / 0.004).abs() < 1e-9, "{r:?}");
        // A gap (0.02, not 0.01): no carried sample, one sample of its own.
        let w = est.estimate(0.02, 0.03, &[row(0.025, 0.025)]);
        let r = w.channel(Channel::Encoder).unwrap();
        assert_eq!((r.status.clone(), r.n), (ChannelStatus::Missing, 1));
        assert!(w.fused.is_none());
    }

    /// Two readings with one time stamp (a link's single read delivered both frames) count as
    /// one instant: three readings at two instants get the line through them, not a quadratic
    /// that their times cannot determine (the fit failed, "did not converge (0 iterations)").
    #[test]
    fn readings_that_share_a_time_stamp_still_give_a_rate() {
        let mut est = encoder_only(1e-6, 0.0);
        let row = encoder_row;
        let rows = [
            row(0.002, 0.0),
            row(0.006, 0.004 - 1e-6),
            row(0.006, 0.004 + 1e-6),
        ];
        let w = est.estimate(0.0, 0.01, &rows);
        let r = w.channel(Channel::Encoder).unwrap();
        assert_eq!(r.status, ChannelStatus::Used, "{r:?}");
        assert!((r.omega - 1.0).abs() < 1e-9, "{r:?}");
        // One reading at 2 ms, the mean of two at 6 ms: σ·√(1 + 1/2) / 4 ms.
        assert!((r.u - 1e-6 * 1.5f64.sqrt() / 0.004).abs() < 1e-9, "{r:?}");
    }

    /// Which channel the consistency gate leaves out: the one that alone disagrees; none
    /// when two precise channels disagree and the rest cannot side with either; the pair.
    #[test]
    fn the_gate_leaves_out_only_a_channel_it_can_tell() {
        let est = |omega: f64, u: f64| {
            Some(RateEst {
                omega,
                v_noise: u * u,
                sens: [0.0; 3],
                n: 10,
                iterations: 0,
                converged: true,
                gate_scale: 1.0,
            })
        };
        let no_bias = [0.0; 3];
        // Gyro, tangential and centripetal agree; the encoder is 20 σ off.
        let ests = [
            est(1.0, 1e-3),
            est(1.0005, 1e-3),
            est(0.999, 5e-3),
            est(1.03, 1.5e-3),
        ];
        let got = inconsistent(&ests, &no_bias, 25.0).map(|g| g.0);
        assert_eq!(got, Some(Channel::Encoder));
        // Gyro and tangential (both precise) 10 σ apart, the encoder too coarse to side: none.
        let ests = [est(1.0, 1e-4), est(1.0014, 1e-4), None, est(1.0, 1e-2)];
        assert_eq!(inconsistent(&ests, &no_bias, 25.0), None);
        // The most precise (the gyro) against two coarser ones that agree with each other: left
        // out (issue 14: one bad sample can make any channel the most precise).
        let ests = [est(1.0, 1e-5), est(1.003, 1e-4), None, est(1.003, 1e-4)];
        assert_eq!(
            inconsistent(&ests, &no_bias, 25.0).map(|g| g.0),
            Some(Channel::Gyro)
        );
        // A pair at odds: named (the caller leaves both out); a pair that agrees: none.
        let ests = [est(1.0, 1e-4), None, None, est(1.01, 1e-3)];
        assert_eq!(
            inconsistent(&ests, &no_bias, 25.0).map(|g| g.0),
            Some(Channel::Gyro)
        );
        let ests = [est(1.0, 1e-4), None, None, est(1.001, 1e-3)];
        assert_eq!(inconsistent(&ests, &no_bias, 25.0), None);
        // One channel: nothing to compare.
        assert_eq!(
            inconsistent(&[est(1.0, 1e-4), None, None, None], &no_bias, 25.0),
            None
        );
    }

    const TAU_: f64 = std::f64::consts::TAU;
}
