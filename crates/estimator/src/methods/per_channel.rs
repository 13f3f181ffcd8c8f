//! Each channel's rate over a window, as an [`Outcome`]: its reported row and, when used,
//! the estimate that goes on to the gate, the weights and the fusion.

use ratebench_core::{Channel, SampleRow};

use super::tangential::{Quadrature, TangentialState, Triangle};
use super::{Anchor, FusionEstimator};
use crate::channels::SensorChannel;
use crate::channels::{BIAS_CENTRIPETAL, BIAS_GYRO, BIAS_TANGENTIAL, RateEst};
use crate::channels::{
    ESTIMATE_MIN_DOF, EncoderChannel, RateContext, SENSOR_ESTIMATE_MIN_SAMPLES,
    TANGENTIAL_ESTIMATE_MIN_SAMPLES,
};
use crate::ml::{CubicPrior, ls_trend};
use crate::screen::Screened;
use crate::{ChannelResult, ChannelStatus};

pub(super) fn result(channel: Channel, status: ChannelStatus) -> ChannelResult {
    ChannelResult {
        channel,
        omega: 0.0,
        u: f64::INFINITY,
        weight: 0.0,
        n: 0,
        iterations: 0,
        converged: true,
        status,
    }
}

pub(super) fn not_converged(e: &RateEst) -> ChannelStatus {
    ChannelStatus::Rejected(format!(
        "the ML fit did not converge ({} iterations)",
        e.iterations
    ))
}

/// One channel's outcome in a window: the row reported for it and, when it is used, the
/// estimate that goes on to the gate, the weights and the fusion.
#[derive(Debug, Clone)]
pub(super) struct Outcome {
    pub(super) result: ChannelResult,
    pub(super) est: Option<RateEst>,
}

impl Outcome {
    /// No estimate: too few samples (`n` of them).
    pub(super) fn missing(channel: Channel, n: usize) -> Self {
        let mut result = result(channel, ChannelStatus::Missing);
        result.n = n;
        Outcome { result, est: None }
    }

    /// A channel that had samples but gave no rate, for the reason `why`.
    pub(super) fn rejected(result: ChannelResult) -> Self {
        Outcome { result, est: None }
    }

    /// The channel's estimate `e` with `status`: kept for the fusion only when `Used`.
    pub(super) fn of(
        channel: Channel,
        e: RateEst,
        status: ChannelStatus,
        bias_var: &[f64; 3],
    ) -> Self {
        let result = ChannelResult {
            channel,
            omega: if e.omega.is_finite() { e.omega } else { 0.0 },
            u: e.total_variance(bias_var).sqrt(),
            weight: 0.0,
            n: e.n,
            iterations: e.iterations,
            converged: e.converged,
            status: status.clone(),
        };
        let est = (status == ChannelStatus::Used).then_some(e);
        Outcome { result, est }
    }
}

/// The window's channels: each one's reported row (`None` when not configured) and the
/// estimates still in the running (`None` when missing or left out).
#[derive(Debug, Default)]
pub(super) struct Channels {
    pub(super) out: [Option<ChannelResult>; 4],
    pub(super) ests: [Option<RateEst>; 4],
}

impl Channels {
    pub(super) fn put(&mut self, o: Option<Outcome>) {
        if let Some(o) = o {
            let i = o.result.channel.index();
            self.ests[i] = o.est;
            self.out[i] = Some(o.result);
        }
    }

    /// Leaves `c` out of the fusion with `status`.
    pub(super) fn leave_out(&mut self, c: Channel, status: ChannelStatus) {
        self.ests[c.index()] = None;
        if let Some(r) = self.out[c.index()].as_mut() {
            r.status = status;
        }
    }
}

/// What the window's estimate needs of its place in the run.
#[derive(Debug, Clone, Copy)]
pub(super) struct WindowSpan {
    pub(super) t_start: f64,
    pub(super) t_end: f64,
    pub(super) mid: f64,
    pub(super) width: f64,
    /// The previous window's fused rate, when that window ends where this one starts.
    pub(super) anchor: Option<Anchor>,
    /// The mean time of the window's rows, s: a channel whose samples miss some rows gives
    /// its rate at (or averaged over) the rows' times, so that every channel estimates the
    /// same quantity.
    pub(super) t_ref: f64,
    /// The window's rows.
    pub(super) n_rows: usize,
    /// Whether `t_ref` is the window's middle (`[estimator] reference = "window"`): then the
    /// gyro and the centripetal channel are carried there, all rows or not.
    pub(super) window_mean: bool,
}

