//! The mechanics: a rigid platform on a shaft, its friction, the motor's torque lag, and an energy
//! ledger.
//!
//! `J·dω/dt = τ_motor − τ_friction(ω) − τ_ripple(θ) + τ_disturbance(t)` with
//! - `τ_friction = c_v·ω + τ_c·sign(ω)` while sliding;
//! - stick-slip (Karnopp): at rest the table stays at rest (ω = 0, no chattering) while the applied
//!   torque `|τ_motor − τ_ripple + τ_disturbance|` is at most the breakaway torque; above it, it
//!   slides in the direction of that torque. A sliding table sticks when its rate crosses zero
//!   (the crossing is located to 1e-12 of the sub-step) or, if `stiction_band_rad_s > 0`, when it
//!   ends a sub-step inside the band, and in both cases only if the applied torque is at most the
//!   breakaway torque; the kinetic energy dropped when snapping into the band is booked as
//!   friction loss. The breakaway instant is located inside the sub-step the same way.
//! - `τ_ripple(θ) = Σ A_k·sin(n_k·θ + φ_k)` (torque ripple and cogging);
//! - `dτ_motor/dt = 2π·f_bw·(clamp(τ_cmd, ±τ_max) − τ_motor)`, or `τ_motor = clamp(τ_cmd)` for an
//!   ideal motor; since the command is clamped before the lag, `|τ_motor| ≤ τ_max` always.
//!
//! Integrator: classical fourth-order Runge–Kutta on `(θ, ω)` and the energy ledger, with the
//! motor's lag solved exactly (an exponential towards the held command) inside each step and
//! the sliding direction held fixed over each step (so the right-hand side is smooth inside it;
//! a step is split at a zero crossing or a breakaway), `substeps` sub-steps per sample period
//! (`h = T/substeps`, `T` the true period).
//! The command and the disturbance noise are held constant over a sample period.

use std::f64::consts::TAU;

use crate::config::{DisturbanceConfig, MotorConfig, PlantConfig, TorqueHarmonic};

/// Work and energy terms integrated with the state, J. `motor − friction − ripple +
/// disturbance` equals the change in kinetic energy.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct EnergyLedger {
    /// Work done by the motor, `∫τ_motor·ω dt`.
    pub motor: f64,
    /// Energy dissipated by friction, `∫τ_friction·ω dt` (plus energy dropped on sticking).
    pub friction: f64,
    /// Work done against the ripple torque, `∫τ_ripple·ω dt`.
    pub ripple: f64,
    /// Work done by the disturbance, `∫τ_disturbance·ω dt`.
    pub disturbance: f64,
}

/// The state integrated by RK4.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
struct State {
    theta: f64,
    omega: f64,
    torque: f64,
    ledger: EnergyLedger,
}

impl State {
    fn add(&self, k: &State, h: f64) -> State {
        State {
            theta: self.theta + h * k.theta,
            omega: self.omega + h * k.omega,
            torque: self.torque + h * k.torque,
            ledger: EnergyLedger {
                motor: self.ledger.motor + h * k.ledger.motor,
                friction: self.ledger.friction + h * k.ledger.friction,
                ripple: self.ledger.ripple + h * k.ledger.ripple,
                disturbance: self.ledger.disturbance + h * k.ledger.disturbance,
            },
        }
    }
}

/// Ripple torque `Σ A·sin(n·θ + φ)` at `theta`.
pub fn ripple_torque(ripple: &[TorqueHarmonic], theta: f64) -> f64 {
    ripple
        .iter()
        .map(|h| h.amplitude_nm * (f64::from(h.harmonic) * theta + h.phase_rad).sin())
        .sum()
}

/// The ripple's potential `U(θ) = Σ −A/n·cos(n·θ + φ)`, whose increase is the work done against
/// the ripple torque (used by tests of the energy ledger).
pub fn ripple_potential(ripple: &[TorqueHarmonic], theta: f64) -> f64 {
    ripple
        .iter()
        .map(|h| {
            let n = f64::from(h.harmonic);
            -h.amplitude_nm / n * (n * theta + h.phase_rad).cos()
        })
        .sum()
}

/// The platform, its friction and its motor.
#[derive(Debug, Clone)]
pub struct Plant {
    plant: PlantConfig,
    disturbance: DisturbanceConfig,
    motor: MotorConfig,
    breakaway: f64,
    state: State,
    /// Sliding direction (+1/−1), or 0 when stuck.
    direction: f64,
    t: f64,
}

/// What is held over one integration interval.
#[derive(Debug, Clone, Copy)]
struct Inputs {
    command: f64,
    noise: f64,
    /// Start of the RK4 step and the motor torque then: the lag is solved exactly from there.
    t0: f64,
    torque0: f64,
}

