//! The bench configuration file (TOML).
//!
//! ```toml
//! [bench]
//! radius_m = 0.15            # accelerometers' distance from the axis, m (> 0, required)
//! g_m_s2 = 9.80665           # local gravity, m/s² (> 0)
//! sample_rate_hz = 1000.0    # nominal sample rate of the channels, Hz (> 0, required)
//! window_s = 0.1             # estimation window, s (at least two sample periods, required)
//! oscillator_scale = 1.0     # M_osc: real period = nominal / M_osc (> 0)
//!
//! [channels.gyro]
//! unit = "deg/h"             # unit of the gyro column: rad/s, deg/s or deg/h
//! scale = 1.0                # scale factor M_g (output per unit of rate, > 0)
//! bias = 0.0                 # nominal bias, channel unit (removed before estimation)
//! bias_range = 0.5           # d: the per-run bias is uniform on [-d, d], channel unit (>= 0)
//! residual_bias_range = 0.05 # d_res: what is left of d after calibration (default: d)
//! bias_model = "per-run"     # per-run (default) or per-sample
//! sigma = 0.1                # white-noise sigma, channel unit, or "estimate"
//! calibration = "cal.toml"   # optional calibration file (relative to this file)
//! range = 1080000            # full scale: |output| above it is refused as impossible (optional)
//!
//! [channels.tangential]      # and [channels.centripetal]: same keys, in g, plus
//! mount_factor = 1.0         # K: mount factor (> 0)
//!
//! [channels.encoder]
//! counts_per_turn = 16777216 # resolution (optional)
//! sigma = 1.5e-6             # random error sigma, rad, or "estimate"
//! mixture = [ { weight = 0.9, mean = 0.0, sigma = 1.2e-6 }, { weight = 0.1, mean = 0.0, sigma = 4e-6 } ]
//! systematic_table = "encoder_sys.csv"   # CSV `angle,error` in rad (optional)
//! time_jitter_s = 1e-4       # sample times' jitter against the latching instants, s (default 0)
//! range = 1e9                # |angle| above it, rad, is refused as impossible (default 2^30)
//! ```
//!
//! The sections `[estimator]`, `[simulation]` and `[service]` belong to the crates that use them:
//! they are kept as raw TOML here and parsed there with [`parse_section`]. Any other top-level key
//! is refused.

use std::f64::consts::TAU;
use std::fmt;
use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;
use serde::{Deserialize, Deserializer};

use crate::Channel;

/// A configuration that could not be read or is not valid.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum ConfigError {
    /// The file could not be read.
    #[error("{file}: {message}")]
    Io {
        /// The file.
        file: String,
        /// The OS error.
        message: String,
    },
    /// The TOML is malformed, or a key is unknown or has the wrong type.
    #[error("{file}: {message}")]
    Parse {
        /// The file.
        file: String,
        /// The parser's message (it names the line, column and key).
        message: String,
    },
    /// A value is out of its allowed range.
    #[error("{file}: `{key}` = {value} is not allowed: expected {allowed}")]
    Invalid {
        /// The file.
        file: String,
        /// The key, dotted (`channels.gyro.sigma`).
        key: String,
        /// The value as found.
        value: String,
        /// What is allowed.
        allowed: String,
    },
    /// A required key is missing.
    #[error("{file}: `{key}` is missing: {why}")]
    Missing {
        /// The file.
        file: String,
        /// The key, dotted.
        key: String,
        /// What it is for.
        why: String,
    },
    /// A file the configuration refers to is malformed.
    #[error("{file}:{line}: {message}")]
    Table {
        /// The referenced file.
        file: String,
        /// The 1-based line.
        line: u64,
        /// What was wrong.
        message: String,
    },
}

/// Checks a value and builds a [`ConfigError::Invalid`] naming the key when it fails.
pub struct Checker<'a> {
    file: &'a str,
    prefix: String,
}

impl<'a> Checker<'a> {
    /// A checker for keys under `prefix` (e.g. `channels.gyro`) of `file`.
    pub fn new(file: &'a str, prefix: &str) -> Self {
        Checker {
            file,
            prefix: prefix.to_string(),
        }
    }