impl WindowSpan {
    /// Whether a channel with `n` of the window's samples is carried from its samples' mean
    /// time to `t_ref`.
    fn carries(&self, n: usize) -> bool {
        self.window_mean || n != self.n_rows
    }

    /// The times the encoder's derivative is averaged over: the rows' times when the encoder
    /// misses some, with either reference. Not the window's bounds with `"window"`: the few
    /// readings of a 10 ms window at a 250 Hz SYNC (2 or 3) fit a line or a quadratic whose
    /// derivative, carried out to the bounds, took the gyro-less fusion's u from ~1e-3 to
    /// 2–3e-3 rad/s (tests/tests/system_faults.rs), while the shift it corrects is far below the
    /// encoder's u.
    fn encoder_over(&self, rows: &[SampleRow], own: usize) -> Option<Vec<f64>> {
        (own != self.n_rows).then(|| rows.iter().map(|r| r.t).collect())
    }
}

/// The sign of the inverse-variance fusion of `ests`, else of the previous fused rate.
fn sign_of(
    ests: &[Option<RateEst>; 4],
    bias_var: &[f64; 3],
    anchor: Option<Anchor>,
) -> Option<f64> {
    let (mut sp, mut spw) = (0.0, 0.0);
    for e in ests.iter().flatten() {
        let p = 1.0 / e.total_variance(bias_var);
        if p.is_finite() {
            sp += p;
            spw += p * e.omega;
        }
    }
    if sp > 0.0 {
        Some(if spw < 0.0 { -1.0 } else { 1.0 })
    } else {
        anchor.map(|a| if a.omega < 0.0 { -1.0 } else { 1.0 })
    }
}

/// Why a channel is left out when an edge sample of its window looks like a spike.
fn edge_spike(z: f64) -> ChannelStatus {
    ChannelStatus::Rejected(format!(
        "the window's first or last sample is {z:.1} standard deviations off the line through \
         the next two, as a spike would be: at a window's edge a spike cannot be told from a \
         change of acceleration"
    ))
}

/// How far, in rms spreads of its own sample times, the gyro's value may be carried along its
/// fitted slope to the window's mean time (further, the channel is left out for the window).
const MAX_CARRY_SPREADS: f64 = 4.0;

/// A channel with `n` samples where it needs `need`: missing, or, when it has samples and its
/// sigma is `estimated` from them, rejected with a note (Student's t needs
/// [`ESTIMATE_MIN_DOF`] degrees of freedom for a finite variance).
fn too_few(channel: Channel, n: usize, need: usize, estimated: bool) -> Outcome {
    if n == 0 || !estimated {
        return Outcome::missing(channel, n);
    }
    let mut r = result(
        channel,
        ChannelStatus::Rejected(format!(
            "{n} samples: too few to estimate sigma from (at least {need}, for \
             {ESTIMATE_MIN_DOF} degrees of freedom: the Student-t widening of u is finite from 3)"
        )),
    );
    r.n = n;
    Outcome::rejected(r)
}

/// `o` left out for `status`, its estimate dropped.
fn left_out(mut o: Outcome, status: ChannelStatus) -> Outcome {
    o.result.status = status;
    o.est = None;
    o
}

