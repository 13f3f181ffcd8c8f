//! The rate controller: pure, no clock of its own (time comes in with every step).
//!
//! Each step:
//! 1. the profile's setpoint (from [`ProfileRunner`]) is clamped to the rate limit and the
//!    *reference* rate moves towards it no faster than the acceleration limit allows over the
//!    elapsed time, so the reference never exceeds either limit;
//!    In a move-to segment the rate setpoint is corrected by `angle_gain_per_s` times the angle
//!    error (the profile's angle minus the table's: the encoder's reading when the service has
//!    one, [`Controller::set_angle`], carried forward between readings by the fused rate);
//! 2. the acceleration feedforward is the profile's own acceleration where the reference follows
//!    the profile, and the reference's slope where the limit holds it back;
//! 3. torque mode (CST): `τ = J·a_ff + b·ω_ref + c·sign(ω_ref) + kp·e + ki·∫e` (`kp`, `ki` the
//!    gains in force, see below), with
//!    `e = ω̄_ref − ω̂` on the fused rate, `ω̄_ref` the reference averaged over the estimate's own
//!    window (see [`Controller::step_measured`]); `c` the sliding friction, or the breakaway
//!    torque while the table is at rest (`|ω̂| < breakaway_below_rad_s`); anti-windup by
//!    conditional integration (the integral is not advanced while the output is saturated in
//!    the direction the error would push it, nor while the acceleration limit holds the
//!    reference back);
//!    the torque is clamped to the torque limit, and cut to 0 when it would push a table that
//!    is already beyond the rate limit further out;
//! 4. velocity mode (CSV): `v = ω_ref + k_i·∫e`, clamped to the rate limit and slewed at the
//!    acceleration limit against the previous command.
//!
//! Every command obeys the limits; the property test `limits_are_never_exceeded` checks it over
//! random profiles, measurements and time steps.
//!
//! # Two sets of gains: the fresh rate and the window estimate
//!
//! The service tells the controller which rate it acts on ([`Controller::set_fresh_feedback`]):
//! the fresh rate (a per-sample rate, about a sample period plus its transport old, see the
//! runtime's `fresh` module) or the window estimate (up to a window and an estimator period old,
//! 10 to 20 ms on the virtual bench). The delay bounds the loop's crossover `ωc ≈ kp/J`: each
//! millisecond costs `ωc·1 ms` of phase. On the window estimate the virtual bench runs
//! `kp = 7.5` (ωc = 15 rad/s, 9° per 10 ms); on the fresh rate, with `fresh_kp_nm_per_rad_s`
//! set, it runs `fresh_kp = 50, fresh_ki = 1250` (ωc = 100 rad/s, the PI's zero at 25 rad/s):
//! 6° a millisecond, and stable with the rate as old as the loop takes it (5 ms and its
//! transport: `the_fresh_gains_stay_stable_on_a_5_ms_old_rate`); at 100 rad/s the integral's
//! zero takes 14° and the motor's 300 Hz torque loop 3°.
//!
//! Why it pays on the loop bench's 0.5 Hz sinusoid (0.2 rad/s): with the window gains most of
//! the error was what the loop leaves of torque it cannot see coming, at `1/|J·s + kp + ki/s|`
//! (19 N·m/(rad/s) at 0.5 Hz, ~10 at 1 Hz): the cogging at the angle (3 mN·m at 32 a turn, at
//! 32·ω up to 6 rad/s) and the feedforward's delay (`J·a` acts a physics step and the motor's
//! lag after it is computed: `J·ȧ·τ`, 2 mN·m at 2 ms). With the fresh gains the loop takes both
//! down about twenty times (`the_fresh_gains_track_the_sinusoid_far_closer`: 1.3e-4 → 7.7e-6 rad/s
//! RMS on the model bench). The integral is kept as the torque it adds (`Σ ki·e·dt`), so a switch
//! between the two sets (the fresh rate too old, or out of agreement with the window estimate,
//! and back) does not step the torque.
//!
//! The error against a fresh rate is the reference at the sample's stamp (its instant: the
//! runtime's `fresh::matched_window`) less the rate ([`Controller::reference_over`]), the
//! reference read as linear between the loop's steps: the step nearest the stamp would be up
//! to half a period away from it as the loop's clock drifts against the sensors',
//! 0.63 rad/s² × up to 0.5 ms of error that is not the table's, which a stiff loop follows.
//! A stiff loop drives that error to zero, so the table follows the reference shifted by
//! `sample instant − matched instant`: matched at the instant, there is no lag whatever the
//! sample's transport (`the_lag_does_not_follow_the_transport_with_stamps_at_the_instant`);
//! the former rule, the reference over the 1 ms before the stamp, left the table 0.5 ms
//! behind. What is left is what the stamp is late by (a constant: a link's `latency_s`).
//!
//! For shutdown, [`Controller::begin_stop`] replaces the profile by rate 0: the reference comes
//! down at [`STOP_ACCEL_FRACTION`] of the acceleration limit, the torque bounded so that the
//! table's own deceleration stays under the limit ([`Controller::torque_bounds`]), and
//! [`Controller::stop_complete`] tells when it is done.

use ratebench_core::profile::{Profile, ProfileRunner, Setpoint};

use crate::config::{ControlConfig, DriveMode};

/// One step's output.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Command {
    /// The profile's setpoint, before limits.
    pub setpoint: Setpoint,
    /// The limited reference rate, rad/s.
    pub reference_rate: f64,
    /// The acceleration feedforward, rad/s².
    pub reference_accel: f64,
    /// Rate error `ω_ref − ω̂`, rad/s, when there is a fused rate.
    pub error: Option<f64>,
    /// Torque command, N·m (CST; 0 in CSV).
    pub torque_nm: f64,
    /// Velocity command, rad/s (CSV; the reference in CST, for information).
    pub velocity_rad_s: f64,
}

/// The rate controller.
#[derive(Debug, Clone)]
pub struct Controller {
    cfg: ControlConfig,
    mode: DriveMode,
    runner: ProfileRunner,
    reference: f64,
    /// The integral term: in torque mode the torque it adds, N·m (`Σ ki·e·dt`, so that a change
    /// of gains between the fresh and the window feedback does not step the torque); in
    /// velocity mode `∫e dt`, rad.
    integral: f64,
    /// Whether the next steps' rate is the fresh rate (the fresh gains apply), see
    /// [`Controller::set_fresh_feedback`].
    fresh: bool,
    velocity: f64,
    angle: f64,
    /// Whether `angle` was set from a measurement for this step (not to be integrated).
    angle_measured: bool,
    last_t: Option<f64>,
    stopping: bool,
    /// Whether the integral is held this step (a ramp, or its end still in the measurement).
    hold_integral: bool,
    /// Whether the reference is on a ramp held back by the acceleration limit, or on its final
    /// approach.
    landing: bool,
    /// The last step the acceleration limit held the reference back, s.
    ramp_end: Option<f64>,
    /// The reference over the last [`HISTORY_S`]: `(t, reference)` after each step.
    history: std::collections::VecDeque<(f64, f64)>,
}

/// The final approach ends when the reference is this close to the target, relative...
const LANDED: f64 = 1e-2;
/// ... or absolute, rad/s (0.02 °/h).
const LANDED_RAD_S: f64 = 1e-7;

/// The controlled stop's ramp, as a fraction of the acceleration limit.
pub const STOP_ACCEL_FRACTION: f64 = 0.9;

/// How far back the reference is kept, to match a measurement's window, s.
pub const HISTORY_S: f64 = 0.5;

impl Controller {
    /// A controller running `profile` from time `t0` (s), with the table at `rate` (rad/s).
    pub fn new(cfg: ControlConfig, mode: DriveMode, profile: Profile, t0: f64, rate: f64) -> Self {
        let reference = rate.clamp(-cfg.max_rate_rad_s, cfg.max_rate_rad_s);
        Controller {
            cfg,
            mode,
            runner: ProfileRunner::new(profile, t0, reference, 0.0),
            reference,
            integral: 0.0,
            fresh: false,
            velocity: reference,
            angle: 0.0,
            angle_measured: false,
            last_t: None,
            stopping: false,
            hold_integral: false,
            landing: false,
            ramp_end: None,
            history: std::collections::VecDeque::new(),
        }
    }

    /// Starts `profile` at time `t`, from the current reference rate and angle.
    pub fn set_profile(&mut self, profile: Profile, t: f64) {
        self.runner = ProfileRunner::new(profile, t, self.reference, self.angle);
        self.stopping = false;
    }

    /// The profile being run.
    pub fn runner(&self) -> &ProfileRunner {
        &self.runner
    }

    /// Starts the controlled stop: rate 0 at the acceleration limit.
    pub fn begin_stop(&mut self) {
        self.stopping = true;
    }

    /// Whether a controlled stop is under way.
    #[cfg(test)]
    pub fn is_stopping(&self) -> bool {
        self.stopping
    }

