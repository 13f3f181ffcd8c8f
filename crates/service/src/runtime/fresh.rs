//! The fresh rate: a per-sample Kalman filter on the gyro, run by the control loop on every
//! gyro sample received since its last cycle, so that the controller acts on a rate as old as
//! the newest gyro sample (under a sample period at 1 kHz), not on the window estimate (up to a
//! window and an estimator period old).
//!
//! The model: the state `(ω, α)`, rate and angular acceleration, driven by white jerk of
//! spectral density `q` (a constant-acceleration model); each gyro sample `y` is read as the
//! rate `ω_y = (y − b0)·u / M_g` (`b0` the nominal bias, `u` the gyro unit in rad/s, `M_g` the
//! scale), with the noise variance `(σ·u / M_g)²` of the bench config's fixed `sigma`. The jerk
//! density is `q = (a_max / t_approach)²·T0`: the acceleration limit reached over the
//! controller's final approach, the sharpest change of acceleration a profile commands, per
//! sample period `T0`.
//!
//! The fresh rate's standard uncertainty is `u = √(P_ωω + d_res²·(u/M_g)²/3)`: the filter's
//! own variance and the gyro's residual bias (uniform on `±d_res`), which the filter cannot
//! see. It is exported (`ratebench_fresh_rate_uncertainty_radians_per_second`, `/status`'s
//! `fresh_uncertainty_rad_s`); the unit test `fresh_u_is_honest` checks it against the
//! simulator's truth. It is NOT the certified rate: the window ML estimate (with its own u)
//! stays what `/status`'s `rate_rad_s` reports and what the safety checks use.
//!
//! One absurd sample cannot move it, two guards:
//! - a sample whose innovation is beyond [`GATE`] standard deviations of its prediction is
//!   refused and counted (`ratebench_fresh_rate_rejected_samples_total`); after
//!   [`RESTART_AFTER_REJECTED`] refused in a row the filter restarts from the next sample (the
//!   gyro's rate really moved, or the filter lost it);
//! - the controller acts on the fresh rate only while it agrees with the certified window
//!   estimate ([`agrees`]): within [`GATE`] combined standard uncertainties plus what the
//!   acceleration limit allows between the window's start and the sample. Otherwise it acts on
//!   the window estimate, which the robust layer screened.
//!
//! The controller compares the fresh rate with its reference at the newest sample's time
//! stamp ([`matched_window`]), which is the sample's instant: a stiff loop drives that error
//! to zero, so any instant between the two would show as a lag of the table of that much (the
//! former rule, the reference over the 1 ms before the stamp, left it 455 µs behind). The
//! stamps are the store's: what a link's `latency_s` subtracts (a constant delay from the
//! sampling instant to the stamp) moves them, and the fresh rate with them. A lag the
//! certified estimator gives its window's estimate must not reach the fresh rate, which is
//! the rate at its newest sample, not a window's.
//!
//! A gap of more than [`RESTART_AFTER_US`] between samples restarts the filter from the next
//! sample. Without a gyro, or with a gyro whose `sigma` is `"estimate"` (no known noise for
//! the filter), there is no fresh rate and the controller acts on a control window cut at now
//! (`super::control_window`, with a window lag), else on the certified window estimate.

use ratebench_core::BenchConfig;
use ratebench_core::config::Sigma;

use crate::config::ControlConfig;
use crate::samples::seconds;

/// A gap between gyro samples that restarts the filter, µs.
pub(crate) const RESTART_AFTER_US: u64 = 50_000;

/// The innovation gate and the agreement bound with the certified rate, standard deviations.
pub(crate) const GATE: f64 = 8.0;

/// Refused samples in a row after which the filter restarts from the next one.
pub(crate) const RESTART_AFTER_REJECTED: u32 = 3;

/// How old the fresh rate may be for the controller to act on it, µs (from the newest gyro
/// sample's stamp to the cycle): older, it falls back to the window estimate.
pub(crate) const MAX_AGE_US: u64 = 5_000;

