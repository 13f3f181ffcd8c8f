//! The joint weighted least-squares problem of the calibration: its observations, start
//! values and the Gauss-Newton refinement (eq. 38–41).

use nalgebra::{DMatrix, DVector};
use ratebench_core::config::Checker;
use ratebench_core::{BenchConfig, Channel, SampleRow};

use super::turns::DetectedTurn;
use super::{CalibrationSettings, input, mean_var};
use crate::EstimatorError;

/// One observation of the joint least-squares problem.
#[derive(Debug, Clone, Copy)]
pub(super) enum Obs {
    /// Encoder rate of turn `i`.
    EncoderRate { turn: usize },
    /// Still mean of channel slot `k` (its bias).
    Still { k: usize },
    /// Mean output of channel slot `k` during turn `i` (gyro, centripetal, tangential).
    TurnMean { k: usize, turn: usize },
    /// Tangential integral from the middle of turn `i` to the middle of `i + 1`, over `span` s.
    Integral { k: usize, turn: usize, span: f64 },
}

/// A sensor channel being calibrated: its slot in the parameter vector and its input's gain.
#[derive(Debug, Clone, Copy)]
pub(super) struct Sensor {
    pub(super) channel: Channel,
    /// Gyro: 1/u; accelerometers: K·r/g.
    pub(super) gain: f64,
}

impl Sensor {
    /// The channel's true input at rate `w` (before the scale factor), and its derivative.
    pub(super) fn input(&self, w: f64) -> (f64, f64) {
        match self.channel {
            Channel::Gyro => (self.gain * w, self.gain),
            Channel::Centripetal => (self.gain * w * w, 2.0 * self.gain * w),
            _ => (0.0, 0.0),
        }
    }
}

/// Still means, variances and counts per sensor: `(mean, var, n)`.
pub(super) type StillStats = Vec<(f64, f64, usize)>;

/// One observation with its value and variance.
pub(super) type Observation = (Obs, f64, f64);

/// The parameter vector's layout: `ω_0..ω_{m-1}`, then `(M_k, b_k)` per sensor.
#[derive(Debug, Clone, Copy)]
pub(super) struct Layout {
    /// Turns.
    pub(super) m: usize,
    /// Sensors.
    pub(super) sensors: usize,
}

impl Layout {
    pub(super) fn len(self) -> usize {
        self.m + 2 * self.sensors
    }
    /// Index of sensor `k`'s scale factor.
    pub(super) fn mi(self, k: usize) -> usize {
        self.m + 2 * k
    }
    /// Index of sensor `k`'s bias.
    pub(super) fn bi(self, k: usize) -> usize {
        self.m + 2 * k + 1
    }
}

/// Checks the caller's settings (the command line's flags, not the config file's keys).
pub(super) fn check_settings(settings: &CalibrationSettings) -> Result<(), EstimatorError> {
    let c = Checker::new("calibration settings", "");
    c.positive("tolerance", settings.tolerance)?;
    c.positive("min_rate_rad_s", settings.min_rate_rad_s)?;
    c.positive("rate_tolerance", settings.rate_tolerance)?;
    if let Some(b) = settings.block_s {
        c.positive("block_s", b)?;
    }
    Ok(())
}

/// The configured gyro and accelerometers, with their input gains.
pub(super) fn sensors_of(
    config: &BenchConfig,
    config_file: &str,
) -> Result<Vec<Sensor>, EstimatorError> {
    let mut sensors = Vec::new();
    for ch in [Channel::Gyro, Channel::Tangential, Channel::Centripetal] {
        if let Some(m) = config.channels.sensor(ch) {
            let gain = match ch {
                Channel::Gyro => 1.0 / m.unit().to_rad_per_s(),
                _ => m.mount_factor() * config.radius_m / config.g_m_s2,
            };
            sensors.push(Sensor { channel: ch, gain });
        }
    }
    if sensors.is_empty() {
        return Err(input(format!(
            "{config_file}: no gyro or accelerometer configured: nothing to calibrate"
        )));
    }
    Ok(sensors)
}