    /// Whether the controlled stop is done: reference at 0 and `rate` below the stopped rate.
    pub fn stop_complete(&self, rate: Option<f64>) -> bool {
        self.stopping
            && self.reference == 0.0
            && rate.is_some_and(|r| r.abs() < self.cfg.stopped_rate_rad_s)
    }

    /// Whether `rate` says the table is at rest (below the stopped rate; unknown is not).
    pub fn at_rest(&self, rate: Option<f64>) -> bool {
        rate.is_some_and(|r| r.abs() < self.cfg.stopped_rate_rad_s)
    }

    /// After a quick stop or while the drive is not enabled: forget the integral, and take the
    /// table's rate (or 0) as the reference, so that a restart begins from where the table is.
    pub fn reset(&mut self, rate: Option<f64>) {
        self.integral = 0.0;
        self.history.clear();
        self.reference = rate
            .unwrap_or(0.0)
            .clamp(-self.cfg.max_rate_rad_s, self.cfg.max_rate_rad_s);
        self.velocity = self.reference;
    }

    /// The table's angle as the controller has it, rad: the last measured angle
    /// ([`Controller::set_angle`]) carried forward by the fused rate, or the fused rate
    /// integrated from 0 when none was measured.
    pub fn angle(&self) -> f64 {
        self.angle
    }

    /// The table's measured angle at the time of the next step, rad (the encoder's reading,
    /// unwrapped, brought to that time): a move-to ends on this angle, not on one integrated
    /// from the rate, which drifts with the rate's error.
    pub fn set_angle(&mut self, angle: f64) {
        if angle.is_finite() {
            self.angle = angle;
            self.angle_measured = true;
        }
    }

    /// Says whether the rate of the next steps is the fresh rate (a per-sample rate about a
    /// sample period old) or the window estimate (up to a window and an estimator period old):
    /// with the fresh rate the loop runs on the fresh gains, when configured
    /// (`fresh_kp_nm_per_rad_s > 0`), otherwise on `kp_nm_per_rad_s` and `ki_nm_per_rad`.
    pub fn set_fresh_feedback(&mut self, fresh: bool) {
        self.fresh = fresh;
    }

    /// The gains of the torque loop in force: `(kp, ki)`, N·m per rad/s and N·m per rad.
    pub fn gains(&self) -> (f64, f64) {
        let c = &self.cfg;
        if self.fresh && c.fresh_kp_nm_per_rad_s > 0.0 {
            (c.fresh_kp_nm_per_rad_s, c.fresh_ki_nm_per_rad)
        } else {
            (c.kp_nm_per_rad_s, c.ki_nm_per_rad)
        }
    }

    /// The reference rate, rad/s.
    #[cfg(test)]
    pub fn reference(&self) -> f64 {
        self.reference
    }

    /// One step at time `t` (s, non-decreasing) with the fused rate `measured` (rad/s), taken
    /// as the rate now: the error is against the reference now.
    #[cfg(test)]
    pub fn step(&mut self, t: f64, measured: Option<f64>) -> Command {
        self.step_measured(t, measured, None)
    }

    /// The mean of the reference over `[from, to]` (s), from the history of the references this
    /// controller stepped to, read as linear between its steps (and held after the last);
    /// `None` when the history does not reach back to `from`, or `to < from`. At `from == to`,
    /// the reference then.
    ///
    /// Linear, not the steps that fall in the window: against the fresh rate the window is an
    /// instant (the sample's stamp, `fresh::matched_window`), and the nearest step would be up
    /// to half a period away from it, as the loop's clock drifts against the sensors': on the
    /// 0.5 Hz sinusoid of 0.2 rad/s, up to 0.63 rad/s² × 0.5 ms of error that is not the
    /// table's, which a stiff loop follows.
    pub fn reference_over(&self, from: f64, to: f64) -> Option<f64> {
        let h = &self.history;
        let first = h.front()?;
        if first.0 > from || to < from || !to.is_finite() {
            return None;
        }
        // The last step at or before `from`.
        let start = h.partition_point(|&(t, _)| t <= from).max(1) - 1;
        let at = |i: usize, x: f64| -> f64 {
            let (ta, ra) = h[i];
            match h.get(i + 1) {
                Some(&(tb, rb)) if tb > ta => {
                    ra + (rb - ra) * ((x - ta) / (tb - ta)).clamp(0.0, 1.0)
                }
                Some(&(_, rb)) => rb,
                None => ra,
            }
        };
        if to == from {
            return Some(at(start, from));
        }
        let mut sum = 0.0;
        let mut i = start;
        loop {
            let lo = h[i].0.max(from);
            let end = h.get(i + 1).map_or(f64::INFINITY, |n| n.0);
            let hi = end.min(to);
            if hi > lo {
                sum += (hi - lo) * 0.5 * (at(i, lo) + at(i, hi));
            }
            if end >= to || i + 1 >= h.len() {
                break;
            }
            i += 1;
        }
        Some(sum / (to - from))
    }

    /// One step at time `t` (s, non-decreasing) with the fused rate `measured` (rad/s), the
    /// average over `window` (`[from, to]`, s, on the same clock as `t`).
    ///
    /// The error is the mean of the reference over that same window less the measurement: a
    /// window-average estimate lags the table by half a window and its age, and against the
    /// reference *now* that lag would read as a rate error during every ramp (5 rad/s² × 15 ms
    /// = 0.075 rad/s on the virtual bench): the loop would brake harder than the reference and
    /// wind the integral up against the ramp. Matched in time, the error is the table's real
    /// departure from the reference; the feedforward drives the ramp. Without `window`, or
    /// when the history does not reach back to it, the reference now is used.
    pub fn step_measured(
        &mut self,
        t: f64,
        measured: Option<f64>,
        window: Option<(f64, f64)>,
    ) -> Command {
        let c = self.cfg;
        let dt = match self.last_t {
            Some(last) => (t - last).clamp(0.0, 10.0 * c.period_s()),
            None => 0.0,
        };
        self.last_t = Some(self.last_t.map_or(t, |last| last.max(t)));
        // The angle now: measured for this step, or carried forward by the fused rate.
        if !std::mem::take(&mut self.angle_measured)
            && let Some(w) = measured
        {
            self.angle += w * dt;
        }
        let setpoint = if self.stopping {
            Setpoint::STILL
        } else {
            self.runner.setpoint(t)
        };
        // A move-to segment also gives an angle: its error corrects the rate setpoint, so the
        // move ends on the angle.
        let correction = match setpoint.angle {
            Some(a) if a.is_finite() => c.angle_gain_per_s * (a - self.angle),
            _ => 0.0,
        };
        let wanted_rate = setpoint.rate + correction;
        let target = if wanted_rate.is_finite() {
            wanted_rate.clamp(-c.max_rate_rad_s, c.max_rate_rad_s)
        } else {
            0.0
        };
        let wanted = target - self.reference;
        // The controlled stop ramps a margin below the limit, so that the loop's corrections
        // (bounded below, in `torque`) fit under it.
        let a_lim = if self.stopping {
            STOP_ACCEL_FRACTION * c.max_accel_rad_s2
        } else {
            c.max_accel_rad_s2
        };
        let mut max_step = a_lim * dt;
        self.update_landing(
            dt > 0.0 && wanted.abs() > max_step,
            &setpoint,
            wanted,
            target,
        );
        if self.landing && c.approach_s > 0.0 {
            // The last approach is exponential: no corner at the end of the ramp.
            max_step = max_step.min(wanted.abs() * (dt / c.approach_s).min(1.0));
        }
        let step = wanted.clamp(-max_step, max_step);
        let previous = self.reference;
        self.reference = (previous + step).clamp(-c.max_rate_rad_s, c.max_rate_rad_s);
        let limited = wanted.abs() > max_step;
        let accel = if limited {
            if dt > 0.0 {
                ((self.reference - previous) / dt).clamp(-a_lim, a_lim)
            } else {
                0.0
            }
        } else if setpoint.accel.is_finite() {
            setpoint.accel.clamp(-a_lim, a_lim)
        } else {
            0.0
        };
        // The reference can sit at the rate limit while the profile still accelerates.
        let accel = if self.reference.abs() >= c.max_rate_rad_s && accel * self.reference > 0.0 {
            0.0
        } else {
            accel
        };
        self.history.push_back((t, self.reference));
        while self
            .history
            .front()
            .is_some_and(|&(h, _)| h < t - HISTORY_S)
        {
            self.history.pop_front();
        }
        let matched = window
            .and_then(|(from, to)| self.reference_over(from, to))
            .unwrap_or(self.reference);
        let error = measured.map(|w| matched - w);
        // The integral is held while the reference ramps (held back by the acceleration limit,
        // or on its final approach), and until the measurement's window starts a window's width
        // after that (so that samples received up to a window late, taken on the ramp, are out
        // of it): what the error shows then is the lag left (the samples' transport, which the
        // receipt times that label the window do not show: 3 ms at 5 rad/s² reads as
        // 0.015 rad/s), not a steady disturbance; integrated, after a 10 → 0.01 °/s step, it
        // held the table below its breakaway torque.
        let ramping = limited && self.reference != previous;
        if ramping {
            self.ramp_end = Some(t);
        }
        self.hold_integral = ramping
            || match (window, self.ramp_end) {
                (Some((from, to)), Some(end)) => from < end + (to - from).max(0.0),
                _ => false,
            };
        let mut cmd = Command {
            setpoint,
            reference_rate: self.reference,
            reference_accel: accel,
            error,
            torque_nm: 0.0,
            velocity_rad_s: self.reference,
        };
        match self.mode {
            DriveMode::Cst => cmd.torque_nm = self.torque(dt, measured, error, accel),
            DriveMode::Csv => cmd.velocity_rad_s = self.velocity(dt, error),
        }
        cmd
    }