/// The instant the controller compares the fresh rate `f` with its reference at, `(from, to)`
/// s on the run's clock: the newest sample's time stamp, both ends (the reference there, read
/// between the loop's steps, [`crate::controller::Controller::reference_over`]).
///
/// The stamp, not a window before it: a gyro sample is the rate at its instant, and the stamp
/// is that instant (format B: the IMU's own time, mapped by `clock::DeviceClock` with the
/// least transport delay it saw; format A: the receipt, less the link's `latency_s` once
/// configured). The controller drives `reference(matched) − ω(sample)` to zero, so the table
/// follows the reference shifted by `sample instant − matched instant`: the former rule (the
/// reference averaged over the 1 ms before the stamp, centred 0.5 ms before it) left the table
/// that far behind (+455 µs measured at 1 kHz on the virtual bench against the reference on
/// the wall clock, the fresh rate being the truth 34 µs before its stamp). The rule was tuned
/// on a model whose stamps were receipts 0.5 ms after the sample, and on a loop bench whose
/// measure of the lag was itself off by up to a period (see `benches/control_loop.rs`).
/// What a stamp is late by, a constant, is left as lag: the links' `latency_s` takes it out.
pub(crate) fn matched_window(f: &FreshRate) -> (f64, f64) {
    let t = seconds(f.t_us);
    (t, t)
}

/// The fresh rate after a sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct FreshRate {
    /// The newest gyro sample's time stamp, µs since the run's epoch (its instant, see
    /// [`matched_window`]).
    pub(crate) t_us: u64,
    /// The rate, rad/s.
    pub(crate) omega: f64,
    /// Its standard uncertainty, rad/s.
    pub(crate) u: f64,
}

/// The per-sample filter (see the module's rules).
#[derive(Debug, Clone)]
pub(crate) struct FreshFilter {
    /// rad/s per gyro output unit, over the scale.
    per_unit: f64,
    /// The nominal bias, gyro unit.
    bias: f64,
    /// The measurement variance, (rad/s)².
    r: f64,
    /// The residual bias's variance, (rad/s)².
    bias_var: f64,
    /// White jerk spectral density, (rad/s³)²·s.
    q: f64,
    /// The initial acceleration variance, (rad/s²)².
    a0_var: f64,
    x: [f64; 2],
    p: [[f64; 2]; 2],
    last: Option<FreshRate>,
    /// Samples refused in a row.
    refused_run: u32,
    /// Samples refused since the start.
    refused: u64,
}

impl FreshFilter {
    /// The filter for the bench's gyro and the controller's limits; `None` without a gyro, or
    /// when its sigma is not a fixed number > 0.
    pub(crate) fn new(bench: &BenchConfig, control: &ControlConfig) -> Option<Self> {
        let g = bench.channels.gyro.as_ref()?;
        let sigma = match g.sigma {
            Some(Sigma::Fixed(s)) if s > 0.0 && s.is_finite() => s,
            _ => return None,
        };
        if !(g.scale.is_finite() && g.scale != 0.0) {
            return None;
        }
        let per_unit = g.unit().to_rad_per_s() / g.scale;
        let t0 = 1.0 / bench.sample_rate_hz;
        let approach = control.approach_s.max(t0);
        let jerk = control.max_accel_rad_s2 / approach;
        let q = jerk * jerk * t0;
        let d = g.residual_bias_range() * per_unit;
        (q.is_finite() && q > 0.0).then_some(FreshFilter {
            per_unit,
            bias: g.bias,
            r: (sigma * per_unit).powi(2),
            bias_var: d * d / 3.0,
            q,
            a0_var: control.max_accel_rad_s2.powi(2),
            x: [0.0; 2],
            p: [[0.0; 2]; 2],
            last: None,
            refused_run: 0,
            refused: 0,
        })
    }

