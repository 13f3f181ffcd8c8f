//! The virtual KVH 1775 IMU: frames from the simulated gyro (and accelerometers) on a pty,
//! paced by the IMU's own clock on a dedicated thread.
//!
//! Its two modes (see [`ratebench_kvh::command`]): in normal mode it sends binary frames and
//! listens for `=CONFIG,1` and `?BIT` (the BIT message follows the next frame; other input is
//! ignored); in configuration mode the binary output stops and it answers `=CONFIG,0|1`,
//! `?CONFIG`, `?BIT`, `=DR`/`?DR` (the new rate takes effect when it returns to normal mode),
//! `=BAUD`/`?BAUD` (stored; a pty has no line rate), `?TEMP`, and `INVALID,<line>` to anything
//! else. The rate at start is the profile's `rate_hz`.
//!
//! The X and Y gyros (and the accelerometers not taken from the bench's channels: X/Y when the
//! IMU is on the axis, Z always) carry white noise of the bench's gyro and tangential
//! accelerometer channels (their `sigma` per bench sample, scaled to the IMU's rate), around 0
//! (gyros) and (0, 0, 1 g).
//!
//! # Its clock and its samples
//! The IMU's clock is the host's monotonic clock, counted from its power-on (the bench's start,
//! or its return after a vanish). Frame `k` stands for the instant `k / rate_hz` after power-on
//! (absolute deadlines, so lateness does not accumulate), and carries the bench's sensors
//! sampled at that instant: the true rate, angle and acceleration there (interpolated between
//! the physics steps, [`crate::TruthHistory`], or carried forward from the newest step by its
//! rate and acceleration when that is at most [`STEP_AHEAD`] before the instant, so that the
//! frame goes out at once, as a real IMU's does; a physics thread later than that is waited for,
//! up to [`MAX_STEP_WAIT`] once per stall of the physics, not per frame, then carried forward
//! all the same), put through
//! the gyro's (and, with `accel_at_radius`, the accelerometers') error laws with a new noise
//! draw per frame ([`ratebench_sim::SensorBank`], its own random stream). So no frame repeats
//! a reading, and frame `k`'s values are the truth at frame `k`'s instant, whatever the
//! thread's and the physics' lateness. The white noise's sigma is the bench's per sample,
//! divided by `√(f_s / rate_hz)` when the IMU is slower than the bench's sample rate `f_s`
//! (it averages over its longer period); at a faster rate it stays the bench's.
//!
//! Format B's time stamp is that instant on the IMU's clock, in µs (wrapping at 2^32, as the
//! IMU's counter does): always a whole number of frame periods since power-on (after
//! configuration mode or a new rate, output resumes on that grid), so it tells a receiver
//! exactly when the frame's sample was taken, however late the frame is written and read.
//! A power-on (the return after a vanish) restarts the counter at 0.
//!
//! If the thread falls more than half a second behind (a stopped process), it skips to the
//! present; the skipped frames' sequence numbers are not sent, so a decoder counts them as a
//! gap, and they are counted as overruns. A pty does not pace bytes, and a client that does not
//! read lets the pty fill: then what the pty holds is discarded (a UART overrun, counted) and
//! the device goes on. The bench's oscillator scale `M_osc` acts on the simulator's own sample
//! clock, not on the IMU's.

use std::io::Write;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use rand::Rng;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use ratebench_core::SampleRow;
use ratebench_kvh::command::{BitMessage, Command, CommandError, Reply};
use ratebench_kvh::{Frame, HEADER_A, Sequence, Status};
use ratebench_sim::SensorBank;

use crate::DeviceError;
use crate::config::{GyroOutput, ImuConfig, KvhFormat};
use crate::faults::{Fate, FaultHandle, garbage};
use crate::pty::{StableLink, discard_pending, open_pty, peer_baud};
use crate::truth::TruthHistory;

/// The longest the thread sleeps at once, so it notices stop and fault commands.
const MAX_SLEEP: Duration = Duration::from_millis(20);
/// How far behind the thread may fall before it skips to the present.
const MAX_LAG: Duration = Duration::from_millis(500);

/// White noise of the axes the bench does not simulate, per bench sample.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub(crate) struct Noise {
    /// Gyro X/Y, rad/s.
    pub(crate) gyro_rad_s: f64,
    /// Accelerometers, g.
    pub(crate) accel_g: f64,
    /// The bench's sample rate, Hz (the sigmas are per sample at this rate).
    pub(crate) sample_rate_hz: f64,
}