    /// Whether the reference is on its final approach, given whether the acceleration limit
    /// holds it back this step (`held`), the setpoint, what is left to the target and the
    /// target.
    ///
    /// The final approach is to a target that stands still (a step of rate). One that moves
    /// (a sinusoid the reference fell behind after a late cycle: at 10 kHz, a cycle some 8 ms
    /// late, `dt` being capped at 10 periods) is caught up at the limit: an exponential
    /// approach would trail it by `slope × approach_s` (0.63 rad/s² × 50 ms = 0.03 rad/s on the
    /// loop bench's sinusoid), and, that being more than the limit allows a step, stay on for
    /// as long as it moves.
    fn update_landing(&mut self, held: bool, setpoint: &Setpoint, wanted: f64, target: f64) {
        if held && setpoint.accel == 0.0 {
            self.landing = true;
        } else if setpoint.accel != 0.0 || wanted.abs() <= (LANDED * target.abs()).max(LANDED_RAD_S)
        {
            self.landing = false;
        }
    }

    fn torque(&mut self, dt: f64, measured: Option<f64>, error: Option<f64>, accel: f64) -> f64 {
        let c = self.cfg;
        let (Some(w), Some(e)) = (measured, error) else {
            // No rate, no loop: the supervisor stops the drive; hold the integral.
            return 0.0;
        };
        let sign = if self.reference.abs() > 1e-12 {
            self.reference.signum()
        } else {
            0.0
        };
        // Friction: sliding (Coulomb) while the table moves, the breakaway torque while it is
        // at rest, so that neither the integral has to build up the difference between the two
        // at every stick (slowly, at a low rate: ki·e·t) nor take it away at every slip.
        let friction = if w.abs() < c.breakaway_below_rad_s {
            c.breakaway_ff_nm.max(c.coulomb_ff_nm)
        } else {
            c.coulomb_ff_nm
        };
        let ff = c.inertia_kg_m2 * accel + c.viscous_ff_nm_s * self.reference + friction * sign;
        // While the acceleration limit holds the reference back, the feedforward carries the
        // ramp and the integral is held, until the measurement is clear of the ramp: what the
        // error shows then is the ramp's transient and what is left of the estimate's lag (the
        // samples' transport, which the window's receipt times do not show: 3 ms at 5 rad/s²
        // is 0.015 rad/s), not a steady disturbance, and integrated it would hold a 0.01 °/s
        // table below its breakaway torque after a step down.
        let (kp, ki) = self.gains();
        let candidate = if self.hold_integral {
            self.integral
        } else {
            self.integral + ki * e * dt
        };
        let (lo, hi) = self.torque_bounds(w);
        let u_candidate = ff + kp * e + candidate;
        if (lo..=hi).contains(&u_candidate)
            || (u_candidate > hi && e < 0.0)
            || (u_candidate < lo && e > 0.0)
        {
            self.integral = candidate;
        }
        let u = ff + kp * e + self.integral;
        let mut torque = if u.is_finite() { u.clamp(lo, hi) } else { 0.0 };
        if w.abs() > c.max_rate_rad_s && torque * w > 0.0 {
            torque = 0.0;
        }
        torque
    }

    /// The torque command's bounds at the measured rate `w`: the torque limit, and, during the
    /// controlled stop with an inertia configured, the torque that would change the table's
    /// rate faster than the acceleration limit: `f ± J·a_max` around the torque that holds the
    /// table, `f` = the friction the feedforward models (`b·ω̂ + c·sign(ω̂)`, up to the
    /// breakaway torque at rest) plus what the integral has learnt (held over the ramp). So the
    /// limit holds for the table, not only for the reference: the loop's corrections (what is
    /// left of the estimate's lag on the ramp, a disturbance) cannot brake it harder than the
    /// limit. Friction the model leaves out and that falls with the rate (viscous) makes the
    /// bound conservative: the table then stops more slowly, never faster.
    pub fn torque_bounds(&self, w: f64) -> (f64, f64) {
        let c = self.cfg;
        let (mut lo, mut hi) = (-c.max_torque_nm, c.max_torque_nm);
        if self.stopping && c.inertia_kg_m2 > 0.0 && w.is_finite() {
            let span = c.inertia_kg_m2 * c.max_accel_rad_s2;
            let learnt = self.integral;
            let (centre, width) = if w.abs() < c.breakaway_below_rad_s || w == 0.0 {
                (learnt, span + c.breakaway_ff_nm.max(c.coulomb_ff_nm))
            } else {
                (
                    c.viscous_ff_nm_s * w + c.coulomb_ff_nm * w.signum() + learnt,
                    span,
                )
            };
            lo = lo.max(centre - width);
            hi = hi.min(centre + width);
            if lo > hi {
                // Only with a learnt torque beyond the torque limit: keep the torque limit.
                (lo, hi) = (-c.max_torque_nm, c.max_torque_nm);
            }
        }
        (lo, hi)
    }