    fn key(&self, key: &str) -> String {
        if self.prefix.is_empty() {
            key.to_string()
        } else {
            format!("{}.{key}", self.prefix)
        }
    }

    /// Fails unless `ok`, naming `key`, `value` and what is `allowed`.
    pub fn check(
        &self,
        ok: bool,
        key: &str,
        value: impl fmt::Display,
        allowed: &str,
    ) -> Result<(), ConfigError> {
        if ok {
            Ok(())
        } else {
            Err(ConfigError::Invalid {
                file: self.file.to_string(),
                key: self.key(key),
                value: value.to_string(),
                allowed: allowed.to_string(),
            })
        }
    }

    /// `value` must be finite and > 0.
    pub fn positive(&self, key: &str, value: f64) -> Result<(), ConfigError> {
        self.check(
            value.is_finite() && value > 0.0,
            key,
            value,
            "a finite number > 0",
        )
    }

    /// `value` must be finite and >= 0.
    pub fn non_negative(&self, key: &str, value: f64) -> Result<(), ConfigError> {
        self.check(
            value.is_finite() && value >= 0.0,
            key,
            value,
            "a finite number >= 0",
        )
    }

    /// `value` must be finite.
    pub fn finite(&self, key: &str, value: f64) -> Result<(), ConfigError> {
        self.check(value.is_finite(), key, value, "a finite number")
    }
}

/// Unit of the gyro's output column.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, serde::Serialize)]
pub enum RateUnit {
    /// rad/s
    #[default]
    #[serde(rename = "rad/s")]
    RadPerSecond,
    /// °/s
    #[serde(rename = "deg/s")]
    DegPerSecond,
    /// °/h
    #[serde(rename = "deg/h")]
    DegPerHour,
}

impl RateUnit {
    /// How many rad/s one unit is.
    pub fn to_rad_per_s(self) -> f64 {
        match self {
            RateUnit::RadPerSecond => 1.0,
            RateUnit::DegPerSecond => std::f64::consts::PI / 180.0,
            RateUnit::DegPerHour => std::f64::consts::PI / 180.0 / 3600.0,
        }
    }
}

/// How a channel's bias behaves, which decides how its uncertainty is stated.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum BiasModel {
    /// One bias for the whole run (the physical truth): the residual bias adds `d_res²/3`.
    #[default]
    PerRun,
    /// The paper's i.i.d. reading: the bias is drawn afresh for every sample.
    PerSample,
}

/// A noise sigma: fixed by configuration, or estimated from the data.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Sigma {
    /// Known sigma, in the channel's unit.
    Fixed(f64),
    /// Estimate jointly with the rate.
    Estimate,
}

impl<'de> Deserialize<'de> for Sigma {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        #[derive(Deserialize)]
        #[serde(untagged)]
        enum Raw {
            Number(f64),
            Int(i64),
            Text(String),
        }
        match Raw::deserialize(d)? {
            Raw::Number(v) => Ok(Sigma::Fixed(v)),
            Raw::Int(v) => Ok(Sigma::Fixed(v as f64)),
            Raw::Text(s) if s == "estimate" => Ok(Sigma::Estimate),
            Raw::Text(s) => Err(serde::de::Error::custom(format!(
                "sigma `{s}`: expected a number > 0 or \"estimate\""
            ))),
        }
    }
}

/// One Gaussian component of a poly-Gaussian (mixture) law.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MixtureComponent {
    /// Weight, > 0; the weights of a mixture sum to 1.
    pub weight: f64,
    /// Mean, channel unit.
    #[serde(default)]
    pub mean: f64,
    /// Sigma, channel unit, > 0.
    pub sigma: f64,
}

/// The `[bench]` section.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Bench {
    /// Radius of the accelerometers from the axis, m.
    pub radius_m: Option<f64>,
    /// Local gravity, m/s².
    #[serde(default = "default_g")]
    pub g_m_s2: f64,
    /// Nominal sample rate, Hz.
    pub sample_rate_hz: Option<f64>,
    /// Estimation window, s.
    pub window_s: Option<f64>,
    /// Oscillator scale `M_osc` (real period = nominal / `M_osc`).
    #[serde(default = "one")]
    pub oscillator_scale: f64,
}