impl FusionEstimator {
    /// The gyro's rate, and its slope (rad/s per device s) for the centripetal channel.
    pub(super) fn gyro_rate(
        &mut self,
        rows: &[SampleRow],
        span: &WindowSpan,
    ) -> (Option<Outcome>, Option<f64>) {
        let Some((ch, k)) = self.gyro else {
            return (None, None);
        };
        let suspect = self.collect(rows, Channel::Gyro, true);
        let need = self.min_n(if ch.sigma.is_none() {
            SENSOR_ESTIMATE_MIN_SAMPLES
        } else {
            1
        });
        if self.buf_y.len() < need {
            return (
                Some(too_few(
                    Channel::Gyro,
                    self.buf_y.len(),
                    need,
                    ch.sigma.is_none(),
                )),
                None,
            );
        }
        let ml = self.settings.ml;
        let tf = ch.fit(
            &self.buf_t,
            &self.buf_y,
            self.flavour,
            &ml,
            &mut self.scratch,
        );
        let f = tf.fit;
        let gyro_slope = f.converged.then_some(tf.slope * k);
        let mut sens = [0.0; 3];
        sens[BIAS_GYRO] = k;
        let (mut omega, mut v_noise) = (f.location * k, f.variance * k * k);
        let dt = span.t_ref - tf.tbar;
        let carried = span.carries(self.buf_y.len()) && dt != 0.0;
        if carried && dt * dt > MAX_CARRY_SPREADS.powi(2) * tf.mean_tau2 {
            // Samples bunched in time (frames that one read delivered together, after a stall)
            // far from the window's mean time: their slope cannot carry the value there. Left
            // out rather than fused with a variance of 1e4 (rad/s)², which the safety's
            // uncertainty bound then turned into a quick stop.
            let n = self.buf_y.len();
            let e = RateEst {
                omega,
                v_noise: f64::INFINITY,
                sens,
                n,
                iterations: f.iterations,
                converged: false,
                gate_scale: 1.0,
            };
            let st = ChannelStatus::Rejected(format!(
                "its {n} samples span {:.1e} s (rms) and lie {dt:.1e} s from the window's mean time: too bunched to carry there",
                tf.mean_tau2.sqrt()
            ));
            return (
                Some(Outcome::of(Channel::Gyro, e, st, &self.bias_var)),
                None,
            );
        }
        if carried && tf.mean_tau2 > 0.0 {
            // The value at the rows' mean time, along the fitted slope (variance σ²/Σ(t−t̄)²).
            omega += tf.slope * k * dt;
            v_noise += f.variance / tf.mean_tau2 * dt * dt * k * k;
        }
        let e = RateEst {
            omega,
            v_noise,
            sens,
            n: self.buf_y.len(),
            iterations: f.iterations,
            converged: f.converged,
            gate_scale: 1.0,
        };
        let st = if f.converged {
            ChannelStatus::Used
        } else {
            not_converged(&e)
        };
        let o = Outcome::of(Channel::Gyro, e, st, &self.bias_var);
        let o = match suspect {
            Some(z) => left_out(o, edge_spike(z)),
            None => o,
        };
        (Some(o), gyro_slope)
    }

