//! The estimator task: at its rate, the window of fresh samples to the estimator, and its
//! result to the metrics, `/status`, the recording and the control loop.
//!
//! # The window lag
//! A window is cut at `now` but ends at `now − lag` (`[service.estimator] window_lag_s`):
//! the samples are stamped at their source's time (a KVH format B frame's device time, the
//! CAN SYNC a TPDO answers), and reach the service later (the UART, the pty, the bus, the
//! reader's scheduling: on the virtual bench on a loaded 2-core host, up to tens of ms). A
//! sample whose stamp falls before the end of a window already cut is dropped and counted
//! (`ratebench_link_late_frames_total`): what a window held is final when it is cut, so a
//! recording replays bit for bit. The lag gives every sample that long to arrive; the
//! delay each link's samples arrive with is `ratebench_link_stamp_delay_seconds`.
//!
//! The trade-off: the certified (window) rate is `lag` older when it is published, so the
//! agreement check of the fresh rate with it (which allows the acceleration limit times the
//! certified window's age) sees an older rate. The control loop acts on its own per-sample
//! fresh rate (`runtime::fresh`), which the lag does not delay, and without one on a control
//! window this task cuts at now, not `lag` before (`runtime::control_window`: never
//! certified, recorded or seen by the safety checks; it does not cut the store). The safety
//! checks do not get slower: the estimate's age
//! (`estimate_timeout_s`) counts from the time a window was cut (`Published::cut_us`), not
//! from its end, so a stalled estimator stops the table as fast as without a lag, and a
//! channel's staleness is judged at the control loop's now. A sample later than the lag is
//! still dropped (counted): a smaller lag loses more samples on a loaded host, a larger one
//! ages the certified rate. Before the control windows, the control without a gyro acted on
//! the certified rate, and on the virtual bench a 0.05 s lag made the table track 10 °/s 2 to
//! 8 times worse; with them the default lag is 0.05 s (`docs/config.md`, "Time stamps").
//!
//! # After a stall
//! With windows back to back, a tick more than two windows late catches up: its window starts
//! where the last one ended and holds up to [`MAX_CATCH_UP_WINDOWS`] windows' time; what a
//! longer stall leaves before that is given up, counted and logged ([`next_window`]). The
//! catch-up is one window, cut once at its end plus the lag, so replay finds the cut from the
//! window's end as it does for every other (`crate::samples::cut_before`): several windows
//! cut at once would each have been cut later than its end plus the lag, and a sample read in
//! between would be late in replay and not live.

use std::sync::Arc;
use std::time::Duration;

use ratebench_core::Channel;
use ratebench_estimator::{ChannelStatus, RateEstimator, WindowEstimate};
use tokio::time::MissedTickBehavior;
use tokio_util::sync::CancellationToken;

use super::shared::{ChannelStatusView, Published, Shared, lock};
use crate::config::Settings;
use crate::safety::ChannelState;
use crate::samples::seconds;
use crate::truth::TruthTrack;

/// Where the estimation window ending at `t_end` starts (µs), on schedule. When the estimator
/// runs once per window (`estimator.rate_hz` = 1 / `window_s`), windows follow each other: the
/// next starts at the previous one's end (half a window to two windows back), so tick jitter
/// neither skips nor repeats a sample. Otherwise (sliding windows at a faster rate, the first
/// window, or after a stall) it is the last `window_us`; the estimator task catches up after
/// a stall ([`next_window`]).
pub(crate) fn next_window_start(last_end: Option<u64>, t_end: u64, window_us: u64) -> u64 {
    match last_end {
        Some(e) if e <= t_end && (window_us / 2..=2 * window_us).contains(&(t_end - e)) => e,
        _ => t_end.saturating_sub(window_us),
    }
}

/// How many windows a stalled estimator catches up with in one window, at most (see
/// [`next_window`]).
pub(crate) const MAX_CATCH_UP_WINDOWS: u64 = 10;

/// The window ending at `t_end` (µs): where it starts, and the span given up before it, if any.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct NextWindow {
    /// Its start, µs.
    pub(crate) start: u64,
    /// `[from, to)`, µs: the span after the last window that no window will hold.
    pub(crate) given_up: Option<(u64, u64)>,
}

