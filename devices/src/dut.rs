//! A virtual gyro under test (DUT) on its own pty: the second gyro a rate test calibrates
//! against the table (`ratebench sequence run --virtual`).
//!
//! It reads the simulated table's true rate ([`TrueState::omega_rad_s`]) at its own data rate,
//! on its own thread, and writes one plain ASCII line per sample, `t,rate` (its own time stamp,
//! s, and its output) or `rate`, in the unit of [`DutConfig::unit`]; or, with
//! `format = "kvh"`, one KVH 1775 format B frame per sample (its time stamp in µs, its output
//! as the gyro Z field's rate, in the unit's angle: rad or deg; the other fields 0, every
//! status bit valid). Its output, for an input
//! `ω` in that unit:
//!
//! ```text
//! y = bias + SF±·ω + quadratic·ω² + cubic·ω³ + b(t) + w,   SF± = SF·(1 ± asymmetry/2)
//! ```
//!
//! `SF₊` for `ω > 0`, `SF₋` for `ω < 0` (so `(SF₊ − SF₋)/SF = asymmetry`), `b(t)` a bias
//! instability (first-order Gauss-Markov: standard deviation `bias_instability`, correlation
//! time `bias_correlation_s`), `w` white noise (standard deviation `white_noise` per sample);
//! then rounded to a multiple of `quantization` (0: none). [`DutConfig::output`] is the
//! noise-free part, for a test that knows the DUT's true parameters. The noise is drawn from
//! `seed` (ChaCha8), so a run is reproducible up to the table's own motion.
//!
//! A client that does not read loses lines (the pty is flushed, as a UART overruns); the DUT
//! never blocks.

use std::f64::consts::PI;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use ratebench_core::ConfigError;
use serde::Deserialize;
use tokio::sync::watch;

use crate::DeviceError;
use crate::pty::{StableLink, discard_pending, open_pty};
use crate::runner::TrueState;

/// The unit of the DUT's input and output.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
pub enum DutUnit {
    /// Degrees per second (default).
    #[default]
    #[serde(rename = "deg/s")]
    DegPerS,
    /// Radians per second.
    #[serde(rename = "rad/s")]
    RadPerS,
}

impl DutUnit {
    /// Units per rad/s.
    pub fn per_rad_s(self) -> f64 {
        match self {
            DutUnit::DegPerS => 180.0 / PI,
            DutUnit::RadPerS => 1.0,
        }
    }
}

/// The columns of the DUT's lines.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
pub enum DutColumns {
    /// `t,rate` (default): the DUT's time stamp, s, and its output.
    #[default]
    #[serde(rename = "t,rate")]
    TimeRate,
    /// `rate`: the output only.
    #[serde(rename = "rate")]
    Rate,
}

/// What the DUT writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
pub enum DutFormat {
    /// ASCII lines, [`DutColumns`] (default).
    #[default]
    #[serde(rename = "ascii")]
    Ascii,
    /// KVH 1775 format B frames: gyro Z is the output (a rate), with the DUT's time stamp.
    #[serde(rename = "kvh")]
    Kvh,
}