    /// The encoder's rate.
    ///
    /// A window with too few samples for the cubic (10 ms at a 250 Hz SYNC has 2 or 3) starts
    /// its fit at the previous window's last sample (read angle, corrected with the rest) when
    /// the windows are contiguous, so that the fit spans the window's width; the two windows'
    /// rates then share that sample's error (a negative correlation between consecutive
    /// encoder rates, not modelled). Windows with enough samples for the cubic are fitted on
    /// their own samples.
    pub(super) fn encoder_rate(
        &mut self,
        rows: &[SampleRow],
        span: &WindowSpan,
    ) -> Option<Outcome> {
        let enc = self.encoder.take()?;
        // Each reading's own time uncertainty, aligned with `buf_t`/`buf_y`, when any row of
        // the window (or the carried reading) has one; else the path without them, unchanged.
        let mut time_u = if rows
            .iter()
            .any(|r| r.encoder.is_some() && r.encoder_time_u.is_some())
        {
            let mut u = Vec::new();
            self.collect_with_time_u(rows, &mut u);
            Some(u)
        } else {
            self.collect(rows, Channel::Encoder, false);
            None
        };
        let own = self.buf_y.len();
        let carry = self.encoder_carry.take();
        if let (Some(&t_last), Some(&y_last)) = (self.buf_t.last(), self.buf_y.last()) {
            let u_last = time_u.as_ref().and_then(|u| u.last().copied().flatten());
            self.encoder_carry = Some((span.t_end, t_last, y_last, u_last));
        } else if let Some((_, t, y, u)) = carry {
            // No sample here: the older one still starts the next window's fit.
            self.encoder_carry = Some((span.t_end, t, y, u));
        }
        if let Some((prev_end, t, y, u)) = carry
            && enc.degree(self.buf_t.len()) != Some(3)
            && (span.t_start - prev_end).abs() <= 1e-6 * span.width
            && self.buf_t.first().is_none_or(|&t0| t < t0)
        {
            self.buf_t.insert(0, t);
            self.buf_y.insert(0, y);
            match (time_u.as_mut(), u) {
                (Some(v), _) => v.insert(0, u),
                (None, Some(_)) => {
                    let mut v = vec![None; self.buf_t.len()];
                    v[0] = u;
                    time_u = Some(v);
                }
                (None, None) => {}
            }
        }
        let need = self.min_n(enc.min_samples());
        let o = if self.buf_y.len() >= need {
            let ml = self.settings.ml;
            enc.correct(&mut self.buf_y);
            let (suspect, u) = match time_u {
                None => (self.encoder_outliers(&enc), None),
                Some(u) => {
                    let (s, u) = self.encoder_outliers_with_time_u(&enc, u);
                    (s, Some(u))
                }
            };
            let over = span.encoder_over(rows, own);
            let prior = self.jerk_prior(rows);
            let e = enc.rate_over(
                &self.buf_t,
                &mut self.buf_y,
                self.flavour,
                &ml,
                self.osc,
                RateContext {
                    over: over.as_deref(),
                    prior,
                    time_u: u.as_deref(),
                },
            );
            let st = if e.converged {
                ChannelStatus::Used
            } else if e.iterations == 0 {
                // No fit was started: the readings share too few time stamps (frames that one
                // read of the link delivered together) for even a line.
                ChannelStatus::Rejected(format!(
                    "no fit: its {} reading(s) have fewer distinct time stamps than its line needs",
                    e.n
                ))
            } else {
                not_converged(&e)
            };
            let o = Outcome::of(Channel::Encoder, e, st, &self.bias_var);
            match suspect {
                Some(z) => left_out(o, edge_spike(z)),
                None => o,
            }
        } else {
            let estimated = enc.random_sigma().is_none();
            too_few(Channel::Encoder, self.buf_y.len(), need, estimated)
        };
        self.encoder = Some(enc);
        Some(o)
    }

    /// [`encoder_outliers`](Self::encoder_outliers) for readings with their own time
    /// uncertainties `u` (aligned with `buf_t`; `None`, the channel's `time_jitter_s`): the
    /// screen's one sigma is the random error widened by the largest time uncertainty in the
    /// window, `√(σ² + (ω·max u)²)`, so that no sound reading is refused for its own time
    /// error (the spike test loses power in a window that holds a reading of large `u`; the
    /// ML fit weighs that reading down and the consistency gate remains). Returns the edge
    /// suspect and the whole time uncertainties of the readings kept, aligned with the
    /// screened `buf_t`.
    fn encoder_outliers_with_time_u(
        &mut self,
        enc: &EncoderChannel,
        u: Vec<Option<f64>>,
    ) -> (Option<f64>, Vec<f64>) {
        let jitter = enc.time_jitter_s();
        let u: Vec<f64> = u.into_iter().map(|u| u.unwrap_or(jitter)).collect();
        let Some(mut screen) = self.screens[Channel::Encoder.index()] else {
            return (None, u);
        };
        let n = self.buf_y.len();
        if n >= 2 {
            let span = self.buf_t[n - 1] - self.buf_t[0];
            let w = (self.buf_y[n - 1] - self.buf_y[0]) / span;
            let u_max = u.iter().copied().fold(0.0, f64::max);
            if let (Some(s), true) = (screen.sigma, w.is_finite()) {
                screen.sigma = Some((s * s + enc.time_variance(w, u_max)).sqrt());
            }
        }
        let (t0, y0) = (self.buf_t.clone(), self.buf_y.clone());
        let mut out = Screened::default();
        screen.outliers(&mut self.buf_t, &mut self.buf_y, &mut out);
        self.count(Channel::Encoder, &out);
        if self.buf_t.len() == n {
            return (out.edge_suspect, u);
        }
        // The kept readings are a subsequence of the screened ones: find each in turn.
        let mut kept = Vec::with_capacity(self.buf_t.len());
        let mut j = 0;
        for (&t, &y) in self.buf_t.iter().zip(&self.buf_y) {
            while j < n && !(t0[j].to_bits() == t.to_bits() && y0[j].to_bits() == y.to_bits()) {
                j += 1;
            }
            kept.push(u.get(j).copied().unwrap_or(jitter));
            j += 1;
        }
        (out.edge_suspect, kept)
    }

