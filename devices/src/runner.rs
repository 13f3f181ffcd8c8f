//! The bench runner: the simulator stepped in real time on a dedicated thread, with the drive's
//! torque applied in closed loop, and the latest true state published to the devices.
//!
//! Step `n` is true `n · T` after start, `T` the simulator's true sample period (`T0 / M_osc`),
//! and is computed at the start of its period, `(n − 1) · T` after start, with the drive's
//! torque of that instant held over the period: a cyclic drive's zero-order hold (a command
//! received during a period acts from the next step on, not back to the start of the period it
//! came in). So the truth at the present is between two recorded steps, interpolated, when a
//! sensor node latches it (a SYNC's instant, a KVH frame's): computed at its end, each step came
//! after the instants of its period had been latched, and every latch got the step before
//! carried forward, its acceleration that of the period before, up to a period stale (on the
//! virtual bench, where the loop's torque changes every millisecond, that error was as large as
//! the acceleration's own sample-to-sample change, issue 14). Absolute deadlines, so the run
//! keeps real time on average however late one step is. A late thread catches up by stepping
//! without sleeping; more than [`MAX_LAG`] behind (a stopped or starved process), it counts a
//! resync and continues from the present, so the physics never runs faster than real time for
//! long.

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
    /// when the (possibly late) thread computed it (on time, a period before it). `None` for a
    /// state not from the runner.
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
            // `next`: the instant the next step is true at; it is computed at the start of its
            // period, `next - period`.
            let mut next = Instant::now() + period;
            let mut resyncs = 0;
            while !stop.load(Ordering::Relaxed) {
                let now = Instant::now();
                let due = next - period;
                if now < due {
                    std::thread::sleep((due - now).min(Duration::from_millis(20)));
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
                if late > next - period + MAX_LAG {
                    resyncs += 1;
                    next = late + period;
                }
                history.push(at, sim.theta(), sim.omega(), sim.epsilon());
                crate::watch::beat(crate::watch::Beat::Physics);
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
    use crate::truth::TruthHistory;
    use ratebench_sim::config::{DisturbanceConfig, PlantConfig, TimeSinusoid};

    /// A frictionless table driven by an external torque of `0.5 + cos(2π·50·t)` N·m (no drive):
    /// its acceleration is `1 + 2·cos(2π·50·t)` rad/s², `t` the true time, exactly.
    fn sinusoid_bench() -> Simulator {
        let dir = env!("CARGO_MANIFEST_DIR");
        let config = crate::config::VirtualBenchConfig::from_toml(
            "bench = \"bench.toml\"\nseed = 5\n",
            "test.toml",
            std::path::Path::new(dir),
        )
        .unwrap();
        let mut sim = config.sim.clone();
        sim.plant = PlantConfig {
            inertia_kg_m2: 0.5,
            viscous_nm_s_per_rad: 0.0,
            coulomb_nm: 0.0,
            stiction_nm: 0.0,
            stiction_band_rad_s: 0.0,
            ripple: Vec::new(),
        };
        sim.disturbance = DisturbanceConfig {
            constant_nm: 0.5,
            noise_nm: 0.0,
            sinusoids: vec![TimeSinusoid {
                amplitude_nm: 1.0,
                frequency_hz: 50.0,
                phase_rad: std::f64::consts::FRAC_PI_2,
            }],
        };
        Simulator::new(&config.bench, &sim, 5).unwrap()
    }

    /// What a sensor node reads at the instant it latches (the present, on the host's clock) is
    /// the truth at that instant, not the newest step's carried forward: the acceleration the
    /// history gives at `now` against the plant's own, `1 + 2·cos(2π·50·t)` rad/s² at the true
    /// time `t` of `now`. With the steps computed at their end, every instant a node asks for
    /// is past the newest step, whose acceleration is that of the period before it: up to a
    /// period stale (0.63 rad/s² a millisecond at the peak slope here), a median error of
    /// 0.2-0.3 rad/s². With each step computed at its start (the drive's torque held over the
    /// period from there, as a cyclic drive holds it), the present lies between two steps and
    /// is interpolated: the median error is the interpolant's, ~0.01 rad/s². The median, so a
    /// few instants at which the physics thread was late do not decide it.
    #[test]
    fn a_node_latching_now_gets_the_acceleration_of_now() {
        let sim = sinusoid_bench();
        let history = TruthHistory::default();
        let (tx, rx) = watch::channel(TrueState::default());
        let stop = Arc::new(AtomicBool::new(false));
        let thread = spawn(sim, None, None, tx, history.clone(), stop.clone()).unwrap();
        let mut asked = Vec::new();
        let until = Instant::now() + Duration::from_millis(400);
        while Instant::now() < until {
            std::thread::sleep(Duration::from_micros(337));
            let now = Instant::now();
            let interpolated = history.newest().is_some_and(|n| n >= now);
            if let Some(t) = history.at_or_carried(now) {
                asked.push((now, t.epsilon_rad_s2, interpolated));
            }
        }
        stop.store(true, Ordering::Relaxed);
        thread.join().unwrap();
        let last = *rx.borrow();
        // Step n is true at `start + n·T` on the host's clock and at `n·T` of true time.
        let start = last.at.unwrap() - Duration::from_secs_f64(last.true_time_s);
        let mut err: Vec<f64> = asked
            .iter()
            .map(|(at, e, _)| {
                let t = at.duration_since(start).as_secs_f64();
                let want = 1.0 + 2.0 * (std::f64::consts::TAU * 50.0 * t).cos();
                (e - want).abs()
            })
            .collect();
        err.sort_by(f64::total_cmp);
        let median = err[err.len() / 2];
        let inside = asked.iter().filter(|a| a.2).count();
        println!(
            "median |ε error| {median:.4} rad/s², 90th percentile {:.4}, over {} instants ({inside} between two steps)",
            err[err.len() * 9 / 10],
            err.len()
        );
        assert!(err.len() > 300, "{} instants asked", err.len());
        assert!(
            median < 0.05,
            "median |ε error| {median:.4} rad/s² over {} instants ({inside} between two steps)",
            err.len()
        );
    }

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
