//! The bench: the plant and its four sensors, stepped one sample period at a time.

use std::f64::consts::TAU;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use ratebench_core::config::{
    BenchConfig, Checker, EncoderModel, MixtureComponent, SensorModel, Sigma, SystematicTable,
};
use ratebench_core::{Channel, ConfigError, SampleRow};

use crate::SimError;
use crate::config::{EncoderSim, SimConfig};
use crate::plant::{EnergyLedger, Plant};

/// Random streams of one seed: each purpose draws from its own ChaCha8 stream, so adding a
/// channel or a disturbance does not change the other channels' draws.
mod stream {
    pub const BIASES: u64 = 0;
    pub const GYRO: u64 = 1;
    pub const TANGENTIAL: u64 = 2;
    pub const CENTRIPETAL: u64 = 3;
    pub const ENCODER: u64 = 4;
    pub const DISTURBANCE: u64 = 5;
}

fn rng(seed: u64, stream: u64) -> ChaCha8Rng {
    let mut r = ChaCha8Rng::seed_from_u64(seed);
    r.set_stream(stream);
    r
}

fn normal(rng: &mut ChaCha8Rng) -> f64 {
    rng.sample(StandardNormal)
}

/// Rounds `x` to the nearest multiple of `lsb` (no rounding when `lsb` is 0). Where `1/lsb` is a
/// whole number (a decimal LSB such as 1e-7), the count is divided by it, which gives the
/// correctly rounded decimal (`33494/1e7` is `0.0033494`, `33494·1e-7` is not).
fn quantise(x: f64, lsb: f64) -> f64 {
    if lsb > 0.0 {
        let inverse = 1.0 / lsb;
        if inverse.fract() == 0.0 {
            (x * inverse).round() / inverse
        } else {
            (x / lsb).round() * lsb
        }
    } else {
        x
    }
}

/// The per-run draws of one simulation: constant for the run, changing with the seed.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RunDraws {
    /// Gyro bias `b`, gyro unit, uniform on `[-d, d]` (on top of the nominal bias `b0`).
    pub gyro_bias: f64,
    /// Tangential accelerometer bias `b`, g.
    pub tangential_bias: f64,
    /// Centripetal accelerometer bias `b`, g.
    pub centripetal_bias: f64,
}

fn fixed_sigma(file: &str, key: &str, sigma: Option<Sigma>) -> Result<Option<f64>, ConfigError> {
    match sigma {
        Some(Sigma::Fixed(s)) => Ok(Some(s)),
        None => Ok(None),
        Some(Sigma::Estimate) => Err(ConfigError::Invalid {
            file: file.to_string(),
            key: key.to_string(),
            value: "\"estimate\"".into(),
            allowed: "a fixed sigma (a number > 0): the simulation needs the true noise".into(),
        }),
    }
}

/// A gyro or accelerometer: `y = gain·x + b0 + b + n (+ random walk)`, then quantisation.
#[derive(Debug, Clone)]
struct Sensor {
    /// Output per unit of the true input (ω in rad/s, ε in rad/s², or ω² in rad²/s²).
    gain: f64,
    b0: f64,
    bias: f64,
    sigma: f64,
    walk_sigma: f64,
    walk: f64,
    lsb: f64,
    rng: ChaCha8Rng,
}

impl Sensor {
    // Private: every argument is one of the sensor's parameters.
    #[allow(clippy::too_many_arguments)]
    fn new(
        file: &str,
        name: &str,
        m: &SensorModel,
        gain: f64,
        bias: f64,
        walk_sigma: f64,
        lsb: f64,
        rng: ChaCha8Rng,
    ) -> Result<Self, ConfigError> {
        let key = format!("channels.{name}.sigma");
        let sigma = fixed_sigma(file, &key, m.sigma)?.ok_or_else(|| ConfigError::Missing {
            file: file.to_string(),
            key,
            why: "the simulation needs the channel's noise sigma".into(),
        })?;
        Ok(Sensor {
            gain,
            b0: m.bias,
            bias,
            sigma,
            walk_sigma,
            walk: 0.0,
            lsb,
            rng,
        })
    }

    fn measure(&mut self, x: f64, dt: f64) -> f64 {
        self.measure_scaled(x, dt, 1.0)
    }