    /// The joint window model's prior on the encoder cubic's third derivative (device time):
    /// the tangential accelerometer's least-squares slope of `ε` over the window's rows,
    /// `α''' = k·â'/M_osc` with the variance of that slope, `σ²/Σ(t − t̄)²` (its per-run bias
    /// does not enter a slope). `None` without a tangential channel with a fixed sigma, or
    /// with fewer than 4 of its samples.
    fn jerk_prior(&mut self, rows: &[SampleRow]) -> Option<CubicPrior> {
        let (ch, k) = self.tangential?;
        let sigma = ch.sigma?;
        let range = self.screens[Channel::Tangential.index()].map_or(f64::MAX, |s| s.range);
        self.span_t.clear();
        self.span_y.clear();
        for r in rows {
            if let Some(a) = r
                .accel_tangential
                .filter(|a| a.is_finite() && a.abs() <= range)
            {
                self.span_t.push(r.t);
                self.span_y.push(a);
            }
        }
        if self.span_y.len() < 4 {
            return None;
        }
        let (_, m2, slope, _) = ls_trend(&self.span_t, &self.span_y, false);
        let s2 = m2 * self.span_y.len() as f64;
        if s2.is_nan() || s2 <= 0.0 {
            return None;
        }
        let g = k / self.osc;
        Some(CubicPrior {
            third_derivative: g * slope,
            variance: g * g * sigma * sigma / s2,
        })
    }

    /// Refuses stuck runs and spikes among the corrected encoder angles in `buf_t`, `buf_y`,
    /// the random error widened by the time stamps' jitter at the window's rate.
    fn encoder_outliers(&mut self, enc: &EncoderChannel) -> Option<f64> {
        let mut screen = self.screens[Channel::Encoder.index()]?;
        let n = self.buf_y.len();
        if n >= 2 {
            let span = self.buf_t[n - 1] - self.buf_t[0];
            let w = (self.buf_y[n - 1] - self.buf_y[0]) / span;
            if let (Some(s), true) = (screen.sigma, w.is_finite()) {
                screen.sigma = Some(s.hypot(w * enc.time_jitter_s()));
            }
        }
        let mut out = Screened::default();
        screen.outliers(&mut self.buf_t, &mut self.buf_y, &mut out);
        self.count(Channel::Encoder, &out);
        out.edge_suspect
    }

    /// The tangential channel's rate: the previous fused rate plus the change since.
    ///
    /// The change of the window-average rate since the previous window is the integral of ε
    /// against a triangle over both windows (rising over the previous one, falling over this
    /// one, unit height, area W): `∫ â·Λ dt`, with `â` the line through the samples at their
    /// own times (module `tangential`: each sample's weight the integral of its hat function
    /// against `Λ`), its variance the samples' noise through those weights plus what each gap
    /// can hide, from the channel's own runs of samples. A window's average is over its sample
    /// ticks, so its span is [t_start, t_end) shifted back by half a sample period, and so is
    /// `Λ` (each sample stands for the interval around it); without the shift the integral
    /// lags by T0/2, an error ε'·W·T0/2.
    pub(super) fn tangential_rate(
        &mut self,
        rows: &[SampleRow],
        span: &WindowSpan,
    ) -> Option<Outcome> {
        let (ch, k) = self.tangential?;
        let suspect = self.collect(rows, Channel::Tangential, true);
        let mut tan = self.tan.take().unwrap_or_default();
        let o = self.tangential_integral(&mut tan, ch, k, suspect, span);
        self.tan = Some(tan);
        Some(o)
    }

