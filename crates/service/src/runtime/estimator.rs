//! The estimator task: at its rate, the window of fresh samples to the estimator, and its
//! result to the metrics, `/status`, the recording and the control loop.
//!
//! # The window lag
//! A window is cut at `now` but ends at `now − lag` (`[service.estimator] window_lag_s`):
//! the samples are stamped at their source's time (a KVH format B frame's device time, the
//! CAN SYNC a TPDO answers), and reach the service later (the UART, the pty, the bus, the
//! reader's scheduling: on the virtual bench on a loaded 2-core host, up to tens of ms). A
//! sample whose stamp falls before the end of a window already cut is dropped and counted
//! (`ratebench_link_late_samples_total`): what a window held is final when it is cut, so a
//! recording replays bit for bit. The lag gives every sample that long to arrive; the
//! delay each link's samples arrive with is `ratebench_link_stamp_delay_seconds`.
//!
//! The trade-off: the certified (window) rate is `lag` older when it is published, so the
//! control loop's fallback to it, and the agreement check of the fresh rate with it (which
//! allows the acceleration limit times the certified window's age), see an older rate. The
//! control loop acts on its own per-sample fresh rate (`runtime::fresh`), which the lag does
//! not delay. The safety checks do not get slower: the estimate's age
//! (`estimate_timeout_s`) counts from the time a window was cut (`Published::cut_us`), not
//! from its end, so a stalled estimator stops the table as fast as without a lag, and a
//! channel's staleness is judged at the control loop's now. A sample later than the lag is
//! still dropped (counted): a smaller lag loses more samples on a loaded host, a larger one
//! ages the certified rate, and with it the control where the loop has no fresh rate (no
//! gyro): on the virtual bench without the gyro a 0.05 s lag made the table track 10 °/s 2 to
//! 8 times worse, which is why the default lag is 0.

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

/// Where the estimation window ending at `t_end` starts (µs). When the estimator runs once per
/// window (`estimator.rate_hz` = 1 / `window_s`), windows follow each other: the next starts at
/// the previous one's end (half a window to two windows back), so tick jitter neither skips nor
/// repeats a sample. Otherwise (sliding windows at a faster rate, the first window, or after a
/// stall) it is the last `window_us`.
pub(crate) fn next_window_start(last_end: Option<u64>, t_end: u64, window_us: u64) -> u64 {
    match last_end {
        Some(e) if e <= t_end && (window_us / 2..=2 * window_us).contains(&(t_end - e)) => e,
        _ => t_end.saturating_sub(window_us),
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

/// Estimates, on `tokio::time::interval` at `service.estimator.rate_hz` (missed ticks
/// skipped), the window `[start, now)` of the fresh channels (see [`next_window_start`]), on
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
    let window_us = settings.window_us();
    let lag_us = settings.window_lag_us();
    let configured = Channel::ALL.map(|c| settings.bench.channels.has(c));
    let mut iv = tokio::time::interval(Duration::from_secs_f64(
        1.0 / settings.service.estimator.rate_hz,
    ));
    iv.set_missed_tick_behavior(MissedTickBehavior::Skip);
    let mut prev = [ChannelState::Missing; 4];
    let mut seq = 0u64;
    // Back-to-back windows start where the last ended (see `next_window_start`): the tangential
    // channel re-anchors its integral to the previous fused rate only across contiguous windows.
    let mut last_end: Option<u64> = None;
    // The estimator's refusal counters at the last window: the metrics take the increments.
    let mut rejected = estimator.rejections();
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
        let (t_start, t_end, cut_at, rows, newest, fresh, seen) = {
            let mut store = lock(&shared.store);
            let cut_at = shared.now_us();
            // The window ends `lag_us` before now (see the module docs).
            let Some(t_end) = cut_at.checked_sub(lag_us) else {
                continue;
            };
            let t_start = next_window_start(last_end, t_end, window_us);
            // A window not estimated is not cut either: every cut is a recorded window end,
            // which replay needs to stamp as live did (`crate::samples::cut_before`).
            if t_end < window_us || t_end <= t_start {
                continue;
            }
            let (rows, newest) = store.window(t_start, t_end);
            let fresh = Channel::ALL.map(|c| store.fresh(c, t_end));
            let seen = Channel::ALL.map(|c| store.last_before(c, t_end).is_some());
            (t_start, t_end, cut_at, rows, newest, fresh, seen)
        };
        last_end = Some(t_end);
        let job = tokio::task::spawn_blocking(move || {
            let t0 = std::time::Instant::now();
            let est = estimator.estimate(seconds(t_start), seconds(t_end), &rows);
            let compute = t0.elapsed().as_secs_f64();
            let rejections = estimator.rejections();
            (estimator, est, compute, rejections)
        });
        let est = match job.await {
            Ok((back, est, compute, rejections)) => {
                estimator = back;
                m.estimator_compute.observe(compute);
                m.add_rejections(&rejections.since(&rejected));
                rejected = rejections;
                est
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
                (configured[i], seen[i], fresh[i]),
                &mut prev[i],
            )
        });
        if let Some(f) = &est.fused {
            lock(&shared.history).push(t_start, t_end, f, views.each_ref().map(|v| v.state));
            m.rate.set(f.omega);
            m.rate_uncertainty.set(f.u);
        }
        if let Some(r) = &shared.recorder {
            r.estimate(&est);
        }
        let virtual_truth = truth.as_mut().and_then(|t| {
            let at = (shared.instant_at(t_start), shared.instant_at(t_end));
            t.window((t_start, t_end), at, seconds(t_end))
        });
        let mut live = lock(&shared.live);
        if virtual_truth.is_some() {
            live.status.virtual_truth = virtual_truth;
        }
        // A window without a fused rate leaves the last good one in force until it is older
        // than `estimate_timeout_s`: then the supervisor stops the drive.
        if let Some(f) = est.fused {
            live.estimate = Some(Published {
                t_start_us: t_start,
                t_end_us: t_end,
                cut_us: cut_at,
                newest_frame_us: newest,
                fused: Some(f),
                seq,
            });
            live.status.rate_rad_s = Some(f.omega);
            live.status.uncertainty_rad_s = Some(f.u);
        }
        for (c, v) in Channel::ALL.into_iter().zip(views) {
            live.status.channels.insert(c.name(), v);
        }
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
