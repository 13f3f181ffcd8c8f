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
    /// True angular acceleration, rad/s²: between two steps the second derivative of the
    /// cubic (its integral over a step is that step's change of rate, exactly), after the
    /// newest step that step's.
    pub epsilon_rad_s2: f64,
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

    /// The host instant of the newest step recorded (`None` before the first).
    pub fn newest(&self) -> Option<Instant> {
        self.lock().back().map(|s| s.at)
    }

    /// The truth at host instant `t` once the physics is close to it: waits (sleeping 200 µs at
    /// a time) until a step no earlier than `t − ahead` is recorded, for at most `wait`, then
    /// answers as [`TruthHistory::at_or_carried`] does (interpolated, or carried forward from
    /// the newest step). For a device thread that samples the truth at its
    /// own instant and sends at once, as a real sensor does: with `ahead` a step or two, it
    /// neither waits for the physics' next step (which would add up to a step to its latency)
    /// nor carries a late physics' state far. Not for an async task (it blocks).
    pub fn at_when_near(&self, t: Instant, ahead: Duration, wait: Duration) -> Option<TruthAt> {
        let deadline = Instant::now() + wait;
        let from = t.checked_sub(ahead).unwrap_or(t);
        while self.newest().is_none_or(|n| n < from) && Instant::now() < deadline {
            std::thread::sleep(Duration::from_micros(200));
        }
        self.at_or_carried(t)
    }

    /// [`TruthHistory::at`], or, past [`TRUTH_EXTRAPOLATION`] after the newest step (a physics
    /// thread stopped or starved for longer), that step carried forward at its rate: the
    /// devices' best guess of where the table is. `None` before the first step (or before the
    /// oldest step kept).
    pub fn at_or_carried(&self, t: Instant) -> Option<TruthAt> {
        if let Some(a) = self.at(t) {
            return Some(a);
        }
        let h = self.lock();
        let s = *h.back()?;
        let dt = t.checked_duration_since(s.at)?.as_secs_f64();
        Some(TruthAt {
            theta_rad: s.theta + s.omega * dt,
            omega_rad_s: s.omega,
            epsilon_rad_s2: 0.0,
        })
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
                // The step before s0 gives the physics' step: a much longer one is a resync.
                let step = i
                    .checked_sub(2)
                    .and_then(|k| h.get(k))
                    .map(|p| s0.at.duration_since(p.at).as_secs_f64());
                if step.is_some_and(|p| len > RESYNC_GAP * p) {
                    return Some(across_gap(&s0, s1, len, dt));
                }
                Some(hermite(&s0, s1, len, dt))
            }
            None if t.duration_since(s0.at) <= TRUTH_EXTRAPOLATION => Some(TruthAt {
                theta_rad: s0.theta + s0.omega * dt + 0.5 * s0.epsilon * dt * dt,
                omega_rad_s: s0.omega + s0.epsilon * dt,
                epsilon_rad_s2: s0.epsilon,
            }),
            None => None,
        }
    }
}

/// Two steps further apart than this many of the physics' steps are the two sides of a resync
/// (the physics fell more than [`crate::MAX_LAG`] behind and went on from the present).
const RESYNC_GAP: f64 = 4.0;

/// Across a resync gap the physics did not move the table in host time (its state after the
/// gap is one step on from the one before it): the angle and the rate linear between the
/// steps, no acceleration. A cubic through the two steps' rates over the long gap would invent
/// a swing of the angle (±ω·gap/4) and accelerations of ±6ω/gap, which the virtual sensors
/// would then read (at 10 °/s and a 0.2 s gap: ±5 rad/s²).
fn across_gap(a: &Step, b: &Step, len: f64, dt: f64) -> TruthAt {
    let s = (dt / len).clamp(0.0, 1.0);
    TruthAt {
        theta_rad: a.theta + s * (b.theta - a.theta),
        omega_rad_s: a.omega + s * (b.omega - a.omega),
        epsilon_rad_s2: 0.0,
    }
}