    /// [`Self::tangential_rate`] on the samples in `buf_t`, `buf_y`, with its state `tan`.
    fn tangential_integral(
        &mut self,
        tan: &mut TangentialState,
        ch: SensorChannel,
        k: f64,
        suspect: Option<f64>,
        span: &WindowSpan,
    ) -> Outcome {
        tan.stats.add(&self.buf_t, &self.buf_y);
        self.span_t.clear();
        self.span_y.clear();
        let carried = if span.anchor.is_some() {
            tan.carry.len()
        } else {
            0
        };
        for &(t, y, _) in &tan.carry[..carried] {
            self.span_t.push(t);
            self.span_y.push(y);
        }
        self.span_t.extend_from_slice(&self.buf_t);
        self.span_y.extend_from_slice(&self.buf_y);
        let prev_gaps = tan.prev.take();
        let prev_weight = std::mem::take(&mut self.prev_tangential_weight);
        let span_n = self.span_y.len();
        let need = self.min_n(if ch.sigma.is_none() {
            TANGENTIAL_ESTIMATE_MIN_SAMPLES
        } else {
            1
        });
        let v1 = ch.sample_variance(&self.span_t, &self.span_y, self.flavour);
        let unweighted = |tan: &mut TangentialState, buf_t: &[f64], buf_y: &[f64]| {
            tan.carry.clear();
            tan.carry
                .extend(buf_t.iter().zip(buf_y).map(|(&t, &y)| (t, y, 0.0)));
        };
        let a = match span.anchor {
            // A window without samples of its own is bridged from the previous one's, held
            // (a gap whose cost its statistics give), as the weighted mean did.
            _ if span_n < need || span_n == 0 => {
                unweighted(tan, &self.buf_t, &self.buf_y);
                let estimated = ch.sigma.is_none() && span_n > 0;
                return too_few(Channel::Tangential, span_n, need, estimated);
            }
            None => {
                unweighted(tan, &self.buf_t, &self.buf_y);
                let mut r = result(
                    Channel::Tangential,
                    ChannelStatus::Rejected(
                        "no previous fused rate to re-anchor the integral to".into(),
                    ),
                );
                r.n = span_n;
                return Outcome::rejected(r);
            }
            Some(a) => a,
        };
        let hp = self.half_period;
        let tri = Triangle {
            s0: 2.0 * a.mid - a.t_end,
            s1: span.t_start,
            s2: span.t_end,
        };
        let q = tan.quadrature(&tri, hp, &self.span_t, &self.span_y, v1, carried, prev_gaps);
        let Quadrature {
            area,
            swy,
            sw2,
            hidden,
            cross,
        } = q;
        let cd = k * area;
        let delta = k * (swy - area * ch.bias);
        let v_delta = k * k * (v1 * sw2 + hidden);
        let cov = k * k * cross;
        let mut sens = a.beta;
        sens[BIAS_TANGENTIAL] += cd;
        let e = RateEst {
            omega: a.omega + delta,
            v_noise: a.v_noise + v_delta + 2.0 * prev_weight * cov,
            sens,
            n: span_n,
            iterations: 0,
            converged: v1.is_finite() && hidden.is_finite(),
            gate_scale: 1.0,
        };
        tan.carry.clear();
        tan.carry.extend(
            self.buf_t
                .iter()
                .zip(&self.buf_y)
                .zip(&tan.w[carried..])
                .map(|((&t, &y), &w)| (t, y, w)),
        );
        let st = if let Some(z) = suspect {
            edge_spike(z)
        } else if e.converged {
            let t_own = span.t_start;
            tan.prev = Some(tan.own_gaps(t_own));
            ChannelStatus::Used
        } else {
            ChannelStatus::Rejected(format!(
                "noise variance {v1} or gap variance {hidden} is not usable"
            ))
        };
        Outcome::of(Channel::Tangential, e, st, &self.bias_var)
    }

