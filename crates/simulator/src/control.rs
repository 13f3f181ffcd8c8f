//! The built-in rate loop of `ratebench simulate`, and the run that follows a profile and writes
//! the samples CSV.
//!
//! The loop acts on the simulator's TRUE state (it is a stand-in that makes the table follow the
//! profile; the bench's real controller, acting on the estimated rate, lives in the service):
//!
//! `τ_cmd = J·a_sp (feedforward) + K_p·(ω_sp − ω) + clamp(K_i·(θ_ref − θ), ±τ_max)`
//!
//! where `θ_ref` integrates the setpoint rate (trapezoidal rule over the true period) and is
//! replaced by the setpoint's angle when the segment asks for a position (move-to). The integral
//! of the rate error is thus the angle error; clamping its term to the torque limit, and pulling
//! `θ_ref` back when it clamps, is the anti-windup.

use std::io::Write;

use ratebench_core::config::{BenchConfig, Checker};
use ratebench_core::profile::{Profile, ProfileRunner, Setpoint};
use ratebench_core::samples::{Column, SamplesWriter};
use ratebench_core::{Channel, SampleRow};

use crate::config::{ControllerConfig, SimConfig};
use crate::{SimError, Simulator};

/// A PI rate loop with acceleration feedforward on the true state.
#[derive(Debug, Clone)]
pub struct RateController {
    cfg: ControllerConfig,
    inertia: f64,
    limit: f64,
    theta_ref: f64,
    last_rate: Option<f64>,
}

impl RateController {
    /// A loop for a plant of inertia `inertia` (kg·m², for the feedforward) and torque limit
    /// `limit` (N·m), starting at angle `theta0` (rad).
    pub fn new(cfg: ControllerConfig, inertia: f64, limit: f64, theta0: f64) -> Self {
        RateController {
            cfg,
            inertia,
            limit,
            theta_ref: theta0,
            last_rate: None,
        }
    }

    /// The reference angle, rad.
    pub fn theta_ref(&self) -> f64 {
        self.theta_ref
    }

    /// The torque command for setpoint `sp`, `dt` (s) after the previous call, with the true
    /// angle `theta` (rad) and rate `omega` (rad/s).
    pub fn command(&mut self, sp: &Setpoint, dt: f64, theta: f64, omega: f64) -> f64 {
        match (sp.angle, self.last_rate) {
            (Some(a), _) => self.theta_ref = a,
            (None, Some(last)) => self.theta_ref += 0.5 * (last + sp.rate) * dt,
            (None, None) => {}
        }
        self.last_rate = Some(sp.rate);
        let ki = self.cfg.ki_nm_per_rad;
        let mut integral = ki * (self.theta_ref - theta);
        if integral.abs() > self.limit {
            integral = integral.signum() * self.limit;
            self.theta_ref = theta + integral / ki;
        }
        let ff = if self.cfg.feedforward {
            self.inertia * sp.accel
        } else {
            0.0
        };
        ff + self.cfg.kp_nm_s_per_rad * (sp.rate - omega) + integral
    }
}

/// What a [`run_profile`] did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RunSummary {
    /// Rows written.
    pub samples: u64,
    /// RMS of `ω − ω_sp` over the rows, rad/s.
    pub rms_rate_error: f64,
    /// Largest `|τ_motor|` seen at a sample, N·m.
    pub max_motor_torque: f64,
    /// Rows at which the command exceeded the torque limit.
    pub saturated: u64,
}

/// The number of samples in `duration_s` (device-clock s) at the bench's sample rate; refuses a
/// duration that is not finite or shorter than one sample period (key `duration`).
pub fn sample_count(bench: &BenchConfig, duration_s: f64) -> Result<u64, SimError> {
    Checker::new("command line", "").check(
        duration_s.is_finite() && duration_s * bench.sample_rate_hz >= 1.0,
        "duration",
        duration_s,
        "a finite duration of at least one sample period",
    )?;
    Ok((duration_s * bench.sample_rate_hz).round() as u64)
}

/// Follows `profile` for `duration_s` (device-clock s) with the built-in [`RateController`],
/// writing the samples CSV (every configured channel and `omega_true`) to `out`; `target` names
/// `out` in errors. The same inputs and seed give the same bytes.
pub fn run_profile<W: Write>(
    bench: &BenchConfig,
    sim: &SimConfig,
    profile: Profile,
    duration_s: f64,
    seed: u64,
    out: W,
    target: &str,
) -> Result<RunSummary, SimError> {
    let n = sample_count(bench, duration_s)?;
    let mut s = Simulator::new(bench, sim, seed)?;
    let io = |e: std::io::Error| SimError::Io {
        target: target.to_string(),
        message: e.to_string(),
    };
    let mut columns: Vec<Column> = Channel::ALL
        .into_iter()
        .filter(|ch| s.has(*ch))
        .map(Column::Channel)
        .collect();
    columns.push(Column::OmegaTrue);
    let mut w = SamplesWriter::new(out, &columns).map_err(io)?;
    let mut runner = ProfileRunner::new(profile, 0.0, 0.0, s.theta());
    let mut ctl = RateController::new(
        sim.controller.clone(),
        sim.plant.inertia_kg_m2,
        sim.motor.torque_limit_nm,
        s.theta(),
    );
    let (mut sum_sq, mut max_torque, mut saturated) = (0.0, 0.0f64, 0);
    for k in 0..n {
        let sp = runner.setpoint(k as f64 / bench.sample_rate_hz);
        let cmd = ctl.command(&sp, s.true_period(), s.theta(), s.omega());
        if cmd.abs() > sim.motor.torque_limit_nm {
            saturated += 1;
        }
        let row: SampleRow = s.step(cmd);
        w.write(&row).map_err(io)?;
        // The setpoint for the instant just sampled, for the tracking error.
        let at = runner.setpoint(row.t);
        sum_sq += (s.omega() - at.rate).powi(2);
        max_torque = max_torque.max(s.motor_torque().abs());
    }
    w.finish().map_err(io)?;
    Ok(RunSummary {
        samples: n,
        rms_rate_error: if n > 0 {
            (sum_sq / n as f64).sqrt()
        } else {
            0.0
        },
        max_motor_torque: max_torque,
        saturated,
    })
}