impl Plant {
    /// A plant at rest at `theta0` (rad), true time 0, motor torque 0. The configs must be
    /// validated ([`crate::SimConfig::validate`]).
    pub fn new(
        plant: PlantConfig,
        disturbance: DisturbanceConfig,
        motor: MotorConfig,
        theta0: f64,
    ) -> Self {
        let breakaway = plant.breakaway_nm();
        Plant {
            plant,
            disturbance,
            motor,
            breakaway,
            state: State {
                theta: theta0,
                ..State::default()
            },
            direction: 0.0,
            t: 0.0,
        }
    }

    /// Unwrapped angle θ, rad.
    pub fn theta(&self) -> f64 {
        self.state.theta
    }

    /// Rate ω, rad/s.
    pub fn omega(&self) -> f64 {
        self.state.omega
    }

    /// Motor torque, N·m.
    pub fn motor_torque(&self) -> f64 {
        self.state.torque
    }

    /// True time, s.
    pub fn time(&self) -> f64 {
        self.t
    }

    /// Whether the table is held by stiction.
    pub fn is_stuck(&self) -> bool {
        self.direction == 0.0
    }

    /// The energy ledger since the start.
    pub fn ledger(&self) -> EnergyLedger {
        self.state.ledger
    }

    /// Kinetic energy `½·J·ω²`, J.
    pub fn kinetic_energy(&self) -> f64 {
        0.5 * self.plant.inertia_kg_m2 * self.state.omega * self.state.omega
    }

    /// The clamped command.
    fn clamp(&self, command: f64) -> f64 {
        let l = self.motor.torque_limit_nm;
        if command.is_nan() {
            0.0
        } else {
            command.clamp(-l, l)
        }
    }

    fn disturbance_at(&self, t: f64, noise: f64) -> f64 {
        let d = &self.disturbance;
        d.constant_nm
            + noise
            + d.sinusoids
                .iter()
                .map(|s| s.amplitude_nm * (TAU * s.frequency_hz * t + s.phase_rad).sin())
                .sum::<f64>()
    }

    /// Torque applied to the platform other than friction, at state `x` and time `t`.
    fn applied(&self, x: &State, t: f64, inputs: Inputs) -> f64 {
        x.torque - ripple_torque(&self.plant.ripple, x.theta) + self.disturbance_at(t, inputs.noise)
    }

    /// The angular acceleration ε at the current instant, rad/s², with `command` and `noise` the
    /// inputs held up to it (0 when stuck).
    pub fn acceleration(&self, command: f64, noise: f64) -> f64 {
        if self.is_stuck() {
            return 0.0;
        }
        let k = self.derivative(
            &self.state,
            self.t,
            self.direction,
            Inputs {
                command: self.clamp(command),
                noise,
                t0: self.t,
                torque0: self.state.torque,
            },
        );
        k.omega
    }

    /// The motor torque at `t` inside a step: the exact solution of the first-order lag from
    /// `torque0` at `t0` towards the (clamped) command.
    fn torque_at(&self, t: f64, inputs: Inputs) -> f64 {
        match self.motor.bandwidth_hz {
            Some(b) => {
                inputs.command
                    + (inputs.torque0 - inputs.command) * (-TAU * b * (t - inputs.t0)).exp()
            }
            None => inputs.command,
        }
    }

    fn derivative(&self, x: &State, t: f64, direction: f64, inputs: Inputs) -> State {
        let p = &self.plant;
        let torque = self.torque_at(t, inputs);
        let stuck = direction == 0.0;
        let friction = if stuck {
            0.0
        } else {
            p.viscous_nm_s_per_rad * x.omega + p.coulomb_nm * direction
        };
        let ripple = ripple_torque(&p.ripple, x.theta);
        let dist = self.disturbance_at(t, inputs.noise);
        let eps = if stuck {
            0.0
        } else {
            (torque - friction - ripple + dist) / p.inertia_kg_m2
        };
        let w = if stuck { 0.0 } else { x.omega };
        State {
            theta: w,
            omega: eps,
            torque: 0.0,
            ledger: EnergyLedger {
                motor: torque * w,
                friction: friction * w,
                ripple: ripple * w,
                disturbance: dist * w,
            },
        }
    }

