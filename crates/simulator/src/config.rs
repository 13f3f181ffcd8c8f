//! The `[simulation]` section of the bench config: what the simulation needs beyond the channel
//! models of `[channels]` (which are the sensors' truth).
//!
//! Every key, its unit and its default (all keys are optional; an absent section is all defaults):
//!
//! ```toml
//! [simulation]
//! substeps = 10                     # RK4 sub-steps per sample period (>= 1)
//! initial_angle_rad = 0.0           # platform angle at t = 0, rad (the table starts at rest)
//!
//! [simulation.plant]
//! inertia_kg_m2 = 0.5               # J, kg·m² (> 0)
//! viscous_nm_s_per_rad = 0.0        # viscous friction coefficient, N·m·s/rad (>= 0)
//! coulomb_nm = 0.0                  # Coulomb (sliding) friction, N·m (>= 0)
//! stiction_nm = 0.0                 # breakaway torque, N·m (>= coulomb_nm; 0 means = coulomb_nm)
//! stiction_band_rad_s = 0.0         # |ω| below which a decelerating table sticks, rad/s (>= 0)
//! # torque ripple and cogging: τ_ripple(θ) = Σ amplitude_nm·sin(harmonic·θ + phase_rad)
//! ripple = [ { amplitude_nm = 0.003, harmonic = 32, phase_rad = 0.0 } ]
//!
//! [simulation.disturbance]          # τ_disturbance(t), added to the motor torque
//! constant_nm = 0.0                 # N·m
//! noise_nm = 0.0                    # white torque noise sigma, N·m, held over each sample period
//! # Σ amplitude_nm·sin(2π·frequency_hz·t + phase_rad), t the true time in s
//! sinusoids = [ { amplitude_nm = 0.001, frequency_hz = 50.0, phase_rad = 0.0 } ]
//!
//! [simulation.motor]
//! torque_limit_nm = 10.0            # |τ_motor| limit, N·m (> 0); the command is clamped to it
//! bandwidth_hz = 300.0              # first-order lag of the torque, Hz (> 0; absent = ideal)
//!
//! [simulation.gyro]
//! bias_random_walk = 0.0            # bias random walk, gyro unit/√s (>= 0)
//! quantisation = 0.0                # output LSB, gyro unit (>= 0; 0 = none)
//!
//! [simulation.tangential]           # and [simulation.centripetal]
//! quantisation = 0.0                # output LSB, g (>= 0; 0 = none)
//!
//! [simulation.encoder]
//! # the random error's sigma is scaled by f(α) = 1 + Σ amplitude·cos(harmonic·α + phase_rad)
//! # (Σ|amplitude| < 1, so f > 0); α the true angle
//! sigma_harmonics = [ { amplitude = 0.3, harmonic = 4, phase_rad = 0.0 } ]
//!
//! [simulation.controller]           # the built-in rate loop of `ratebench simulate` only
//! kp_nm_s_per_rad = 60.0            # proportional gain on the rate error, N·m per rad/s (>= 0)
//! ki_nm_per_rad = 1500.0            # integral gain on the angle error, N·m per rad (>= 0)
//! feedforward = true                # add J·(setpoint acceleration) to the command
//! ```

use ratebench_core::ConfigError;
use ratebench_core::config::Checker;
use serde::Deserialize;

/// The whole `[simulation]` section.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimConfig {
    /// RK4 sub-steps per sample period.
    pub substeps: u32,
    /// Platform angle at `t = 0`, rad.
    pub initial_angle_rad: f64,
    /// The mechanics.
    pub plant: PlantConfig,
    /// External torque.
    pub disturbance: DisturbanceConfig,
    /// The torque motor.
    pub motor: MotorConfig,
    /// Gyro settings beyond its channel model.
    pub gyro: GyroSim,
    /// Tangential accelerometer settings beyond its channel model.
    pub tangential: AccelSim,
    /// Centripetal accelerometer settings beyond its channel model.
    pub centripetal: AccelSim,
    /// Encoder settings beyond its channel model.
    pub encoder: EncoderSim,
    /// Gains of the built-in rate loop used by [`crate::run_profile`].
    pub controller: ControllerConfig,
}

impl Default for SimConfig {
    fn default() -> Self {
        SimConfig {
            substeps: 10,
            initial_angle_rad: 0.0,
            plant: PlantConfig::default(),
            disturbance: DisturbanceConfig::default(),
            motor: MotorConfig::default(),
            gyro: GyroSim::default(),
            tangential: AccelSim::default(),
            centripetal: AccelSim::default(),
            encoder: EncoderSim::default(),
            controller: ControllerConfig::default(),
        }
    }
}