/// Where the window ending at `t_end` starts, with the catch-up after a stall: when the
/// estimator runs once per window or twice (its period `period_us` within half a window to
/// two windows, so that windows follow each other, [`next_window_start`]), a tick that comes
/// more than two windows after the last window's end (a starved estimator) does not skip the
/// time between: the window starts where the last ended, and holds up to
/// [`MAX_CATCH_UP_WINDOWS`] windows' time (one estimate, whose cost grows with its samples: a
/// long stall leaves no backlog of windows behind it). What a longer stall leaves before that
/// is given up ([`NextWindow::given_up`]: counted and logged by the estimator task). Every
/// span is estimated at most once, and in order; a window ending at the same time as the last
/// one, or before it, is not estimated.
pub(crate) fn next_window(
    last_end: Option<u64>,
    t_end: u64,
    window_us: u64,
    period_us: u64,
) -> NextWindow {
    let back_to_back = (window_us / 2..=2 * window_us).contains(&period_us);
    let bound = MAX_CATCH_UP_WINDOWS * window_us;
    match last_end {
        Some(e) if back_to_back && e <= t_end && t_end - e > 2 * window_us => {
            if t_end - e <= bound {
                NextWindow {
                    start: e,
                    given_up: None,
                }
            } else {
                NextWindow {
                    start: t_end - bound,
                    given_up: Some((e, t_end - bound)),
                }
            }
        }
        _ => NextWindow {
            start: next_window_start(last_end, t_end, window_us),
            given_up: None,
        },
    }
}

/// A channel's state after a window, and why it is not used: missing (not configured, or never
/// heard from), stale (no sample within its timeout), rejected (fresh, but the estimator gave no
/// usable estimate: its reason, or too few samples in the window), else ok, which is used in
/// the fusion. A fresh channel without an estimate is never shown ok (with weight 0).
pub(crate) fn channel_state(
    configured: bool,
    seen: bool,
    fresh: bool,
    r: Option<&ratebench_estimator::ChannelResult>,
) -> (ChannelState, Option<String>) {
    if !configured {
        return (ChannelState::Missing, Some("not configured".into()));
    }
    if !seen {
        return (ChannelState::Missing, Some("no sample yet".into()));
    }
    if !fresh {
        return (
            ChannelState::Stale,
            Some("no sample within its timeout".into()),
        );
    }
    match r.map(|r| (&r.status, r.n)) {
        Some((ChannelStatus::Used, _)) => (ChannelState::Ok, None),
        Some((ChannelStatus::Rejected(why), _)) => (ChannelState::Rejected, Some(why.clone())),
        Some((ChannelStatus::Missing, n)) => (
            ChannelState::Rejected,
            Some(format!(
                "no estimate in the window: {n} sample(s), too few for its fit"
            )),
        ),
        None => (
            ChannelState::Rejected,
            Some("the estimator does not report it".into()),
        ),
    }
}

/// The estimator's fixed timing, µs: its window, the lag, its period.
#[derive(Clone, Copy)]
struct Timing {
    window_us: u64,
    lag_us: u64,
    period_us: u64,
}

/// One window taken from the store under its lock: its bounds, the instant it was cut, its
/// rows, the newest frame it holds, each channel's freshness and whether it was ever seen, and
/// the control window cut with it (if one was wanted).
struct Cut {
    t_start: u64,
    t_end: u64,
    cut_at: u64,
    rows: Vec<ratebench_core::SampleRow>,
    newest: Option<u64>,
    fresh: [bool; 4],
    seen: [bool; 4],
    /// Per channel, the samples in the window refused for a slow SYNC round trip.
    slow_round_trip: [usize; 4],
    control_job: Option<super::control_window::ControlJob>,
}

