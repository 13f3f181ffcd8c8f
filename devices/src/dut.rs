//! A virtual gyro under test (DUT) on its own pty: the second gyro a rate test calibrates
//! against the table (`ratebench sequence run --virtual`).
//!
//! It samples the simulated table's true rate at its own data rate, on its own thread, and
//! writes one plain ASCII line per sample, `t,rate` (its own time stamp, s, and its output) or
//! `rate`, in the unit of [`DutConfig::unit`]; or, with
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
//! # Its clock and its samples
//! The DUT has a clock of its own, counted from its start, which runs `clock_error_ppm` fast
//! against the host's monotonic clock (a crystal's error; default 0). Sample `k` (1-based)
//! stands for the instant its clock reads `k / rate_hz`, and carries the table's true rate at
//! that instant (the bench's [`TruthHistory`], interpolated between the physics steps, or
//! carried forward from the newest step when the physics is a little behind), whatever the
//! thread's lateness; its line's `t` (or its KVH frame's time stamp) is that reading. So the
//! stamp tells a receiver exactly when the sample was taken on the DUT's clock, and a receiver
//! that maps the DUT's clock to its own (offset and drift, as `sequence run` does) places the
//! sample where the truth was. Sampling the latest physics state when the thread wakes, with
//! the scheduled stamp (as it did before), put a sample up to a sleep's overshoot plus a
//! physics step away from its stamp, varying from line to line.
//!
//! A client that does not read loses lines (the pty is flushed, as a UART overruns); the DUT
//! never blocks.
//!
//! With `format = "canopen"` the same model is a CANopen node on the bench's CAN bus instead
//! ([`VirtualCanDut`], in `dut/can.rs`): its output goes out in a TPDO, one per SYNC.

use std::f64::consts::PI;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crate::DeviceError;
use crate::pty::{StableLink, discard_pending, open_pty};
use crate::truth::TruthHistory;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use ratebench_core::ConfigError;
use serde::Deserialize;

mod can;
mod eds;
pub use can::{CanDutLink, VirtualCanDut};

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
    /// A CANopen node on the bench's CAN bus answering each SYNC with a TPDO
    /// ([`VirtualCanDut`]); not a pty.
    #[serde(rename = "canopen")]
    Canopen,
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
/// format = "ascii"          # or "kvh": KVH 1775 format B frames, gyro Z the output;
///                           # or "canopen": a node on the CAN bus ([`VirtualCanDut`])
/// clock_error_ppm = 0.0     # how fast the DUT's clock runs against the host's, ppm
///                           # (|e| <= 1000; default 0; not for canopen, which has no clock)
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
    /// How fast the DUT's clock (its stamps) runs against the host's, ppm (a crystal's error).
    #[serde(default)]
    pub clock_error_ppm: f64,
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
            clock_error_ppm: 0.0,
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
        if !(self.clock_error_ppm.is_finite() && self.clock_error_ppm.abs() <= 1000.0) {
            return bad(
                "clock_error_ppm",
                self.clock_error_ppm,
                "a finite number in -1000..=1000",
            );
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
    /// The bias instability's standard deviation and correlation time, s.
    sigma_b: f64,
    tau_s: f64,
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
            sigma_b: c.bias_instability,
            tau_s: c.bias_correlation_s,
        }
    }

    /// The next sample's noise (samples at `rate_hz`).
    fn next(&mut self) -> f64 {
        self.bias = self.phi * self.bias + self.drive * normal(&mut self.rng);
        self.bias + self.white * normal(&mut self.rng)
    }

    /// The noise of a sample `dt_s` after the last (for a DUT sampled at irregular instants,
    /// e.g. on SYNC): the Gauss-Markov bias stepped over `dt_s`, the white noise per sample.
    fn next_after(&mut self, dt_s: f64) -> f64 {
        let phi = (-dt_s.max(0.0) / self.tau_s).exp();
        let drive = self.sigma_b * (1.0 - phi * phi).sqrt();
        self.bias = phi * self.bias + drive * normal(&mut self.rng);
        self.bias + self.white * normal(&mut self.rng)
    }
}