/// The virtual DUT's true parameters (a TOML table; every key optional).
///
/// ```toml
/// unit = "deg/s"            # of the input and the output: "deg/s" (default) or "rad/s"
/// scale_factor = 1.0005     # SF, output per input (finite, != 0; default 1)
/// asymmetry = 50e-6         # (SF₊ − SF₋)/SF (|a| < 1; default 0)
/// quadratic = 1e-6          # output per input² (default 0)
/// cubic = 0.0               # output per input³ (default 0)
/// bias = 0.02               # output unit (default 0)
/// white_noise = 0.02        # standard deviation per sample, output unit (>= 0; default 0)
/// bias_instability = 0.002  # standard deviation of the Gauss-Markov bias, output unit (>= 0)
/// bias_correlation_s = 1.0  # its correlation time, s (> 0; default 1)
/// quantization = 0.0        # output resolution, output unit (>= 0; 0: none)
/// rate_hz = 100.0           # lines per second, 1..=2000 (default 100)
/// columns = "t,rate"        # or "rate" (ASCII lines)
/// format = "ascii"          # or "kvh": KVH 1775 format B frames, gyro Z the output
/// seed = 1                  # of the noise (default 1)
/// ```
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DutConfig {
    /// Unit of the input and output.
    #[serde(default)]
    pub unit: DutUnit,
    /// Scale factor, output per input.
    #[serde(default = "one")]
    pub scale_factor: f64,
    /// `(SF₊ − SF₋)/SF`.
    #[serde(default)]
    pub asymmetry: f64,
    /// Quadratic term, output per input².
    #[serde(default)]
    pub quadratic: f64,
    /// Cubic term, output per input³.
    #[serde(default)]
    pub cubic: f64,
    /// Bias, output unit.
    #[serde(default)]
    pub bias: f64,
    /// White noise, standard deviation per sample, output unit.
    #[serde(default)]
    pub white_noise: f64,
    /// Bias instability (Gauss-Markov), standard deviation, output unit.
    #[serde(default)]
    pub bias_instability: f64,
    /// Its correlation time, s.
    #[serde(default = "one_s")]
    pub bias_correlation_s: f64,
    /// Output resolution, output unit (0: none).
    #[serde(default)]
    pub quantization: f64,
    /// Lines per second.
    #[serde(default = "hundred")]
    pub rate_hz: f64,
    /// The columns of a line.
    #[serde(default)]
    pub columns: DutColumns,
    /// ASCII lines or KVH frames.
    #[serde(default)]
    pub format: DutFormat,
    /// Seed of the noise.
    #[serde(default = "seed_one")]
    pub seed: u64,
}

fn one() -> f64 {
    1.0
}
fn one_s() -> f64 {
    1.0
}
fn hundred() -> f64 {
    100.0
}
fn seed_one() -> u64 {
    1
}

impl Default for DutConfig {
    /// A DUT with the figures of the issue's honesty test: SF 1 + 500 ppm, 50 ppm asymmetry,
    /// a 0.02 °/s bias, 0.02 °/s white noise at 100 Hz and a 0.002 °/s bias instability over
    /// 1 s.
    fn default() -> Self {
        DutConfig {
            unit: DutUnit::DegPerS,
            scale_factor: 1.0005,
            asymmetry: 50e-6,
            quadratic: 0.0,
            cubic: 0.0,
            bias: 0.02,
            white_noise: 0.02,
            bias_instability: 0.002,
            bias_correlation_s: 1.0,
            quantization: 0.0,
            rate_hz: 100.0,
            columns: DutColumns::TimeRate,
            format: DutFormat::Ascii,
            seed: 1,
        }
    }
}

impl DutConfig {
    /// Parses and checks a DUT table; `file` names it in errors.
    pub fn from_toml(text: &str, file: &str) -> Result<Self, ConfigError> {
        let c: DutConfig = ratebench_core::config::parse_toml(text, file)?;
        c.validate(file)?;
        Ok(c)
    }

    /// Checks every value, naming the key, the value and what is allowed.
    pub fn validate(&self, file: &str) -> Result<(), ConfigError> {
        let bad = |key: &str, value: f64, allowed: &str| {
            Err(ConfigError::Invalid {
                file: file.to_string(),
                key: key.to_string(),
                value: value.to_string(),
                allowed: allowed.to_string(),
            })
        };
        if !(self.scale_factor.is_finite() && self.scale_factor != 0.0) {
            return bad(
                "scale_factor",
                self.scale_factor,
                "a finite, non-zero number",
            );
        }
        if !(self.asymmetry.is_finite() && self.asymmetry.abs() < 1.0) {
            return bad("asymmetry", self.asymmetry, "a finite number in (-1, 1)");
        }
        for (k, v) in [
            ("quadratic", self.quadratic),
            ("cubic", self.cubic),
            ("bias", self.bias),
        ] {
            if !v.is_finite() {
                return bad(k, v, "a finite number");
            }
        }
        for (k, v) in [
            ("white_noise", self.white_noise),
            ("bias_instability", self.bias_instability),
            ("quantization", self.quantization),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return bad(k, v, "a finite number >= 0");
            }
        }
        if !(self.bias_correlation_s.is_finite() && self.bias_correlation_s > 0.0) {
            return bad(
                "bias_correlation_s",
                self.bias_correlation_s,
                "a finite number > 0",
            );
        }
        if !(self.rate_hz.is_finite() && (1.0..=2000.0).contains(&self.rate_hz)) {
            return bad("rate_hz", self.rate_hz, "1..=2000");
        }
        Ok(())
    }

    /// The noise-free output for the input `rate` (in [`DutConfig::unit`]).
    pub fn output(&self, rate: f64) -> f64 {
        let sf = if rate > 0.0 {
            self.scale_factor * (1.0 + self.asymmetry / 2.0)
        } else {
            self.scale_factor * (1.0 - self.asymmetry / 2.0)
        };
        self.bias + sf * rate + self.quadratic * rate * rate + self.cubic * rate * rate * rate
    }
}