fn default_g() -> f64 {
    9.80665
}

fn one() -> f64 {
    1.0
}

/// The error model of a gyro or accelerometer channel.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SensorModel {
    /// Unit of the output (gyro only; accelerometers are in g).
    #[serde(default)]
    pub unit: Option<RateUnit>,
    /// Scale factor `M`.
    #[serde(default = "one")]
    pub scale: f64,
    /// Mount factor `K` (accelerometers only).
    #[serde(default)]
    pub mount_factor: Option<f64>,
    /// Nominal (calibrated) bias, channel unit.
    #[serde(default)]
    pub bias: f64,
    /// Bias range `d`: the per-run bias is uniform on `[-d, d]`, channel unit.
    #[serde(default)]
    pub bias_range: f64,
    /// Residual bias range `d_res` after calibration; defaults to `bias_range`.
    #[serde(default)]
    pub residual_bias_range: Option<f64>,
    /// Which bias model is in force.
    #[serde(default)]
    pub bias_model: BiasModel,
    /// White-noise sigma, channel unit.
    pub sigma: Option<Sigma>,
    /// Calibration file, resolved against the config's folder.
    #[serde(default)]
    pub calibration: Option<PathBuf>,
    /// Full scale, channel unit: an output whose magnitude exceeds it cannot come from the
    /// sensor and is refused at input (`None`: no limit).
    #[serde(default)]
    pub range: Option<f64>,
}

impl SensorModel {
    /// `d_res`: the residual bias range in force.
    pub fn residual_bias_range(&self) -> f64 {
        self.residual_bias_range.unwrap_or(self.bias_range)
    }

    /// The mount factor `K` (1 when not set).
    pub fn mount_factor(&self) -> f64 {
        self.mount_factor.unwrap_or(1.0)
    }

    /// The gyro's unit (rad/s when not set).
    pub fn unit(&self) -> RateUnit {
        self.unit.unwrap_or_default()
    }
}

/// The error model of the encoder channel.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EncoderModel {
    /// Resolution, counts per turn.
    #[serde(default)]
    pub counts_per_turn: Option<u64>,
    /// Random error sigma, rad (used where no mixture is given).
    pub sigma: Option<Sigma>,
    /// The poly-Gaussian law of the random error, rad.
    #[serde(default)]
    pub mixture: Vec<MixtureComponent>,
    /// Systematic error table (CSV `angle,error`, rad), resolved against the config's folder.
    #[serde(default)]
    pub systematic_table: Option<PathBuf>,
    /// Standard deviation of the sample times' error against the instants the angles were
    /// latched (the acquisition's time-stamping jitter, such as a CAN frame's receipt time
    /// against its SYNC), s. A time error `δt` reads as an angle error `ω·δt`; 0: the times are
    /// exact.
    #[serde(default)]
    pub time_jitter_s: f64,
    /// Calibration file.
    #[serde(default)]
    pub calibration: Option<PathBuf>,
    /// Largest magnitude of a reading, rad: above it a reading is refused at input
    /// (default [`EncoderModel::DEFAULT_RANGE_RAD`]).
    #[serde(default)]
    pub range: Option<f64>,
}

impl EncoderModel {
    /// The default [`range`](Self::range): 2^30 rad, past which an f64 angle resolves no
    /// better than 2.4e-7 rad (a 24-bit encoder's count is 3.7e-7 rad).
    pub const DEFAULT_RANGE_RAD: f64 = 1_073_741_824.0;

    /// The range in force, rad.
    pub fn range(&self) -> f64 {
        self.range.unwrap_or(Self::DEFAULT_RANGE_RAD)
    }
}

/// The `[channels]` section: a missing channel is not in use.
#[derive(Debug, Clone, PartialEq, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Channels {
    /// The gyro.
    pub gyro: Option<SensorModel>,
    /// The tangential accelerometer.
    pub tangential: Option<SensorModel>,
    /// The centripetal accelerometer.
    pub centripetal: Option<SensorModel>,
    /// The encoder.
    pub encoder: Option<EncoderModel>,
}