/// Stage 1, step 1: each sensor's still mean and variance.
pub(super) fn still_statistics(
    still: &[SampleRow],
    sensors: &[Sensor],
    still_file: &str,
) -> Result<StillStats, EstimatorError> {
    if still.len() < 2 {
        return Err(input(format!(
            "{still_file}: {} rows: the still recording needs at least 2",
            still.len()
        )));
    }
    let mut still_stats = Vec::new();
    for s in sensors {
        let v: Vec<f64> = still.iter().filter_map(|r| r.get(s.channel)).collect();
        if v.len() < 2 {
            return Err(input(format!(
                "{still_file}: {} samples of `{}`: the still recording needs at least 2 of every \
                 configured sensor",
                v.len(),
                s.channel.sample_column()
            )));
        }
        let (mean, var) = mean_var(&v);
        still_stats.push((mean, var, v.len()));
    }
    Ok(still_stats)
}

/// The largest `χ²/dof` of a still channel's spread about its mean, against its noise model,
/// that is taken for noise: the model's σ may be off by some tens of per cent (the encoder's
/// random error varies over the turn), but a platform that moves spreads the angle by many
/// orders more.
pub(super) const STILL_CHI2_LIMIT: f64 = 4.0;

/// Refuses a still recording that moves: for the encoder (corrected and unwrapped) and every
/// sensor with a fixed sigma, the spread about the mean as `χ²/dof = Σ(y − ȳ)²/σ²/(n − 1)`
/// must be within [`STILL_CHI2_LIMIT`] and within 5 standard deviations of the ratio's
/// (`√(2/(n − 1))`) of 1.
pub(super) fn check_still(
    config: &BenchConfig,
    still: &[SampleRow],
    enc_var: Option<f64>,
    still_file: &str,
) -> Result<(), EstimatorError> {
    let mut checks: Vec<(Channel, Vec<f64>, f64)> = Vec::new();
    if let Some(var) = enc_var {
        let table = config.encoder_systematic.as_ref();
        let mut angles: Vec<f64> = Vec::new();
        for raw in still.iter().filter_map(|r| r.encoder) {
            let a = match table {
                Some(t) => raw - t.error_at(raw - t.error_at(raw)),
                None => raw,
            };
            let u = match angles.last() {
                Some(&p) => {
                    p + (a - p) - std::f64::consts::TAU * ((a - p) / std::f64::consts::TAU).round()
                }
                None => a,
            };
            angles.push(u);
        }
        checks.push((Channel::Encoder, angles, var));
    }
    for ch in [Channel::Gyro, Channel::Tangential, Channel::Centripetal] {
        if let Some(ratebench_core::config::Sigma::Fixed(s)) =
            config.channels.sensor(ch).and_then(|m| m.sigma)
        {
            let v: Vec<f64> = still.iter().filter_map(|r| r.get(ch)).collect();
            checks.push((ch, v, s * s));
        }
    }
    for (ch, v, var) in checks {
        if v.len() < 3 {
            continue;
        }
        let (_, s2) = mean_var(&v);
        let dof = (v.len() - 1) as f64;
        let ratio = s2 / var;
        let limit = STILL_CHI2_LIMIT.max(1.0 + 5.0 * (2.0 / dof).sqrt());
        if ratio.is_nan() || ratio > limit {
            let ratio = if ratio < 1e4 {
                format!("{ratio:.4}")
            } else {
                format!("{ratio:.4e}")
            };
            return Err(input(format!(
                "{still_file}: the platform moves in the still recording: `{}` spreads about \
                 its mean by χ²/dof = {ratio:.4} against its noise model (σ = {:.3e}, {} \
                 samples), where about 1 (at most {limit:.2}) was expected",
                ch.sample_column(),
                var.sqrt(),
                v.len()
            )));
        }
    }
    Ok(())
}