    fn rk4(&self, x: &State, t: f64, h: f64, direction: f64, inputs: Inputs) -> State {
        let inputs = Inputs {
            t0: t,
            torque0: x.torque,
            ..inputs
        };
        let k1 = self.derivative(x, t, direction, inputs);
        let k2 = self.derivative(&x.add(&k1, h / 2.0), t + h / 2.0, direction, inputs);
        let k3 = self.derivative(&x.add(&k2, h / 2.0), t + h / 2.0, direction, inputs);
        let k4 = self.derivative(&x.add(&k3, h), t + h, direction, inputs);
        let mut y = *x;
        let c = h / 6.0;
        for (k, w) in [(k1, 1.0), (k2, 2.0), (k3, 2.0), (k4, 1.0)] {
            y = y.add(&k, c * w);
        }
        y.torque = self.torque_at(t + h, inputs);
        if direction == 0.0 {
            y.omega = 0.0;
            y.theta = x.theta;
        }
        y
    }

    /// Advances the plant by `dt` (true time, s) in `substeps` RK4 sub-steps, with `command`
    /// (N·m, clamped to the limit) and the disturbance noise `noise` (N·m) held.
    pub fn advance(&mut self, dt: f64, substeps: u32, command: f64, noise: f64) {
        let inputs = Inputs {
            command: self.clamp(command),
            noise,
            t0: self.t,
            torque0: self.state.torque,
        };
        if self.motor.bandwidth_hz.is_none() {
            self.state.torque = inputs.command;
        }
        let h = dt / f64::from(substeps.max(1));
        let t0 = self.t;
        for i in 0..substeps.max(1) {
            self.substep(t0 + h * f64::from(i), h, inputs);
        }
        self.t = t0 + dt;
    }