impl Channels {
    /// Whether `channel` is configured.
    pub fn has(&self, channel: Channel) -> bool {
        match channel {
            Channel::Gyro => self.gyro.is_some(),
            Channel::Tangential => self.tangential.is_some(),
            Channel::Centripetal => self.centripetal.is_some(),
            Channel::Encoder => self.encoder.is_some(),
        }
    }

    /// The model of a gyro or accelerometer channel (`None` for the encoder or when absent).
    pub fn sensor(&self, channel: Channel) -> Option<&SensorModel> {
        match channel {
            Channel::Gyro => self.gyro.as_ref(),
            Channel::Tangential => self.tangential.as_ref(),
            Channel::Centripetal => self.centripetal.as_ref(),
            Channel::Encoder => None,
        }
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawConfig {
    bench: Bench,
    #[serde(default)]
    channels: Channels,
    #[serde(default)]
    estimator: Option<toml::Table>,
    #[serde(default)]
    simulation: Option<toml::Table>,
    #[serde(default)]
    service: Option<toml::Table>,
}

/// A validated bench configuration.
#[derive(Debug, Clone, PartialEq)]
pub struct BenchConfig {
    /// The file it came from (for error messages).
    pub file: String,
    /// Radius of the accelerometers, m.
    pub radius_m: f64,
    /// Gravity, m/s².
    pub g_m_s2: f64,
    /// Nominal sample rate, Hz.
    pub sample_rate_hz: f64,
    /// Window, s.
    pub window_s: f64,
    /// Oscillator scale `M_osc`.
    pub oscillator_scale: f64,
    /// Channel models; paths in them are already resolved against the config's folder.
    pub channels: Channels,
    /// Encoder systematic error table, loaded when configured.
    pub encoder_systematic: Option<SystematicTable>,
    /// The raw `[estimator]` section.
    pub estimator: Option<toml::Table>,
    /// The raw `[simulation]` section.
    pub simulation: Option<toml::Table>,
    /// The raw `[service]` section.
    pub service: Option<toml::Table>,
}

impl BenchConfig {
    /// Reads and validates the config at `path`; relative paths in it are taken from its folder.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = read_file(path)?;
        let base = path.parent().unwrap_or(Path::new("."));
        Self::from_toml(&text, &path.display().to_string(), base)
    }

    /// Parses and validates config text; `file` names it in errors, `base` resolves paths.
    pub fn from_toml(text: &str, file: &str, base: &Path) -> Result<Self, ConfigError> {
        let raw: RawConfig = parse_toml(text, file)?;
        let c = Checker::new(file, "bench");
        let missing = |key: &str, why: &str| ConfigError::Missing {
            file: file.to_string(),
            key: key.to_string(),
            why: why.to_string(),
        };
        let radius_m = raw
            .bench
            .radius_m
            .ok_or_else(|| missing("bench.radius_m", "the accelerometers' radius in m"))?;
        c.positive("radius_m", radius_m)?;
        c.positive("g_m_s2", raw.bench.g_m_s2)?;
        let sample_rate_hz = raw
            .bench
            .sample_rate_hz
            .ok_or_else(|| missing("bench.sample_rate_hz", "the channels' sample rate in Hz"))?;
        c.positive("sample_rate_hz", sample_rate_hz)?;
        let window_s = raw
            .bench
            .window_s
            .ok_or_else(|| missing("bench.window_s", "the estimation window in s"))?;
        c.check(
            window_s.is_finite() && window_s * sample_rate_hz >= 2.0,
            "window_s",
            window_s,
            "a window of at least two sample periods",
        )?;
        c.positive("oscillator_scale", raw.bench.oscillator_scale)?;

        let mut channels = raw.channels;
        for (name, model) in [
            ("gyro", channels.gyro.as_mut()),
            ("tangential", channels.tangential.as_mut()),
            ("centripetal", channels.centripetal.as_mut()),
        ] {
            if let Some(m) = model {
                validate_sensor(file, name, m, base)?;
            }
        }
        let mut encoder_systematic = None;
        if let Some(e) = channels.encoder.as_mut() {
            let c = Checker::new(file, "channels.encoder");
            if let Some(n) = e.counts_per_turn {
                c.check(n >= 2, "counts_per_turn", n, "at least 2 counts per turn")?;
            }
            validate_sigma(&c, e.sigma)?;
            validate_mixture(&c, "mixture", &e.mixture)?;
            c.check(
                e.time_jitter_s.is_finite() && e.time_jitter_s >= 0.0,
                "time_jitter_s",
                e.time_jitter_s,
                "a time in s, >= 0",
            )?;
            if let Some(r) = e.range {
                c.check(
                    r.is_finite() && r >= TAU,
                    "range",
                    r,
                    "a finite angle in rad, >= 2π",
                )?;
            }
            c.check(
                e.sigma.is_some() || !e.mixture.is_empty(),
                "sigma",
                "(absent)",
                "a sigma or a mixture for the encoder's random error",
            )?;
            if let Some(p) = e.systematic_table.as_mut() {
                *p = base.join(&*p);
                encoder_systematic = Some(SystematicTable::load(p)?);
            }
            if let Some(p) = e.calibration.as_mut() {
                *p = base.join(&*p);
            }
        }
        Ok(BenchConfig {
            file: file.to_string(),
            radius_m,
            g_m_s2: raw.bench.g_m_s2,
            sample_rate_hz,
            window_s,
            oscillator_scale: raw.bench.oscillator_scale,
            channels,
            encoder_systematic,
            estimator: raw.estimator,
            simulation: raw.simulation,
            service: raw.service,
        })
    }

    /// The nominal sample period, s.
    pub fn sample_period_s(&self) -> f64 {
        1.0 / self.sample_rate_hz
    }
}

fn validate_sigma(c: &Checker<'_>, sigma: Option<Sigma>) -> Result<(), ConfigError> {
    if let Some(Sigma::Fixed(s)) = sigma {
        c.check(
            s.is_finite() && s > 0.0,
            "sigma",
            s,
            "a number > 0 or \"estimate\"",
        )?;
    }
    Ok(())
}

/// Checks a mixture's components: weights > 0 summing to 1, sigmas > 0, means finite.
pub fn validate_mixture(
    c: &Checker<'_>,
    key: &str,
    mixture: &[MixtureComponent],
) -> Result<(), ConfigError> {
    for (i, m) in mixture.iter().enumerate() {
        c.positive(&format!("{key}[{i}].weight"), m.weight)?;
        c.positive(&format!("{key}[{i}].sigma"), m.sigma)?;
        c.finite(&format!("{key}[{i}].mean"), m.mean)?;
    }
    if !mixture.is_empty() {
        let total: f64 = mixture.iter().map(|m| m.weight).sum();
        c.check(
            (total - 1.0).abs() < 1e-9,
            key,
            format!("weights summing to {total}"),
            "weights summing to 1",
        )?;
    }
    Ok(())
}

fn validate_sensor(
    file: &str,
    name: &str,
    m: &mut SensorModel,
    base: &Path,
) -> Result<(), ConfigError> {
    let c = Checker::new(file, &format!("channels.{name}"));
    c.check(
        m.scale.is_finite() && m.scale != 0.0,
        "scale",
        m.scale,
        "a finite, non-zero scale factor",
    )?;
    c.finite("bias", m.bias)?;
    c.non_negative("bias_range", m.bias_range)?;
    if let Some(d) = m.residual_bias_range {
        c.non_negative("residual_bias_range", d)?;
    }
    if let Some(r) = m.range {
        c.check(
            r.is_finite() && r > m.bias.abs(),
            "range",
            r,
            &format!("a finite full scale > |bias| = {}", m.bias.abs()),
        )?;
    }
    validate_sigma(&c, m.sigma)?;
    c.check(
        m.sigma.is_some(),
        "sigma",
        "(absent)",
        "a number > 0 or \"estimate\"",
    )?;
    if name == "gyro" {
        c.check(
            m.mount_factor.is_none(),
            "mount_factor",
            m.mount_factor.unwrap_or(0.0),
            "no mount factor on the gyro",
        )?;
    } else {
        c.check(
            m.unit.is_none(),
            "unit",
            "(set)",
            "no unit: accelerometers are in g",
        )?;
        if let Some(k) = m.mount_factor {
            c.check(
                k.is_finite() && k != 0.0,
                "mount_factor",
                k,
                "a finite, non-zero mount factor",
            )?;
        }
    }
    if let Some(p) = m.calibration.as_mut() {
        *p = base.join(&*p);
    }
    Ok(())
}

/// Parses one of the raw sections (`[estimator]`, `[simulation]`, `[service]`) into its crate's
/// type; an absent section gives `T::default()`. Errors name the section.
pub fn parse_section<T: DeserializeOwned + Default>(
    file: &str,
    section: &str,
    table: Option<&toml::Table>,
) -> Result<T, ConfigError> {
    match table {
        None => Ok(T::default()),
        Some(t) => T::deserialize(toml::Value::Table(t.clone())).map_err(|e| ConfigError::Parse {
            file: file.to_string(),
            message: format!("in [{section}]: {}", e.to_string().trim_end()),
        }),
    }
}

/// Reads a config file (or a file a config names) as text; the error names the file.
pub fn read_file(path: &Path) -> Result<String, ConfigError> {
    std::fs::read_to_string(path).map_err(|e| ConfigError::Io {
        file: path.display().to_string(),
        message: e.to_string(),
    })
}

/// Parses TOML text into `T`; `file` names it in errors (the parser's message names the line,
/// column and key).
pub fn parse_toml<T: DeserializeOwned>(text: &str, file: &str) -> Result<T, ConfigError> {
    toml::from_str(text).map_err(|e| ConfigError::Parse {
        file: file.to_string(),
        message: e.to_string(),
    })
}

/// A periodic table of the encoder's systematic error: read angle minus true angle, over a turn.
#[derive(Debug, Clone, PartialEq)]
pub struct SystematicTable {
    angles: Vec<f64>,
    errors: Vec<f64>,
}

impl SystematicTable {
    /// Builds a table from points `(angle, error)` in rad; angles strictly increasing in [0, 2π).
    pub fn new(points: Vec<(f64, f64)>) -> Result<Self, String> {
        if points.is_empty() {
            return Err("the table has no rows".into());
        }
        if let Some((i, why)) = Self::bad_point(&points) {
            return Err(format!("row {}: {why}", i + 1));
        }
        let (angles, errors) = points.into_iter().unzip();
        Ok(SystematicTable { angles, errors })
    }