/// The tangential integrals between the middles of consecutive turns, of sensor slot `k`.
pub(super) fn tangential_integrals(
    config: &BenchConfig,
    turns: &[DetectedTurn],
    turns_rows: &[SampleRow],
    k: usize,
    still_var: f64,
    obs: &mut Vec<Observation>,
) {
    for i in 0..turns.len().saturating_sub(1) {
        let a = (turns[i].row_a + turns[i].row_b) / 2;
        let b = (turns[i + 1].row_a + turns[i + 1].row_b) / 2;
        let mut sum = 0.0;
        let mut sum_dt2 = 0.0;
        let mut complete = true;
        for j in a..b {
            let dt = (turns_rows[j + 1].t - turns_rows[j].t) / config.oscillator_scale;
            match turns_rows[j].accel_tangential {
                Some(v) => {
                    sum += v * dt;
                    sum_dt2 += dt * dt;
                }
                None => complete = false,
            }
        }
        if complete && b > a {
            let span = (turns_rows[b].t - turns_rows[a].t) / config.oscillator_scale;
            let var = (still_var * sum_dt2).max(f64::MIN_POSITIVE);
            obs.push((Obs::Integral { k, turn: i, span }, sum, var));
        }
    }
}

/// Every observation of the joint problem: the encoder's turn rates, the still means, the
/// turn means and the tangential integrals.
pub(super) fn observations(
    config: &BenchConfig,
    sensors: &[Sensor],
    still_stats: &StillStats,
    turns: &[DetectedTurn],
    turns_rows: &[SampleRow],
    enc: (&[f64], &[f64]),
) -> Vec<Observation> {
    let (enc_rates, enc_rate_var) = enc;
    let mut obs: Vec<Observation> = Vec::new();
    for i in 0..turns.len() {
        obs.push((Obs::EncoderRate { turn: i }, enc_rates[i], enc_rate_var[i]));
    }
    for (k, s) in sensors.iter().enumerate() {
        let (mean, var, n) = still_stats[k];
        obs.push((
            Obs::Still { k },
            mean,
            (var / n as f64).max(f64::MIN_POSITIVE),
        ));
        for (i, t) in turns.iter().enumerate() {
            let v: Vec<f64> = turns_rows[t.row_a..=t.row_b]
                .iter()
                .filter_map(|r| r.get(s.channel))
                .collect();
            if v.len() >= 2 {
                let (mean, var) = mean_var(&v);
                obs.push((
                    Obs::TurnMean { k, turn: i },
                    mean,
                    (var / v.len() as f64).max(f64::MIN_POSITIVE),
                ));
            }
        }
        if s.channel == Channel::Tangential {
            tangential_integrals(config, turns, turns_rows, k, still_stats[k].1, &mut obs);
        }
    }
    obs
}

/// Step 3: the start values, the encoder's turn rates and, for each scale, the paper's
/// weighted least squares from the still bias.
pub(super) fn start_values(
    layout: Layout,
    sensors: &[Sensor],
    still_stats: &StillStats,
    obs: &[Observation],
    enc_rates: &[f64],
    turns_file: &str,
) -> Result<DVector<f64>, EstimatorError> {
    let mut theta = DVector::<f64>::zeros(layout.len());
    for i in 0..layout.m {
        theta[i] = enc_rates[i];
    }
    for (k, s) in sensors.iter().enumerate() {
        let b0 = still_stats[k].0;
        theta[layout.bi(k)] = b0;
        let (mut num, mut den) = (0.0, 0.0);
        for &(o, y, var) in obs {
            let (x, yy) = match o {
                Obs::TurnMean { k: kk, turn } if kk == k && s.channel != Channel::Tangential => {
                    (s.input(enc_rates[turn]).0, y - b0)
                }
                Obs::Integral { k: kk, turn, span } if kk == k => (
                    s.gain * (enc_rates[turn + 1] - enc_rates[turn]),
                    y - b0 * span,
                ),
                _ => continue,
            };
            num += x * yy / var;
            den += x * x / var;
        }
        if !(den > 0.0 && num.is_finite()) {
            return Err(input(format!(
                "{turns_file}: cannot calibrate the {} scale factor: {}",
                s.channel,
                if s.channel == Channel::Tangential {
                    "no change of rate between two detected turns"
                } else {
                    "no turn at a non-zero rate"
                }
            )));
        }
        theta[layout.mi(k)] = num / den;
    }
    Ok(theta)
}

