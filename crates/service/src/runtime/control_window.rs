//! The control window: a window estimate cut at `now`, for the controller alone, when it has no
//! fresh rate (no gyro, a gyro with `sigma = "estimate"`, a silent gyro, or a fresh rate out of
//! agreement), so that the window lag does not delay the control.
//!
//! # Why a second window estimate, and not a filter on the encoder
//! The certified windows end `window_lag_s` before they are cut (the estimator's module docs):
//! without a fresh rate the controller would act on a rate `lag` older than it need be, and on
//! the virtual bench a 0.05 s lag made the table track 10 °/s 2 to 8 times worse without the
//! gyro. Two ways out were weighed: a per-sample filter on the encoder's angle and the
//! tangential accelerometer (like [`super::fresh`]'s on the gyro), or this. This was chosen
//! because
//! - it is the very estimate the loop acted on without a lag, which is what the degraded loop
//!   (its window gains, `kp_nm_per_rad_s`) was tuned and tested on: with the lag it gives the
//!   controller back the rate it had at `window_lag_s = 0`, no new model to tune, and nothing
//!   to trust that the whole-system tests have not already judged;
//! - it runs the same method with its robust layer (range checks, outlier rejection, the
//!   consistency gate), so one absurd encoder or accelerometer sample cannot move it either;
//!   a new filter on the encoder would need its own guards against quantisation, the stamps'
//!   jitter, the tangential accelerometer's bias, and the centripetal channel's sign;
//! - its cost is one more window estimate per estimator period, only while no fresh rate is
//!   in force (the control loop says so, [`ControlWindow::wanted`]), and only with a lag
//!   (without one the certified window is already cut at `now`).
//!
//! What it gives up: the samples that arrive after `now` for a window cut at `now` are missing
//! from it (as every window missed them without a lag). They are not dropped: the certified
//! window, cut `lag` later, still holds them.
//!
//! # What it is not
//! Never certified: not `/status`'s `rate_rad_s`, not in the metrics' rate, not recorded, not
//! in `GET /estimates`, never seen by the safety checks (no estimate, uncertainty, trip rate,
//! the stop's "at rest"), which keep the certified window estimate. It runs on its own
//! estimator (built from `[service.estimator] method` and the bench config), so the certified
//! estimator's state (the tangential channel's re-anchoring across contiguous windows) sees
//! exactly the windows it saw before, and a recording replays bit for bit: replay compares the
//! certified estimates, and the store is not cut by a control window ([`SampleStore::rows`]).
//!
//! Two guards, as for the fresh rate ([`in_force`]): the controller acts on the control window
//! only while its fused uncertainty is within `max_uncertainty_rad_s` and it agrees with the
//! certified window in force (within [`super::fresh::GATE`] combined standard uncertainties
//! plus what the acceleration limit allows between the certified window's start and the
//! control window's end), and only while it is at least as new as the certified window.
//! Otherwise it acts on the certified window, as without a lag.
//!
//! [`SampleStore::rows`]: crate::samples::SampleStore::rows

use ratebench_core::SampleRow;
use ratebench_estimator::{Fused, RateEstimator, WindowEstimate};

use super::shared::Published;
use crate::config::Settings;
use crate::safety::Supervisor;
use crate::samples::{SampleStore, seconds};

/// The control window as the control loop and the estimator task share it (in the live state).
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct ControlWindow {
    /// Set by the control loop each cycle: no fresh rate is in force, a control window is
    /// wanted.
    pub(crate) wanted: bool,
    /// The newest control window (cleared when one is not wanted, or not estimated).
    pub(crate) latest: Option<Published>,
}

/// The rate the controller acts on from a control window.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct ControlRate {
    /// The fused rate, rad/s.
    pub(crate) omega: f64,
    /// Its window, s (the controller matches its reference over it).
    pub(crate) window: (f64, f64),
    /// Counts the control windows, so the loop sees a new one.
    pub(crate) seq: u64,
    /// The newest receipt in the window, µs (the frame-to-command latency).
    pub(crate) newest_frame_us: Option<u64>,
}