    /// The index of the first point that breaks the rules of [`SystematicTable::new`], and why.
    fn bad_point(points: &[(f64, f64)]) -> Option<(usize, String)> {
        for (i, (a, e)) in points.iter().enumerate() {
            if !(a.is_finite() && e.is_finite()) {
                return Some((i, "angle and error must be finite".into()));
            }
            if !(0.0..TAU).contains(a) {
                return Some((i, format!("angle {a} rad is outside [0, 2π)")));
            }
            if i > 0 && *a <= points[i - 1].0 {
                return Some((i, format!("angle {a} rad does not increase")));
            }
        }
        None
    }

    /// Reads a CSV with header `angle,error`.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let file = path.display().to_string();
        let err = |line: u64, message: String| ConfigError::Table {
            file: file.clone(),
            line,
            message,
        };
        let text = read_file(path)?;
        let mut lines = text.lines().enumerate();
        match lines.next() {
            Some((_, h)) if h.split(',').map(str::trim).eq(["angle", "error"]) => {}
            _ => return Err(err(1, "expected the header `angle,error`".into())),
        }
        let mut points = Vec::new();
        // The file line of each point, for errors about the points.
        let mut point_lines = Vec::new();
        for (i, line) in lines {
            let n = i as u64 + 1;
            if line.trim().is_empty() {
                continue;
            }
            let fields: Vec<&str> = line.split(',').map(str::trim).collect();
            if fields.len() != 2 {
                return Err(err(
                    n,
                    format!("{} fields, expected 2 (angle,error)", fields.len()),
                ));
            }
            let parse = |s: &str, what: &str| -> Result<f64, ConfigError> {
                let v: f64 = s
                    .parse()
                    .map_err(|_| err(n, format!("{what} `{s}` is not a number")))?;
                if v.is_finite() {
                    Ok(v)
                } else {
                    Err(err(n, format!("{what} `{s}` is not finite")))
                }
            };
            points.push((parse(fields[0], "angle")?, parse(fields[1], "error")?));
            point_lines.push(n);
        }
        if let Some((i, why)) = Self::bad_point(&points) {
            return Err(err(point_lines[i], why));
        }
        SystematicTable::new(points).map_err(|m| err(1, m))
    }