    /// [`Sensor::measure`] with the white noise's sigma times `scale` (1: the bench's law).
    fn measure_scaled(&mut self, x: f64, dt: f64, scale: f64) -> f64 {
        if self.walk_sigma > 0.0 {
            self.walk += self.walk_sigma * dt.sqrt() * normal(&mut self.rng);
        }
        let n = self.sigma * scale * normal(&mut self.rng);
        quantise(
            self.gain * x + self.b0 + self.bias + n + self.walk,
            self.lsb,
        )
    }
}

/// The encoder: `α̂ = wrap_2π(quantise(α + Δα0(α) + f(α)·ζ))`.
#[derive(Debug, Clone)]
struct Encoder {
    counts_per_turn: Option<u64>,
    mixture: Vec<MixtureComponent>,
    systematic: Option<SystematicTable>,
    sigma_factor: EncoderSim,
    rng: ChaCha8Rng,
    last_count: Option<i64>,
}

impl Encoder {
    fn new(
        file: &str,
        m: &EncoderModel,
        systematic: Option<SystematicTable>,
        sim: &EncoderSim,
        rng: ChaCha8Rng,
    ) -> Result<Self, ConfigError> {
        let sigma = fixed_sigma(file, "channels.encoder.sigma", m.sigma)?;
        let mixture = if m.mixture.is_empty() {
            let sigma = sigma.ok_or_else(|| ConfigError::Missing {
                file: file.to_string(),
                key: "channels.encoder.sigma".into(),
                why: "the simulation needs the encoder's random error (sigma or mixture)".into(),
            })?;
            vec![MixtureComponent {
                weight: 1.0,
                mean: 0.0,
                sigma,
            }]
        } else {
            m.mixture.clone()
        };
        Ok(Encoder {
            counts_per_turn: m.counts_per_turn,
            mixture,
            systematic,
            sigma_factor: sim.clone(),
            rng,
            last_count: None,
        })
    }

    /// A draw of the poly-Gaussian random error (before the angle factor).
    fn random_error(&mut self) -> f64 {
        let u: f64 = self.rng.random();
        let mut acc = 0.0;
        let last = self.mixture.len() - 1;
        let mut pick = &self.mixture[last];
        for c in &self.mixture[..last] {
            acc += c.weight;
            if u < acc {
                pick = c;
                break;
            }
        }
        let (mean, sigma) = (pick.mean, pick.sigma);
        mean + sigma * normal(&mut self.rng)
    }

    /// The reading before quantisation and wrapping: `α + Δα0(α) + f(α)·ζ`.
    fn read(&mut self, alpha: f64) -> f64 {
        let sys = self
            .systematic
            .as_ref()
            .map(|t| t.error_at(alpha))
            .unwrap_or(0.0);
        let zeta = self.sigma_factor.sigma_factor(alpha) * self.random_error();
        alpha + sys + zeta
    }

    /// The reading at the unwrapped angle `alpha`, unwrapped: rounded to a count (times
    /// `2π/counts_per_turn`) when the encoder has counts, else as read.
    fn measure_unwrapped(&mut self, alpha: f64) -> f64 {
        let read = self.read(alpha);
        match self.counts_per_turn {
            Some(cpt) => (read * cpt as f64 / TAU).round() * (TAU / cpt as f64),
            None => read,
        }
    }

    fn measure(&mut self, alpha: f64) -> f64 {
        let read = self.read(alpha);
        match self.counts_per_turn {
            Some(cpt) => {
                let count = (read * cpt as f64 / TAU).round() as i64;
                self.last_count = Some(count);
                count.rem_euclid(cpt as i64) as f64 * (TAU / cpt as f64)
            }
            None => {
                let w = read.rem_euclid(TAU);
                if w >= TAU { 0.0 } else { w }
            }
        }
    }
}

