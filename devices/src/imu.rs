//! The virtual KVH 1775 IMU: frames from the simulated gyro (and accelerometers) on a pty,
//! paced by the IMU's own clock on a dedicated thread.
//!
//! Frame `k` (k = 1, 2, …) is due `k / rate_hz` after start (absolute deadlines, so lateness does
//! not accumulate). If the thread falls more than half a second behind (a stopped process), it
//! skips to the present; the skipped frames' sequence numbers are not sent, so a decoder counts
//! them as a gap, and they are counted as overruns. A pty does not pace bytes, and a client that
//! does not read lets the pty fill: then what the pty holds is discarded (a UART overrun,
//! counted) and the device goes on.
//!
//! Each frame carries the latest simulated sample (sample and hold): at `rate_hz` equal to the
//! bench's sample rate every sample goes out once, and the error laws hold frame by frame; at
//! another rate samples repeat or are skipped. The IMU's clock is the host's monotonic clock;
//! the bench's oscillator scale `M_osc` acts on the simulated samples' clock, not on this pacing.

use std::io::Write;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use ratebench_kvh::{Frame, HEADER_A, Sequence, Status};
use tokio::sync::watch;

use crate::DeviceError;
use crate::config::{GyroOutput, ImuConfig, KvhFormat};
use crate::faults::{Fate, FaultHandle, garbage};
use crate::pty::{StableLink, discard_pending, open_pty, peer_baud};
use crate::runner::TrueState;

/// The longest the thread sleeps at once, so it notices stop and fault commands.
const MAX_SLEEP: Duration = Duration::from_millis(20);
/// How far behind the thread may fall before it skips to the present.
const MAX_LAG: Duration = Duration::from_millis(500);

/// The values of one frame from the bench's state.
pub(crate) struct FrameMaker {
    config: ImuConfig,
    /// rad/s per unit of the bench's gyro channel.
    gyro_to_rad_s: f64,
    period_s: f64,
}

impl FrameMaker {
    pub(crate) fn new(config: ImuConfig, gyro_to_rad_s: f64) -> Self {
        let period_s = 1.0 / config.rate_hz;
        FrameMaker {
            config,
            gyro_to_rad_s,
            period_s,
        }
    }

    /// Frame number `k` from the latest state.
    pub(crate) fn frame(&self, k: u64, state: &TrueState) -> Frame {
        let mut status = Status::NORMAL;
        let gyro_z = match state.sample.gyro {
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
                axis(state.sample.accel_tangential, ratebench_kvh::Axis::X),
                axis(state.sample.accel_centripetal, ratebench_kvh::Axis::Y),
                1.0,
            ]
        } else {
            [0.0, 0.0, 1.0]
        };
        let timestamp_us = match self.config.format {
            KvhFormat::A => None,
            // The device clock in µs, wrapping at 2^32 as the IMU's counter does.
            KvhFormat::B => Some((k as f64 * self.period_s * 1e6).round() as u64 as u32),
        };
        Frame {
            gyro: [0.0, 0.0, gyro_z as f32],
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

/// Creates the pty, points the stable link at it, and starts the IMU's thread.
pub(crate) fn spawn(
    config: ImuConfig,
    gyro_to_rad_s: f64,
    link: StableLink,
    faults: FaultHandle,
    state: watch::Receiver<TrueState>,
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
    let maker = FrameMaker::new(config.clone(), gyro_to_rad_s);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(crate::stream::IMU);
    let peer2 = peer.clone();
    let thread = std::thread::Builder::new()
        .name("virtual-kvh".into())
        .spawn(move || run(maker, pty, link, faults, state, stop, rng, peer2))
        .map_err(|e| DeviceError::io("starting the IMU's thread", e))?;
    Ok(ImuTask {
        thread,
        link: path,
        peer_baud: peer,
    })
}

// Private: the thread's state, moved in once.
#[allow(clippy::too_many_arguments)]
fn run(
    maker: FrameMaker,
    pty: crate::pty::Pty,
    link: StableLink,
    faults: FaultHandle,
    state: watch::Receiver<TrueState>,
    stop: Arc<AtomicBool>,
    mut rng: ChaCha8Rng,
    peer: Arc<Mutex<Option<String>>>,
) {
    let period = Duration::from_secs_f64(maker.period_s);
    let mut pty = Some(pty);
    let mut back_at: Option<Instant> = None;
    let start = Instant::now();
    let mut k: u64 = 0;
    let mut next = start + period;
    let mut buf = Vec::with_capacity(128);
    let mut last_baud_check = start;
    let mut write_error_logged = false;
    while !stop.load(Ordering::Relaxed) {
        let now = Instant::now();
        if let Some(d) = faults.take_vanish() {
            pty = None;
            link.remove();
            faults.set_vanished(true);
            back_at = Some(now + d);
            tracing::info!(device = "imu", "vanished for {d:?}");
        }
        if back_at.is_some_and(|t| now >= t) {
            match open_pty().and_then(|p| link.point_to(&p.slave).map(|()| p)) {
                Ok(p) => {
                    tracing::info!(device = "imu", "back on {}", p.slave.display());
                    pty = Some(p);
                    back_at = None;
                    faults.set_vanished(false);
                }
                Err(e) => {
                    tracing::warn!(device = "imu", "cannot re-create the pty: {e}; retrying");
                    back_at = Some(now + Duration::from_millis(100));
                }
            }
        }
        if now < next {
            std::thread::sleep((next - now).min(MAX_SLEEP));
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
        next += period;
        let Some(p) = pty.as_ref() else {
            faults.count(|c| c.vanished += 1);
            continue;
        };
        let frame = maker.frame(k, &state.borrow());
        buf.clear();
        match faults.fate(&mut rng) {
            Fate::Drop | Fate::Stalled => continue,
            Fate::Send {
                garbage: burst,
                corrupt,
            } => {
                if let Some(n) = burst {
                    // Never the header's first byte, so the garbage cannot start a frame.
                    garbage(&mut rng, n, (HEADER_A >> 24) as u8, &mut buf);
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
        match (&p.master).write(&buf) {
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
                if !write_error_logged {
                    tracing::warn!(device = "imu", "writing to the pty: {e}");
                    write_error_logged = true;
                }
            }
        }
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
    use ratebench_core::SampleRow;

    fn state(gyro: Option<f64>, tan: Option<f64>, cen: Option<f64>) -> TrueState {
        TrueState {
            sample: SampleRow {
                gyro,
                accel_tangential: tan,
                accel_centripetal: cen,
                ..SampleRow::default()
            },
            ..TrueState::default()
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
}
