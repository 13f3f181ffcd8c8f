//! The bench runner: the simulator stepped in real time on a dedicated thread, with the drive's
//! torque applied in closed loop, and the latest true state published to the devices.
//!
//! Step `n` is due `n · T` after start, `T` the simulator's true sample period (`T0 / M_osc`):
//! absolute deadlines, so the run keeps real time on average however late one step is. A late
//! thread catches up by stepping without sleeping; more than [`MAX_LAG`] behind (a stopped or
//! starved process), it counts a resync and continues from the present, so the physics never
//! runs faster than real time for long.

use std::f64::consts::TAU;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use ratebench_canopen::cia402::DriveState;
use ratebench_core::SampleRow;
use ratebench_sim::Simulator;
use tokio::sync::watch;

use crate::DeviceError;
use crate::drive::DriveCore;

/// How far behind real time the runner may fall before it resyncs.
pub const MAX_LAG: Duration = Duration::from_millis(200);

/// The simulated bench's state after one step: the truth (for tests to compare with what the
/// devices report) and the sensors' sample the devices send.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct TrueState {
    /// Steps taken (the sample index; 0 before the first).
    pub index: u64,
    /// True time since start, s.
    pub true_time_s: f64,
    /// The sensors' outputs at this instant (gyro in the bench's gyro unit, accelerometers in
    /// g, encoder in rad wrapped to [0, 2π)), with `omega_true`.
    pub sample: SampleRow,
    /// True unwrapped angle, rad.
    pub theta_rad: f64,
    /// True rate, rad/s.
    pub omega_rad_s: f64,
    /// True angular acceleration, rad/s².
    pub epsilon_rad_s2: f64,
    /// The motor's actual torque, N·m.
    pub motor_torque_nm: f64,
    /// What the drive asked of the motor over the last step, N·m (0 without a drive).
    pub commanded_torque_nm: f64,
    /// The drive's CiA 402 state (`None` without a drive, or while it is vanished).
    pub drive_state: Option<DriveState>,
    /// The encoder's reading unwrapped over turns, rad (what the encoder node counts).
    pub encoder_unwrapped_rad: Option<f64>,
    /// Times the runner fell more than [`MAX_LAG`] behind and resynced.
    pub resyncs: u64,
    /// The host instant this state is true at: the step's place in the runner's schedule, not
    /// when the (possibly late) thread computed it. `None` for a state not from the runner.
    pub at: Option<Instant>,
}

/// How far [`TrueState::encoder_at`] carries a state forward: a few physics steps.
pub const MAX_EXTRAPOLATION: Duration = Duration::from_millis(5);

impl TrueState {
    /// The step's encoder reading (unwrapped, rad) carried to the host instant `now` by the true
    /// motion since the step, `ω·Δt + ε·Δt²/2`, with `Δt` from [`TrueState::at`] to `now`, at
    /// most `MAX_EXTRAPOLATION` (5 ms): for a client that has only this state. (The virtual
    /// encoder node does not use it: it reads the encoder afresh at the true angle of the SYNC
    /// it answers, with a new draw of its random error, so that two SYNCs in one step do not
    /// share one.)
    pub fn encoder_at(&self, now: Instant) -> Option<f64> {
        let dt = self.at.map_or(0.0, |at| {
            now.saturating_duration_since(at)
                .min(MAX_EXTRAPOLATION)
                .as_secs_f64()
        });
        self.encoder_unwrapped_rad
            .map(|a| a + self.omega_rad_s * dt + 0.5 * self.epsilon_rad_s2 * dt * dt)
    }
}

/// Unwraps the encoder's reading: the exact count when the bench gives counts per turn, else
/// the wrapped angle followed over turns.
struct EncoderUnwrap {
    counts_per_turn: Option<u64>,
    last: Option<f64>,
    turns: f64,
}