/// Cuts the next window (after `last_end`, ending `lag_us` before now), counting and logging
/// (once) what a stall longer than the catch-up gives up; `None` when no window is due. The
/// control window, when `control` is given, is cut at now under the same lock, without cutting
/// the store.
fn cut(
    shared: &Shared,
    timing: &Timing,
    last_end: Option<u64>,
    control: Option<&mut super::control_window::ControlWindows>,
    given_up_logged: &mut bool,
) -> Option<Cut> {
    let Timing {
        window_us,
        lag_us,
        period_us,
    } = *timing;
    let mut store = lock(&shared.store);
    let cut_at = shared.now_us();
    // The window ends `lag_us` before now (see the module docs).
    let t_end = cut_at.checked_sub(lag_us)?;
    let next = next_window(last_end, t_end, window_us, period_us);
    let t_start = next.start;
    // A window not estimated is not cut either: every cut is a recorded window end, which
    // replay needs to stamp as live did (`crate::samples::cut_before`). One window, however
    // long the catch-up: it is cut when it was due to be, at its end plus the lag, as replay
    // takes it.
    if t_end < window_us || t_end <= t_start {
        return None;
    }
    if let Some((from, to)) = next.given_up {
        shared.metrics.estimate_given_up.inc_by(seconds(to - from));
        if !*given_up_logged {
            *given_up_logged = true;
            tracing::warn!(
                from_s = seconds(from),
                to_s = seconds(to),
                "the estimator stalled for more than {MAX_CATCH_UP_WINDOWS} windows: the time \
                 before the last {MAX_CATCH_UP_WINDOWS} is not estimated (counted in \
                 ratebench_estimate_given_up_seconds_total; logged once)"
            );
        }
    } else if t_start == last_end.unwrap_or(u64::MAX) && t_end - t_start > 2 * window_us {
        tracing::debug!(
            windows = (t_end - t_start) as f64 / window_us as f64,
            "the estimator catches up after a stall"
        );
    }
    let (rows, newest) = store.window(t_start, t_end);
    let fresh = Channel::ALL.map(|c| store.fresh(c, t_end));
    let seen = Channel::ALL.map(|c| store.last_before(c, t_end).is_some());
    let slow_round_trip = Channel::ALL.map(|c| store.rejected_in(c, t_start, t_end));
    // The control window ends at now, and does not cut the store.
    let control_job = control.and_then(|c| c.cut(&store, cut_at));
    Some(Cut {
        t_start,
        t_end,
        cut_at,
        rows,
        newest,
        fresh,
        seen,
        slow_round_trip,
        control_job,
    })
}

/// Estimates, on `tokio::time::interval` at `service.estimator.rate_hz` (missed ticks
/// skipped), the window `[start, now)` of the fresh channels (see [`next_window`]), on
/// tokio's blocking pool so that a slow window never holds up the link readers. Ends at
/// `cancel`, or when the estimator panics (then the estimates age, and the supervisor stops
/// the drive).
pub(super) async fn estimator_task(
    shared: Arc<Shared>,
    settings: Arc<Settings>,
    (mut estimator, mut truth): (Box<dyn RateEstimator>, Option<TruthTrack>),
    cancel: CancellationToken,
) {
    let m = &shared.metrics;
    let timing = Timing {
        window_us: settings.window_us(),
        lag_us: settings.window_lag_us(),
        period_us: (1e6 / settings.service.estimator.rate_hz).round() as u64,
    };
    // The time given up after stalls, and whether that was logged.
    let mut given_up_logged = false;
    let configured = Channel::ALL.map(|c| settings.bench.channels.has(c));
    let mut iv = ticker(settings.service.estimator.rate_hz);
    let mut prev = [ChannelState::Missing; 4];
    let mut seq = 0u64;
    // Back-to-back windows start where the last ended (see `next_window`): the tangential
    // channel re-anchors its integral to the previous fused rate only across contiguous windows.
    let mut last_end: Option<u64> = None;
    // The estimator's refusal counters at the last window: the metrics take the increments.
    let mut rejected = estimator.rejections();
    // The control windows (cut at now, for the controller alone: `super::control_window`).
    let mut control = super::control_window::ControlWindows::new(&settings);
    tracing::info!(
        window_lag_s = seconds(timing.lag_us),
        control_windows = control.is_some(),
        "estimator: windows end window_lag_s before they are cut; without a fresh rate the \
         controller acts on control windows cut at now when control_windows"
    );
    loop {
        tokio::select! {
            _ = iv.tick() => {}
            () = cancel.cancelled() => {
                if let Some(t) = &mut truth {
                    t.finish();
                }
                return;
            }
        }
        let control_wanted = control.is_some() && lock(&shared.live).control_window.wanted;
        let Some(cut) = cut(
            &shared,
            &timing,
            last_end,
            control.as_mut().filter(|_| control_wanted),
            &mut given_up_logged,
        ) else {
            continue;
        };
        last_end = Some(cut.t_end);
        m.add_slow_round_trip(&cut.slow_round_trip);
        let job = tokio::task::spawn_blocking(move || {
            // The control window first: the controller waits for it, the certified window's
            // age for the safety checks counts from its cut either way.
            let control_est = cut
                .control_job
                .and_then(|j| Some(control.as_mut()?.estimate(j, cut.cut_at)));
            let t0 = std::time::Instant::now();
            let est = estimator.estimate(seconds(cut.t_start), seconds(cut.t_end), &cut.rows);
            let compute = t0.elapsed().as_secs_f64();
            let rejections = estimator.rejections();
            (estimator, control, control_est, est, compute, rejections)
        });
        let (est, control_est, refused) = match job.await {
            Ok((back, control_back, control_est, est, compute, rejections)) => {
                estimator = back;
                control = control_back;
                m.estimator_compute.observe(compute);
                let refused = rejections.since(&rejected);
                m.add_rejections(&refused);
                rejected = rejections;
                (est, control_est, refused)
            }
            Err(e) => {
                tracing::error!("the estimator failed: {e}; no more estimates");
                if let Some(t) = &mut truth {
                    t.finish();
                }
                return;
            }
        };
        seq += 1;
        let views = Channel::ALL.map(|c| {
            let i = c.index();
            channel_view(
                &shared,
                c,
                &est,
                (configured[i], cut.seen[i], cut.fresh[i]),
                &mut prev[i],
            )
        });
        let (t_start, t_end) = (cut.t_start, cut.t_end);
        let refused = crate::record::window_rejections(&refused, &cut.slow_round_trip);
        record(&shared, (t_start, t_end), (&est, refused), &views);
        let virtual_truth = truth.as_mut().and_then(|t| {
            let at = (shared.instant_at(t_start), shared.instant_at(t_end));
            t.window((t_start, t_end), at, seconds(t_end))
        });
        let window = Published {
            t_start_us: t_start,
            t_end_us: t_end,
            cut_us: cut.cut_at,
            newest_frame_us: cut.newest,
            fused: est.fused,
            seq,
        };
        publish(&shared, window, views, control_est, virtual_truth);
    }
}