/// The estimator task's side: its own estimator and the end of its last window.
pub(crate) struct ControlWindows {
    estimator: Box<dyn RateEstimator>,
    window_us: u64,
    last_end: Option<u64>,
    seq: u64,
}

/// A control window cut, to estimate.
pub(crate) struct ControlJob {
    t_start_us: u64,
    t_end_us: u64,
    rows: Vec<SampleRow>,
    newest: Option<u64>,
}

impl ControlWindows {
    /// The control windows of `settings`: `None` without a window lag (the certified window
    /// is then cut at `now` already), or when the method cannot be built (logged: the
    /// controller then acts on the certified window).
    pub(crate) fn new(settings: &Settings) -> Option<Self> {
        if settings.window_lag_us() == 0 {
            return None;
        }
        match ratebench_estimator::build(settings.service.estimator.method, &settings.bench) {
            Ok(estimator) => Some(ControlWindows {
                estimator,
                window_us: settings.window_us(),
                last_end: None,
                seq: 0,
            }),
            Err(e) => {
                tracing::warn!(
                    "no control window ({e}): without a fresh rate the controller acts on the \
                     certified window, window_lag_s older"
                );
                None
            }
        }
    }

    /// The control window ending at `now_us`, from `store` (not cut: [`SampleStore::rows`]);
    /// back to back with the last one when that ended half a window to two windows ago (see
    /// [`super::estimator::next_window_start`]).
    pub(crate) fn cut(&mut self, store: &SampleStore, now_us: u64) -> Option<ControlJob> {
        let t_start_us = super::estimator::next_window_start(self.last_end, now_us, self.window_us);
        if now_us < self.window_us || now_us <= t_start_us {
            return None;
        }
        let (rows, newest) = store.rows(t_start_us, now_us);
        self.last_end = Some(now_us);
        Some(ControlJob {
            t_start_us,
            t_end_us: now_us,
            rows,
            newest,
        })
    }

    /// Estimates `job` (on the estimator task's blocking job), cut at `cut_us`.
    pub(crate) fn estimate(&mut self, job: ControlJob, cut_us: u64) -> Published {
        let est: WindowEstimate =
            self.estimator
                .estimate(seconds(job.t_start_us), seconds(job.t_end_us), &job.rows);
        self.seq += 1;
        Published {
            t_start_us: job.t_start_us,
            t_end_us: job.t_end_us,
            cut_us,
            newest_frame_us: job.newest,
            fused: est.fused,
            seq: self.seq,
        }
    }
}

/// Why a control window is not acted on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Refused {
    /// Its fused uncertainty is above `max_uncertainty_rad_s`.
    Uncertain,
    /// It disagrees with the certified window in force.
    Disagrees,
}

impl Refused {
    /// The label of `ratebench_control_windows_refused_total{reason}`.
    pub(crate) fn label(self) -> &'static str {
        match self {
            Refused::Uncertain => "uncertain",
            Refused::Disagrees => "disagrees",
        }
    }
}

/// The control rate from `control` (the newest control window), given the certified window in
/// force `certified`: `Ok(None)` when there is none to act on (none, no fused rate, older than
/// the certified, or no certified window at all), `Err` when one is refused (see the module's
/// guards).
pub(crate) fn in_force(
    control: Option<Published>,
    certified: Option<Published>,
    supervisor: &Supervisor,
    max_accel_rad_s2: f64,
) -> Result<Option<ControlRate>, Refused> {
    let (Some(c), Some(p)) = (control, certified) else {
        return Ok(None);
    };
    let (Some(f), Some(cf)) = (c.fused, p.fused) else {
        return Ok(None);
    };
    if c.cut_us < p.cut_us {
        return Ok(None);
    }
    if !supervisor.certain(&f) {
        return Err(Refused::Uncertain);
    }
    if !agrees(&f, c.t_end_us, &cf, p.t_start_us, max_accel_rad_s2) {
        return Err(Refused::Disagrees);
    }
    Ok(Some(ControlRate {
        omega: f.omega,
        window: (seconds(c.t_start_us), seconds(c.t_end_us)),
        seq: c.seq,
        newest_frame_us: c.newest_frame_us,
    }))
}