impl EncoderUnwrap {
    fn update(&mut self, sim: &Simulator, wrapped: Option<f64>) -> Option<f64> {
        if let (Some(cpt), Some(count)) = (self.counts_per_turn, sim.encoder_count()) {
            return Some(count as f64 * TAU / cpt as f64);
        }
        let w = wrapped?;
        if let Some(last) = self.last {
            let d = w - last;
            if d > TAU / 2.0 {
                self.turns -= 1.0;
            } else if d < -TAU / 2.0 {
                self.turns += 1.0;
            }
        }
        self.last = Some(w);
        Some(w + self.turns * TAU)
    }
}

/// Starts the runner's thread.
pub(crate) fn spawn(
    mut sim: Simulator,
    counts_per_turn: Option<u64>,
    drive: Option<Arc<Mutex<DriveCore>>>,
    tx: watch::Sender<TrueState>,
    history: crate::truth::TruthHistory,
    stop: Arc<AtomicBool>,
) -> Result<JoinHandle<()>, DeviceError> {
    let period_s = sim.true_period();
    let mut unwrap = EncoderUnwrap {
        counts_per_turn,
        last: None,
        turns: 0.0,
    };
    std::thread::Builder::new()
        .name("virtual-bench-physics".into())
        .spawn(move || {
            let period = Duration::from_secs_f64(period_s);
            let mut next = Instant::now() + period;
            let mut resyncs = 0;
            while !stop.load(Ordering::Relaxed) {
                let now = Instant::now();
                if now < next {
                    std::thread::sleep((next - now).min(Duration::from_millis(20)));
                    continue;
                }
                let omega = sim.omega();
                let (torque, drive_state) = match &drive {
                    Some(d) => {
                        let mut d = d.lock().unwrap_or_else(|e| e.into_inner());
                        let t = d.output_torque(omega, period_s);
                        (t, d.state())
                    }
                    None => (0.0, None),
                };
                let sample = sim.step(torque);
                let encoder_unwrapped_rad = unwrap.update(&sim, sample.encoder);
                let at = next;
                next += period;
                let late = Instant::now();
                if late > next + MAX_LAG {
                    resyncs += 1;
                    next = late + period;
                }
                history.push(at, sim.theta(), sim.omega(), sim.epsilon());
                tx.send_replace(TrueState {
                    index: sim.sample_index(),
                    true_time_s: sim.true_time(),
                    sample,
                    theta_rad: sim.theta(),
                    omega_rad_s: sim.omega(),
                    epsilon_rad_s2: sim.epsilon(),
                    motor_torque_nm: sim.motor_torque(),
                    commanded_torque_nm: torque,
                    drive_state,
                    encoder_unwrapped_rad,
                    resyncs,
                    at: Some(at),
                });
            }
        })
        .map_err(|e| DeviceError::io("starting the physics thread", e))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_encoder_is_latched_at_the_instant_asked_not_at_the_step() {
        let at = Instant::now();
        let s = TrueState {
            encoder_unwrapped_rad: Some(1.0),
            omega_rad_s: 0.2,
            epsilon_rad_s2: 4.0,
            at: Some(at),
            ..TrueState::default()
        };
        let later = |ms| at + Duration::from_micros(ms);
        assert_eq!(s.encoder_at(at), Some(1.0));
        // 1 ms on: 0.2·1e-3 + 4·(1e-3)²/2.
        let a = s.encoder_at(later(1000)).unwrap();
        assert!((a - (1.0 + 2e-4 + 2e-6)).abs() < 1e-12, "{a}");
        // Carried at most MAX_EXTRAPOLATION.
        let cap = MAX_EXTRAPOLATION.as_secs_f64();
        let a = s.encoder_at(later(60_000)).unwrap();
        assert!(
            (a - (1.0 + 0.2 * cap + 2.0 * cap * cap)).abs() < 1e-12,
            "{a}"
        );
        // A time before the step does not run it backwards; a state without a time is as is.
        assert_eq!(s.encoder_at(at - Duration::from_millis(1)), Some(1.0));
        let untimed = TrueState { at: None, ..s };
        assert_eq!(untimed.encoder_at(later(1000)), Some(1.0));
        assert_eq!(TrueState::default().encoder_at(at), None);
    }
}