    /// The systematic error at `angle` (any real angle; the table is periodic in 2π), by linear
    /// interpolation between neighbours, wrapping from the last point to the first.
    pub fn error_at(&self, angle: f64) -> f64 {
        let a = angle.rem_euclid(TAU);
        let n = self.angles.len();
        if n == 1 {
            return self.errors[0];
        }
        // First point with angle > a.
        let hi = self.angles.partition_point(|x| *x <= a);
        let (a0, e0, a1, e1) = if hi == 0 {
            (
                self.angles[n - 1] - TAU,
                self.errors[n - 1],
                self.angles[0],
                self.errors[0],
            )
        } else if hi == n {
            (
                self.angles[n - 1],
                self.errors[n - 1],
                self.angles[0] + TAU,
                self.errors[0],
            )
        } else {
            (
                self.angles[hi - 1],
                self.errors[hi - 1],
                self.angles[hi],
                self.errors[hi],
            )
        };
        e0 + (e1 - e0) * (a - a0) / (a1 - a0)
    }

    /// The table's points.
    pub fn points(&self) -> impl Iterator<Item = (f64, f64)> + '_ {
        self.angles.iter().copied().zip(self.errors.iter().copied())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const GOOD: &str = r#"
[bench]
radius_m = 0.15
sample_rate_hz = 1000
window_s = 0.1

[channels.gyro]
unit = "deg/h"
bias_range = 0.5
sigma = 0.1

[channels.tangential]
mount_factor = 1.0
sigma = 1e-5

[channels.encoder]
mixture = [ { weight = 0.9, sigma = 1e-6 }, { weight = 0.1, sigma = 4e-6 } ]

[simulation]
seed = 7
"#;