/// The simulated bench. Each [`Simulator::step`] holds a torque command over one sample period,
/// advances the plant, and samples every configured sensor at the new instant.
///
/// Time: sample `n` is taken at device-clock time `t = n/f_s` (`f_s` = `bench.sample_rate_hz`,
/// `T0 = 1/f_s`), which is the row's `t`; the true time is `n·T0/M_osc`
/// (`M_osc` = `bench.oscillator_scale`). The first `step` returns sample 1.
///
/// Measurement equations (the estimator inverts exactly these), with the truth at the sample
/// instant; `b0` is the channel's `bias`, `b` its per-run draw ([`RunDraws`]), `n ~ N(0, σ²)`:
/// - gyro, unit `u`: `y = M_g·ω/u + b0 + b + n + w`, `w` a random walk of
///   `bias_random_walk·√T` per sample (T the true period), then rounded to `quantisation`;
/// - tangential (g): `â = M_τ·K_τ·ε·r/g + b0 + b + n`, then rounded;
/// - centripetal (g): `â = M_c·K_c·ω²·r/g + b0 + b + n`, then rounded;
/// - encoder (rad): `α̂ = wrap_2π(quantise(α + Δα0(α) + f(α)·ζ))`, `Δα0` the systematic table
///   (read − true), `ζ` drawn from the mixture (or `N(0, σ²)` without one), `f` the sigma factor
///   of `[simulation.encoder]`; `quantise` rounds to the nearest of `counts_per_turn` counts.
///
/// `ε` at an instant is the left limit: computed with the command and disturbance held over the
/// period that ends there (0 while the table is stuck).
#[derive(Debug, Clone)]
pub struct Simulator {
    sim: SimConfig,
    sample_rate_hz: f64,
    true_period: f64,
    plant: Plant,
    n: u64,
    draws: RunDraws,
    gyro: Option<Sensor>,
    tangential: Option<Sensor>,
    centripetal: Option<Sensor>,
    encoder: Option<Encoder>,
    disturbance_rng: ChaCha8Rng,
    epsilon: f64,
    last_row: Option<SampleRow>,
    seed: u64,
}

impl Simulator {
    /// Sets up a run: validates `sim` and the channels' use for simulation (a sigma must be a
    /// number), and draws the per-run biases from `seed`.
    pub fn new(bench: &BenchConfig, sim: &SimConfig, seed: u64) -> Result<Self, SimError> {
        let file = bench.file.as_str();
        sim.validate(file)?;
        let mut biases = rng(seed, stream::BIASES);
        let mut draw = |m: Option<&SensorModel>| {
            // Always draw, so a channel's bias does not depend on which others are configured.
            let u: f64 = biases.random();
            m.map(|m| m.bias_range * (2.0 * u - 1.0)).unwrap_or(0.0)
        };
        let ch = &bench.channels;
        let draws = RunDraws {
            gyro_bias: draw(ch.gyro.as_ref()),
            tangential_bias: draw(ch.tangential.as_ref()),
            centripetal_bias: draw(ch.centripetal.as_ref()),
        };
        let gyro = ch
            .gyro
            .as_ref()
            .map(|m| {
                Sensor::new(
                    file,
                    "gyro",
                    m,
                    m.scale / m.unit().to_rad_per_s(),
                    draws.gyro_bias,
                    sim.gyro.bias_random_walk,
                    sim.gyro.quantisation,
                    rng(seed, stream::GYRO),
                )
            })
            .transpose()?;
        // An accelerometer's gain is `M·K·r/g` (its reading in g of ε or ω², as above); its
        // bias does not walk.
        let r_over_g = bench.radius_m / bench.g_m_s2;
        let accel = |name: &str, m: Option<&SensorModel>, bias: f64, lsb: f64, stream: u64| {
            m.map(|m| {
                let gain = m.scale * m.mount_factor() * r_over_g;
                Sensor::new(file, name, m, gain, bias, 0.0, lsb, rng(seed, stream))
            })
            .transpose()
        };
        let tangential = accel(
            "tangential",
            ch.tangential.as_ref(),
            draws.tangential_bias,
            sim.tangential.quantisation,
            stream::TANGENTIAL,
        )?;
        let centripetal = accel(
            "centripetal",
            ch.centripetal.as_ref(),
            draws.centripetal_bias,
            sim.centripetal.quantisation,
            stream::CENTRIPETAL,
        )?;
        let encoder = ch
            .encoder
            .as_ref()
            .map(|m| {
                Encoder::new(
                    file,
                    m,
                    bench.encoder_systematic.clone(),
                    &sim.encoder,
                    rng(seed, stream::ENCODER),
                )
            })
            .transpose()?;
        Checker::new(file, "bench").positive("sample_rate_hz", bench.sample_rate_hz)?;
        let plant = Plant::new(
            sim.plant.clone(),
            sim.disturbance.clone(),
            sim.motor.clone(),
            sim.initial_angle_rad,
        );
        Ok(Simulator {
            sim: sim.clone(),
            sample_rate_hz: bench.sample_rate_hz,
            true_period: 1.0 / bench.sample_rate_hz / bench.oscillator_scale,
            plant,
            n: 0,
            draws,
            gyro,
            tangential,
            centripetal,
            encoder,
            disturbance_rng: rng(seed, stream::DISTURBANCE),
            epsilon: 0.0,
            last_row: None,
            seed,
        })
    }