/// The control window the loop acts on: the newest one [`in_force`] accepts, held while its
/// window ends no earlier than the certified window in force (so still the newer rate) when
/// the newer ones are refused or missing: a refused control window (too few samples yet, under
/// load) does not send the loop back to the `window_lag_s` older certified window while an
/// accepted one is newer than that. A run of refused ones is logged when it starts and ends.
#[derive(Debug, Default)]
pub(crate) struct ControlInForce {
    /// The newest accepted, with its window's end, µs.
    held: Option<(ControlRate, u64)>,
    /// Why the newest was refused, while they are.
    refused: Option<Refused>,
    /// The newest control window judged (its seq and end): each is counted once, not once a
    /// cycle.
    judged: Option<(u64, u64)>,
    /// A refusal of a newly judged window, not yet taken by [`ControlInForce::take_new_refusal`].
    new_refusal: Option<Refused>,
}

impl ControlInForce {
    /// The control rate in force given the newest control window `latest` and the certified
    /// window in force `certified` (see [`in_force`] for the rest).
    pub(crate) fn update(
        &mut self,
        latest: Option<Published>,
        certified: Option<Published>,
        supervisor: &Supervisor,
        max_accel_rad_s2: f64,
    ) -> Option<ControlRate> {
        let r = in_force(latest, certified, supervisor, max_accel_rad_s2);
        match (r, self.refused) {
            (Err(why), None) => tracing::warn!(
                ?why,
                "control window refused: the controller holds the last one accepted while it \
                 is newer than the certified window, then acts on the certified window"
            ),
            (Ok(Some(_)), Some(_)) => tracing::info!("control window in force again"),
            _ => {}
        }
        self.refused = r.err();
        if let Some(p) = latest
            && self.judged != Some((p.seq, p.t_end_us))
        {
            self.judged = Some((p.seq, p.t_end_us));
            self.new_refusal = r.err().or(self.new_refusal);
        }
        if let (Ok(Some(c)), Some(p)) = (r, latest) {
            self.held = Some((c, p.t_end_us));
        }
        let certified_end = certified?.t_end_us;
        self.held
            .filter(|(_, end)| *end >= certified_end)
            .map(|(c, _)| c)
    }
}

impl ControlInForce {
    /// The refusal of the newest control window, once per window (for the metric).
    pub(crate) fn take_new_refusal(&mut self) -> Option<Refused> {
        self.new_refusal.take()
    }
}

/// Whether the control window's `f` (ending at `t_end_us`) agrees with the certified `cf` of a
/// window that started at `t_start_us`: within [`super::fresh::GATE`] combined standard
/// uncertainties plus the change the acceleration limit allows between the two.
fn agrees(f: &Fused, t_end_us: u64, cf: &Fused, t_start_us: u64, max_accel: f64) -> bool {
    let moved = max_accel * seconds(t_end_us.saturating_sub(t_start_us));
    (f.omega - cf.omega).abs() <= super::fresh::GATE * f.u.hypot(cf.u) + moved
}

#[cfg(test)]
mod tests {
    use super::*;

    fn published(t_start_us: u64, t_end_us: u64, cut_us: u64, fused: Option<Fused>) -> Published {
        Published {
            t_start_us,
            t_end_us,
            cut_us,
            newest_frame_us: Some(t_end_us - 100),
            fused,
            seq: 7,
        }
    }

    fn supervisor(max_u: f64) -> Supervisor {
        let c = crate::config::ControlConfig {
            max_uncertainty_rad_s: max_u,
            ..crate::config::ControlConfig::default()
        };
        Supervisor::new(&c)
    }