/// Observation `o`'s predicted value at `theta`, and its non-zero partial derivatives.
pub(super) fn predict(
    layout: Layout,
    sensors: &[Sensor],
    theta: &DVector<f64>,
    o: Obs,
) -> (f64, Vec<(usize, f64)>) {
    let (mi, bi) = (|k| layout.mi(k), |k| layout.bi(k));
    match o {
        Obs::EncoderRate { turn } => (theta[turn], vec![(turn, 1.0)]),
        Obs::Still { k } => (theta[bi(k)], vec![(bi(k), 1.0)]),
        Obs::TurnMean { k, turn } => {
            let s = sensors[k];
            let (x, dx) = s.input(theta[turn]);
            let mk = theta[mi(k)];
            (
                mk * x + theta[bi(k)],
                vec![(turn, mk * dx), (mi(k), x), (bi(k), 1.0)],
            )
        }
        Obs::Integral { k, turn, span } => {
            let s = sensors[k];
            let dw = theta[turn + 1] - theta[turn];
            let mk = theta[mi(k)];
            (
                mk * s.gain * dw + theta[bi(k)] * span,
                vec![
                    (turn + 1, mk * s.gain),
                    (turn, -mk * s.gain),
                    (mi(k), s.gain * dw),
                    (bi(k), span),
                ],
            )
        }
    }
}

/// The refined solution: parameters, their covariance, χ² and the iterations done.
pub(super) struct Refined {
    pub(super) theta: DVector<f64>,
    pub(super) cov: DMatrix<f64>,
    pub(super) chi2: f64,
    pub(super) iterations: u32,
}

/// Refinement (eq. 38–41): Gauss-Newton on the joint weighted least squares from `theta`.
pub(super) fn refine(
    layout: Layout,
    sensors: &[Sensor],
    obs: &[Observation],
    mut theta: DVector<f64>,
    settings: &CalibrationSettings,
    turns_file: &str,
) -> Result<Refined, EstimatorError> {
    let np = layout.len();
    let mut iterations = 0;
    let mut cov;
    let mut chi2;
    loop {
        let mut nmat = DMatrix::<f64>::zeros(np, np);
        let mut rhs = DVector::<f64>::zeros(np);
        chi2 = 0.0;
        for &(o, y, var) in obs {
            let (f, jac) = predict(layout, sensors, &theta, o);
            let r = y - f;
            chi2 += r * r / var;
            for &(a, ja) in &jac {
                rhs[a] += ja * r / var;
                for &(b, jb) in &jac {
                    nmat[(a, b)] += ja * jb / var;
                }
            }
        }
        // Scale the normal equations to unit diagonal before factoring: the parameters differ
        // by many orders of magnitude.
        let d: Vec<f64> = (0..np)
            .map(|i| {
                let v = nmat[(i, i)];
                if v > 0.0 { 1.0 / v.sqrt() } else { 1.0 }
            })
            .collect();
        let scaled = DMatrix::from_fn(np, np, |i, j| nmat[(i, j)] * d[i] * d[j]);
        let chol = scaled.cholesky().ok_or_else(|| {
            input(format!(
                "{turns_file}: the calibration problem is singular: the turns do not determine \
                 every scale factor and bias"
            ))
        })?;
        let inv = chol.inverse();
        cov = DMatrix::from_fn(np, np, |i, j| inv[(i, j)] * d[i] * d[j]);
        let step = &cov * &rhs;
        if iterations >= settings.max_iterations {
            return Err(input(format!(
                "{turns_file}: the refinement did not converge to {} in {} iterations",
                settings.tolerance, settings.max_iterations
            )));
        }
        iterations += 1;
        theta += &step;
        let mut worst: f64 = 0.0;
        for i in 0..layout.m {
            worst = worst.max((step[i] / theta[i]).abs());
        }
        for k in 0..layout.sensors {
            worst = worst.max((step[layout.mi(k)] / theta[layout.mi(k)]).abs());
        }
        if worst.is_nan() {
            return Err(input(format!(
                "{turns_file}: the refinement diverged (not a number)"
            )));
        }
        if worst < settings.tolerance {
            break;
        }
    }
    Ok(Refined {
        theta,
        cov,
        chi2,
        iterations,
    })
}