/// The DUT's noise: a Gauss-Markov bias and white noise, one step per sample.
#[derive(Debug, Clone)]
struct Noise {
    rng: ChaCha8Rng,
    bias: f64,
    phi: f64,
    drive: f64,
    white: f64,
}

impl Noise {
    fn new(c: &DutConfig) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(c.seed);
        let phi = (-1.0 / (c.rate_hz * c.bias_correlation_s)).exp();
        let bias = c.bias_instability * normal(&mut rng);
        Noise {
            rng,
            bias,
            phi,
            drive: c.bias_instability * (1.0 - phi * phi).sqrt(),
            white: c.white_noise,
        }
    }

    /// The next sample's noise.
    fn next(&mut self) -> f64 {
        self.bias = self.phi * self.bias + self.drive * normal(&mut self.rng);
        self.bias + self.white * normal(&mut self.rng)
    }
}

/// A standard normal deviate (Box-Muller).
fn normal(rng: &mut ChaCha8Rng) -> f64 {
    let u1: f64 = 1.0 - rng.random::<f64>();
    let u2: f64 = rng.random::<f64>();
    (-2.0 * u1.ln()).sqrt() * (2.0 * PI * u2).cos()
}

/// The line of sample `k` (1-based) at the input `rate`, noise included.
fn line(c: &DutConfig, noise: &mut Noise, k: u64, rate: f64) -> String {
    let y = sample(c, noise, rate);
    match c.columns {
        DutColumns::TimeRate => format!("{:.6},{y:.9e}\n", k as f64 / c.rate_hz),
        DutColumns::Rate => format!("{y:.9e}\n"),
    }
}

/// The output for the input `rate`, noise and quantisation included.
fn sample(c: &DutConfig, noise: &mut Noise, rate: f64) -> f64 {
    let y = c.output(rate) + noise.next();
    if c.quantization > 0.0 {
        (y / c.quantization).round() * c.quantization
    } else {
        y
    }
}

/// The bytes of sample `k` (1-based) at the input `rate`: a line, or a KVH frame.
fn bytes(c: &DutConfig, noise: &mut Noise, k: u64, rate: f64) -> Vec<u8> {
    match c.format {
        DutFormat::Ascii => line(c, noise, k, rate).into_bytes(),
        DutFormat::Kvh => {
            let y = sample(c, noise, rate);
            let frame = ratebench_kvh::Frame {
                gyro: [0.0, 0.0, y as f32],
                accel: [0.0; 3],
                status: ratebench_kvh::Status::NORMAL,
                sequence: ratebench_kvh::Sequence::wrapping(k),
                temperature: 25,
                // The DUT's clock in µs, wrapping at 2^32 as a KVH's counter does.
                timestamp_us: Some((k as f64 / c.rate_hz * 1e6).round() as u64 as u32),
            };
            let mut out = Vec::with_capacity(frame.encoded_len());
            frame.encode(&mut out);
            out
        }
    }
}