/// The cubic Hermite interpolant of the angle between `a` and `b` (`len` s apart), and its
/// derivative, `dt` s after `a`.
fn hermite(a: &Step, b: &Step, len: f64, dt: f64) -> TruthAt {
    if len <= 0.0 {
        return TruthAt {
            theta_rad: a.theta,
            omega_rad_s: a.omega,
            epsilon_rad_s2: a.epsilon,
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
    // d²/dt², on the angle's change (not the angles themselves: an angle of hundreds of rad
    // would lose digits in the sum).
    let e_theta = (6.0 - 12.0 * s) / (len * len);
    let e10 = (6.0 * s - 4.0) / len;
    let e11 = (6.0 * s - 2.0) / len;
    let epsilon = e_theta * (b.theta - a.theta) + e10 * a.omega + e11 * b.omega;
    TruthAt {
        theta_rad: theta,
        omega_rad_s: omega,
        epsilon_rad_s2: epsilon,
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
            assert!((a.epsilon_rad_s2 - eps).abs() < 1e-6, "{us} µs: {a:?}");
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

    /// Between steps the acceleration is the cubic's: its mean over a step is the step's
    /// change of rate divided by its length, whatever the rate did (here a sine, 1 ms steps, at
    /// an angle of 300 rad, where the digits of the angle count).
    #[test]
    fn the_acceleration_between_steps_integrates_to_the_change_of_rate() {
        let t0 = Instant::now();
        let w = |t: f64| 2.0 + 0.5 * (40.0 * t).sin();
        let th = |t: f64| 300.0 + 2.0 * t - 0.5 / 40.0 * ((40.0 * t).cos() - 1.0);
        let e = |t: f64| 20.0 * (40.0 * t).cos();
        let h = TruthHistory::default();
        for k in 0..50u64 {
            let t = k as f64 * 1e-3;
            h.push(t0 + Duration::from_millis(k), th(t), w(t), e(t));
        }
        for k in [3u64, 17, 40] {
            // The mean of ε over step k (midpoint rule on 100 points).
            let mean = (0..100)
                .map(|i| {
                    let at = t0 + Duration::from_micros(k * 1000 + i * 10 + 5);
                    h.at(at).unwrap().epsilon_rad_s2
                })
                .sum::<f64>()
                / 100.0;
            let want = (w((k + 1) as f64 * 1e-3) - w(k as f64 * 1e-3)) / 1e-3;
            assert!((mean - want).abs() < 1e-3, "step {k}: {mean} vs {want}");
            let mid = h.at(t0 + Duration::from_micros(k * 1000 + 500)).unwrap();
            let exact = e(k as f64 * 1e-3 + 5e-4);
            assert!(
                (mid.epsilon_rad_s2 - exact).abs() < 0.05,
                "{mid:?} vs {exact}"
            );
        }
    }

    #[test]
    fn waiting_for_a_step_returns_once_the_physics_is_past_the_instant() {
        let t0 = Instant::now();
        let h = TruthHistory::default();
        h.push(t0, 0.0, 1.0, 0.0);
        let h2 = h.clone();
        let pusher = std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(30));
            h2.push(t0 + Duration::from_millis(10), 0.02, 3.0, 0.0);
        });
        // 5 ms after the only step, 2 ms ahead allowed: waits for the step pushed 30 ms on,
        // and interpolates.
        let a = h
            .at_when_near(
                t0 + Duration::from_millis(5),
                Duration::from_millis(2),
                Duration::from_secs(5),
            )
            .unwrap();
        pusher.join().unwrap();
        assert!(h.newest() == Some(t0 + Duration::from_millis(10)));
        assert!((a.omega_rad_s - 2.0).abs() < 0.6, "{a:?}");
        assert!(
            a.omega_rad_s > 1.0 + 1e-9,
            "interpolated, not carried forward: {a:?}"
        );
        // A bounded wait: past the newest step it carries the newest forward.
        let far = h
            .at_when_near(
                t0 + Duration::from_millis(20),
                Duration::ZERO,
                Duration::from_millis(1),
            )
            .unwrap();
        assert!((far.omega_rad_s - 3.0).abs() < 1e-12, "{far:?}");
        // A physics thread stopped for a second: carried at its rate, where `at` gives up.
        let late = t0 + Duration::from_millis(1010);
        assert_eq!(h.at(late), None);
        let c = h.at_or_carried(late).unwrap();
        assert!((c.theta_rad - (0.02 + 3.0)).abs() < 1e-9, "{c:?}");
        // Within `ahead` of the newest step: no wait, carried forward.
        let t = Instant::now();
        let near = h
            .at_when_near(
                t0 + Duration::from_millis(11),
                Duration::from_millis(2),
                Duration::from_secs(5),
            )
            .unwrap();
        assert!(t.elapsed() < Duration::from_secs(1));
        assert!((near.omega_rad_s - 3.0).abs() < 1e-12, "{near:?}");
    }

    /// A resync: steps every 1 ms, then one 200 ms later that is one step of motion on (the
    /// physics paused in host time). Inside the gap the truth is linear between the steps,
    /// with no invented swing of the angle or acceleration; outside it, the cubic as before.
    #[test]
    fn across_a_resync_gap_the_truth_is_linear_not_a_swing() {
        let t0 = Instant::now();
        let h = TruthHistory::default();
        let w = 0.17;
        for k in 0..10u64 {
            h.push(t0 + Duration::from_millis(k), w * k as f64 * 1e-3, w, 0.0);
        }
        h.push(t0 + Duration::from_millis(209), w * 10e-3, w, 0.0);
        let (a, b) = (9e-3 * w, 10e-3 * w);
        for ms in [10u64, 50, 109, 200] {
            let x = h.at(t0 + Duration::from_millis(ms)).unwrap();
            assert!(
                x.theta_rad >= a - 1e-12 && x.theta_rad <= b + 1e-12,
                "{ms} ms: {x:?}"
            );
            assert_eq!(x.epsilon_rad_s2, 0.0, "{ms} ms");
            assert!((x.omega_rad_s - w).abs() < 1e-12);
        }
        let x = h.at(t0 + Duration::from_micros(4500)).unwrap();
        assert!((x.theta_rad - w * 4.5e-3).abs() < 1e-12, "{x:?}");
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