    /// Sets up a run from the bench config's own `[simulation]` section.
    pub fn from_bench(bench: &BenchConfig, seed: u64) -> Result<Self, SimError> {
        let sim = SimConfig::from_section(&bench.file, bench.simulation.as_ref())?;
        Simulator::new(bench, &sim, seed)
    }

    /// Holds `torque_command_nm` (clamped to the motor's limit; NaN counts as 0) over one sample
    /// period, advances, and returns the sample at the new instant: every configured channel and
    /// `omega_true`.
    pub fn step(&mut self, torque_command_nm: f64) -> SampleRow {
        let noise = if self.sim.disturbance.noise_nm > 0.0 {
            self.sim.disturbance.noise_nm * normal(&mut self.disturbance_rng)
        } else {
            0.0
        };
        self.plant.advance(
            self.true_period,
            self.sim.substeps,
            torque_command_nm,
            noise,
        );
        self.n += 1;
        self.epsilon = self.plant.acceleration(torque_command_nm, noise);
        let (omega, theta, eps, dt) = (
            self.plant.omega(),
            self.plant.theta(),
            self.epsilon,
            self.true_period,
        );
        let row = SampleRow {
            t: self.n as f64 / self.sample_rate_hz,
            gyro: self.gyro.as_mut().map(|s| s.measure(omega, dt)),
            accel_tangential: self.tangential.as_mut().map(|s| s.measure(eps, dt)),
            accel_centripetal: self
                .centripetal
                .as_mut()
                .map(|s| s.measure(omega * omega, dt)),
            encoder: self.encoder.as_mut().map(|e| e.measure(theta)),
            omega_true: Some(omega),
            encoder_time_u: None,
        };
        self.last_row = Some(row);
        row
    }

    /// The bench's sensors with this run's biases and error laws, to be sampled at true states
    /// of the caller's choosing (a virtual device sampling at its own instants, see
    /// [`SensorBank`]). Their noise comes from random streams of their own, derived from the
    /// run's seed and `stream` (one per device): the bank's draws neither change nor repeat the
    /// simulator's, and the same seed and stream give the same draws. The gyro's random walk
    /// starts from its value now.
    pub fn sensors(&self, stream: u64) -> SensorBank {
        let fork = |channel: u64| rng(self.seed, (stream + 1) << 8 | channel);
        let sensor = |s: &Option<Sensor>, channel: u64| {
            s.as_ref().map(|s| Sensor {
                rng: fork(channel),
                ..s.clone()
            })
        };
        SensorBank {
            gyro: sensor(&self.gyro, stream::GYRO),
            tangential: sensor(&self.tangential, stream::TANGENTIAL),
            centripetal: sensor(&self.centripetal, stream::CENTRIPETAL),
            encoder: self.encoder.as_ref().map(|e| Encoder {
                rng: fork(stream::ENCODER),
                last_count: None,
                ..e.clone()
            }),
        }
    }

    /// The sample returned by the last [`Simulator::step`] (`None` before the first).
    pub fn last_sample(&self) -> Option<&SampleRow> {
        self.last_row.as_ref()
    }

    /// The last value of one channel (`None` before the first step or if not configured), for a
    /// virtual device that carries one sensor.
    pub fn channel(&self, channel: Channel) -> Option<f64> {
        self.last_row.and_then(|r| r.get(channel))
    }

    /// Whether `channel` is simulated (configured in the bench config).
    pub fn has(&self, channel: Channel) -> bool {
        match channel {
            Channel::Gyro => self.gyro.is_some(),
            Channel::Tangential => self.tangential.is_some(),
            Channel::Centripetal => self.centripetal.is_some(),
            Channel::Encoder => self.encoder.is_some(),
        }
    }

    /// The encoder's last reading as an unwrapped count (multi-turn; take it modulo
    /// `counts_per_turn` for a single-turn position), when `counts_per_turn` is configured.
    pub fn encoder_count(&self) -> Option<i64> {
        self.encoder.as_ref().and_then(|e| e.last_count)
    }

    /// Index of the last sample (0 before the first step).
    pub fn sample_index(&self) -> u64 {
        self.n
    }

    /// Device-clock time of the last sample, `n/f_s`, s.
    pub fn device_time(&self) -> f64 {
        self.n as f64 / self.sample_rate_hz
    }