/// The estimator's clock: a tick at `rate_hz`, missed ticks skipped (a late window is caught
/// up by [`next_window`], not by a burst of ticks).
fn ticker(rate_hz: f64) -> tokio::time::Interval {
    let mut iv = tokio::time::interval(Duration::from_secs_f64(1.0 / rate_hz));
    iv.set_missed_tick_behavior(MissedTickBehavior::Skip);
    iv
}

/// A window's fused rate into the ring of `GET /estimates` and the metrics, and the window
/// with what was refused in it (per channel, [`crate::record::window_rejections`]) into the
/// recording (when recording).
fn record(
    shared: &Shared,
    (t_start, t_end): (u64, u64),
    (est, refused): (&WindowEstimate, [u64; 4]),
    views: &[ChannelStatusView; 4],
) {
    if let Some(f) = &est.fused {
        lock(&shared.history).push(t_start, t_end, f, views.each_ref().map(|v| v.state));
        shared.metrics.rate.set(f.omega);
        shared.metrics.rate_uncertainty.set(f.u);
    }
    if let Some(r) = &shared.recorder {
        r.estimate(est, refused);
    }
}

/// Puts a window's results where the control loop and `/status` read them: the control window
/// (if any), the virtual truth, the certified window when it has a fused rate, and the
/// channels' views.
fn publish(
    shared: &Shared,
    window: Published,
    views: [ChannelStatusView; 4],
    control_est: Option<Published>,
    virtual_truth: Option<crate::truth::VirtualTruth>,
) {
    let mut live = lock(&shared.live);
    live.control_window.latest = control_est;
    if virtual_truth.is_some() {
        live.status.virtual_truth = virtual_truth;
    }
    // A window without a fused rate leaves the last good one in force until it is older than
    // `estimate_timeout_s`: then the supervisor stops the drive.
    if let Some(f) = window.fused {
        live.estimate = Some(window);
        live.status.rate_rad_s = Some(f.omega);
        live.status.uncertainty_rad_s = Some(f.u);
    }
    for (c, v) in Channel::ALL.into_iter().zip(views) {
        live.status.channels.insert(c.name(), v);
    }
}