    /// The control window ends at now and holds the samples up to it, without cutting the
    /// store (a sample stamped after the certified window's end is not late); the certified
    /// window, `lag` before, holds none of the newest rate. Without a lag there is none.
    #[test]
    fn the_control_window_ends_at_now_and_cuts_nothing() {
        use ratebench_core::Channel;

        use crate::samples::Sample;

        let lag = "window_lag_s = 0.0";
        assert!(ControlWindows::new(&crate::testbench::settings(&[])).is_none());
        let settings = crate::testbench::settings(&[(lag, "window_lag_s = 0.05")]);
        let mut cw = ControlWindows::new(&settings).expect("control windows with a lag");
        let mut store =
            SampleStore::new(settings.timeouts_us(), 1_000_000).with_lag(settings.window_lag_us());
        // 0.1 rad/s until 0.95 s, then 0.3 rad/s: the encoder's angle and the gyro's rate, 1 kHz.
        let rate = |t_us: u64| if t_us < 950_000 { 0.1 } else { 0.3 };
        let mut angle = 0.0;
        for t_us in (0..1_000_000).step_by(1000) {
            for (channel, value) in [(Channel::Gyro, rate(t_us)), (Channel::Encoder, angle)] {
                let s = Sample {
                    channel,
                    t_us,
                    device_us: None,
                    value,
                    time_u_s: None,
                };
                assert!(store.push(s));
            }
            angle += rate(t_us) * 1e-3;
        }
        let now = 1_000_000;
        // The certified window, cut now, ends 0.05 s before: the old rate.
        let (rows, _) = store.window(now - 50_000 - 10_000, now - 50_000);
        let cut = store.cut_end();
        assert_eq!(cut, now - 50_000);
        assert!(rows.iter().all(|r| r.gyro == Some(0.1)), "{rows:?}");
        let receipt = store.receipt(now);
        let job = cw.cut(&store, now).expect("a control window");
        assert_eq!(store.cut_end(), cut, "the control window cut the store");
        assert_eq!(
            store.receipt(now),
            receipt,
            "a read now is put after a control cut"
        );
        let p = cw.estimate(job, now);
        assert_eq!(
            (p.t_start_us, p.t_end_us, p.cut_us),
            (now - 10_000, now, now)
        );
        assert_eq!(p.newest_frame_us, Some(999_000));
        let f = p.fused.expect("a fused rate");
        assert!((f.omega - 0.3).abs() < 1e-9, "{f:?}");
        // The next one follows it back to back.
        let next = cw
            .cut(&store, now + 10_000)
            .expect("the next control window");
        assert_eq!(next.t_start_us, now);
        assert_eq!(cw.estimate(next, now + 10_000).seq, p.seq + 1);
    }

    /// A refused control window leaves the last accepted one in force while that ends no
    /// earlier than the certified window; then the certified window is acted on.
    #[test]
    fn a_refused_control_window_holds_the_last_one_while_it_is_newer() {
        let sup = supervisor(1e-3);
        let fused = |omega, u| Some(Fused { omega, u });
        let mut cif = ControlInForce::default();
        let cert = |end: u64| published(end - 10_000, end, end + 50_000, fused(0.1745, 4e-4));
        let ctrl = |end: u64, u| published(end - 10_000, end, end, fused(0.1747, u));
        let ok = cif.update(Some(ctrl(1_000_000, 5e-4)), Some(cert(950_000)), &sup, 0.5);
        assert_eq!(ok.map(|c| c.window), Some((0.99, 1.0)));
        // Refused as too uncertain: the last one holds while the certified ends before it...
        let held = cif.update(Some(ctrl(1_010_000, 5e-3)), Some(cert(960_000)), &sup, 0.5);
        assert_eq!(held, ok);
        let held = cif.update(
            Some(ctrl(1_050_000, 5e-3)),
            Some(cert(1_000_000)),
            &sup,
            0.5,
        );
        assert_eq!(held, ok);
        // ... and no longer once the certified window is newer.
        let gone = cif.update(
            Some(ctrl(1_060_000, 5e-3)),
            Some(cert(1_010_000)),
            &sup,
            0.5,
        );
        assert_eq!(gone, None);
        // Not computed (a fresh rate was in force meanwhile): an old one is not taken again.
        assert_eq!(cif.update(None, Some(cert(1_010_000)), &sup, 0.5), None);
        // Accepted again.
        let back = cif.update(
            Some(ctrl(1_070_000, 5e-4)),
            Some(cert(1_020_000)),
            &sup,
            0.5,
        );
        assert_eq!(back.map(|c| c.window), Some((1.06, 1.07)));
        assert_eq!(
            cif.update(None, None, &sup, 0.5),
            None,
            "no certified window"
        );
    }