    /// Takes the gyro sample `value` (gyro unit) stamped `t_us`; a sample older than the
    /// last one is ignored, one not finite or beyond the gate is refused and counted.
    pub(crate) fn push(&mut self, t_us: u64, value: f64) {
        let w = (value - self.bias) * self.per_unit;
        if !w.is_finite() {
            self.refused += 1;
            return;
        }
        let dt_us = match self.last {
            Some(l) if t_us < l.t_us => return,
            Some(l)
                if t_us - l.t_us <= RESTART_AFTER_US
                    && self.refused_run < RESTART_AFTER_REJECTED =>
            {
                Some(t_us - l.t_us)
            }
            _ => None,
        };
        match dt_us {
            None => {
                self.x = [w, 0.0];
                self.p = [[self.r, 0.0], [0.0, self.a0_var]];
            }
            Some(dt_us) => {
                let (x, p) = (self.x, self.p);
                self.predict(seconds(dt_us));
                if !self.update(w) {
                    // Refused: the state stays as it was before the sample.
                    (self.x, self.p) = (x, p);
                    self.refused_run += 1;
                    self.refused += 1;
                    return;
                }
            }
        }
        self.refused_run = 0;
        self.last = Some(FreshRate {
            t_us,
            omega: self.x[0],
            u: (self.p[0][0] + self.bias_var).sqrt(),
        });
    }

    fn predict(&mut self, dt: f64) {
        let [w, a] = self.x;
        self.x = [w + a * dt, a];
        let p = self.p;
        // F P Fᵀ with F = [[1, dt], [0, 1]], plus the white-jerk Q.
        let p00 = p[0][0] + dt * (p[1][0] + p[0][1]) + dt * dt * p[1][1];
        let p01 = p[0][1] + dt * p[1][1];
        let p11 = p[1][1];
        let q = self.q;
        self.p = [
            [p00 + q * dt.powi(3) / 3.0, p01 + q * dt * dt / 2.0],
            [p01 + q * dt * dt / 2.0, p11 + q * dt],
        ];
    }

    /// Takes the rate `w`, unless its innovation is beyond [`GATE`] standard deviations of the
    /// prediction (then `false`, nothing changed).
    fn update(&mut self, w: f64) -> bool {
        let p = self.p;
        let s = p[0][0] + self.r;
        let innovation = w - self.x[0];
        if innovation.abs() > GATE * s.sqrt() {
            return false;
        }
        let k = [p[0][0] / s, p[1][0] / s];
        self.x = [self.x[0] + k[0] * innovation, self.x[1] + k[1] * innovation];
        // (I − K H) P, kept symmetric.
        let p00 = (1.0 - k[0]) * p[0][0];
        let p01 = (1.0 - k[0]) * p[0][1];
        let p11 = p[1][1] - k[1] * p[0][1];
        self.p = [[p00, p01], [p01, p11]];
        true
    }

    /// Samples refused since the start (innovation beyond the gate).
    pub(crate) fn refused(&self) -> u64 {
        self.refused
    }

    /// The rate after the newest sample.
    pub(crate) fn latest(&self) -> Option<FreshRate> {
        self.last
    }

    /// The newest sample's stamp, µs.
    pub(crate) fn last_t_us(&self) -> Option<u64> {
        self.last.map(|l| l.t_us)
    }
}

/// The fresh rate in force at `now_us`: the filter's, when its newest sample is at most
/// [`MAX_AGE_US`] old and it [`agrees`] with the certified window estimate `certified`
/// (`(rate, u, window start µs)`; none: no fresh rate either).
pub(crate) fn in_force(
    fresh: Option<FreshRate>,
    now_us: u64,
    certified: Option<(f64, f64, u64)>,
    max_accel_rad_s2: f64,
) -> Option<FreshRate> {
    let (rate, u, t_start_us) = certified?;
    fresh.filter(|f| {
        now_us.saturating_sub(f.t_us) <= MAX_AGE_US
            && agrees(f, rate, u, t_start_us, max_accel_rad_s2)
    })
}