    fn parse(text: &str) -> Result<BenchConfig, ConfigError> {
        BenchConfig::from_toml(text, "bench.toml", Path::new("/cfg"))
    }

    #[test]
    fn good_config_parses_with_defaults() {
        let c = parse(GOOD).unwrap();
        assert_eq!(c.radius_m, 0.15);
        assert_eq!(c.g_m_s2, 9.80665);
        let g = c.channels.gyro.as_ref().unwrap();
        assert_eq!(g.unit(), RateUnit::DegPerHour);
        assert_eq!(g.sigma, Some(Sigma::Fixed(0.1)));
        assert_eq!(g.bias_model, BiasModel::PerRun);
        assert_eq!(g.residual_bias_range(), 0.5);
        assert!(!c.channels.has(Channel::Centripetal));
        assert_eq!(c.channels.encoder.as_ref().unwrap().mixture.len(), 2);
        assert!(c.simulation.is_some());
    }

    fn invalid_key(text: &str) -> String {
        match parse(text) {
            Err(ConfigError::Invalid { key, .. }) => key,
            Err(ConfigError::Missing { key, .. }) => key,
            other => panic!("expected an invalid-value error, got {other:?}"),
        }
    }

    #[test]
    fn bad_values_are_refused_with_their_key() {
        assert_eq!(
            invalid_key(&GOOD.replace("sigma = 0.1", "sigma = -0.1")),
            "channels.gyro.sigma"
        );
        assert_eq!(
            invalid_key(&GOOD.replace("radius_m = 0.15", "radius_m = 0")),
            "bench.radius_m"
        );
        assert_eq!(
            invalid_key(&GOOD.replace("radius_m = 0.15\n", "")),
            "bench.radius_m"
        );
        assert_eq!(
            invalid_key(&GOOD.replace("window_s = 0.1", "window_s = 0.001")),
            "bench.window_s"
        );
        assert_eq!(
            invalid_key(&GOOD.replace("weight = 0.1", "weight = 0.2")),
            "channels.encoder.mixture"
        );
        assert_eq!(
            invalid_key(&GOOD.replace("bias_range = 0.5", "bias_range = -1")),
            "channels.gyro.bias_range"
        );
        let msg = parse(&GOOD.replace("sigma = 0.1", "sigma = -0.1"))
            .unwrap_err()
            .to_string();
        assert_eq!(
            msg,
            "bench.toml: `channels.gyro.sigma` = -0.1 is not allowed: expected a number > 0 or \"estimate\""
        );
    }