    /// The centripetal channel's rate: |ω| from ω², the sign from the channels already in
    /// `ests` (else the previous window's).
    pub(super) fn centripetal_rate(
        &mut self,
        rows: &[SampleRow],
        span: &WindowSpan,
        gyro_slope: Option<f64>,
        ests: &[Option<RateEst>; 4],
    ) -> Option<Outcome> {
        let (ch, k) = self.centripetal?;
        let suspect = self.collect(rows, Channel::Centripetal, true);
        let need = self.min_n(if ch.sigma.is_none() {
            SENSOR_ESTIMATE_MIN_SAMPLES
        } else {
            1
        });
        if self.buf_y.len() < need {
            return Some(too_few(
                Channel::Centripetal,
                self.buf_y.len(),
                need,
                ch.sigma.is_none(),
            ));
        }
        let bias_var = self.bias_var;
        let ml = self.settings.ml;
        let mut tf = ch.fit(
            &self.buf_t,
            &self.buf_y,
            self.flavour,
            &ml,
            &mut self.scratch,
        );
        let n = self.buf_y.len();
        let dt = span.t_ref - tf.tbar;
        if span.carries(n) && dt != 0.0 && tf.mean_tau2 > 0.0 {
            // ω² at the rows' mean time, along the fitted slope.
            tf.fit.location += tf.slope * dt;
            tf.fit.variance += tf.fit.variance / tf.mean_tau2 * dt * dt;
            tf.mean_tau2 += dt * dt;
        }
        let f = tf.fit;
        // The mean of ω² over the window exceeds the centre value by the rate's variance
        // within the window, ε²·mean(τ²) under a constant acceleration ε. ε comes from the
        // gyro's slope where there is one, else from the slope of ω² itself, 2·ω·ε (which
        // vanishes near ω = 0 and cannot see a sign change).
        let xm = f.location * k;
        let sx = tf.slope * k;
        let eps2 = match gyro_slope {
            Some(e) => e * e,
            None if xm > 0.0 => sx * sx / (4.0 * xm),
            None => 0.0,
        };
        let x = xm - eps2 * tf.mean_tau2;
        let half = self
            .buf_t
            .first()
            .zip(self.buf_t.last())
            .map_or(0.0, |(a, b)| 0.5 * (b - a));
        // |ω| must stay above the change across half the window, or ω may change sign inside
        // it and √(mean ω²) is not |mean ω|.
        let crosses = x <= eps2 * half * half;
        let sd = (f.variance + bias_var[BIAS_CENTRIPETAL]).sqrt() * k;
        let sign = sign_of(ests, &bias_var, span.anchor);
        let snr = self.settings.centripetal_min_snr;
        let reject = |why: String| {
            Outcome::rejected(ChannelResult {
                n,
                iterations: f.iterations,
                converged: f.converged,
                ..result(Channel::Centripetal, ChannelStatus::Rejected(why))
            })
        };
        let o = if let Some(z) = suspect {
            reject(match edge_spike(z) {
                ChannelStatus::Rejected(why) => why,
                _ => String::new(),
            })
        } else if !f.converged {
            reject(format!(
                "the ML fit did not converge ({} iterations)",
                f.iterations
            ))
        } else if x.partial_cmp(&(snr * sd)) != Some(std::cmp::Ordering::Greater) {
            reject(format!(
                "ω² = {x:.3e} ± {sd:.3e} rad²/s² is not {snr} standard uncertainties above 0: the rate is too low for the centripetal accelerometer"
            ))
        } else if crosses {
            reject(format!(
                "the rate may change sign within the window (|ω| ≈ {:.3e} rad/s, change across half the window ≈ {:.3e} rad/s): √(mean ω²) is not |ω|",
                x.max(0.0).sqrt(),
                eps2.sqrt() * half
            ))
        } else if let Some(sign) = sign {
            let w = x.sqrt();
            // The delta method's |dω/dx| = k/(2ω), at most what the accelerometer's full
            // scale allows: a rate beyond it cannot be measured, so no smaller uncertainty.
            let w_u = self.centripetal_full_scale.map_or(w, |fs| w.min(fs));
            let dw = sign * k / (2.0 * w_u);
            let mut sens = [0.0; 3];
            sens[BIAS_CENTRIPETAL] = dw;
            let e = RateEst {
                omega: sign * w,
                v_noise: f.variance * dw * dw,
                sens,
                n,
                iterations: f.iterations,
                converged: true,
                gate_scale: 1.0,
            };
            Outcome::of(Channel::Centripetal, e, ChannelStatus::Used, &bias_var)
        } else {
            reject(
                "no sign: the centripetal accelerometer gives |ω| only and no other channel or previous window gives the sign".into(),
            )
        };
        Some(o)
    }
}