/// One harmonic of the angle in a torque: `amplitude_nm·sin(harmonic·θ + phase_rad)`.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TorqueHarmonic {
    /// Amplitude, N·m.
    pub amplitude_nm: f64,
    /// Harmonic number (cycles per turn, >= 1).
    pub harmonic: u32,
    /// Phase, rad.
    #[serde(default)]
    pub phase_rad: f64,
}

/// `[simulation.plant]`: the rigid platform and its friction.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PlantConfig {
    /// `J`, kg·m².
    pub inertia_kg_m2: f64,
    /// Viscous friction coefficient, N·m·s/rad.
    pub viscous_nm_s_per_rad: f64,
    /// Coulomb friction, N·m.
    pub coulomb_nm: f64,
    /// Breakaway (static friction) torque, N·m; 0 means equal to `coulomb_nm`.
    pub stiction_nm: f64,
    /// Rate band where a decelerating table sticks (Karnopp), rad/s.
    pub stiction_band_rad_s: f64,
    /// Torque ripple and cogging harmonics of the angle.
    pub ripple: Vec<TorqueHarmonic>,
}

impl Default for PlantConfig {
    fn default() -> Self {
        PlantConfig {
            inertia_kg_m2: 0.5,
            viscous_nm_s_per_rad: 0.0,
            coulomb_nm: 0.0,
            stiction_nm: 0.0,
            stiction_band_rad_s: 0.0,
            ripple: Vec::new(),
        }
    }
}

impl PlantConfig {
    /// The breakaway torque in force (`stiction_nm`, or `coulomb_nm` when that is 0).
    pub fn breakaway_nm(&self) -> f64 {
        self.stiction_nm.max(self.coulomb_nm)
    }
}

/// One sinusoid of time in the disturbance torque.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TimeSinusoid {
    /// Amplitude, N·m.
    pub amplitude_nm: f64,
    /// Frequency, Hz (> 0).
    pub frequency_hz: f64,
    /// Phase, rad.
    #[serde(default)]
    pub phase_rad: f64,
}

/// `[simulation.disturbance]`: external torque on the platform.
#[derive(Debug, Clone, PartialEq, Default, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DisturbanceConfig {
    /// Constant torque, N·m.
    pub constant_nm: f64,
    /// White torque noise sigma, N·m, one draw held over each sample period.
    pub noise_nm: f64,
    /// Sinusoids of the true time.
    pub sinusoids: Vec<TimeSinusoid>,
}

/// `[simulation.motor]`: the torque motor and its drive.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MotorConfig {
    /// Torque limit, N·m: the command is clamped to ±this.
    pub torque_limit_nm: f64,
    /// First-order bandwidth of the torque loop, Hz; `None`: the torque follows at once.
    pub bandwidth_hz: Option<f64>,
}

impl Default for MotorConfig {
    fn default() -> Self {
        MotorConfig {
            torque_limit_nm: 10.0,
            bandwidth_hz: None,
        }
    }
}

/// `[simulation.gyro]`.
#[derive(Debug, Clone, PartialEq, Default, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GyroSim {
    /// Bias random walk, gyro unit/√s.
    pub bias_random_walk: f64,
    /// Output LSB, gyro unit (0: none).
    pub quantisation: f64,
}

/// `[simulation.tangential]` and `[simulation.centripetal]`.
#[derive(Debug, Clone, PartialEq, Default, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AccelSim {
    /// Output LSB, g (0: none).
    pub quantisation: f64,
}

/// One harmonic of the encoder's sigma factor: `amplitude·cos(harmonic·α + phase_rad)`.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SigmaHarmonic {
    /// Relative amplitude (dimensionless).
    pub amplitude: f64,
    /// Harmonic number (>= 1).
    pub harmonic: u32,
    /// Phase, rad.
    #[serde(default)]
    pub phase_rad: f64,
}

/// `[simulation.encoder]`.
#[derive(Debug, Clone, PartialEq, Default, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EncoderSim {
    /// Harmonics of the angle that scale the random error's sigma.
    pub sigma_harmonics: Vec<SigmaHarmonic>,
}

impl EncoderSim {
    /// The sigma factor `f(α) = 1 + Σ a_k·cos(n_k·α + φ_k)` at the true angle `alpha` (rad).
    pub fn sigma_factor(&self, alpha: f64) -> f64 {
        1.0 + self
            .sigma_harmonics
            .iter()
            .map(|h| h.amplitude * (f64::from(h.harmonic) * alpha + h.phase_rad).cos())
            .sum::<f64>()
    }
}