    fn velocity(&mut self, dt: f64, error: Option<f64>) -> f64 {
        let c = self.cfg;
        if let Some(e) = error {
            let candidate = self.integral + e * dt;
            let v = self.reference + c.csv_ki_per_s * candidate;
            if v.abs() <= c.max_rate_rad_s || e * v < 0.0 {
                self.integral = candidate;
            }
        }
        let v = self.reference + c.csv_ki_per_s * self.integral;
        let v = if v.is_finite() { v } else { self.reference };
        let max_step = c.max_accel_rad_s2 * dt;
        let v = (self.velocity + (v - self.velocity).clamp(-max_step, max_step))
            .clamp(-c.max_rate_rad_s, c.max_rate_rad_s);
        self.velocity = v;
        v
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use ratebench_core::profile::Segment;

    fn cfg() -> ControlConfig {
        ControlConfig {
            kp_nm_per_rad_s: 2.0,
            ki_nm_per_rad: 20.0,
            inertia_kg_m2: 0.1,
            max_rate_rad_s: 1.0,
            max_accel_rad_s2: 0.5,
            max_torque_nm: 1.0,
            trip_rate_rad_s: 1.2,
            ..ControlConfig::default()
        }
    }

    /// A rigid platform `J·dω/dt = τ − b·ω`.
    struct Plant {
        j: f64,
        b: f64,
        w: f64,
    }

    impl Plant {
        fn step(&mut self, torque: f64, dt: f64) {
            self.w += (torque - self.b * self.w) / self.j * dt;
        }
    }

    #[test]
    fn tracks_a_constant_rate_and_ramps_under_the_accel_limit() {
        let c = cfg();
        let mut ctl = Controller::new(c, DriveMode::Cst, Profile::constant(0.8), 0.0, 0.0);
        let mut plant = Plant {
            j: 0.1,
            b: 0.05,
            w: 0.0,
        };
        let dt = c.period_s();
        let mut last_ref = 0.0;
        for k in 0..10_000 {
            let t = k as f64 * dt;
            let cmd = ctl.step(t, Some(plant.w));
            assert!((cmd.reference_rate - last_ref).abs() <= c.max_accel_rad_s2 * dt + 1e-12);
            last_ref = cmd.reference_rate;
            if t < 1.0 {
                // Ramping at 0.5 rad/s² the first 1.6 s.
                assert!((cmd.reference_rate - 0.5 * t).abs() < 1e-9, "{t} {cmd:?}");
            }
            plant.step(cmd.torque_nm, dt);
        }
        assert!((plant.w - 0.8).abs() < 1e-4, "{}", plant.w);
    }

    #[test]
    fn integral_does_not_wind_up_while_saturated() {
        let c = cfg();
        let mut ctl = Controller::new(c, DriveMode::Cst, Profile::constant(1.0), 0.0, 0.0);
        // A stuck table: the torque saturates for 20 s.
        for k in 0..20_000 {
            let cmd = ctl.step(k as f64 * c.period_s(), Some(0.0));
            if k > 3000 {
                assert_eq!(cmd.torque_nm, c.max_torque_nm);
            }
        }
        // Without anti-windup ki·∫e would be ~20·18 N·m: then overshoot for many seconds.
        assert!(ctl.integral <= c.max_torque_nm + 1e-9);
        // The table frees itself at the reference: the torque leaves saturation at once.
        let cmd = ctl.step(20.001, Some(1.0));
        assert!(cmd.torque_nm < c.max_torque_nm, "{cmd:?}");
    }

    #[test]
    fn controlled_stop_decelerates_at_the_limit_and_completes() {
        // The plant's viscous friction modelled, as the stop's torque bound expects.
        let c = ControlConfig {
            viscous_ff_nm_s: 0.05,
            ..cfg()
        };
        let mut ctl = Controller::new(c, DriveMode::Cst, Profile::constant(1.0), 0.0, 0.0);
        let mut plant = Plant {
            j: 0.1,
            b: 0.05,
            w: 0.0,
        };
        let dt = c.period_s();
        let mut t = 0.0;
        for _ in 0..5000 {
            let cmd = ctl.step(t, Some(plant.w));
            plant.step(cmd.torque_nm, dt);
            t += dt;
        }
        assert!((plant.w - 1.0).abs() < 0.01);
        ctl.begin_stop();
        let start = t;
        let mut last_ref = ctl.reference();
        while !ctl.stop_complete(Some(plant.w)) {
            let cmd = ctl.step(t, Some(plant.w));
            assert!(last_ref - cmd.reference_rate <= c.max_accel_rad_s2 * dt + 1e-12);
            assert!(cmd.reference_rate <= last_ref);
            last_ref = cmd.reference_rate;
            plant.step(cmd.torque_nm, dt);
            t += dt;
            assert!(t - start < 5.0, "stop did not complete");
        }
        // 1 rad/s at 0.9 · 0.5 rad/s² takes 2.2 s.
        assert!(t - start >= 1.0 / 0.45 - 2.0 * dt, "{}", t - start);
    }

    #[test]
    fn csv_velocity_follows_the_reference() {
        let c = cfg();
        let mut ctl = Controller::new(c, DriveMode::Csv, Profile::constant(0.5), 0.0, 0.0);
        let mut w = 0.0;
        let dt = c.period_s();
        for k in 0..5000 {
            let cmd = ctl.step(k as f64 * dt, Some(w));
            assert_eq!(cmd.torque_nm, 0.0);
            // A drive with a good velocity loop, 1 % low.
            w = 0.99 * cmd.velocity_rad_s;
        }
        assert!((w - 0.5).abs() < 2e-3, "{w}");
    }

    #[test]
    fn a_move_ends_on_its_angle_despite_a_rate_offset() {
        // A drive whose velocity loop runs 5 % slow, no integral correction of the rate: the
        // angle term alone makes up for it.
        let end_angle = |angle_gain_per_s: f64| {
            let c = ControlConfig {
                csv_ki_per_s: 0.0,
                angle_gain_per_s,
                ..cfg()
            };
            let profile = Profile::move_to(1.0, 0.5, 0.4);
            let mut ctl = Controller::new(c, DriveMode::Csv, profile, 0.0, 0.0);
            let (mut w, mut angle) = (0.0, 0.0);
            let dt = c.period_s();
            for k in 0..5000 {
                let cmd = ctl.step(k as f64 * dt, Some(w));
                w = 0.95 * cmd.velocity_rad_s;
                angle += w * dt;
            }
            angle
        };
        let without = end_angle(0.0);
        let with = end_angle(2.0);
        assert!((without - 0.95).abs() < 0.01, "{without}");
        assert!((with - 1.0).abs() < 0.01, "{with}");
        assert!((with - 1.0).abs() < 0.2 * (without - 1.0).abs());
    }

    /// The table starts at 0.7 rad and its measured rate reads 3 % high: integrated, the
    /// controller's angle would start at 0 and run ahead, and the move would end 0.7 rad plus
    /// 3 % short. Given the measured angle every 4th step (an encoder at a 250 Hz SYNC), the
    /// move ends on the angle asked, absolute.
    #[test]
    fn a_move_ends_on_the_measured_angle() {
        // No integral correction of the rate (it would settle the angle too, only slowly).
        let c = ControlConfig {
            angle_gain_per_s: 2.0,
            csv_ki_per_s: 0.0,
            ..cfg()
        };
        let profile = Profile::move_to(1.0, 0.5, 0.4);
        let run = |measure: bool| {
            let mut ctl = Controller::new(c, DriveMode::Csv, profile.clone(), 0.0, 0.0);
            let (mut w, mut angle) = (0.0, 0.7);
            let dt = c.period_s();
            if measure {
                ctl.set_angle(angle);
                ctl.set_profile(profile.clone(), 0.0);
            }
            for k in 0..6000 {
                if measure && k % 4 == 0 {
                    ctl.set_angle(angle);
                }
                let cmd = ctl.step(k as f64 * dt, Some(1.03 * w));
                w = cmd.velocity_rad_s;
                angle += w * dt;
            }
            angle
        };
        let measured = run(true);
        assert!((measured - 1.0).abs() < 1e-3, "{measured}");
        let integrated = run(false);
        assert!((integrated - 1.0).abs() > 0.5, "{integrated}");
    }

    fn segment() -> impl Strategy<Value = Segment> {
        prop_oneof![
            (-5.0..5.0f64).prop_map(|rate| Segment::Constant {
                rate,
                duration: Some(0.3)
            }),
            (-5.0..5.0f64, 0.1..50.0f64).prop_map(|(rate, accel)| Segment::Ramp {
                rate,
                accel,
                duration: Some(0.3)
            }),
            (0.0..5.0f64, 0.1..20.0f64).prop_map(|(amplitude, frequency_hz)| {
                Segment::Sinusoid {
                    amplitude,
                    frequency_hz,
                    phase: 0.0,
                    offset: 0.0,
                    duration: Some(0.3),
                }
            }),
        ]
    }

    /// The virtual bench's table (devices/bench.toml: J = 0.5 kg·m², viscous 0.02 N·m·s,
    /// Coulomb 0.04 N·m, breakaway 0.06 N·m, stiction band 1 µrad/s, the cogging and ripple,
    /// the 300 Hz torque loop) under the virtual bench's control defaults, closed on a fused
    /// rate as the service gets it: the average of the true rate over 10 ms windows back to
    /// back, whose samples arrive `transport` late (their receipt times, which label the
    /// window, lag the measurement), published at the window's end. Returns the true rates
    /// at 1 kHz from `profile_at` on, and whether the table was ever stuck after `from` s.
    struct BenchLoop {
        plant: ratebench_sim::plant::Plant,
        ctl: Controller,
        matched: bool,
        /// The latest fused rate and its window.
        published: Option<(f64, (f64, f64))>,
        /// (time, true rate) of the last 100 ms, to form the windows.
        past: std::collections::VecDeque<(f64, f64)>,
    }

    fn bench_control() -> ControlConfig {
        // The virtual bench's service settings (ratebench-virtual's DEFAULT_SERVICE).
        let table: toml::Table = include_str!("../../../devices/virtual-service.toml")
            .parse()
            .unwrap();
        let control = table["control"].clone();
        let mut c: ControlConfig = control.try_into().unwrap();
        c.timing = crate::config::Timing::Thread;
        c
    }

    /// The virtual bench's plant (`devices/bench.toml`: its inertia, friction, torque ripple
    /// and motor) under `disturbance`, at rest at angle 0.
    fn bench_plant(
        disturbance: ratebench_sim::config::DisturbanceConfig,
    ) -> ratebench_sim::plant::Plant {
        use ratebench_sim::config::{MotorConfig, PlantConfig, TorqueHarmonic};
        let h = |a: f64, n: u32, p: f64| TorqueHarmonic {
            amplitude_nm: a,
            harmonic: n,
            phase_rad: p,
        };
        let plant = PlantConfig {
            inertia_kg_m2: 0.5,
            viscous_nm_s_per_rad: 0.02,
            coulomb_nm: 0.04,
            stiction_nm: 0.06,
            stiction_band_rad_s: 1e-6,
            ripple: vec![h(0.002, 1, 0.0), h(0.003, 32, 0.7), h(0.001, 64, 1.9)],
        };
        let motor = MotorConfig {
            torque_limit_nm: 8.0,
            bandwidth_hz: Some(300.0),
        };
        ratebench_sim::plant::Plant::new(plant, disturbance, motor, 0.0)
    }

    impl BenchLoop {
        fn new(matched: bool, rate: f64) -> Self {
            let plant = bench_plant(Default::default());
            let ctl = Controller::new(
                bench_control(),
                DriveMode::Cst,
                Profile::constant(rate),
                0.0,
                0.0,
            );
            BenchLoop {
                plant,
                ctl,
                matched,
                published: None,
                past: Default::default(),
            }
        }

        /// Runs `profile` from `t0` for `secs`: the true rate and whether the table stuck, per ms.
        fn run(&mut self, t0: f64, secs: f64, profile: Option<Profile>) -> Vec<(f64, bool)> {
            const DT: f64 = 1e-3;
            let transport = 0.003;
            if let Some(p) = profile {
                self.ctl.set_profile(p, t0);
            }
            let mut out = Vec::new();
            let n = (secs / DT).round() as usize;
            for k in 0..n {
                let t = t0 + k as f64 * DT;
                let past = &mut self.past;
                past.push_back((t, self.plant.omega()));
                while past.front().is_some_and(|p| p.0 < t - 0.1) {
                    past.pop_front();
                }
                // A window ends every 10 ms: the samples received in it were taken `transport`
                // earlier.
                if k % 10 == 0 && t > 0.0 {
                    let (from, to) = (t - 0.01, t);
                    let taken: Vec<f64> = past
                        .iter()
                        .filter(|p| p.0 >= from - transport && p.0 < to - transport)
                        .map(|p| p.1)
                        .collect();
                    let mean = taken.iter().sum::<f64>() / taken.len() as f64;
                    self.published = Some((mean, (from, to)));
                }
                let published = self.published;
                let cmd = match (published, self.matched) {
                    (Some((w, win)), true) => self.ctl.step_measured(t, Some(w), Some(win)),
                    (w, _) => self.ctl.step(t, Some(w.map_or(0.0, |w| w.0))),
                };
                self.plant.advance(DT, 10, cmd.torque_nm, 0.0);
                out.push((self.plant.omega(), self.plant.is_stuck()));
            }
            out
        }
    }

    /// The virtual bench's table (as [`BenchLoop`]'s, with the torque noise and the 50 Hz
    /// pick-up of `devices/bench.toml`) on the fresh rate, as the service runs it: the physics
    /// steps every 1 ms with the torque held over the step (the drive applies what it has at
    /// the step's start); the gyro's sample of a step's end (the true rate and the gyro's white
    /// noise, 0.5 °/h a sample) is received `receipt_s` later, stamped `stamp_s` after its
    /// instant; the control loop runs `cycles` times a physics step, its clock apart from the
    /// physics' (its cycles fall anywhere in the step), on the newest sample received, matched
    /// to the reference at its stamp (`fresh::matched_window`), as `decide` does, or, with
    /// `match_s > 0`, averaged over that long before the stamp (the former rule).
    struct FreshLoop {
        cfg: ControlConfig,
        /// Control cycles per physics step.
        cycles: u32,
        /// From a sample's instant to its receipt, s.
        receipt_s: f64,
        /// From a sample's instant to its stamp, s (format B: the least transport delay the
        /// device clock's mapping keeps, 0 here; format A: the receipt's, `receipt_s`).
        stamp_s: f64,
        /// The reference is averaged over this long before the stamp, s (0: at the stamp).
        match_s: f64,
        /// When the controlled stop begins, s.
        stop_at: Option<f64>,
        /// Every `.0` s the host stalls for `.1` s: no control cycle runs (the drive holds the
        /// last command) and the samples taken are received at the stall's end.
        stalls: Option<(f64, f64)>,
    }

    /// One physics step of a [`FreshLoop`].
    #[derive(Debug, Clone, Copy)]
    struct FreshStep {
        /// The step's end, s.
        t: f64,
        /// The true rate then, rad/s.
        omega: f64,
        /// The profile's rate then, rad/s.
        profile: f64,
        /// Whether the table is stuck.
        stuck: bool,
    }

    impl FreshLoop {
        fn new(cfg: ControlConfig) -> Self {
            FreshLoop {
                cfg,
                cycles: 1,
                receipt_s: 5e-4,
                stamp_s: 0.0,
                match_s: 0.0,
                stop_at: None,
                stalls: None,
            }
        }

        fn run(&self, profile: Profile, secs: f64) -> Vec<FreshStep> {
            use rand::{Rng, SeedableRng};
            use ratebench_sim::config::{DisturbanceConfig, TimeSinusoid};
            const DT: f64 = 1e-3;
            let disturbance = DisturbanceConfig {
                constant_nm: 0.0,
                noise_nm: 2e-4,
                sinusoids: vec![TimeSinusoid {
                    amplitude_nm: 5e-4,
                    frequency_hz: 50.0,
                    phase_rad: 0.0,
                }],
            };
            let mut plant = bench_plant(disturbance);
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
            let mut gauss = move || {
                let (u1, u2): (f64, f64) = (rng.random::<f64>().max(1e-300), rng.random());
                (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
            };
            let mut phases = rand_chacha::ChaCha8Rng::seed_from_u64(8);
            let gyro_sigma = 0.5 * std::f64::consts::PI / 180.0 / 3600.0;
            let mut reference = ProfileRunner::new(profile.clone(), 0.0, 0.0, 0.0);
            let mut ctl = Controller::new(self.cfg, DriveMode::Cst, profile, 0.0, 0.0);
            let mut torque = 0.0;
            let mut queue = std::collections::VecDeque::new();
            let mut newest: Option<(f64, (f64, f64))> = None;
            let mut out = Vec::new();
            let cycles = self.cycles.max(1);
            for k in 0..(secs / DT).round() as usize {
                let t = k as f64 * DT;
                plant.advance(DT, 10, torque, 2e-4 * gauss());
                let sampled = plant.omega() + gyro_sigma * gauss();
                let stalled = |x: f64| {
                    self.stalls
                        .map(|(every, len)| {
                            (x.rem_euclid(every) < len).then(|| x - x.rem_euclid(every) + len)
                        })
                        .unwrap_or(None)
                };
                let receipt = t + DT + self.receipt_s;
                let stamp = t + DT + self.stamp_s;
                queue.push_back((stalled(receipt).unwrap_or(receipt), stamp, sampled));
                let phase = phases.random::<f64>() * DT / f64::from(cycles);
                for c in 0..cycles {
                    let tc = t + DT + phase + f64::from(c) * DT / f64::from(cycles);
                    if stalled(tc).is_some() {
                        continue;
                    }
                    if self.stop_at.is_some_and(|at| tc >= at) && !ctl.is_stopping() {
                        ctl.begin_stop();
                    }
                    while let Some(&(_, stamp, w)) = queue.front().filter(|q| q.0 <= tc) {
                        queue.pop_front();
                        newest = Some((w, (stamp - self.match_s, stamp)));
                    }
                    ctl.set_fresh_feedback(newest.is_some());
                    let cmd = match newest {
                        Some((w, win)) => ctl.step_measured(tc, Some(w), Some(win)),
                        None => ctl.step_measured(tc, Some(0.0), None),
                    };
                    // The drive holds the last command at the next step's start.
                    torque = cmd.torque_nm;
                }
                out.push(FreshStep {
                    t: t + DT,
                    omega: plant.omega(),
                    profile: reference.setpoint(t + DT).rate,
                    stuck: plant.is_stuck(),
                });
            }
            out
        }
    }

    fn rms(v: impl Iterator<Item = f64>) -> f64 {
        let (sum, n) = v.fold((0.0, 0usize), |(s, n), e| (s + e * e, n + 1));
        (sum / n.max(1) as f64).sqrt()
    }

    fn sine() -> Profile {
        Profile {
            unit: Default::default(),
            repeat: false,
            segments: vec![Segment::Sinusoid {
                amplitude: 0.2,
                frequency_hz: 0.5,
                phase: 0.0,
                offset: 0.0,
                duration: None,
            }],
        }
    }

    /// The tracking error of `run` from 2 s on: its RMS, and the RMS of what is left once its
    /// part at 0.5 Hz (a gain or a lag) is taken out.
    fn tracking(run: &[FreshStep]) -> (f64, f64) {
        let tail: Vec<&FreshStep> = run.iter().filter(|s| s.t >= 2.0).collect();
        let w = std::f64::consts::PI;
        let n = tail.len() as f64;
        let (gs, gc) = tail.iter().fold((0.0, 0.0), |(a, b), s| {
            let e = s.omega - s.profile;
            (
                a + 2.0 * e * (w * s.t).sin() / n,
                b + 2.0 * e * (w * s.t).cos() / n,
            )
        });
        let all = rms(tail.iter().map(|s| s.omega - s.profile));
        let rest = rms(tail
            .iter()
            .map(|s| s.omega - s.profile - gs * (w * s.t).sin() - gc * (w * s.t).cos()));
        (all, rest)
    }

    /// The table's lag behind the profile in `run` from 2 s on, s: the error's part along the
    /// profile's derivative (`A·ω0·cos ω0t` for `A·sin ω0t`, [`sine`]) over its amplitude.
    fn lag_s(run: &[FreshStep]) -> f64 {
        let tail: Vec<&FreshStep> = run.iter().filter(|s| s.t >= 2.0).collect();
        let w = std::f64::consts::PI;
        // Least squares of the error on sin and cos (not the orthogonality of a whole number
        // of periods: the tail is 6 s, three periods, so both agree).
        let (mut ss, mut sc, mut cc, mut es, mut ec) = (0.0, 0.0, 0.0, 0.0, 0.0);
        for p in &tail {
            let (sn, cs) = (w * p.t).sin_cos();
            let e = p.omega - p.profile;
            (ss, sc, cc, es, ec) = (
                ss + sn * sn,
                sc + sn * cs,
                cc + cs * cs,
                es + e * sn,
                ec + e * cs,
            );
        }
        let det = ss * cc - sc * sc;
        let along_cos = (ss * ec - sc * es) / det;
        // ω(t) = A·sin(ω0(t − lag)) ≈ A·sin ω0t − A·ω0·lag·cos ω0t.
        -along_cos / (0.2 * w)
    }

    /// The run-to-run lag (issue 15): the fresh rate's transport changes from run to run (and
    /// with the load); the controller compares the rate with the reference at the sample's
    /// stamp, so with stamps at the sample's instant (format B, the device's time) the table is
    /// on the reference whatever the transport: |lag| < 15 µs for a sample received 0.2, 1 or
    /// 3 ms after its instant, at 1 and 10 control cycles a physics step. The former rule (the
    /// reference over the 1 ms before the stamp) leaves it 0.5 ms behind; with stamps at the
    /// receipt (format A, no `latency_s`) it leads by the transport (its rate is compared with
    /// the reference that late), which is what a link's `latency_s` subtracts.
    #[test]
    fn the_lag_does_not_follow_the_transport_with_stamps_at_the_instant() {
        for cycles in [1, 10] {
            for receipt_s in [2e-4, 1e-3, 3e-3] {
                let mut l = FreshLoop::new(bench_control());
                (l.cycles, l.receipt_s) = (cycles, receipt_s);
                let run = l.run(sine(), 8.0);
                let (now, rest) = tracking(&run);
                let now_lag = lag_s(&run);
                l.match_s = 1e-3;
                let former = lag_s(&l.run(sine(), 8.0));
                l.match_s = 0.0;
                l.stamp_s = receipt_s;
                let at_receipt = lag_s(&l.run(sine(), 8.0));
                println!(
                    "{cycles} cycles a step, received {:.1} ms late: lag {:+.1} µs (RMS {now:.2e}, \
                     rest {rest:.2e} rad/s); former rule {:+.1} µs; stamped at receipt {:+.1} µs",
                    receipt_s * 1e3,
                    now_lag * 1e6,
                    former * 1e6,
                    at_receipt * 1e6
                );
                assert!(now_lag.abs() < 15e-6, "lag {now_lag:e} s");
                assert!(
                    (former - 5e-4).abs() < 30e-6,
                    "former rule: lag {former:e} s"
                );
                assert!(
                    (at_receipt + receipt_s).abs() < 30e-6,
                    "stamped at receipt: lag {at_receipt:e} s"
                );
            }
        }
    }

    /// The 0.5 Hz sinusoid of 0.2 rad/s (the loop bench's) on the fresh rate at 1 kHz and
    /// 10 kHz: with the virtual bench's fresh gains (kp 50, ki 1250) the error is under a
    /// quarter of the window gains' (kp 7.5, ki 60) on the same fresh rate, where the ripple
    /// at the angle (3 mN·m at 32 per turn) and the feedforward's delay (the torque acts a step
    /// and the motor's lag later) were most of it. Measured: 1.33e-4 → 7.8e-6 rad/s at 1 kHz.
    #[test]
    fn the_fresh_gains_track_the_sinusoid_far_closer() {
        let fresh = bench_control();
        assert!(fresh.fresh_kp_nm_per_rad_s > fresh.kp_nm_per_rad_s);
        let window_gains = ControlConfig {
            fresh_kp_nm_per_rad_s: 0.0,
            ..fresh
        };
        for cycles in [1, 10] {
            let mut with = FreshLoop::new(fresh);
            with.cycles = cycles;
            let mut without = FreshLoop::new(window_gains);
            without.cycles = cycles;
            let (new, new_rest) = tracking(&with.run(sine(), 8.0));
            let (old, _) = tracking(&without.run(sine(), 8.0));
            println!(
                "{cycles} cycles a step: window gains {old:.3e}, fresh gains {new:.3e} rad/s (rest {new_rest:.3e})"
            );
            assert!(new < 0.25 * old, "{new:.3e} against {old:.3e}");
            assert!(new < 2e-5, "{new:.3e} rad/s");
        }
    }

    /// The fresh gains' margin: with the fresh rate as old as the loop takes it (5 ms,
    /// `fresh::MAX_AGE_US`, and its transport) the loop still settles, matched at the
    /// samples' stamps: what is left is not an oscillation.
    /// A loaded host: every 0.5 s the loop stalls 15 ms (the drive holds the last torque) and
    /// the samples of the stall arrive at its end. The fresh gains recover sooner than the
    /// window gains: measured 2.6e-4 against 5.1e-4 rad/s RMS.
    #[test]
    fn the_fresh_gains_recover_from_stalls_sooner() {
        let fresh = bench_control();
        let window_gains = ControlConfig {
            fresh_kp_nm_per_rad_s: 0.0,
            ..fresh
        };
        let run = |c: ControlConfig| {
            let mut l = FreshLoop::new(c);
            l.stalls = Some((0.5, 0.015));
            tracking(&l.run(sine(), 8.0)).0
        };
        let (new, old) = (run(fresh), run(window_gains));
        println!("15 ms stalls every 0.5 s: window gains {old:.3e}, fresh gains {new:.3e} rad/s");
        assert!(new < 0.7 * old, "{new:.3e} against {old:.3e}");
    }

    #[test]
    fn the_fresh_gains_stay_stable_on_a_5_ms_old_rate() {
        let mut l = FreshLoop::new(bench_control());
        l.receipt_s = 5.5e-3;
        let (all, rest) = tracking(&l.run(sine(), 8.0));
        println!("5.5 ms late: error {all:.3e} rad/s, without its 0.5 Hz part {rest:.3e}");
        assert!(rest < 2e-4, "{rest:.3e} rad/s besides the lag");
        // 5 ms of lag on a slope of 0.63 rad/s²: 2.2e-3 rad/s RMS.
        assert!(all < 3e-3, "{all:.3e} rad/s");
    }

    /// 10 °/s, then 0.01 °/s on the fresh rate with the fresh gains: the table comes down
    /// without reversing or sticking, and holds 0.01 °/s to within 2e-5 rad/s on average and
    /// RMS from 1 s after the step (the window loop's bounds, [`BenchLoop`]).
    #[test]
    fn on_the_fresh_rate_the_bench_comes_down_to_0_01_deg_per_s_without_sticking() {
        let deg = std::f64::consts::PI / 180.0;
        let profile = Profile {
            unit: Default::default(),
            repeat: false,
            segments: vec![
                Segment::Constant {
                    rate: 10.0 * deg,
                    duration: Some(2.0),
                },
                Segment::Constant {
                    rate: 0.01 * deg,
                    duration: None,
                },
            ],
        };
        let run = FreshLoop::new(bench_control()).run(profile, 4.0);
        let at10: Vec<f64> = run
            .iter()
            .filter(|s| s.t > 1.0 && s.t <= 2.0)
            .map(|s| s.omega)
            .collect();
        let mean10 = at10.iter().sum::<f64>() / at10.len() as f64;
        assert!((mean10 - 10.0 * deg).abs() < 1e-4, "10 °/s: {mean10}");
        let after: Vec<&FreshStep> = run.iter().filter(|s| s.t > 2.0).collect();
        let lowest = after.iter().map(|s| s.omega).fold(f64::INFINITY, f64::min);
        let stuck = after.iter().filter(|s| s.stuck).count();
        let tail: Vec<f64> = after
            .iter()
            .filter(|s| s.t > 3.0)
            .map(|s| s.omega - 0.01 * deg)
            .collect();
        let mean = tail.iter().sum::<f64>() / tail.len() as f64;
        let rms = rms(tail.iter().copied());
        println!(
            "lowest {lowest:.3e} rad/s, stuck {stuck} ms, mean error {mean:.3e}, rms {rms:.3e}"
        );
        assert!(lowest > 0.0, "the table reversed to {lowest:.3e} rad/s");
        assert_eq!(stuck, 0, "the table stuck for {stuck} ms");
        assert!(mean.abs() < 2e-5, "mean error {mean:.3e} rad/s");
        assert!(rms < 2e-5, "RMS error {rms:.3e} rad/s");
    }

    /// From rest at 0.01 °/s on the fresh rate: the table breaks away within 0.5 s and slides at
    /// the rate without sticking again.
    #[test]
    fn on_the_fresh_rate_the_bench_breaks_away_at_0_01_deg_per_s() {
        let deg = std::f64::consts::PI / 180.0;
        let run = FreshLoop::new(bench_control()).run(Profile::constant(0.01 * deg), 2.0);
        let first_move = run.iter().position(|s| !s.stuck).unwrap_or(run.len());
        let tail: Vec<&FreshStep> = run.iter().filter(|s| s.t > 1.0).collect();
        let mean = tail.iter().map(|s| s.omega - 0.01 * deg).sum::<f64>() / tail.len() as f64;
        let rms = rms(tail.iter().map(|s| s.omega - 0.01 * deg));
        let stuck = tail.iter().filter(|s| s.stuck).count();
        println!(
            "broke away after {first_move} ms; mean error {mean:.3e}, rms {rms:.3e}, stuck {stuck} ms"
        );
        assert!(first_move < 500, "stuck for {first_move} ms");
        assert!(mean.abs() < 2e-5, "mean {mean:.3e}");
        assert_eq!(stuck, 0, "stuck again");
        assert!(rms < 2e-5, "RMS error {rms:.3e} rad/s");
    }

    /// Asserts that the rate `w` (rad/s, a sample every 1 ms from the stop's start) falls no
    /// steeper than the 5 rad/s² limit over every 50 ms, nor than 2 % over it over every 1 ms,
    /// and ends at rest (within 2e-3 rad/s); prints the figures, returns the last rate.
    fn assert_stops_under_the_limit(w: &[f64]) -> f64 {
        let steepest_50 = w
            .windows(51)
            .map(|p| (p[0] - p[50]) / 0.05)
            .fold(0.0, f64::max);
        let steepest_1 = w
            .windows(2)
            .map(|p| (p[0] - p[1]) / 1e-3)
            .fold(0.0, f64::max);
        let end = w[w.len() - 1];
        println!(
            "stop: steepest {steepest_50:.3} rad/s² over 50 ms, {steepest_1:.3} over 1 ms, end {end:.2e}"
        );
        assert!(steepest_50 <= 5.0, "{steepest_50:.3} rad/s² over 50 ms");
        assert!(steepest_1 <= 5.0 * 1.02, "{steepest_1:.3} rad/s² over 1 ms");
        assert!(end.abs() < 2e-3, "still at {end} rad/s");
        end
    }

    /// The controlled stop from 2 rad/s on the fresh rate with the fresh gains: the table's own
    /// deceleration over every 50 ms and every 1 ms stays under the 5 rad/s² limit, and it ends
    /// at rest.
    #[test]
    fn on_the_fresh_rate_the_bench_stops_under_the_acceleration_limit() {
        let mut l = FreshLoop::new(bench_control());
        l.stop_at = Some(2.0);
        let run = l.run(Profile::constant(2.0), 3.5);
        let before = run.iter().rfind(|s| s.t < 2.0).map(|s| s.omega);
        assert!(before.is_some_and(|w| (w - 2.0).abs() < 1e-3), "{before:?}");
        let w: Vec<f64> = run
            .iter()
            .filter(|s| s.t >= 1.999)
            .map(|s| s.omega)
            .collect();
        assert_stops_under_the_limit(&w);
    }

    /// After a late cycle on a sinusoid (20 ms without a step, at 10 kHz: `dt` capped at 1 ms,
    /// so the profile moved 0.013 rad/s, more than the limit allows the step) the reference
    /// catches the profile up at the acceleration limit, and follows it again within 10 ms; it does not fall into the final approach, which trailed a moving profile
    /// by its slope × `approach_s` (0.03 rad/s) for as long as it moved.
    #[test]
    fn after_a_late_cycle_the_reference_catches_a_sinusoid_up() {
        let c = ControlConfig {
            rate_hz: 10_000.0,
            ..bench_control()
        };
        let mut ctl = Controller::new(c, DriveMode::Cst, sine(), 0.0, 0.0);
        let profile = |t: f64| 0.2 * (std::f64::consts::PI * t).sin();
        let mut t = 0.0;
        while t < 1.0 {
            ctl.step(t, Some(profile(t)));
            t += 1e-4;
        }
        // 20 ms late.
        t += 2e-2;
        let mut worst_after_10ms = 0.0f64;
        let resume = t;
        while t < resume + 0.3 {
            let cmd = ctl.step(t, Some(profile(t)));
            if t > resume + 0.01 {
                worst_after_10ms = worst_after_10ms.max((cmd.reference_rate - profile(t)).abs());
            }
            t += 1e-4;
        }
        println!(
            "reference off the profile from 10 ms after the late cycle: at most {worst_after_10ms:.3e} rad/s"
        );
        assert!(worst_after_10ms < 1e-4, "{worst_after_10ms:.3e} rad/s");
    }

    /// The reference over a window is the mean of the reference read as linear between the
    /// steps, wherever the window falls between them: on a ramp, the reference at its middle.
    #[test]
    fn the_reference_over_a_window_is_read_between_the_steps() {
        let c = cfg();
        let mut ctl = Controller::new(c, DriveMode::Cst, Profile::constant(1.0), 0.0, 0.0);
        // Ramping at 0.5 rad/s² from 0, a step every 1 ms.
        for k in 0..200 {
            ctl.step(k as f64 * 1e-3, Some(0.0));
        }
        for (from, to) in [
            (0.1003, 0.1013),
            (0.1, 0.11),
            (0.15025, 0.15075),
            (0.1234, 0.1234),
        ] {
            let mid = 0.5 * (from + to);
            let got = ctl.reference_over(from, to).unwrap();
            assert!(
                (got - 0.5 * mid).abs() < 1e-12,
                "[{from}, {to}]: {got} against {}",
                0.5 * mid
            );
        }
        // After the last step: held.
        let last = ctl.reference();
        assert!((last - 0.5 * 0.199).abs() < 1e-12, "{last}");
        assert!((ctl.reference_over(0.199, 0.3).unwrap() - last).abs() < 1e-15);
        assert_eq!(ctl.reference_over(-1.0, 0.1), None);
        assert_eq!(ctl.reference_over(0.1, 0.05), None);
    }

    /// 10 °/s, then 0.01 °/s (the 35 ms ramp at 5 rad/s²): against the reference of the
    /// estimate's own window the table comes down without reversing or sticking and holds
    /// 0.01 °/s from 1 s after the step to within 2e-5 rad/s on average (the system test's
    /// bound); against the reference now (the former error) the estimate's ~13 ms lag reads as
    /// 0.065 rad/s of error all along the ramp, the table reverses and sticks.
    #[test]
    fn the_bench_comes_down_from_10_to_0_01_deg_per_s_without_sticking() {
        let deg = std::f64::consts::PI / 180.0;
        for matched in [true, false] {
            let mut b = BenchLoop::new(matched, 10.0 * deg);
            let warm = b.run(0.0, 2.0, None);
            let at10 = warm[1000..].iter().map(|p| p.0).sum::<f64>() / 1000.0;
            assert!((at10 - 10.0 * deg).abs() < 1e-3, "10 °/s: {at10}");
            let after = b.run(2.0, 2.0, Some(Profile::constant(0.01 * deg)));
            let lowest = after.iter().map(|p| p.0).fold(f64::INFINITY, f64::min);
            let stuck = after.iter().filter(|p| p.1).count();
            let tail = &after[1000..];
            let mean = tail.iter().map(|p| p.0).sum::<f64>() / tail.len() as f64;
            let err = mean - 0.01 * deg;
            let rms = (tail.iter().map(|p| (p.0 - 0.01 * deg).powi(2)).sum::<f64>()
                / tail.len() as f64)
                .sqrt();
            println!(
                "matched {matched}: lowest {lowest:.3e} rad/s, stuck {stuck} ms, mean error {err:.3e}, rms {rms:.3e}"
            );
            if matched {
                // The samples' 3 ms of transport, which the receipt times do not show, still
                // read as 0.015 rad/s of error on a ramp at 5 rad/s²: with a plain ramp to the
                // end the table dips to -5e-3 rad/s (the loop, τ = J/kp = 67 ms, cannot follow
                // the corner); the final approach (50 ms) takes the corner away.
                assert!(lowest > 0.0, "the table reversed to {lowest:.3e} rad/s");
                assert_eq!(stuck, 0, "the table stuck for {stuck} ms");
                assert!(err.abs() < 2e-5, "mean error {err:.3e} rad/s");
                assert!(rms < 5e-5, "RMS error {rms:.3e} rad/s");
            } else {
                assert!(
                    stuck > 0 || err.abs() > 2e-5,
                    "the former error no longer fails: stuck {stuck} ms, mean error {err:.3e}"
                );
            }
        }
    }

    /// From rest at 0.01 °/s: the breakaway feedforward (0.06 N·m while |ω̂| < 2e-5 rad/s)
    /// frees the table as soon as the integral has added the ripple at its angle (a few mN·m),
    /// instead of the whole 0.02 N·m between Coulomb and breakaway (at a rate error of
    /// 1.7e-4 rad/s the integral builds 0.01 N·m per second: 2 s); then it slides, at the rate,
    /// without sticking again (with 0.065 N·m, the excess at the slip overshoots the rate and
    /// the loop falls into a stick-slip cycle: measured RMS 1.5e-4 rad/s).
    #[test]
    fn the_bench_breaks_away_at_0_01_deg_per_s() {
        let deg = std::f64::consts::PI / 180.0;
        let mut b = BenchLoop::new(true, 0.01 * deg);
        let out = b.run(0.0, 2.0, None);
        let first_move = out.iter().position(|p| !p.1).unwrap_or(out.len());
        let tail = &out[1000..];
        let mean = tail.iter().map(|p| p.0).sum::<f64>() / tail.len() as f64;
        let rms = (tail.iter().map(|p| (p.0 - 0.01 * deg).powi(2)).sum::<f64>()
            / tail.len() as f64)
            .sqrt();
        let stuck = tail.iter().filter(|p| p.1).count();
        println!(
            "broke away after {first_move} ms; mean error {:.3e}, rms {rms:.3e}, stuck {stuck} ms of 1000",
            mean - 0.01 * deg
        );
        assert!(first_move < 500, "stuck for {first_move} ms");
        assert!((mean - 0.01 * deg).abs() < 2e-5, "mean {mean:.3e}");
        assert_eq!(stuck, 0, "stuck again");
        assert!(rms < 5e-5, "RMS error {rms:.3e} rad/s");
    }

    /// The controlled stop from 2 rad/s on the bench's plant (as the system test): the table's
    /// own deceleration, over every 50 ms and every 1 ms, stays under the 5 rad/s² limit, with
    /// 3 ms of transport the window's times do not show, and the table ends at rest.
    #[test]
    fn the_bench_stops_under_the_acceleration_limit() {
        let mut b = BenchLoop::new(true, 2.0);
        let run = b.run(0.0, 2.0, None);
        assert!((run[run.len() - 1].0 - 2.0).abs() < 1e-3);
        b.ctl.begin_stop();
        let stop = b.run(2.0, 1.5, None);
        let w: Vec<f64> = std::iter::once(run[run.len() - 1].0)
            .chain(stop.iter().map(|p| p.0))
            .collect();
        let end = assert_stops_under_the_limit(&w);
        assert!(b.ctl.stop_complete(Some(end)));
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]
        #[test]
        fn limits_are_never_exceeded(
            segments in proptest::collection::vec(segment(), 1..4),
            measured in proptest::collection::vec(proptest::option::weighted(0.9, -3.0..3.0f64), 200),
            dts in proptest::collection::vec(0.0..0.003f64, 200),
            csv in any::<bool>(),
            stop_at in 0usize..400,
        ) {
            let c = cfg();
            let profile = Profile { unit: Default::default(), repeat: true, segments };
            let mode = if csv { DriveMode::Csv } else { DriveMode::Cst };
            let mut ctl = Controller::new(c, mode, profile, 0.0, 0.0);
            let mut t = 0.0;
            let mut last_ref = 0.0;
            let mut last_v = 0.0;
            for k in 0..400 {
                if k == stop_at { ctl.begin_stop(); }
                let dt = dts[k % dts.len()];
                t += dt;
                let cmd = ctl.step(t, measured[k % measured.len()]);
                let allowed = c.max_accel_rad_s2 * dt.min(10.0 * c.period_s()) + 1e-12;
                prop_assert!(cmd.torque_nm.abs() <= c.max_torque_nm);
                prop_assert!(cmd.reference_rate.abs() <= c.max_rate_rad_s);
                prop_assert!(cmd.velocity_rad_s.abs() <= c.max_rate_rad_s);
                prop_assert!(cmd.reference_accel.abs() <= c.max_accel_rad_s2);
                prop_assert!((cmd.reference_rate - last_ref).abs() <= allowed);
                if csv {
                    prop_assert!((cmd.velocity_rad_s - last_v).abs() <= allowed);
                }
                last_ref = cmd.reference_rate;
                last_v = cmd.velocity_rad_s;
            }
        }
    }
}

/// Refuses a profile (validated, in rad) that asks for more than the limits of `cfg`: a rate
/// above `max_rate_rad_s` (a sinusoid's offset plus amplitude), an acceleration above
/// `max_accel_rad_s2` (a sinusoid's peak `2π·f·amplitude`), a move-to angle beyond
/// `max_angle_rad`. The error names the segment, the value and the limit. (The loop would
/// otherwise clamp them silently: the table would not do what was asked.)
pub fn check_limits(cfg: &ControlConfig, profile: &Profile) -> Result<(), String> {
    use ratebench_core::profile::Segment;
    let rate_key = (
        "service.control.max_rate_rad_s",
        cfg.max_rate_rad_s,
        "rad/s",
    );
    let accel_key = (
        "service.control.max_accel_rad_s2",
        cfg.max_accel_rad_s2,
        "rad/s²",
    );
    let angle_key = ("service.control.max_angle_rad", cfg.max_angle_rad, "rad");
    for (i, seg) in profile.segments.iter().enumerate() {
        let (kind, asks): (&str, Vec<Ask>) = match seg {
            Segment::Hold { .. } => ("hold", vec![]),
            Segment::Constant { rate, .. } => ("constant", vec![("rate", rate.abs(), rate_key)]),
            Segment::Ramp { rate, accel, .. } => (
                "ramp",
                vec![
                    ("rate", rate.abs(), rate_key),
                    ("accel", accel.abs(), accel_key),
                ],
            ),
            Segment::Sinusoid {
                amplitude,
                frequency_hz,
                offset,
                ..
            } => (
                "sinusoid",
                vec![
                    (
                        "|offset| + |amplitude|",
                        offset.abs() + amplitude.abs(),
                        rate_key,
                    ),
                    (
                        "peak acceleration 2π·frequency_hz·|amplitude|",
                        2.0 * std::f64::consts::PI * frequency_hz.abs() * amplitude.abs(),
                        accel_key,
                    ),
                ],
            ),
            Segment::MoveTo {
                angle,
                max_rate,
                accel,
            } => (
                "move-to",
                vec![
                    ("|angle|", angle.abs(), angle_key),
                    ("max_rate", max_rate.abs(), rate_key),
                    ("accel", accel.abs(), accel_key),
                ],
            ),
        };
        for (what, value, (key, limit, unit)) in asks {
            if value.is_nan() || value > limit {
                return Err(format!(
                    "segment {i} ({kind}): {what} = {} {unit} is beyond {key} = {limit} {unit}",
                    number(value)
                ));
            }
        }
    }
    Ok(())
}

/// What a segment asks for: what, how much, and the limit (key, value, unit).
type Ask = (&'static str, f64, Limit);
/// A limit: its key, its value and its unit.
type Limit = (&'static str, f64, &'static str);

/// `v` for a message: in exponent form when very large or small.
fn number(v: f64) -> String {
    if v != 0.0 && !(1e-3..1e6).contains(&v.abs()) {
        format!("{v:e}")
    } else {
        format!("{v}")
    }
}

#[cfg(test)]
mod limit_tests {
    use super::*;

    fn profile(json: &str) -> Profile {
        serde_json::from_str::<Profile>(json)
            .unwrap()
            .validate("test")
            .unwrap()
    }

    #[test]
    fn profiles_beyond_the_limits_are_refused_naming_the_limit_and_the_value() {
        let cfg = ControlConfig::default();
        for (json, names) in [
            (
                r#"{"segment":[{"kind":"constant","rate":100.0}]}"#,
                &["segment 0 (constant)", "rate = 100", "max_rate_rad_s = 10"][..],
            ),
            (
                r#"{"segment":[{"kind":"hold","duration":1.0},{"kind":"ramp","rate":-11.0,"accel":1.0}]}"#,
                &["segment 1 (ramp)", "rate = 11", "max_rate_rad_s"],
            ),
            (
                r#"{"segment":[{"kind":"ramp","rate":1.0,"accel":50.0}]}"#,
                &["accel = 50", "max_accel_rad_s2 = 5"],
            ),
            (
                r#"{"segment":[{"kind":"move-to","angle":1e300,"max_rate":1.0,"accel":1.0}]}"#,
                &["|angle| = 1e300", "max_angle_rad"],
            ),
            (
                r#"{"segment":[{"kind":"sinusoid","amplitude":1.0,"frequency_hz":1.0}]}"#,
                &["peak acceleration", "6.28", "max_accel_rad_s2"],
            ),
            (
                r#"{"segment":[{"kind":"sinusoid","amplitude":6.0,"frequency_hz":0.01,"offset":5.0}]}"#,
                &["|offset| + |amplitude| = 11", "max_rate_rad_s"],
            ),
        ] {
            let e = check_limits(&cfg, &profile(json)).expect_err(json);
            for n in names {
                assert!(e.contains(n), "{json}: {e} lacks {n}");
            }
        }
        // At the limits: taken.
        for json in [
            r#"{"segment":[{"kind":"constant","rate":10.0}]}"#,
            r#"{"segment":[{"kind":"ramp","rate":-10.0,"accel":5.0}]}"#,
            r#"{"segment":[{"kind":"move-to","angle":6000.0,"max_rate":10.0,"accel":5.0}]}"#,
            r#"{"segment":[{"kind":"sinusoid","amplitude":0.5,"frequency_hz":1.0}]}"#,
            r#"{"segment":[{"kind":"hold"}]}"#,
        ] {
            assert_eq!(check_limits(&cfg, &profile(json)), Ok(()), "{json}");
        }
    }
}