/// A running virtual DUT.
#[derive(Debug)]
pub struct VirtualDut {
    path: PathBuf,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl VirtualDut {
    /// Starts the DUT of `config` (checked) on a new pty, named by the stable link `link`,
    /// reading the truth from `truth` (e.g. [`crate::VirtualBench::subscribe`]).
    pub fn start(
        config: DutConfig,
        truth: watch::Receiver<TrueState>,
        link: &Path,
    ) -> Result<VirtualDut, DeviceError> {
        config.validate("(virtual DUT)")?;
        let pty = open_pty().map_err(|e| DeviceError::io("opening the DUT's pty", e))?;
        let stable = StableLink::new(link.to_path_buf());
        stable.point_to(&pty.slave).map_err(|e| {
            DeviceError::io(format!("linking {} to the DUT's pty", link.display()), e)
        })?;
        let stop = Arc::new(AtomicBool::new(false));
        let stop2 = stop.clone();
        let thread = std::thread::Builder::new()
            .name("virtual-dut".into())
            .spawn(move || run(config, pty, stable, truth, stop2))
            .map_err(|e| DeviceError::io("starting the DUT's thread", e))?;
        Ok(VirtualDut {
            path: link.to_path_buf(),
            stop,
            thread: Some(thread),
        })
    }

    /// The DUT's stable serial path (open it at any baud rate).
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Stops the DUT, waits for its thread and removes its link.
    pub fn shutdown(mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for VirtualDut {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
    }
}

fn run(
    config: DutConfig,
    pty: crate::pty::Pty,
    link: StableLink,
    truth: watch::Receiver<TrueState>,
    stop: Arc<AtomicBool>,
) {
    let period = Duration::from_secs_f64(1.0 / config.rate_hz);
    let to_unit = config.unit.per_rad_s();
    let mut noise = Noise::new(&config);
    let mut k: u64 = 0;
    let mut next = Instant::now() + period;
    let mut logged = false;
    while !stop.load(Ordering::Relaxed) {
        let now = Instant::now();
        if now < next {
            std::thread::sleep((next - now).min(Duration::from_millis(5)));
            continue;
        }
        if now > next + crate::MAX_LAG {
            // Starved: skip to the present (the DUT's clock keeps counting the lost lines).
            let behind = ((now - next).as_secs_f64() * config.rate_hz) as u64;
            k += behind;
            next += period * behind as u32;
        }
        k += 1;
        next += period;
        let rate = truth.borrow().omega_rad_s * to_unit;
        let text = bytes(&config, &mut noise, k, rate);
        match (&pty.master).write(&text) {
            Ok(n) if n == text.len() => {}
            Ok(_) => discard_pending(&pty.master),
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => discard_pending(&pty.master),
            Err(e) => {
                if !logged {
                    tracing::warn!(device = "dut", "writing to the pty: {e}");
                    logged = true;
                }
            }
        }
    }
    link.remove();
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::{BufRead, BufReader};

    #[test]
    fn the_output_has_the_configured_scale_factors_bias_and_terms() {
        let c = DutConfig {
            scale_factor: 2.0,
            asymmetry: 0.1,
            quadratic: 0.01,
            cubic: 0.001,
            bias: 0.5,
            ..DutConfig::default()
        };
        assert_eq!(c.output(0.0), 0.5);
        let p = c.output(10.0);
        assert!((p - (0.5 + 2.1 * 10.0 + 1.0 + 1.0)).abs() < 1e-12, "{p}");
        let n = c.output(-10.0);
        assert!((n - (0.5 - 1.9 * 10.0 + 1.0 - 1.0)).abs() < 1e-12, "{n}");
    }

    #[test]
    fn bad_values_are_refused_naming_the_key() {
        for (text, key) in [
            ("scale_factor = 0.0", "scale_factor"),
            ("asymmetry = 1.5", "asymmetry"),
            ("white_noise = -1.0", "white_noise"),
            ("rate_hz = 0.5", "rate_hz"),
            ("bias_correlation_s = 0.0", "bias_correlation_s"),
        ] {
            let e = DutConfig::from_toml(text, "dut.toml")
                .unwrap_err()
                .to_string();
            assert!(e.contains(key) && e.contains("dut.toml"), "{text}: {e}");
        }
        let e = DutConfig::from_toml("scale = 1.0", "dut.toml").unwrap_err();
        assert!(e.to_string().contains("scale"), "{e}");
        assert_eq!(
            DutConfig::from_toml("", "dut.toml").unwrap().scale_factor,
            1.0
        );
    }

    #[test]
    fn the_noise_has_the_configured_white_and_bias_deviations() {
        let c = DutConfig {
            white_noise: 0.1,
            bias_instability: 0.0,
            ..DutConfig::default()
        };
        let mut n = Noise::new(&c);
        let xs: Vec<f64> = (0..20_000).map(|_| n.next()).collect();
        let mean = xs.iter().sum::<f64>() / xs.len() as f64;
        let sd = (xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / xs.len() as f64).sqrt();
        assert!(mean.abs() < 0.005, "{mean}");
        assert!((sd - 0.1).abs() < 0.003, "{sd}");
        // A Gauss-Markov bias alone: its standard deviation, and correlated over a sample.
        let c = DutConfig {
            white_noise: 0.0,
            bias_instability: 0.05,
            bias_correlation_s: 0.1,
            ..DutConfig::default()
        };
        let mut n = Noise::new(&c);
        let xs: Vec<f64> = (0..200_000).map(|_| n.next()).collect();
        let sd = (xs.iter().map(|x| x * x).sum::<f64>() / xs.len() as f64).sqrt();
        assert!((sd - 0.05).abs() < 0.005, "{sd}");
        let lag1 = xs.windows(2).map(|w| w[0] * w[1]).sum::<f64>() / xs.len() as f64;
        let rho = lag1 / (sd * sd);
        assert!((rho - (-0.1f64).exp()).abs() < 0.02, "{rho}");
    }

    #[test]
    fn lines_on_the_pty_carry_the_true_rate_through_the_model() {
        let dir = tempfile::tempdir().unwrap();
        let state = TrueState {
            omega_rad_s: 0.5,
            ..TrueState::default()
        };
        let (_tx, rx) = watch::channel(state);
        let c = DutConfig {
            white_noise: 0.0,
            bias_instability: 0.0,
            quantization: 1e-3,
            rate_hz: 200.0,
            ..DutConfig::default()
        };
        let dut = VirtualDut::start(c.clone(), rx, &dir.path().join("dut")).unwrap();
        let f = std::fs::File::open(dut.path()).unwrap();
        let mut r = BufReader::new(f);
        let mut last_t = 0.0;
        for _ in 0..20 {
            let mut l = String::new();
            r.read_line(&mut l).unwrap();
            let (t, y) = l.trim().split_once(',').unwrap();
            let (t, y): (f64, f64) = (t.parse().unwrap(), y.parse().unwrap());
            assert!(t > last_t, "{l}");
            last_t = t;
            let want = (c.output(0.5 * 180.0 / PI) / 1e-3).round() * 1e-3;
            assert!((y - want).abs() < 1e-9, "{y} vs {want}");
        }
        dut.shutdown();
        assert!(!dir.path().join("dut").exists());
    }

    #[test]
    fn kvh_frames_on_the_pty_carry_the_output_and_the_dut_clock() {
        use std::io::Read;
        let dir = tempfile::tempdir().unwrap();
        let state = TrueState {
            omega_rad_s: -0.25,
            ..TrueState::default()
        };
        let (_tx, rx) = watch::channel(state);
        let c = DutConfig {
            white_noise: 0.0,
            bias_instability: 0.0,
            rate_hz: 200.0,
            format: DutFormat::Kvh,
            ..DutConfig::default()
        };
        let dut = VirtualDut::start(c.clone(), rx, &dir.path().join("dut")).unwrap();
        let mut f = std::fs::File::open(dut.path()).unwrap();
        let mut dec = ratebench_kvh::StreamDecoder::new(ratebench_kvh::Decoder::with_formats(
            ratebench_kvh::Formats::OnlyB,
        ));
        let mut frames = Vec::new();
        let mut buf = [0u8; 256];
        while frames.len() < 20 {
            let n = f.read(&mut buf).unwrap();
            dec.feed(&buf[..n], |fr| frames.push(fr));
        }
        let want = c.output(-0.25 * 180.0 / PI) as f32;
        let mut last = None;
        for fr in &frames {
            assert_eq!(fr.field(ratebench_kvh::Field::GyroZ), Some(want));
            // 200 Hz: the DUT's clock steps 5000 µs a frame (a multiple when the thread was
            // starved and skipped samples).
            let ts = fr.timestamp_us.expect("format B");
            if let Some(l) = last {
                let d = ts.wrapping_sub(l);
                assert!(d > 0 && d % 5000 == 0, "{d} µs: {frames:?}");
            }
            last = Some(ts);
        }
        dut.shutdown();
    }
}