    #[test]
    fn each_refused_control_window_is_counted_once() {
        let sup = supervisor(1e-3);
        let fused = |omega, u| Some(Fused { omega, u });
        let mut cif = ControlInForce::default();
        let cert = published(940_000, 950_000, 1_000_000, fused(0.1745, 4e-4));
        let vague = published(990_000, 1_000_000, 1_000_000, fused(0.1747, 2e-3));
        let far = published(1_000_000, 1_010_000, 1_010_000, fused(0.30, 5e-4));
        // The control loop sees the same window on many cycles: one refusal.
        for _ in 0..5 {
            cif.update(Some(vague), Some(cert), &sup, 0.5);
        }
        assert_eq!(cif.take_new_refusal(), Some(Refused::Uncertain));
        assert_eq!(cif.take_new_refusal(), None);
        cif.update(Some(vague), Some(cert), &sup, 0.5);
        assert_eq!(cif.take_new_refusal(), None, "the same window again");
        // The next window, refused for another reason.
        cif.update(Some(far), Some(cert), &sup, 0.5);
        assert_eq!(cif.take_new_refusal(), Some(Refused::Disagrees));
        assert_eq!(Refused::Disagrees.label(), "disagrees");
        // An accepted window is no refusal.
        let good = published(1_010_000, 1_020_000, 1_020_000, fused(0.1747, 5e-4));
        assert!(cif.update(Some(good), Some(cert), &sup, 0.5).is_some());
        assert_eq!(cif.take_new_refusal(), None);
    }

    #[test]
    fn the_control_window_is_acted_on_only_when_guarded() {
        let sup = supervisor(1e-3);
        let fused = |omega, u| Some(Fused { omega, u });
        // The certified window [0.94, 0.95) s, cut at 1.0 s (lag 0.05 s).
        let cert = published(940_000, 950_000, 1_000_000, fused(0.1745, 4e-4));
        let ctrl = published(990_000, 1_000_000, 1_000_000, fused(0.1747, 5e-4));
        let r = in_force(Some(ctrl), Some(cert), &sup, 0.5).expect("in force");
        assert_eq!(
            r,
            Some(ControlRate {
                omega: 0.1747,
                window: (0.99, 1.0),
                seq: 7,
                newest_frame_us: Some(999_900),
            })
        );
        // Too uncertain for the supervisor's bound.
        let vague = published(990_000, 1_000_000, 1_000_000, fused(0.1747, 2e-3));
        assert_eq!(
            in_force(Some(vague), Some(cert), &sup, 0.5),
            Err(Refused::Uncertain)
        );
        // 60 ms at 0.5 rad/s² allows 0.03 rad/s, plus 8 combined u (5.1e-3).
        let near = published(990_000, 1_000_000, 1_000_000, fused(0.1745 + 0.0350, 5e-4));
        assert!(in_force(Some(near), Some(cert), &sup, 0.5).is_ok());
        let far = published(990_000, 1_000_000, 1_000_000, fused(0.1745 + 0.0353, 5e-4));
        assert_eq!(
            in_force(Some(far), Some(cert), &sup, 0.5),
            Err(Refused::Disagrees)
        );
        let absurd = published(990_000, 1_000_000, 1_000_000, fused(f64::NAN, 5e-4));
        assert!(in_force(Some(absurd), Some(cert), &sup, 0.5).is_err());
        // Older than the certified window, without a fused rate, or without a certified
        // window: nothing to act on (the certified window stays what the loop acts on).
        let old = published(980_000, 990_000, 990_000, fused(0.1747, 5e-4));
        assert_eq!(in_force(Some(old), Some(cert), &sup, 0.5), Ok(None));
        let empty = published(990_000, 1_000_000, 1_000_000, None);
        assert_eq!(in_force(Some(empty), Some(cert), &sup, 0.5), Ok(None));
        assert_eq!(in_force(Some(ctrl), None, &sup, 0.5), Ok(None));
        assert_eq!(in_force(None, Some(cert), &sup, 0.5), Ok(None));
    }
}