/// Whether `f` agrees with the certified rate `rate ± u` of a window that started at
/// `t_start_us`: within [`GATE`] combined standard uncertainties plus the change the
/// acceleration limit allows from the window's start to `f`'s sample.
pub(crate) fn agrees(f: &FreshRate, rate: f64, u: f64, t_start_us: u64, max_accel: f64) -> bool {
    let moved = max_accel * seconds(f.t_us.saturating_sub(t_start_us));
    (f.omega - rate).abs() <= GATE * f.u.hypot(u) + moved
}

#[cfg(test)]
mod tests {
    use super::*;

    fn bench() -> BenchConfig {
        let path =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../devices/bench.toml");
        BenchConfig::load(&path).expect("devices/bench.toml")
    }

    fn control() -> ControlConfig {
        let text = include_str!("../../../../devices/virtual-service.toml");
        let t: toml::Table = text.parse().expect("virtual-service.toml");
        t["control"].clone().try_into().expect("[control]")
    }

    /// RMS of `(fresh − truth) / u` over a simulated run of the bench's table holding a 0.5 Hz
    /// sinusoid of 0.2 rad/s (the loop benchmark's profile), the gyro samples from the
    /// simulator's sensor model.
    ///
    /// The sim's table is driven on its true state (feedforward and a P loop), so this checks
    /// the filter alone: its error against the truth, in units of its own u, must have an RMS
    /// in [0.7, 1.3] (an honest u gives 1; over-confident > 1.3, over-cautious < 0.7), and its
    /// error RMS must stay within 5 % of the gyro's own per-sample noise (the filter adds none).
    #[test]
    fn fresh_u_is_honest() {
        let b = bench();
        let c = control();
        let mut sim = ratebench_sim::Simulator::from_bench(&b, 11).expect("the simulator");
        let mut f = FreshFilter::new(&b, &c).expect("a filter");
        let g = b.channels.gyro.clone().expect("a gyro");
        let (amp, w0) = (0.2, std::f64::consts::PI);
        let t0_us = (1e6 / b.sample_rate_hz).round() as u64;
        let (mut z2, mut e2, mut n) = (0.0, 0.0, 0u64);
        let mut torque = 0.0;
        for i in 0..20_000u64 {
            let row = sim.step(torque);
            let (Some(y), Some(truth)) = (row.gyro, row.omega_true) else {
                panic!("the simulator gives the gyro and the truth");
            };
            f.push(i * t0_us, y);
            let fr = f.latest().expect("a rate");
            if i >= 1000 {
                let e = fr.omega - truth;
                z2 += (e / fr.u).powi(2);
                e2 += e * e;
                n += 1;
            }
            let t = (i + 1) as f64 * t0_us as f64 * 1e-6;
            let (r, a) = (amp * (w0 * t).sin(), amp * w0 * (w0 * t).cos());
            torque = c.inertia_kg_m2 * a
                + c.viscous_ff_nm_s * r
                + c.coulomb_ff_nm * r.signum()
                + c.kp_nm_per_rad_s * (r - sim.omega());
        }
        let rms_z = (z2 / n as f64).sqrt();
        let rms_e = (e2 / n as f64).sqrt();
        let Some(Sigma::Fixed(sigma)) = g.sigma else {
            panic!("a fixed sigma");
        };
        let noise = sigma * g.unit().to_rad_per_s() / g.scale;
        println!(
            "fresh rate: RMS(z) = {rms_z:.3}, RMS(error) = {rms_e:.3e} rad/s, gyro noise {noise:.3e} rad/s"
        );
        assert!((0.7..=1.3).contains(&rms_z), "RMS(z) = {rms_z}");
        assert!(
            rms_e < noise,
            "RMS(error) = {rms_e:.3e} rad/s, noise {noise:.3e}"
        );
    }