    fn substep(&mut self, t: f64, h: f64, inputs: Inputs) {
        let mut t = t;
        let end = t + h;
        let mut left = h;
        // A sub-step splits at most at a few zero crossings; the guard keeps a pathological
        // input from looping.
        for _ in 0..8 {
            if left <= 0.0 {
                break;
            }
            if self.direction == 0.0 {
                let applied = self.applied(&self.state, t, inputs);
                if applied.abs() > self.breakaway {
                    self.direction = applied.signum();
                } else {
                    let held = self.rk4(&self.state, t, left, 0.0, inputs);
                    if self.applied(&held, t + left, inputs).abs() <= self.breakaway {
                        self.state = held;
                        return;
                    }
                    // The applied torque exceeds the breakaway torque inside: find when.
                    let (mut lo, mut hi) = (0.0, left);
                    for _ in 0..60 {
                        let mid = 0.5 * (lo + hi);
                        let x = self.rk4(&self.state, t, mid, 0.0, inputs);
                        if self.applied(&x, t + mid, inputs).abs() > self.breakaway {
                            hi = mid;
                        } else {
                            lo = mid;
                        }
                        if hi - lo <= 1e-12 * left {
                            break;
                        }
                    }
                    self.state = self.rk4(&self.state, t, hi, 0.0, inputs);
                    t += hi;
                    left -= hi;
                    self.direction = self.applied(&self.state, t, inputs).signum();
                    continue;
                }
            }
            let s = self.direction;
            let next = self.rk4(&self.state, t, left, s, inputs);
            if next.omega * s >= 0.0 {
                let band = self.plant.stiction_band_rad_s;
                if band > 0.0
                    && next.omega.abs() < band
                    && self.applied(&next, end, inputs).abs() <= self.breakaway
                {
                    let mut stuck = next;
                    stuck.ledger.friction +=
                        0.5 * self.plant.inertia_kg_m2 * next.omega * next.omega;
                    stuck.omega = 0.0;
                    self.state = stuck;
                    self.direction = 0.0;
                } else {
                    self.state = next;
                }
                return;
            }
            // The rate crosses zero inside: find the crossing by bisection on the RK4 step.
            let (mut lo, mut hi) = (0.0, left);
            for _ in 0..60 {
                let mid = 0.5 * (lo + hi);
                if self.rk4(&self.state, t, mid, s, inputs).omega * s > 0.0 {
                    lo = mid;
                } else {
                    hi = mid;
                }
                if hi - lo <= 1e-12 * left {
                    break;
                }
            }
            let mut at = self.rk4(&self.state, t, hi, s, inputs);
            at.ledger.friction += 0.5 * self.plant.inertia_kg_m2 * at.omega * at.omega;
            at.omega = 0.0;
            self.state = at;
            t += hi;
            left -= hi;
            let applied = self.applied(&self.state, t, inputs);
            self.direction = if applied.abs() > self.breakaway {
                applied.signum()
            } else {
                0.0
            };
        }
        if left > 0.0 {
            self.state = self.rk4(&self.state, t, left, self.direction, inputs);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plant(p: PlantConfig, bandwidth_hz: Option<f64>, limit: f64) -> Plant {
        Plant::new(
            p,
            DisturbanceConfig::default(),
            MotorConfig {
                torque_limit_nm: limit,
                bandwidth_hz,
            },
            0.0,
        )
    }

    fn frictionless() -> PlantConfig {
        PlantConfig {
            inertia_kg_m2: 0.5,
            ..PlantConfig::default()
        }
    }

    fn rel(a: f64, b: f64) -> f64 {
        (a - b).abs() / b.abs()
    }

    #[test]
    fn constant_torque_without_friction_matches_the_closed_form() {
        let mut p = plant(frictionless(), None, 10.0);
        for _ in 0..1000 {
            p.advance(1e-3, 10, 1.0, 0.0);
        }
        let t = p.time();
        assert!(rel(t, 1.0) < 1e-12);
        // ω = τ/J·t, θ = τ/(2J)·t².
        assert!(rel(p.omega(), 2.0 * t) < 1e-9, "{}", p.omega());
        assert!(rel(p.theta(), t * t) < 1e-9, "{}", p.theta());
        assert!(!p.is_stuck());
    }

    #[test]
    fn motor_lag_matches_the_closed_form() {
        let (bw, tau_c, j) = (50.0, 1.0, 0.5);
        let mut p = plant(frictionless(), Some(bw), 10.0);
        let tc = 1.0 / (TAU * bw);
        // h = 50 µs, h/τ_lag = 0.016: RK4's error on the exponential forcing is below 1e-9.
        for k in 1..=500 {
            p.advance(1e-3, 20, tau_c, 0.0);
            let t = p.time();
            let e = (-t / tc).exp();
            let torque = tau_c * (1.0 - e);
            let omega = tau_c / j * (t - tc * (1.0 - e));
            let theta = tau_c / j * (0.5 * t * t - tc * t + tc * tc * (1.0 - e));
            assert!((p.motor_torque() - torque).abs() < 1e-9, "{k}");
            assert!(rel(p.omega(), omega) < 1e-9, "{k}: {} {omega}", p.omega());
            // θ ∝ t³ at first: its relative error is checked once it is not vanishingly small.
            if k >= 10 {
                assert!(rel(p.theta(), theta) < 1e-9, "{k}: {} {theta}", p.theta());
            } else {
                assert!(
                    (p.theta() - theta).abs() < 1e-14,
                    "{k}: {} {theta}",
                    p.theta()
                );
            }
        }
        // One time constant after a step, the torque is at 1 − 1/e of the command.
        let mut q = plant(frictionless(), Some(bw), 10.0);
        q.advance(tc, 100, tau_c, 0.0);
        assert!((q.motor_torque() - (1.0 - (-1.0f64).exp())).abs() < 1e-9);
    }

    #[test]
    fn torque_limit_clamps_the_command() {
        let mut p = plant(frictionless(), None, 2.0);
        for _ in 0..100 {
            p.advance(1e-3, 4, 100.0, 0.0);
        }
        assert_eq!(p.motor_torque(), 2.0);
        assert!(rel(p.omega(), 2.0 / 0.5 * 0.1) < 1e-9);
        let mut q = plant(frictionless(), Some(100.0), 2.0);
        for _ in 0..200 {
            q.advance(1e-3, 4, -100.0, 0.0);
            assert!(q.motor_torque() >= -2.0 - 1e-12);
        }
        assert!((q.motor_torque() + 2.0).abs() < 1e-6);
        // A NaN command counts as 0.
        q.advance(1e-3, 4, f64::NAN, 0.0);
        assert!(q.motor_torque().is_finite());
    }

    #[test]
    fn work_balances_kinetic_energy_friction_and_ripple() {
        let ripple = vec![
            TorqueHarmonic {
                amplitude_nm: 0.02,
                harmonic: 3,
                phase_rad: 0.4,
            },
            TorqueHarmonic {
                amplitude_nm: 0.005,
                harmonic: 32,
                phase_rad: 0.0,
            },
        ];
        let cfg = PlantConfig {
            inertia_kg_m2: 0.5,
            viscous_nm_s_per_rad: 0.05,
            coulomb_nm: 0.02,
            stiction_nm: 0.03,
            stiction_band_rad_s: 0.0,
            ripple: ripple.clone(),
        };
        let mut p = Plant::new(
            cfg,
            DisturbanceConfig {
                constant_nm: 0.001,
                noise_nm: 0.0,
                sinusoids: vec![crate::config::TimeSinusoid {
                    amplitude_nm: 0.002,
                    frequency_hz: 7.0,
                    phase_rad: 0.0,
                }],
            },
            MotorConfig {
                torque_limit_nm: 1.0,
                bandwidth_hz: Some(200.0),
            },
            0.3,
        );
        let theta0 = p.theta();
        let mut stuck_samples = 0;
        for k in 0..4000 {
            let t = f64::from(k) * 1e-3;
            p.advance(1e-3, 10, 0.3 * (TAU * 0.5 * t).sin(), 0.0);
            stuck_samples += usize::from(p.is_stuck());
        }
        // The command reverses twice: the table sticks and breaks away on the way.
        assert!(stuck_samples > 0);
        let l = p.ledger();
        let balance = l.motor - l.friction - l.ripple + l.disturbance - p.kinetic_energy();
        assert!(l.motor > 0.01 && l.friction > 0.01, "{l:?}");
        assert!(balance.abs() < 1e-9 * l.motor, "{balance} of {l:?}");
        let du = ripple_potential(&ripple, p.theta()) - ripple_potential(&ripple, theta0);
        assert!((l.ripple - du).abs() < 1e-9, "{} vs {du}", l.ripple);
    }

    fn sticky() -> PlantConfig {
        PlantConfig {
            inertia_kg_m2: 0.5,
            viscous_nm_s_per_rad: 0.0,
            coulomb_nm: 0.05,
            stiction_nm: 0.1,
            stiction_band_rad_s: 0.0,
            ripple: Vec::new(),
        }
    }

    #[test]
    fn stiction_holds_below_breakaway_and_slides_above() {
        let mut p = plant(sticky(), None, 5.0);
        for _ in 0..2000 {
            p.advance(1e-3, 10, 0.099, 0.0);
            assert!(p.is_stuck());
            assert_eq!(p.omega(), 0.0);
            assert_eq!(p.theta(), 0.0);
        }
        let mut q = plant(sticky(), None, 5.0);
        for _ in 0..1000 {
            q.advance(1e-3, 10, 0.11, 0.0);
            assert!(!q.is_stuck());
        }
        // Sliding from the first sub-step: ε = (0.11 − 0.05)/0.5.
        assert!(rel(q.omega(), 0.12 * q.time()) < 1e-9, "{}", q.omega());
    }

    #[test]
    fn a_sliding_table_stops_and_stays_stopped_without_chattering() {
        let mut p = plant(sticky(), None, 5.0);
        for _ in 0..500 {
            p.advance(1e-3, 10, 0.2, 0.0);
        }
        let w = p.omega();
        assert!(w > 0.1);
        // 0.03 N·m against 0.05 N·m of Coulomb friction: ε = −0.04 rad/s², stop at w/0.04.
        let t_stop = p.time() + w / 0.04;
        let mut transitions = 0;
        let mut was_stuck = false;
        let mut stopped_at = None;
        for _ in 0..10_000 {
            p.advance(1e-3, 10, 0.03, 0.0);
            assert!(p.omega() >= 0.0, "no reversal");
            if p.is_stuck() != was_stuck {
                transitions += 1;
                was_stuck = p.is_stuck();
                stopped_at.get_or_insert(p.time());
            }
        }
        assert_eq!(transitions, 1, "stuck once and for all");
        assert!(p.is_stuck() && p.omega() == 0.0);
        let stopped_at = stopped_at.unwrap_or(f64::NAN);
        assert!(
            stopped_at >= t_stop - 1e-9 && stopped_at - t_stop <= 1e-3 + 1e-9,
            "{stopped_at} vs {t_stop}"
        );
    }

    #[test]
    fn karnopp_band_sticks_a_viscous_decay() {
        let cfg = PlantConfig {
            inertia_kg_m2: 0.5,
            viscous_nm_s_per_rad: 0.5,
            coulomb_nm: 0.0,
            stiction_nm: 0.01,
            stiction_band_rad_s: 1e-4,
            ripple: Vec::new(),
        };
        let mut p = plant(cfg.clone(), None, 5.0);
        p.advance(0.1, 100, 1.0, 0.0);
        assert!(p.omega() > 0.05);
        for _ in 0..20_000 {
            p.advance(1e-3, 1, 0.0, 0.0);
        }
        assert!(p.is_stuck() && p.omega() == 0.0);
        let l = p.ledger();
        assert!((l.motor - l.friction).abs() < 1e-9, "{l:?}");
        // Without the band, the decay never reaches zero.
        let mut q = plant(
            PlantConfig {
                stiction_band_rad_s: 0.0,
                ..cfg
            },
            None,
            5.0,
        );
        q.advance(0.1, 100, 1.0, 0.0);
        for _ in 0..1000 {
            q.advance(1e-3, 1, 0.0, 0.0);
        }
        assert!(!q.is_stuck() && q.omega() > 0.0);
    }
}