    #[test]
    fn unknown_keys_and_types_are_parse_errors() {
        for text in [
            GOOD.replace("[simulation]", "[simulatoin]"),
            GOOD.replace("unit = \"deg/h\"", "unit = \"rpm\""),
            GOOD.replace("sigma = 0.1", "sigma = \"guess\""),
            GOOD.replace("mount_factor = 1.0", "mount_factr = 1.0"),
        ] {
            assert!(
                matches!(parse(&text), Err(ConfigError::Parse { .. })),
                "{text}"
            );
        }
    }

    #[test]
    fn sections_parse_into_their_types() {
        #[derive(Deserialize, Default, Debug)]
        #[serde(deny_unknown_fields)]
        struct Sim {
            seed: u64,
        }
        let c = parse(GOOD).unwrap();
        let s: Sim = parse_section(&c.file, "simulation", c.simulation.as_ref()).unwrap();
        assert_eq!(s.seed, 7);
        let bad = parse(&GOOD.replace("seed = 7", "seed = 7\nsead = 8")).unwrap();
        let e = parse_section::<Sim>(&bad.file, "simulation", bad.simulation.as_ref()).unwrap_err();
        assert!(e.to_string().contains("sead"), "{e}");
    }

    #[test]
    fn systematic_table_interpolates_periodically() {
        let t = SystematicTable::new(vec![(0.0, 1.0), (std::f64::consts::PI, 3.0)]).unwrap();
        assert!((t.error_at(0.0) - 1.0).abs() < 1e-12);
        assert!((t.error_at(std::f64::consts::FRAC_PI_2) - 2.0).abs() < 1e-12);
        assert!((t.error_at(1.5 * std::f64::consts::PI) - 2.0).abs() < 1e-12);
        assert!((t.error_at(TAU + std::f64::consts::FRAC_PI_2) - 2.0).abs() < 1e-12);
        assert!((t.error_at(-std::f64::consts::FRAC_PI_2) - 2.0).abs() < 1e-12);
        assert!(SystematicTable::new(vec![(1.0, 0.0), (0.5, 0.0)]).is_err());
        assert!(SystematicTable::new(vec![(7.0, 0.0)]).is_err());
    }

    #[test]
    fn systematic_table_file_errors_name_the_line() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("sys.csv");
        std::fs::write(&p, "angle,error\n0.0,1e-6\n1.0,abc\n").unwrap();
        match SystematicTable::load(&p) {
            Err(ConfigError::Table { line, .. }) => assert_eq!(line, 3),
            other => panic!("{other:?}"),
        }
        // Regression: a point that breaks the table's rules was reported at line 0.
        std::fs::write(&p, "angle,error\n0.5,1e-6\n\n0.2,2e-6\n").unwrap();
        match SystematicTable::load(&p) {
            Err(ConfigError::Table { line, message, .. }) => {
                assert_eq!(line, 4, "{message}");
                assert!(message.contains("does not increase"), "{message}");
            }
            other => panic!("{other:?}"),
        }
        std::fs::write(&p, "angle,error\n").unwrap();
        match SystematicTable::load(&p) {
            Err(ConfigError::Table { line, message, .. }) => {
                assert_eq!(line, 1, "{message}");
                assert!(message.contains("no rows"), "{message}");
            }
            other => panic!("{other:?}"),
        }
        std::fs::write(&p, "angle,error\n0.0,1e-6\n3.0,2e-6\n").unwrap();
        let t = SystematicTable::load(&p).unwrap();
        assert_eq!(t.points().count(), 2);
    }
}
