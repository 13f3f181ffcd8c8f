//! How the control loop keeps its period: on a dedicated thread sleeping to absolute
//! deadlines (`timing = "thread"`), or on tokio's timer (`timing = "tokio"`).

use std::future::Future;
use std::pin::Pin;
use std::time::Duration;

use tokio::time::{Instant, MissedTickBehavior};

use super::control::{ControlCore, RunReport};
use crate::config::Timing;
use crate::error::ControlError;

/// The running control loop; its report when the service is done.
pub(super) type ControlJoin = Pin<Box<dyn Future<Output = Result<RunReport, ControlError>> + Send>>;

/// Readies the calling thread for the control loop: its timer slack at the least (1 ns; the
/// kernel's default of 50 µs lets every sleep overrun by up to that, half a period at 10 kHz)
/// and, with `priority` 1 to 99, `SCHED_FIFO` at that priority, so that ordinary threads (the
/// runtime's, the estimator's, a build) no longer delay its wake-ups. Stalls from outside the
/// process (a virtual machine's CPUs taken away) are beyond what a priority can prevent.
fn ready_control_thread(priority: u8) -> Result<(), ControlError> {
    #[cfg(target_os = "linux")]
    nix::sys::prctl::set_timerslack(1)
        .map_err(|e| ControlError::TimerSlack(std::io::Error::from(e)))?;
    if priority > 0 {
        use thread_priority::{
            RealtimeThreadSchedulePolicy, ThreadPriority, ThreadPriorityValue,
            ThreadSchedulePolicy, set_thread_priority_and_policy, thread_native_id,
        };
        let value = ThreadPriorityValue::try_from(priority)
            .map_err(|message| ControlError::PriorityValue { priority, message })?;
        set_thread_priority_and_policy(
            thread_native_id(),
            ThreadPriority::Crossplatform(value),
            ThreadSchedulePolicy::Realtime(RealtimeThreadSchedulePolicy::Fifo),
        )
        .map_err(|source| ControlError::Priority { priority, source })?;
    }
    Ok(())
}

/// Starts `core` with `timing` at `period_s`. On the thread, a cycle that starts more than a
/// period late is a deadline miss and the schedule restarts from now instead of bursting; on
/// tokio, missed ticks are skipped (its timer has 1 ms resolution).
pub(super) fn start_control(
    mut core: ControlCore,
    timing: Timing,
    period_s: f64,
    priority: u8,
) -> ControlJoin {
    let period = Duration::from_secs_f64(period_s);
    match timing {
        Timing::Tokio => Box::pin(async move {
            let mut iv = tokio::time::interval(period);
            iv.set_missed_tick_behavior(MissedTickBehavior::Skip);
            loop {
                let scheduled = iv.tick().await;
                let start = Instant::now();
                let late = start.saturating_duration_since(scheduled);
                if let Some(r) = core.cycle(start.into_std(), late > period) {
                    // The loop's queues close with it (the CAN writer drains them).
                    drop(core);
                    return Ok(r);
                }
            }
        }),
        Timing::Thread => {
            let (tx, rx) = tokio::sync::oneshot::channel();
            let spawned = std::thread::Builder::new()
                .name("ratebench-control".into())
                .spawn(move || {
                    if let Err(e) = ready_control_thread(priority) {
                        let _ = tx.send(Err(e));
                        return;
                    }
                    let mut next = std::time::Instant::now();
                    loop {
                        next += period;
                        let now = std::time::Instant::now();
                        if next > now {
                            std::thread::sleep(next - now);
                        }
                        let start = std::time::Instant::now();
                        let late = start.saturating_duration_since(next);
                        let missed = late > period;
                        if missed {
                            next = start;
                        }
                        if let Some(r) = core.cycle(start, missed) {
                            // The loop's queues close with it (the CAN writer drains them).
                            drop(core);
                            let _ = tx.send(Ok(r));
                            return;
                        }
                    }
                });
            Box::pin(async move {
                spawned.map_err(ControlError::Spawn)?;
                rx.await.map_err(|_| ControlError::Ended)?
            })
        }
    }
}