/// The virtual DUT's noise, draw by draw, as the DUT draws it from its seed: the `k`-th draw
/// is the noise of sample `k` (a DUT that skips samples when starved draws theirs too), so a
/// test that knows the DUT's parameters can take from each line the noise the DUT added to it,
/// and judge what is left: what the rest of the system (the table, the time bases, the dwell
/// cut) contributed.
#[derive(Debug, Clone)]
pub struct DutNoise(Noise);

impl DutNoise {
    /// The noise of the DUT `c` (its seed, white noise, bias instability, data rate).
    pub fn new(c: &DutConfig) -> Self {
        DutNoise(Noise::new(c))
    }

    /// The next sample's noise, output unit (before quantisation).
    pub fn next_draw(&mut self) -> f64 {
        self.0.next()
    }
}

/// The most skipped samples whose noise a starved DUT draws (their draws keep the noise of
/// sample `k` the `k`-th draw; past this a stop of hours is not replayed).
const MAX_SKIPPED_DRAWS: u64 = 1_000_000;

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
    let n = noise.next();
    with_noise(c, rate, n)
}

/// The output for the input `rate` with the noise `n`, quantised.
fn with_noise(c: &DutConfig, rate: f64, n: f64) -> f64 {
    let y = c.output(rate) + n;
    if c.quantization > 0.0 {
        (y / c.quantization).round() * c.quantization
    } else {
        y
    }
}