    #[test]
    fn no_filter_without_a_fixed_sigma() {
        let mut b = bench();
        if let Some(g) = b.channels.gyro.as_mut() {
            g.sigma = Some(Sigma::Estimate);
        }
        assert!(FreshFilter::new(&b, &control()).is_none());
        b.channels.gyro = None;
        assert!(FreshFilter::new(&b, &control()).is_none());
    }

    #[test]
    fn a_gap_restarts_and_old_samples_are_ignored() {
        let b = bench();
        let g = b.channels.gyro.clone().expect("a gyro");
        let mut f = FreshFilter::new(&b, &control()).expect("a filter");
        let raw = |w: f64| w * g.scale / g.unit().to_rad_per_s() + g.bias;
        for i in 0..100 {
            f.push(1_000 * i, raw(0.1));
        }
        let a = f.latest().expect("a rate");
        assert!((a.omega - 0.1).abs() < 1e-9, "{a:?}");
        f.push(50_000, raw(5.0));
        assert_eq!(f.latest(), Some(a), "an older sample is ignored");
        f.push(99_000 + RESTART_AFTER_US + 1, raw(0.3));
        let b2 = f.latest().expect("a rate");
        assert_eq!(
            b2.omega,
            (raw(0.3) - g.bias) * g.unit().to_rad_per_s() / g.scale
        );
        let certified = Some((0.3, 1e-4, b2.t_us));
        assert!(in_force(Some(b2), b2.t_us + MAX_AGE_US, certified, 1.0).is_some());
        assert!(in_force(Some(b2), b2.t_us + MAX_AGE_US + 1, certified, 1.0).is_none());
        assert!(
            in_force(Some(b2), b2.t_us, None, 1.0).is_none(),
            "no certified rate, no fresh rate"
        );
    }

    #[test]
    fn one_absurd_sample_is_refused_and_a_real_change_restarts() {
        let b = bench();
        let g = b.channels.gyro.clone().expect("a gyro");
        let mut f = FreshFilter::new(&b, &control()).expect("a filter");
        let raw = |w: f64| w * g.scale / g.unit().to_rad_per_s() + g.bias;
        for i in 0..200 {
            f.push(1_000 * i, raw(0.1));
        }
        for (k, bad) in [f64::from(f32::MAX), 1e308, -3.0, 0.1 + 1e-3]
            .into_iter()
            .enumerate()
        {
            let before = f.latest();
            f.push(200_000 + 1_000 * k as u64, raw(bad));
            assert_eq!(f.latest(), before, "{bad} moved the fresh rate");
            assert_eq!(f.refused(), k as u64 + 1);
            // The next good sample is taken again.
            f.push(200_500 + 1_000 * k as u64, raw(0.1));
            assert!((f.latest().unwrap().omega - 0.1).abs() < 1e-9);
        }
        // A real step, refused RESTART_AFTER_REJECTED times, restarts the filter on it.
        let t = 204_000;
        for i in 0..u64::from(RESTART_AFTER_REJECTED) {
            f.push(t + 1_000 * i, raw(0.5));
            assert!((f.latest().unwrap().omega - 0.1).abs() < 1e-9);
        }
        f.push(t + 10_000, raw(0.5));
        assert!(
            (f.latest().unwrap().omega - 0.5).abs() < 1e-9,
            "restarted on the step"
        );
    }

    #[test]
    fn the_fresh_rate_must_agree_with_the_certified_one() {
        let f = FreshRate {
            t_us: 20_000,
            omega: 1.0,
            u: 1e-5,
        };
        // 10 ms since the window's start at 2 rad/s² allows 0.02 rad/s, plus 8 u.
        assert!(agrees(&f, 1.0 - 0.02, 1e-5, 10_000, 2.0));
        assert!(!agrees(&f, 1.0 - 0.0203, 1e-5, 10_000, 2.0));
        assert!(!agrees(&f, f64::NAN, 1e-5, 10_000, 2.0));
        let far = FreshRate { omega: 1e36, ..f };
        assert!(in_force(Some(far), 20_000, Some((1.0, 1e-4, 10_000)), 2.0).is_none());
    }
}