/// Channel `c` after the window `est`: its state from `(configured, seen, fresh)` and the
/// estimate, logged and counted when it changed from `prev`, into the metrics, and its view
/// for `/status`.
fn channel_view(
    shared: &Shared,
    c: Channel,
    est: &WindowEstimate,
    (configured, seen, fresh): (bool, bool, bool),
    prev: &mut ChannelState,
) -> ChannelStatusView {
    let m = &shared.metrics;
    let r = est.channel(c);
    let (state, reason) = channel_state(configured, seen, fresh, r);
    if state != *prev {
        match state {
            ChannelState::Stale => {
                m.channel_rejections
                    .with_label_values(&[c.name(), "stale"])
                    .inc();
                tracing::warn!(channel = c.name(), "channel stale: left out of the fusion");
            }
            ChannelState::Rejected => {
                let label = match r.map(|r| &r.status) {
                    Some(ChannelStatus::Rejected(_)) => "estimator",
                    _ => "too_few_samples",
                };
                m.channel_rejections
                    .with_label_values(&[c.name(), label])
                    .inc();
                tracing::warn!(
                    channel = c.name(),
                    "channel rejected: {}",
                    reason.as_deref().unwrap_or("")
                );
            }
            ChannelState::Ok if *prev == ChannelState::Stale => {
                tracing::info!(channel = c.name(), "channel back: fused again");
            }
            _ => {}
        }
        *prev = state;
    }
    m.set_channel_state(c, state);
    let used = r.filter(|r| r.status == ChannelStatus::Used);
    m.set_channel_estimate(c, used.map(|r| (r.omega, r.u, r.weight)));
    ChannelStatusView {
        state,
        reason,
        rate_rad_s: used.map(|r| r.omega),
        uncertainty_rad_s: used.map(|r| r.u),
        weight: used.map_or(0.0, |r| r.weight),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A starved estimator at 100 Hz with 10 ms windows: ticks on time with jitter, then stalls
    /// of 25 ms, 95 ms (within the catch-up bound of 100 ms) and 420 ms (beyond it). Every span
    /// is estimated once, in order, none twice; only the stall beyond the bound gives up time,
    /// exactly what is before the bound.
    #[test]
    fn a_starved_estimator_estimates_every_window_once_in_order() {
        let w = 10_000;
        let mut ticks: Vec<u64> = (1..=20).map(|i| i * w + (i * 3_700) % 1_500).collect();
        let mut t = *ticks.last().unwrap();
        for stall in [25_000, 95_000, 420_000] {
            t += stall;
            ticks.push(t);
            for _ in 0..5 {
                t += w;
                ticks.push(t);
            }
        }
        let mut last_end: Option<u64> = None;
        let (mut covered, mut given_up) = (Vec::new(), Vec::new());
        for &t_end in &ticks {
            let n = next_window(last_end, t_end, w, w);
            if let Some(e) = last_end {
                match n.given_up {
                    None => assert_eq!(n.start, e, "a gap or an overlap before {t_end}"),
                    Some((from, to)) => {
                        assert_eq!((from, to), (e, n.start));
                        assert_eq!(t_end - n.start, MAX_CATCH_UP_WINDOWS * w);
                        given_up.push((from, to));
                    }
                }
            }
            assert!(n.start < t_end);
            covered.push((n.start, t_end));
            last_end = Some(t_end);
        }
        // In order, back to back (but for what was given up), none twice.
        for p in covered.windows(2) {
            assert!(p[0].1 <= p[1].0, "{p:?} overlap");
        }
        let span: u64 = covered.iter().map(|(a, b)| b - a).sum::<u64>()
            + given_up.iter().map(|(a, b)| b - a).sum::<u64>();
        assert_eq!(span, ticks.last().unwrap() - covered[0].0);
        // Only the 420 ms stall gave up time: 420 ms less the 100 ms caught up, from the end of
        // the window before it.
        assert_eq!(given_up.len(), 1, "{given_up:?}");
        assert_eq!(
            given_up[0].1 - given_up[0].0,
            420_000 - MAX_CATCH_UP_WINDOWS * w
        );
        // The 25 ms and 95 ms stalls were caught up in one window each.
        assert!(covered.iter().any(|(a, b)| b - a == 25_000));
        assert!(covered.iter().any(|(a, b)| b - a == 95_000));
    }

    /// Sliding windows (the estimator faster than twice a window), windows with gaps (slower
    /// than half a window) and the first window keep the rule on schedule: nothing to catch up.
    #[test]
    fn no_catch_up_unless_windows_follow_each_other() {
        let w = 10_000;
        for period in [2_000, 30_000] {
            let n = next_window(Some(40_000), 100_000, w, period);
            assert_eq!((n.start, n.given_up), (90_000, None), "period {period}");
        }
        assert_eq!(next_window(None, 100_000, w, w).start, 90_000);
        // On schedule, back to back, as before.
        assert_eq!(next_window(Some(90_000), 100_400, w, w).start, 90_000);
        // A tick that ends before the last window's end is not a catch-up.
        assert_eq!(next_window(Some(90_000), 80_000, w, w).start, 70_000);
    }
}