/// A standard normal draw (Box–Muller).
fn gauss(rng: &mut ChaCha8Rng) -> f64 {
    let u1: f64 = rng.random::<f64>().max(f64::MIN_POSITIVE);
    let u2: f64 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// The values of one frame from the bench's state.
pub(crate) struct FrameMaker {
    config: ImuConfig,
    /// rad/s per unit of the bench's gyro channel.
    gyro_to_rad_s: f64,
    period_s: f64,
    noise: Noise,
}

impl FrameMaker {
    #[cfg(test)]
    pub(crate) fn new(config: ImuConfig, gyro_to_rad_s: f64) -> Self {
        Self::with_noise(config, gyro_to_rad_s, Noise::default())
    }

    pub(crate) fn with_noise(config: ImuConfig, gyro_to_rad_s: f64, noise: Noise) -> Self {
        let period_s = 1.0 / config.rate_hz;
        FrameMaker {
            config,
            gyro_to_rad_s,
            period_s,
            noise,
        }
    }

    /// The same IMU at another data rate.
    fn at_rate(&self, rate_hz: f64) -> Self {
        let mut c = self.config.clone();
        c.rate_hz = rate_hz;
        Self::with_noise(c, self.gyro_to_rad_s, self.noise)
    }

    /// Frame number `k` carrying `sample`, without noise on the other axes, its time stamp `k`
    /// periods.
    #[cfg(test)]
    pub(crate) fn frame(&self, k: u64, sample: &SampleRow) -> Frame {
        self.frame_at(
            k,
            (k as f64 * self.period_s * 1e6).round() as u64,
            sample,
            None,
        )
    }

    /// The factor on a per-sample sigma of the bench for one frame: averaging over a frame
    /// period longer than the bench's sample period shrinks it.
    fn sigma_scale(&self) -> f64 {
        1.0 / (self.noise.sample_rate_hz * self.period_s).max(1.0).sqrt()
    }

    /// Frame number `k` at device time `t_us` (µs since power-on) carrying `sample` (the bench's
    /// sensors at that instant: gyro in the bench's gyro unit, accelerometers in g), with the
    /// other axes' noise drawn from `rng`.
    pub(crate) fn frame_at(
        &self,
        k: u64,
        t_us: u64,
        sample: &SampleRow,
        mut rng: Option<&mut ChaCha8Rng>,
    ) -> Frame {
        let per_frame = 1.0 / self.sigma_scale();
        let mut draw = |sigma: f64| match rng.as_deref_mut() {
            Some(r) if sigma > 0.0 => gauss(r) * sigma / per_frame,
            _ => 0.0,
        };
        let unit = self.config.gyro_angle_unit.per_rad()
            * match self.config.gyro_output {
                GyroOutput::Rate => 1.0,
                GyroOutput::DeltaAngle => self.period_s,
            };
        let gx = draw(self.noise.gyro_rad_s) * unit;
        let gy = draw(self.noise.gyro_rad_s) * unit;
        let (ax, ay, az) = (
            draw(self.noise.accel_g),
            draw(self.noise.accel_g),
            1.0 + draw(self.noise.accel_g),
        );
        let mut status = Status::NORMAL;
        let gyro_z = match sample.gyro {
            Some(g) => {
                let rate = g * self.gyro_to_rad_s * self.config.gyro_angle_unit.per_rad();
                match self.config.gyro_output {
                    GyroOutput::Rate => rate,
                    GyroOutput::DeltaAngle => rate * self.period_s,
                }
            }
            None => {
                status = status.with_gyro_valid(ratebench_kvh::Axis::Z, false);
                0.0
            }
        };
        let accel = if self.config.accel_at_radius {
            let mut axis = |v: Option<f64>, a| match v {
                Some(g) => g as f32,
                None => {
                    status = status.with_accel_valid(a, false);
                    0.0
                }
            };
            [
                axis(sample.accel_tangential, ratebench_kvh::Axis::X),
                axis(sample.accel_centripetal, ratebench_kvh::Axis::Y),
                az as f32,
            ]
        } else {
            [ax as f32, ay as f32, az as f32]
        };
        let timestamp_us = match self.config.format {
            KvhFormat::A => None,
            // The device clock in µs, wrapping at 2^32 as the IMU's counter does.
            KvhFormat::B => Some(t_us as u32),
        };
        Frame {
            gyro: [gx as f32, gy as f32, gyro_z as f32],
            accel,
            status,
            sequence: Sequence::wrapping(k),
            temperature: self.config.temperature,
            timestamp_us,
        }
    }
}

/// What the bench keeps of the IMU.
pub(crate) struct ImuTask {
    pub(crate) thread: JoinHandle<()>,
    pub(crate) link: PathBuf,
    pub(crate) peer_baud: Arc<Mutex<Option<String>>>,
}

/// How long a frame waits for a late physics thread to come near its instant (then the newest
/// step is carried forward). A frame that waited goes out late, with its instant in its time
/// stamp; the service drops it if its window was already cut. Longer waits (250 ms) made the
/// gyro's samples late in bursts on a loaded host, and the closed loop worse.
///
/// One wait per stall of the physics, not one per frame: once a frame has waited this long in
/// vain, the frames after it do not wait (they carry the newest step forward and go out on
/// time) until the physics is near a frame's instant again. Waits per frame chained: a physics
/// thread starved for 200 ms held the IMU to one frame per 20 ms, each later than the last, and
/// the service dropped them all as late (the gyro's windows empty for 230 ms, issue 14).
pub(crate) const MAX_STEP_WAIT: Duration = Duration::from_millis(20);
/// How far before a frame's instant the newest physics step may be for the frame to go out
/// without waiting (the truth carried forward from it by its rate and acceleration).
pub(crate) const STEP_AHEAD: Duration = Duration::from_millis(2);

/// The IMU's sensors: the bench's truth sampled at a frame's instant through the error laws.
pub(crate) struct Sampler {
    truth: TruthHistory,
    bank: SensorBank,
    /// Take the accelerometers from the bench (`accel_at_radius`).
    accels: bool,
    /// A frame waited [`MAX_STEP_WAIT`] for the physics in vain, and the physics has not been
    /// near a frame's instant since: the frames do not wait.
    physics_behind: bool,
    /// Frames that waited [`MAX_STEP_WAIT`] in vain.
    pub(crate) waits_timed_out: u64,
    /// How far the last sample's instant was past the newest physics step (zero: between two
    /// steps, interpolated), for the frame trace.
    ahead: Duration,
}

impl Sampler {
    pub(crate) fn new(truth: TruthHistory, bank: SensorBank, accels: bool) -> Self {
        Sampler {
            truth,
            bank,
            accels,
            physics_behind: false,
            waits_timed_out: 0,
            ahead: Duration::ZERO,
        }
    }

    /// The truth at `at`: waited for (at most [`MAX_STEP_WAIT`], and not while the physics is
    /// known to be behind), then interpolated or carried forward.
    fn truth_at(&mut self, at: Instant) -> Option<crate::truth::TruthAt> {
        if self.physics_behind {
            let near = self.truth.newest().is_some_and(|n| n + STEP_AHEAD >= at);
            self.physics_behind = !near;
        } else if !self.truth.wait_near(at, STEP_AHEAD, MAX_STEP_WAIT) {
            self.physics_behind = true;
            self.waits_timed_out += 1;
        }
        self.ahead = self
            .truth
            .newest()
            .map_or(Duration::ZERO, |n| at.saturating_duration_since(n));
        self.truth.at_or_carried(at)
    }

    /// The sample of the instant `at` (frames `period_s` apart, the white noise's sigma times
    /// `scale`): every channel `None` (sent as invalid) before the physics' first step. A
    /// physics still more than [`STEP_AHEAD`] behind after [`MAX_STEP_WAIT`] is carried forward
    /// ([`TruthHistory::at_or_carried`]): sending such frames invalid instead was tried, and at
    /// load 13 it left whole windows without a gyro sample (the physics thread is then behind
    /// by more than 22 ms for long stretches).
    fn sample(&mut self, at: Instant, period_s: f64, scale: f64) -> SampleRow {
        let Some(t) = self.truth_at(at) else {
            return SampleRow::default();
        };
        let gyro = self.bank.gyro(t.omega_rad_s, period_s, scale);
        let (accel_tangential, accel_centripetal) = if self.accels {
            (
                self.bank.tangential(t.epsilon_rad_s2, scale),
                self.bank.centripetal(t.omega_rad_s, scale),
            )
        } else {
            (None, None)
        };
        SampleRow {
            gyro,
            accel_tangential,
            accel_centripetal,
            omega_true: Some(t.omega_rad_s),
            ..SampleRow::default()
        }
    }
}

/// The first instant on the IMU's frame grid (`start` + whole periods) after `now`.
fn next_on_grid(start: Instant, now: Instant, period: Duration) -> Instant {
    let p = period.as_nanos().max(1);
    let n = now.saturating_duration_since(start).as_nanos() / p + 1;
    start + Duration::from_nanos((n * p).min(u128::from(u64::MAX)) as u64)
}

/// Creates the pty, points the stable link at it, and starts the IMU's thread.
// Private: the IMU's parts.
#[allow(clippy::too_many_arguments)]
pub(crate) fn spawn(
    config: ImuConfig,
    gyro_to_rad_s: f64,
    noise: Noise,
    link: StableLink,
    faults: FaultHandle,
    sampler: Sampler,
    stop: Arc<AtomicBool>,
    seed: u64,
) -> Result<ImuTask, DeviceError> {
    let pty = open_pty().map_err(|e| DeviceError::io("opening the IMU's pty", e))?;
    link.point_to(&pty.slave).map_err(|e| {
        DeviceError::io(
            format!("linking {} to the IMU's pty", link.path().display()),
            e,
        )
    })?;
    let path = link.path().to_path_buf();
    let peer = Arc::new(Mutex::new(None));
    let maker = FrameMaker::with_noise(config.clone(), gyro_to_rad_s, noise);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(crate::stream::IMU);
    let peer2 = peer.clone();
    let thread = std::thread::Builder::new()
        .name("virtual-kvh".into())
        .spawn(move || run(maker, pty, link, faults, sampler, stop, rng, peer2))
        .map_err(|e| DeviceError::io("starting the IMU's thread", e))?;
    Ok(ImuTask {
        thread,
        link: path,
        peer_baud: peer,
    })
}

/// The IMU's command side: its mode, the settings commands change, and the bytes of a line
/// being received.
struct Console {
    config_mode: bool,
    rate_hz: f64,
    baud: u32,
    temperature: i16,
    line: Vec<u8>,
    /// A `?BIT` in normal mode: the BIT message follows the next frame.
    bit_due: bool,
    /// The data rate changed: the frame maker takes it when output resumes.
    rate_changed: bool,
}

impl Console {
    fn new(config: &ImuConfig) -> Self {
        Console {
            config_mode: false,
            rate_hz: config.rate_hz,
            baud: 921_600,
            temperature: config.temperature,
            line: Vec::new(),
            bit_due: false,
            rate_changed: false,
        }
    }

    /// Bytes received: the replies to every complete line, appended to `out`.
    fn input(&mut self, bytes: &[u8], out: &mut Vec<u8>) {
        for &b in bytes {
            if b == b'\r' || b == b'\n' {
                if !self.line.is_empty() {
                    let line = String::from_utf8_lossy(&self.line).into_owned();
                    self.line.clear();
                    self.command(&line, out);
                }
            } else if self.line.len() < 256 {
                self.line.push(b);
            }
        }
    }

    fn command(&mut self, line: &str, out: &mut Vec<u8>) {
        let reply = |r: Reply, out: &mut Vec<u8>| out.extend_from_slice(r.line().as_bytes());
        let cmd = match Command::parse(line) {
            Ok(c) => c,
            // Normal mode ignores what it does not act on.
            Err(_) if !self.config_mode => return,
            Err(CommandError::Unknown(_)) | Err(CommandError::BadParameter { .. }) => {
                reply(Reply::Invalid(line.trim().to_string()), out);
                return;
            }
        };
        if !self.config_mode {
            match cmd {
                Command::Config(true) => {
                    self.config_mode = true;
                    reply(Reply::Config(true), out);
                }
                Command::Bit => self.bit_due = true,
                _ => {}
            }
            return;
        }
        match cmd {
            Command::Config(on) => {
                self.config_mode = on;
                reply(Reply::Config(on), out);
            }
            Command::QueryConfig => reply(Reply::Config(true), out),
            Command::Bit => out.extend_from_slice(&BitMessage::ALL_PASSED.encode()),
            Command::SetDataRate(r) => {
                self.rate_hz = f64::from(r);
                self.rate_changed = true;
                reply(Reply::DataRate(r), out);
            }
            Command::QueryDataRate => reply(Reply::DataRate(self.rate_hz.round() as u16), out),
            Command::SetBaud(b) => {
                self.baud = b;
                reply(Reply::Baud(b), out);
            }
            Command::QueryBaud => reply(Reply::Baud(self.baud), out),
            Command::QueryTemp => reply(Reply::Temp(f32::from(self.temperature)), out),
        }
    }
}

/// Writes `buf` to the pty; a full pty (a client that does not read) is discarded and counted.
fn write_out(p: &crate::pty::Pty, buf: &[u8], faults: &FaultHandle, logged: &mut bool) {
    if buf.is_empty() {
        return;
    }
    match (&p.master).write(buf) {
        Ok(n) if n == buf.len() => {}
        Ok(_) => {
            // Part of it fit: the client does not read and the pty is full.
            discard_pending(&p.master);
            faults.count(|c| c.overruns += 1);
        }
        Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
            // The client does not read: discard what the pty holds, as a UART overruns.
            discard_pending(&p.master);
            faults.count(|c| c.overruns += 1);
        }
        Err(e) => {
            if !*logged {
                tracing::warn!(device = "imu", "writing to the pty: {e}");
                *logged = true;
            }
        }
    }
}