/// The bytes of sample `k` (1-based) at the input `rate`: a line, or a KVH frame.
fn bytes(c: &DutConfig, noise: &mut Noise, k: u64, rate: f64) -> Vec<u8> {
    match c.format {
        DutFormat::Ascii | DutFormat::Canopen => line(c, noise, k, rate).into_bytes(),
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

/// The table's true rate (rad/s) at a host instant, for the DUT's thread (`None`: no truth
/// there, taken as 0).
pub type TrueRate = Box<dyn FnMut(Instant) -> Option<f64> + Send>;

/// The true rate at an instant from the bench's history, as the virtual IMU samples it: waited
/// for while the physics is less than a step or two behind the instant (at most 20 ms, once
/// per stall of the physics, not per sample, as the IMU does), then
/// interpolated between the physics steps or carried forward from the newest.
pub fn rate_from_history(truth: TruthHistory) -> TrueRate {
    let mut behind = false;
    Box::new(move |at| {
        if behind {
            behind = truth
                .newest()
                .is_none_or(|n| n + crate::imu::STEP_AHEAD < at);
        } else if !truth.wait_near(at, crate::imu::STEP_AHEAD, crate::imu::MAX_STEP_WAIT) {
            behind = true;
        }
        truth.at_or_carried(at).map(|a| a.omega_rad_s)
    })
}

impl VirtualDut {
    /// Starts the DUT of `config` (checked) on a new pty, named by the stable link `link`,
    /// sampling the truth in `truth` (e.g. [`crate::VirtualBench::truth`]) at each sample's
    /// instant ([`rate_from_history`]).
    pub fn start(
        config: DutConfig,
        truth: TruthHistory,
        link: &Path,
    ) -> Result<VirtualDut, DeviceError> {
        Self::start_with(config, rate_from_history(truth), link)
    }

    /// [`VirtualDut::start`] with the true rate at an instant from `rate`.
    pub fn start_with(
        config: DutConfig,
        rate: TrueRate,
        link: &Path,
    ) -> Result<VirtualDut, DeviceError> {
        config.validate("(virtual DUT)")?;
        if config.format == DutFormat::Canopen {
            return Err(ConfigError::Invalid {
                file: "(virtual DUT)".into(),
                key: "format".into(),
                value: "canopen".into(),
                allowed: "ascii or kvh on a pty (a canopen DUT is a VirtualCanDut on the bus)"
                    .into(),
            }
            .into());
        }
        let pty = open_pty().map_err(|e| DeviceError::io("opening the DUT's pty", e))?;
        let stable = StableLink::new(link.to_path_buf());
        stable.point_to(&pty.slave).map_err(|e| {
            DeviceError::io(format!("linking {} to the DUT's pty", link.display()), e)
        })?;
        let stop = Arc::new(AtomicBool::new(false));
        let stop2 = stop.clone();
        // The DUT's clock starts now, not when its thread first runs.
        let clock = DutClock::new(&config, Instant::now());
        let thread = std::thread::Builder::new()
            .name("virtual-dut".into())
            .spawn(move || run(config, clock, pty, stable, rate, stop2))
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

/// The DUT's clock: sample `k` stands for the reading `k / rate_hz` of a clock started at
/// `start` and running `clock_error_ppm` fast, i.e. the host instant
/// `start + (k / rate_hz) / (1 + clock_error_ppm·1e-6)`.
#[derive(Debug, Clone, Copy)]
struct DutClock {
    start: Instant,
    /// Host seconds per sample.
    host_period_s: f64,
}

impl DutClock {
    fn new(c: &DutConfig, start: Instant) -> Self {
        DutClock {
            start,
            host_period_s: 1.0 / (c.rate_hz * (1.0 + c.clock_error_ppm * 1e-6)),
        }
    }

    /// The host instant sample `k` stands for.
    fn at(&self, k: u64) -> Instant {
        self.start + Duration::from_secs_f64(k as f64 * self.host_period_s)
    }

    /// The samples due by `now` (the last one's number).
    fn due(&self, now: Instant) -> u64 {
        (now.saturating_duration_since(self.start).as_secs_f64() / self.host_period_s) as u64
    }
}

fn run(
    config: DutConfig,
    clock: DutClock,
    pty: crate::pty::Pty,
    link: StableLink,
    mut rate: TrueRate,
    stop: Arc<AtomicBool>,
) {
    let to_unit = config.unit.per_rad_s();
    let mut noise = Noise::new(&config);
    let mut k: u64 = 0;
    let mut logged = false;
    while !stop.load(Ordering::Relaxed) {
        let now = Instant::now();
        let next = clock.at(k + 1);
        if now < next {
            std::thread::sleep((next - now).min(Duration::from_millis(5)));
            continue;
        }
        if now > next + crate::MAX_LAG {
            // Starved: skip to the present (the DUT's clock keeps counting the lost lines, and
            // their noise is drawn, so that sample k's noise stays the k-th draw).
            let skip_to = clock.due(now).max(k + 1) - 1;
            for _ in 0..(skip_to - k).min(MAX_SKIPPED_DRAWS) {
                noise.next();
            }
            k = skip_to;
        }
        k += 1;
        // The truth at the instant the sample stands for, not when the thread woke.
        let omega = rate(clock.at(k)).unwrap_or(0.0) * to_unit;
        let text = bytes(&config, &mut noise, k, omega);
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

    /// A table turning at `omega` rad/s from a second ago to 3.9 s on (the history keeps 5 s),
    /// a step every 100 ms.
    fn constant_truth(omega: f64) -> TruthHistory {
        let h = TruthHistory::default();
        let from = Instant::now() - Duration::from_secs(1);
        for i in 0..50u32 {
            let s = f64::from(i) * 0.1;
            h.push(from + Duration::from_secs_f64(s), omega * s, omega, 0.0);
        }
        h
    }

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
        let rx = constant_truth(0.5);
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

    /// On a ramp (1 rad/s² from a known instant), with the DUT's clock 300 ppm fast: every
    /// line's output is the truth at the host instant its stamp stands for, `start + t/(1 +
    /// 300e-6)`, for one `start` common to all lines (the DUT thread's start, between the two
    /// instants taken around `VirtualDut::start`), whatever the thread's lateness when it woke.
    /// The output is linear in the stamp with the slope `a/(1 + e)` and no scatter about that
    /// line: sampling the newest state when the thread wakes (the old DUT) scattered it by the
    /// wake-up's lateness, 1 ms of which is 1e-3 rad/s here.
    #[test]
    fn each_sample_is_the_truth_at_the_instant_of_its_stamp_on_the_duts_clock() {
        let dir = tempfile::tempdir().unwrap();
        let h = TruthHistory::default();
        let t0 = Instant::now();
        let a = 1.0;
        // Steps every ms from 0.1 s before now to 4 s on: θ = a·s²/2, ω = a·s (s from t0).
        for i in -100i64..4000 {
            let s = i as f64 * 1e-3;
            let at = if i < 0 {
                t0 - Duration::from_secs_f64(-s)
            } else {
                t0 + Duration::from_secs_f64(s)
            };
            h.push(at, 0.5 * a * s * s, a * s, a);
        }
        let c = DutConfig {
            unit: DutUnit::RadPerS,
            scale_factor: 1.0,
            asymmetry: 0.0,
            bias: 0.0,
            white_noise: 0.0,
            bias_instability: 0.0,
            rate_hz: 200.0,
            clock_error_ppm: 300.0,
            ..DutConfig::default()
        };
        let before = Instant::now();
        let dut = VirtualDut::start(c, h, &dir.path().join("dut")).unwrap();
        let after = Instant::now();
        let mut r = BufReader::new(std::fs::File::open(dut.path()).unwrap());
        let mut pts = Vec::new();
        while pts.len() < 300 {
            let mut l = String::new();
            r.read_line(&mut l).unwrap();
            let (t, y) = l.trim().split_once(',').unwrap();
            pts.push((t.parse::<f64>().unwrap(), y.parse::<f64>().unwrap()));
        }
        dut.shutdown();
        let scale = 1.0 + 300e-6;
        // y = a·(start − t0 + t/scale): each line gives start − t0; all the same, to the
        // lines' printed resolution (1 µs in t, 10 digits in y).
        let offs: Vec<f64> = pts.iter().map(|(t, y)| y / a - t / scale).collect();
        let (lo, hi) = offs
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), o| {
                (l.min(*o), h.max(*o))
            });
        assert!(
            hi - lo < 3e-6,
            "spread of start − t0 over the lines: {:.2e} s",
            hi - lo
        );
        let start_min = before.duration_since(t0).as_secs_f64();
        let start_max = after.duration_since(t0).as_secs_f64();
        assert!(
            lo > start_min - 2e-6 && hi < start_max + 2e-6,
            "start − t0 in [{lo}, {hi}], the DUT started in [{start_min}, {start_max}]"
        );
        // The clock error is in the stamps: over 1.5 s, 300 ppm is 450 µs of the DUT's time,
        // 450e-6 rad/s here; a DUT whose stamps ran at the host's rate would show it.
        let (t_a, y_a) = pts[0];
        let (t_b, y_b) = pts[pts.len() - 1];
        let slope = (y_b - y_a) / (t_b - t_a);
        assert!(
            (slope * scale - a).abs() < 2e-5,
            "slope {slope}, want {}",
            a / scale
        );
    }

    /// A noisy DUT's line `k` (its stamp `k/rate_hz`) carries the noise-free output plus the
    /// `k`-th draw of [`DutNoise`] from the same parameters: what a test takes off to see the
    /// rest of the system.
    #[test]
    fn the_noise_of_line_k_is_the_kth_draw_of_the_duts_noise() {
        let dir = tempfile::tempdir().unwrap();
        let c = DutConfig {
            white_noise: 0.01,
            bias_instability: 0.002,
            bias_correlation_s: 0.05,
            rate_hz: 200.0,
            seed: 7,
            ..DutConfig::default()
        };
        let dut =
            VirtualDut::start(c.clone(), constant_truth(0.5), &dir.path().join("dut")).unwrap();
        let mut r = BufReader::new(std::fs::File::open(dut.path()).unwrap());
        let mut lines = Vec::new();
        while lines.len() < 40 {
            let mut l = String::new();
            r.read_line(&mut l).unwrap();
            let (t, y) = l.trim().split_once(',').unwrap();
            let k = (t.parse::<f64>().unwrap() * c.rate_hz).round() as usize;
            lines.push((k, y.parse::<f64>().unwrap()));
        }
        dut.shutdown();
        let mut noise = DutNoise::new(&c);
        let draws: Vec<f64> = (0..lines.last().unwrap().0)
            .map(|_| noise.next_draw())
            .collect();
        let clean = c.output(0.5 * 180.0 / PI);
        for (k, y) in &lines {
            // to the line's 10 significant digits
            let n = y - clean;
            assert!(
                (n - draws[k - 1]).abs() < 1e-9 * clean.abs(),
                "line {k}: {n} vs {}",
                draws[k - 1]
            );
        }
        // Not a constant: the draws differ line to line.
        assert!((lines[0].1 - lines[1].1).abs() > 1e-6);
    }

    #[test]
    fn kvh_frames_on_the_pty_carry_the_output_and_the_dut_clock() {
        use std::io::Read;
        let dir = tempfile::tempdir().unwrap();
        let rx = constant_truth(-0.25);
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