/// `[simulation.controller]`: the built-in rate loop of [`crate::run_profile`], acting on the
/// TRUE state. The bench's real controller lives in the service.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ControllerConfig {
    /// Proportional gain on the rate error, N·m per rad/s.
    pub kp_nm_s_per_rad: f64,
    /// Integral gain on the angle error (the integral of the rate error), N·m per rad.
    pub ki_nm_per_rad: f64,
    /// Add `J·a_setpoint` to the command.
    pub feedforward: bool,
}

impl Default for ControllerConfig {
    fn default() -> Self {
        ControllerConfig {
            kp_nm_s_per_rad: 60.0,
            ki_nm_per_rad: 1500.0,
            feedforward: true,
        }
    }
}

impl SimConfig {
    /// Parses the raw `[simulation]` section of a bench config (`file` names it in errors) and
    /// validates it.
    pub fn from_section(file: &str, table: Option<&toml::Table>) -> Result<Self, ConfigError> {
        let c: SimConfig = ratebench_core::config::parse_section(file, "simulation", table)?;
        c.validate(file)?;
        Ok(c)
    }

    /// Checks every value; errors name the key (`simulation.plant.inertia_kg_m2`).
    pub fn validate(&self, file: &str) -> Result<(), ConfigError> {
        let c = Checker::new(file, "simulation");
        c.check(
            self.substeps >= 1,
            "substeps",
            self.substeps,
            "at least 1 sub-step",
        )?;
        c.finite("initial_angle_rad", self.initial_angle_rad)?;

        let p = &self.plant;
        let c = Checker::new(file, "simulation.plant");
        c.positive("inertia_kg_m2", p.inertia_kg_m2)?;
        c.non_negative("viscous_nm_s_per_rad", p.viscous_nm_s_per_rad)?;
        c.non_negative("coulomb_nm", p.coulomb_nm)?;
        c.non_negative("stiction_nm", p.stiction_nm)?;
        c.check(
            p.stiction_nm == 0.0 || p.stiction_nm >= p.coulomb_nm,
            "stiction_nm",
            p.stiction_nm,
            "0 (same as coulomb_nm) or a breakaway torque >= coulomb_nm",
        )?;
        c.non_negative("stiction_band_rad_s", p.stiction_band_rad_s)?;
        for (i, h) in p.ripple.iter().enumerate() {
            c.finite(&format!("ripple[{i}].amplitude_nm"), h.amplitude_nm)?;
            c.check(
                h.harmonic >= 1,
                &format!("ripple[{i}].harmonic"),
                h.harmonic,
                "a harmonic number >= 1",
            )?;
            c.finite(&format!("ripple[{i}].phase_rad"), h.phase_rad)?;
        }

        let d = &self.disturbance;
        let c = Checker::new(file, "simulation.disturbance");
        c.finite("constant_nm", d.constant_nm)?;
        c.non_negative("noise_nm", d.noise_nm)?;
        for (i, s) in d.sinusoids.iter().enumerate() {
            c.finite(&format!("sinusoids[{i}].amplitude_nm"), s.amplitude_nm)?;
            c.positive(&format!("sinusoids[{i}].frequency_hz"), s.frequency_hz)?;
            c.finite(&format!("sinusoids[{i}].phase_rad"), s.phase_rad)?;
        }

        let m = &self.motor;
        let c = Checker::new(file, "simulation.motor");
        c.positive("torque_limit_nm", m.torque_limit_nm)?;
        if let Some(b) = m.bandwidth_hz {
            c.positive("bandwidth_hz", b)?;
        }

        let c = Checker::new(file, "simulation.gyro");
        c.non_negative("bias_random_walk", self.gyro.bias_random_walk)?;
        c.non_negative("quantisation", self.gyro.quantisation)?;
        Checker::new(file, "simulation.tangential")
            .non_negative("quantisation", self.tangential.quantisation)?;
        Checker::new(file, "simulation.centripetal")
            .non_negative("quantisation", self.centripetal.quantisation)?;

        let c = Checker::new(file, "simulation.encoder");
        let mut total = 0.0;
        for (i, h) in self.encoder.sigma_harmonics.iter().enumerate() {
            c.finite(&format!("sigma_harmonics[{i}].amplitude"), h.amplitude)?;
            c.check(
                h.harmonic >= 1,
                &format!("sigma_harmonics[{i}].harmonic"),
                h.harmonic,
                "a harmonic number >= 1",
            )?;
            c.finite(&format!("sigma_harmonics[{i}].phase_rad"), h.phase_rad)?;
            total += h.amplitude.abs();
        }
        c.check(
            total < 1.0,
            "sigma_harmonics",
            format!("amplitudes whose absolute values sum to {total}"),
            "absolute amplitudes summing to less than 1 (the sigma factor must stay > 0)",
        )?;

        let k = &self.controller;
        let c = Checker::new(file, "simulation.controller");
        c.non_negative("kp_nm_s_per_rad", k.kp_nm_s_per_rad)?;
        c.non_negative("ki_nm_per_rad", k.ki_nm_per_rad)?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn section(text: &str) -> Result<SimConfig, ConfigError> {
        let t: toml::Table = toml::from_str(text).map_err(|e| ConfigError::Parse {
            file: "t".into(),
            message: e.to_string(),
        })?;
        SimConfig::from_section("bench.toml", Some(&t))
    }

    fn bad_key(text: &str) -> String {
        match section(text) {
            Err(ConfigError::Invalid { key, .. }) => key,
            other => panic!("expected an invalid value in {text:?}, got {other:?}"),
        }
    }

    #[test]
    fn absent_section_is_all_defaults() {
        let c = SimConfig::from_section("bench.toml", None).unwrap();
        assert_eq!(c, SimConfig::default());
        assert_eq!(c.substeps, 10);
        assert_eq!(c.plant.inertia_kg_m2, 0.5);
    }

    #[test]
    fn bad_values_are_refused_with_their_key() {
        let cases = [
            ("substeps = 0", "simulation.substeps"),
            (
                "[plant]\ninertia_kg_m2 = 0",
                "simulation.plant.inertia_kg_m2",
            ),
            (
                "[plant]\ninertia_kg_m2 = nan",
                "simulation.plant.inertia_kg_m2",
            ),
            (
                "[plant]\nviscous_nm_s_per_rad = -1",
                "simulation.plant.viscous_nm_s_per_rad",
            ),
            (
                "[plant]\ncoulomb_nm = 0.1\nstiction_nm = 0.05",
                "simulation.plant.stiction_nm",
            ),
            (
                "[plant]\nripple = [{ amplitude_nm = 0.1, harmonic = 0 }]",
                "simulation.plant.ripple[0].harmonic",
            ),
            (
                "[disturbance]\nsinusoids = [{ amplitude_nm = 0.1, frequency_hz = -2 }]",
                "simulation.disturbance.sinusoids[0].frequency_hz",
            ),
            (
                "[motor]\ntorque_limit_nm = 0",
                "simulation.motor.torque_limit_nm",
            ),
            (
                "[motor]\nbandwidth_hz = -5",
                "simulation.motor.bandwidth_hz",
            ),
            (
                "[gyro]\nbias_random_walk = -1e-3",
                "simulation.gyro.bias_random_walk",
            ),
            (
                "[centripetal]\nquantisation = -1",
                "simulation.centripetal.quantisation",
            ),
            (
                "[encoder]\nsigma_harmonics = [{ amplitude = 0.6, harmonic = 2 }, { amplitude = -0.5, harmonic = 3 }]",
                "simulation.encoder.sigma_harmonics",
            ),
            (
                "[controller]\nkp_nm_s_per_rad = -1",
                "simulation.controller.kp_nm_s_per_rad",
            ),
        ];
        for (text, key) in cases {
            assert_eq!(bad_key(text), key, "{text}");
        }
        let msg = section("[plant]\ninertia_kg_m2 = -2")
            .unwrap_err()
            .to_string();
        assert_eq!(
            msg,
            "bench.toml: `simulation.plant.inertia_kg_m2` = -2 is not allowed: expected a finite number > 0"
        );
    }

    #[test]
    fn unknown_keys_are_refused_naming_the_key() {
        for (text, word) in [
            ("substep = 3", "substep"),
            ("[plant]\ninertia = 0.5", "inertia"),
            ("[motor]\nlimit_nm = 3", "limit_nm"),
            (
                "[plant]\nripple = [{ amplitude = 0.1, harmonic = 2 }]",
                "amplitude",
            ),
        ] {
            match section(text) {
                Err(ConfigError::Parse { message, .. }) => {
                    assert!(message.contains(word), "{message}");
                    assert!(message.contains("[simulation]"), "{message}");
                }
                other => panic!("{text}: {other:?}"),
            }
        }
    }

    #[test]
    fn sigma_factor_follows_its_harmonics() {
        let e = EncoderSim {
            sigma_harmonics: vec![SigmaHarmonic {
                amplitude: 0.3,
                harmonic: 4,
                phase_rad: 0.0,
            }],
        };
        assert!((e.sigma_factor(0.0) - 1.3).abs() < 1e-15);
        assert!((e.sigma_factor(std::f64::consts::PI / 4.0) - 0.7).abs() < 1e-15);
        assert_eq!(EncoderSim::default().sigma_factor(1.0), 1.0);
    }
}