/// A vanish the faults asked for (the pty closed, the link removed), or the pty re-created
/// when its time `back_at` has come; `true` if it came back (a power-on).
fn vanish_and_return(
    link: &StableLink,
    faults: &FaultHandle,
    pty: &mut Option<crate::pty::Pty>,
    back_at: &mut Option<Instant>,
    now: Instant,
) -> bool {
    if let Some(d) = faults.take_vanish() {
        *pty = None;
        link.remove();
        faults.set_vanished(true);
        *back_at = Some(now + d);
        tracing::info!(device = "imu", "vanished for {d:?}");
    }
    if back_at.is_some_and(|t| now >= t) {
        match open_pty().and_then(|p| link.point_to(&p.slave).map(|()| p)) {
            Ok(p) => {
                tracing::info!(device = "imu", "back on {}", p.slave.display());
                *pty = Some(p);
                *back_at = None;
                faults.set_vanished(false);
                return true;
            }
            Err(e) => {
                tracing::warn!(device = "imu", "cannot re-create the pty: {e}; retrying");
                *back_at = Some(now + Duration::from_millis(100));
            }
        }
    }
    false
}

/// The bytes of `frame` into `buf` as the faults decide (garbage before it, a damaged CRC);
/// `false` if the frame is dropped.
fn frame_with_faults(
    frame: &Frame,
    faults: &FaultHandle,
    rng: &mut ChaCha8Rng,
    buf: &mut Vec<u8>,
) -> bool {
    match faults.fate(rng) {
        Fate::Drop | Fate::Stalled => return false,
        Fate::Send {
            garbage: burst,
            corrupt,
        } => {
            if let Some(n) = burst {
                // Never the header's first byte, so the garbage cannot start a frame.
                garbage(rng, n, (HEADER_A >> 24) as u8, buf);
            }
            let (bytes, len) = frame.to_array();
            let at = buf.len();
            buf.extend_from_slice(&bytes[..len]);
            if corrupt {
                // Flip bits of the CRC: the frame fails its check.
                buf[at + len - 1] ^= 0xA5;
            }
        }
    }
    true
}

