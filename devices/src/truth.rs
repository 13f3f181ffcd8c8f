//! [`TruthHistory`]: the simulated table's true angle and rate over the last few seconds, by
//! host instant, so that a client can ask what the table truly did over any recent interval
//! (the mean rate over an estimation window is the change of the true angle across it divided
//! by its length).
//!
//! The physics thread records every step (not only the latest, as the state's watch channel
//! does): a reader that is late never misses a step.

use std::collections::VecDeque;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// How long the history keeps the steps.
pub const TRUTH_HISTORY: Duration = Duration::from_secs(5);

/// How far past the newest step [`TruthHistory::at`] carries the truth forward (by the rate and
/// the acceleration of that step): a physics thread that is a few steps behind still answers,
/// one that has stopped does not.
pub const TRUTH_EXTRAPOLATION: Duration = Duration::from_millis(50);

/// The truth at one instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TruthAt {
    /// True unwrapped angle, rad.
    pub theta_rad: f64,
    /// True rate, rad/s.
    pub omega_rad_s: f64,
}

#[derive(Debug, Clone, Copy)]
struct Step {
    at: Instant,
    theta: f64,
    omega: f64,
    epsilon: f64,
}

/// The steps of the last [`TRUTH_HISTORY`], shared by the physics thread (which adds them) and
/// the readers. Cheap to clone.
#[derive(Debug, Clone, Default)]
pub struct TruthHistory(Arc<Mutex<VecDeque<Step>>>);

impl TruthHistory {
    fn lock(&self) -> std::sync::MutexGuard<'_, VecDeque<Step>> {
        self.0.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Records the step true at `at`; forgets those older than [`TRUTH_HISTORY`] before it.
    pub(crate) fn push(&self, at: Instant, theta: f64, omega: f64, epsilon: f64) {
        let mut h = self.lock();
        if h.back().is_some_and(|b| at <= b.at) {
            return;
        }
        h.push_back(Step {
            at,
            theta,
            omega,
            epsilon,
        });
        while h.front().is_some_and(|f| f.at + TRUTH_HISTORY < at) {
            h.pop_front();
        }
    }

    /// The truth at host instant `t`: between two steps, the cubic that matches both steps'
    /// angle and rate (Hermite); after the newest, that step carried forward by its rate and
    /// acceleration for at most [`TRUTH_EXTRAPOLATION`]. `None` before the oldest step kept,
    /// or further than that past the newest.
    pub fn at(&self, t: Instant) -> Option<TruthAt> {
        let h = self.lock();
        let i = h.partition_point(|s| s.at <= t);
        let s0 = *h.get(i.checked_sub(1)?)?;
        let dt = t.duration_since(s0.at).as_secs_f64();
        match h.get(i) {
            Some(s1) => {
                let len = s1.at.duration_since(s0.at).as_secs_f64();
                Some(hermite(&s0, s1, len, dt))
            }
            None if t.duration_since(s0.at) <= TRUTH_EXTRAPOLATION => Some(TruthAt {
                theta_rad: s0.theta + s0.omega * dt + 0.5 * s0.epsilon * dt * dt,
                omega_rad_s: s0.omega + s0.epsilon * dt,
            }),
            None => None,
        }
    }
}

/// The cubic Hermite interpolant of the angle between `a` and `b` (`len` s apart), and its
/// derivative, `dt` s after `a`.
fn hermite(a: &Step, b: &Step, len: f64, dt: f64) -> TruthAt {
    if len <= 0.0 {
        return TruthAt {
            theta_rad: a.theta,
            omega_rad_s: a.omega,
        };
    }
    let s = dt / len;
    let (s2, s3) = (s * s, s * s * s);
    let h00 = 2.0 * s3 - 3.0 * s2 + 1.0;
    let h10 = s3 - 2.0 * s2 + s;
    let h01 = -2.0 * s3 + 3.0 * s2;
    let h11 = s3 - s2;
    let theta = h00 * a.theta + h10 * len * a.omega + h01 * b.theta + h11 * len * b.omega;
    // d/dt of the same cubic.
    let d00 = (6.0 * s2 - 6.0 * s) / len;
    let d10 = 3.0 * s2 - 4.0 * s + 1.0;
    let d01 = (-6.0 * s2 + 6.0 * s) / len;
    let d11 = 3.0 * s2 - 2.0 * s;
    let omega = d00 * a.theta + d10 * a.omega + d01 * b.theta + d11 * b.omega;
    TruthAt {
        theta_rad: theta,
        omega_rad_s: omega,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A table at constant acceleration, stepped every ms: the history gives its angle and rate
    /// at any instant between the steps (a cubic holds a parabola exactly), and after the newest
    /// step for at most TRUTH_EXTRAPOLATION.
    #[test]
    fn the_truth_between_and_after_the_steps() {
        let t0 = Instant::now();
        let (w0, eps) = (0.3, 2.0);
        let theta = |t: f64| 1.0 + w0 * t + 0.5 * eps * t * t;
        let h = TruthHistory::default();
        assert_eq!(h.at(t0), None, "an empty history knows nothing");
        for k in 0..100u64 {
            let t = k as f64 * 1e-3;
            h.push(t0 + Duration::from_millis(k), theta(t), w0 + eps * t, eps);
        }
        for us in [0u64, 1, 500, 12_345, 98_999, 99_000, 120_000] {
            let t = us as f64 * 1e-6;
            let a = h
                .at(t0 + Duration::from_micros(us))
                .expect("within the history");
            assert!((a.theta_rad - theta(t)).abs() < 1e-12, "{us} µs: {a:?}");
            assert!(
                (a.omega_rad_s - (w0 + eps * t)).abs() < 1e-9,
                "{us} µs: {a:?}"
            );
        }
        let late = t0 + Duration::from_millis(99) + TRUTH_EXTRAPOLATION + Duration::from_millis(1);
        assert_eq!(h.at(late), None, "too far past the newest step");
        assert_eq!(
            h.at(t0 - Duration::from_millis(1)),
            None,
            "before the oldest"
        );
        // Out-of-order steps are ignored.
        h.push(t0, 99.0, 99.0, 99.0);
        assert!((h.at(t0).unwrap().theta_rad - 1.0).abs() < 1e-15);
    }

    #[test]
    fn old_steps_are_forgotten() {
        let t0 = Instant::now();
        let h = TruthHistory::default();
        h.push(t0, 0.0, 0.0, 0.0);
        h.push(t0 + TRUTH_HISTORY + Duration::from_secs(1), 1.0, 0.0, 0.0);
        assert_eq!(h.at(t0), None);
        assert_eq!(h.lock().len(), 1);
    }
}