    /// True time, s.
    pub fn true_time(&self) -> f64 {
        self.plant.time()
    }

    /// The true sample period `T0/M_osc`, s.
    pub fn true_period(&self) -> f64 {
        self.true_period
    }

    /// The nominal (device-clock) sample period `T0`, s.
    pub fn nominal_period(&self) -> f64 {
        1.0 / self.sample_rate_hz
    }

    /// True unwrapped angle θ, rad (what an encoder of infinite resolution would count).
    pub fn theta(&self) -> f64 {
        self.plant.theta()
    }

    /// True rate ω, rad/s.
    pub fn omega(&self) -> f64 {
        self.plant.omega()
    }

    /// True angular acceleration ε at the last sample instant (left limit), rad/s².
    pub fn epsilon(&self) -> f64 {
        self.epsilon
    }

    /// The motor's actual torque, N·m.
    pub fn motor_torque(&self) -> f64 {
        self.plant.motor_torque()
    }

    /// Whether stiction holds the table.
    pub fn is_stuck(&self) -> bool {
        self.plant.is_stuck()
    }

    /// The per-run draws (the biases).
    pub fn draws(&self) -> RunDraws {
        self.draws
    }

    /// The gyro's bias random-walk part at the last sample, gyro unit (0 without a gyro).
    pub fn gyro_walk(&self) -> f64 {
        self.gyro.as_ref().map(|g| g.walk).unwrap_or(0.0)
    }

    /// The energy ledger since the start.
    pub fn ledger(&self) -> EnergyLedger {
        self.plant.ledger()
    }

    /// Kinetic energy, J.
    pub fn kinetic_energy(&self) -> f64 {
        self.plant.kinetic_energy()
    }

    /// The `[simulation]` settings in force.
    pub fn config(&self) -> &SimConfig {
        &self.sim
    }
}

/// The bench's four sensors, with a run's biases and error laws (the measurement equations of
/// [`Simulator`]), sampled at any true state: what a virtual device uses to take its sample at
/// its own instant (a KVH frame's time stamp, the SYNC a CANopen node answers) instead of the
/// simulator's latest step. Every call draws new noise (no reading repeats); the quantisation,
/// the systematic table and the bias random walk are the simulator's. Made by
/// [`Simulator::sensors`].
#[derive(Debug, Clone)]
pub struct SensorBank {
    gyro: Option<Sensor>,
    tangential: Option<Sensor>,
    centripetal: Option<Sensor>,
    encoder: Option<Encoder>,
}

impl SensorBank {
    /// The gyro (bench's gyro unit) at true rate `omega` (rad/s); `dt` (s) is the time since
    /// its previous sample (the random walk's step), `scale` multiplies the white noise's sigma
    /// (1: the bench's law at its sample rate). `None` without a gyro.
    pub fn gyro(&mut self, omega: f64, dt: f64, scale: f64) -> Option<f64> {
        self.gyro
            .as_mut()
            .map(|s| s.measure_scaled(omega, dt, scale))
    }

    /// The tangential accelerometer (g) at true acceleration `epsilon` (rad/s²), its noise's
    /// sigma times `scale`. `None` without one.
    pub fn tangential(&mut self, epsilon: f64, scale: f64) -> Option<f64> {
        self.tangential
            .as_mut()
            .map(|s| s.measure_scaled(epsilon, 0.0, scale))
    }

    /// The centripetal accelerometer (g) at true rate `omega` (rad/s), its noise's sigma times
    /// `scale`. `None` without one.
    pub fn centripetal(&mut self, omega: f64, scale: f64) -> Option<f64> {
        self.centripetal
            .as_mut()
            .map(|s| s.measure_scaled(omega * omega, 0.0, scale))
    }

    /// The encoder at the true unwrapped angle `theta` (rad): its reading unwrapped over turns
    /// (a whole number of counts times `2π/counts_per_turn` when it has counts). `None` without
    /// one.
    pub fn encoder_unwrapped(&mut self, theta: f64) -> Option<f64> {
        self.encoder.as_mut().map(|e| e.measure_unwrapped(theta))
    }

    /// Whether `channel` is simulated.
    pub fn has(&self, channel: Channel) -> bool {
        match channel {
            Channel::Gyro => self.gyro.is_some(),
            Channel::Tangential => self.tangential.is_some(),
            Channel::Centripetal => self.centripetal.is_some(),
            Channel::Encoder => self.encoder.is_some(),
        }
    }
}