/// Traces a frame about to go out (target `ratebench_devices::latch`, level trace, as the CAN
/// nodes' latches; issue 14), so that a run's frames can be set against the service's stamps
/// and the truth: `behind_ns`, how long before the event the frame's instant `due` was (a
/// subscriber takes the instant of the event, less that); `imu_device_us`, its time stamp before
/// the 32-bit wrap (µs since power-on); `omega`, the true rate it sampled (absent before the
/// physics' first step); `ahead_ns`, how far `due` was past the newest physics step (zero:
/// interpolated between two steps; else carried forward from the newest).
fn trace_frame(due: Instant, t_us: u64, sample: &SampleRow, ahead: Duration) {
    if tracing::enabled!(target: "ratebench_devices::latch", tracing::Level::TRACE) {
        tracing::trace!(
            target: "ratebench_devices::latch",
            behind_ns = Instant::now().saturating_duration_since(due).as_nanos() as u64,
            imu_device_us = t_us,
            omega = sample.omega_true,
            ahead_ns = ahead.as_nanos() as u64,
            "imu frame"
        );
    }
}

// Private: the thread's state, moved in once.
#[allow(clippy::too_many_arguments)]
fn run(
    mut maker: FrameMaker,
    pty: crate::pty::Pty,
    link: StableLink,
    faults: FaultHandle,
    mut sampler: Sampler,
    stop: Arc<AtomicBool>,
    mut rng: ChaCha8Rng,
    peer: Arc<Mutex<Option<String>>>,
) {
    let mut period = Duration::from_secs_f64(maker.period_s);
    let mut noise_rng = rng.clone();
    noise_rng.set_stream(crate::stream::IMU + 1000);
    let mut pty = Some(pty);
    let mut back_at: Option<Instant> = None;
    // Power-on: the device clock's zero.
    let mut start = Instant::now();
    let mut k: u64 = 0;
    let mut next = start + period;
    let mut buf = Vec::with_capacity(128);
    let mut replies = Vec::with_capacity(128);
    let mut input = [0u8; 256];
    let mut console = Console::new(&maker.config);
    let mut last_baud_check = start;
    let mut write_error_logged = false;
    while !stop.load(Ordering::Relaxed) {
        let now = Instant::now();
        if vanish_and_return(&link, &faults, &mut pty, &mut back_at, now) {
            // Power-on: normal mode at the configured rate, the clock from 0.
            console = Console::new(&maker.config);
            maker = maker.at_rate(console.rate_hz);
            period = Duration::from_secs_f64(maker.period_s);
            start = now;
            next = start + period;
        }
        // Commands: what the client wrote (nothing, or an error without a client, is no input).
        if let Some(p) = pty.as_ref() {
            replies.clear();
            while let Ok(n) = std::io::Read::read(&mut &p.master, &mut input) {
                if n == 0 {
                    break;
                }
                console.input(&input[..n], &mut replies);
            }
            let was_config = console.config_mode;
            write_out(p, &replies, &faults, &mut write_error_logged);
            if console.rate_changed && !console.config_mode {
                console.rate_changed = false;
                maker = maker.at_rate(console.rate_hz);
                period = Duration::from_secs_f64(maker.period_s);
                next = next_on_grid(start, now, period);
            }
            if was_config {
                // No binary output: the schedule starts again when the mode ends, on the grid.
                next = next_on_grid(start, now, period);
                std::thread::sleep(Duration::from_millis(2));
                continue;
            }
        }
        if now < next {
            std::thread::sleep((next - now).min(MAX_SLEEP).min(Duration::from_millis(5)));
            continue;
        }
        if now > next + MAX_LAG {
            // Skip to the present; the frames not sent show as a sequence gap.
            let behind = ((now - next).as_secs_f64() / maker.period_s) as u64;
            k += behind;
            next += period * behind as u32;
            faults.count(|c| c.overruns += behind);
        }
        k += 1;
        // The instant frame k stands for: its sample's, and its time stamp's.
        let due = next;
        next += period;
        let Some(p) = pty.as_ref() else {
            faults.count(|c| c.vanished += 1);
            continue;
        };
        let sample = sampler.sample(due, maker.period_s, maker.sigma_scale());
        let t_us = due.saturating_duration_since(start).as_micros() as u64;
        let frame = maker.frame_at(k, t_us, &sample, Some(&mut noise_rng));
        trace_frame(due, t_us, &sample, sampler.ahead);
        buf.clear();
        if !frame_with_faults(&frame, &faults, &mut rng, &mut buf) {
            continue;
        }
        if std::mem::take(&mut console.bit_due) {
            buf.extend_from_slice(&BitMessage::ALL_PASSED.encode());
        }
        write_out(p, &buf, &faults, &mut write_error_logged);
        crate::watch::beat(crate::watch::Beat::ImuFrame);
        if now.duration_since(last_baud_check) > Duration::from_millis(500) {
            last_baud_check = now;
            *peer.lock().unwrap_or_else(|e| e.into_inner()) = peer_baud(&p.master);
        }
    }
    link.remove();
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::AngleUnit;

    fn state(gyro: Option<f64>, tan: Option<f64>, cen: Option<f64>) -> SampleRow {
        SampleRow {
            gyro,
            accel_tangential: tan,
            accel_centripetal: cen,
            ..SampleRow::default()
        }
    }

    #[test]
    fn gyro_z_is_converted_to_the_configured_output() {
        let deg_h = std::f64::consts::PI / 180.0 / 3600.0;
        let s = state(Some(3600.0), None, None); // 3600 °/h = 1 °/s
        let mut c = ImuConfig {
            gyro_angle_unit: AngleUnit::Deg,
            ..ImuConfig::default()
        };
        let f = FrameMaker::new(c.clone(), deg_h).frame(1, &s);
        assert!((f.gyro[2] - 1.0).abs() < 1e-6, "{}", f.gyro[2]);
        assert_eq!(f.status, Status::NORMAL);
        c.gyro_output = GyroOutput::DeltaAngle;
        c.rate_hz = 500.0;
        c.gyro_angle_unit = AngleUnit::Rad;
        let f = FrameMaker::new(c, deg_h).frame(1, &s);
        let want = (1.0f64).to_radians() / 500.0;
        assert!((f64::from(f.gyro[2]) - want).abs() < 1e-9, "{}", f.gyro[2]);
    }

    #[test]
    fn accelerometers_at_radius_go_to_x_and_y_and_missing_ones_are_invalid() {
        let c = ImuConfig {
            accel_at_radius: true,
            format: KvhFormat::B,
            ..ImuConfig::default()
        };
        let f = FrameMaker::new(c.clone(), 1.0).frame(130, &state(Some(0.1), Some(0.25), None));
        assert_eq!(f.accel[0], 0.25);
        assert!(f.status.accel_valid(ratebench_kvh::Axis::X));
        assert!(!f.status.accel_valid(ratebench_kvh::Axis::Y));
        assert_eq!(f.sequence.get(), 130 - 128);
        assert_eq!(f.timestamp_us, Some(130_000));
        let f = FrameMaker::new(c, 1.0).frame(1, &state(None, Some(0.0), Some(0.0)));
        assert!(!f.status.gyro_valid(ratebench_kvh::Axis::Z));
    }

    /// The IMU's sample is the truth at the frame's instant, not at the physics step before
    /// it: between two steps 1 ms apart, a rate that changes by 0.02 rad/s per ms is read at
    /// the instant asked (within the gyro's bias, scale error and noise, ~3e-5 rad/s), and two
    /// samples of one instant differ (a new noise draw each).
    #[test]
    fn a_frame_samples_the_truth_at_its_own_instant() {
        let dir = concat!(env!("CARGO_MANIFEST_DIR"));
        let config = crate::config::VirtualBenchConfig::from_toml(
            "bench = \"bench.toml\"\nseed = 3\n",
            "test.toml",
            std::path::Path::new(dir),
        )
        .unwrap();
        let sim = ratebench_sim::Simulator::new(&config.bench, &config.sim, 3).unwrap();
        let truth = TruthHistory::default();
        let t0 = Instant::now();
        let w = |t: f64| 1.0 + 0.5 * (40.0 * t).sin();
        let th = |t: f64| t - 0.5 / 40.0 * ((40.0 * t).cos() - 1.0);
        let e = |t: f64| 20.0 * (40.0 * t).cos();
        for k in 0..100u64 {
            let t = k as f64 * 1e-3;
            truth.push(t0 + Duration::from_millis(k), th(t), w(t), e(t));
        }
        let mut sampler = Sampler::new(truth, sim.sensors(9), true);
        let deg_h = std::f64::consts::PI / 180.0 / 3600.0;
        let mut last = None;
        for us in [1_500u64, 10_250, 10_750, 33_100, 80_900] {
            let at = t0 + Duration::from_micros(us);
            let s = sampler.sample(at, 1e-3, 1.0);
            let g = s.gyro.unwrap() * deg_h;
            let want = w(us as f64 * 1e-6);
            assert!(
                (g - want).abs() < 1e-4,
                "{us} µs: gyro {g} rad/s, truth {want}"
            );
            assert_ne!(Some(s.gyro), last, "a new draw");
            last = Some(s.gyro);
            let again = sampler.sample(at, 1e-3, 1.0);
            assert_ne!(again.gyro, s.gyro, "the same instant twice: two draws");
            // The accelerometers at radius are sampled at the same instant.
            assert!(s.accel_tangential.is_some() && s.accel_centripetal.is_some());
        }
        // Before the physics' first step: the frame's channels are invalid.
        let mut none = Sampler::new(TruthHistory::default(), sim.sensors(10), true);
        let s = none.sample(t0, 1e-3, 1.0);
        assert_eq!((s.gyro, s.accel_tangential), (None, None));
        // A physics 30 ms behind the frame (newest step at 99 ms): after the wait, carried
        // forward (valid); 1 ms behind: carried, valid.
        for ms in [129, 100] {
            let s = sampler.sample(t0 + Duration::from_millis(ms), 1e-3, 1.0);
            assert!(s.gyro.is_some(), "{ms} ms");
        }
    }

    /// A physics thread that stops (starved, or stopped) holds one frame for
    /// [`MAX_STEP_WAIT`], not every frame: the frames after it go out at once, the truth carried
    /// forward, until the physics is near a frame's instant again; then a frame waits again.
    /// (Each frame waited up to 20 ms before: 10 frames of a stalled physics took 200 ms, and
    /// the gyro went silent for as long as the physics did, issue 14.)
    #[test]
    fn a_stalled_physics_holds_one_frame_not_every_frame() {
        let dir = concat!(env!("CARGO_MANIFEST_DIR"));
        let config = crate::config::VirtualBenchConfig::from_toml(
            "bench = \"bench.toml\"\nseed = 3\n",
            "test.toml",
            std::path::Path::new(dir),
        )
        .unwrap();
        let sim = ratebench_sim::Simulator::new(&config.bench, &config.sim, 3).unwrap();
        let truth = TruthHistory::default();
        let t0 = Instant::now();
        truth.push(t0, 0.0, 0.25, 0.0);
        let mut sampler = Sampler::new(truth.clone(), sim.sensors(11), false);
        // Ten frames 1 ms apart, 50 ms after the newest step: the physics is stalled.
        let start = Instant::now();
        for k in 0..10u64 {
            let at = t0 + Duration::from_millis(50 + k);
            let s = sampler.sample(at, 1e-3, 1.0);
            // Carried forward at the step's rate.
            assert_eq!(s.omega_true, Some(0.25), "frame {k}");
        }
        let took = start.elapsed();
        assert_eq!(
            sampler.waits_timed_out, 1,
            "one wait per stall, took {took:?}"
        );
        assert!(
            took < MAX_STEP_WAIT * 9,
            "ten frames of a stalled physics took {took:?}"
        );
        // The physics catches up past the frames' instants: the next frame does not wait, and
        // the one after a new stall waits again (once).
        for k in 1..=70u64 {
            truth.push(t0 + Duration::from_millis(k), 0.0, 0.25, 0.0);
        }
        let _ = sampler.sample(t0 + Duration::from_millis(70), 1e-3, 1.0);
        assert_eq!(sampler.waits_timed_out, 1);
        for k in 0..5u64 {
            let _ = sampler.sample(t0 + Duration::from_millis(120 + k), 1e-3, 1.0);
        }
        assert_eq!(sampler.waits_timed_out, 2);
    }

    /// A frame waiting for a late physics is woken by the step it waits for, not by a poll:
    /// it returns as soon as the step is pushed (well before its bound).
    #[test]
    fn a_waiting_frame_is_woken_by_the_step() {
        let truth = TruthHistory::default();
        let t0 = Instant::now();
        truth.push(t0, 0.0, 0.0, 0.0);
        let h = truth.clone();
        let pusher = std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(20));
            h.push(t0 + Duration::from_millis(10), 0.0, 0.0, 0.0);
        });
        let start = Instant::now();
        let near = truth.wait_near(
            t0 + Duration::from_millis(10),
            Duration::ZERO,
            Duration::from_secs(10),
        );
        let took = start.elapsed();
        pusher.join().unwrap();
        assert!(near);
        assert!(took < Duration::from_secs(5), "{took:?}");
    }

    #[test]
    fn the_frame_grid_resumes_on_whole_periods_since_power_on() {
        let start = Instant::now();
        let p = Duration::from_micros(2000);
        let n = next_on_grid(start, start + Duration::from_micros(7_300), p);
        assert_eq!(n - start, Duration::from_micros(8_000));
        let n = next_on_grid(start, start + Duration::from_micros(8_000), p);
        assert_eq!(n - start, Duration::from_micros(10_000));
        assert_eq!(next_on_grid(start, start, p) - start, p);
    }
}
