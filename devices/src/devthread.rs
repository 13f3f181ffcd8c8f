//! The bench's CAN devices' own thread: a single-threaded tokio runtime (`virtual-bench-can`)
//! that runs the CANopen nodes, the slcan adapter and the scheduled fault events, apart from
//! the runtime of whoever started the bench.
//!
//! In `ratebench run --virtual` the service and the bench share one process. With the nodes as
//! tasks on the service's runtime, a service task that held a worker (a slow poll, a blocking
//! call, a worker the OS did not schedule) held every node queued behind it on that worker:
//! no TPDO, no heartbeat, no SYNC answered, and the service's own frames unheard by the drive,
//! which then stopped on a heartbeat timeout (EMCY 0x8130, issue 14). Real devices do not wait
//! for their master's scheduler; on their own thread, neither do these.

use std::future::Future;
use std::thread::JoinHandle;

use tokio::runtime::Handle;
use tokio::sync::oneshot;

use crate::DeviceError;

/// The running thread: spawn on it with [`DeviceThread::spawn`]; it ends with
/// [`DeviceThread::stop`] or when dropped (the tasks still on it are dropped with its runtime).
#[derive(Debug)]
pub(crate) struct DeviceThread {
    handle: Handle,
    stop: Option<oneshot::Sender<()>>,
    thread: Option<JoinHandle<()>>,
}

impl DeviceThread {
    /// Starts the thread and its runtime (time and I/O enabled), at SCHED_FIFO `priority`
    /// (0: ordinary scheduling; see [`raise_priority`]).
    pub(crate) fn start(priority: u8) -> Result<DeviceThread, DeviceError> {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .map_err(|e| DeviceError::io("building the CAN devices' runtime", e))?;
        let handle = rt.handle().clone();
        let (stop, stopped) = oneshot::channel::<()>();
        let thread = std::thread::Builder::new()
            .name("virtual-bench-can".into())
            .spawn(move || {
                raise_priority(priority, "virtual-bench-can");
                rt.block_on(async {
                    let _ = stopped.await;
                });
            })
            .map_err(|e| DeviceError::io("starting the CAN devices' thread", e))?;
        Ok(DeviceThread {
            handle,
            stop: Some(stop),
            thread: Some(thread),
        })
    }

    /// Runs `f` on the devices' thread.
    pub(crate) fn spawn<F>(&self, f: F) -> tokio::task::JoinHandle<F::Output>
    where
        F: Future + Send + 'static,
        F::Output: Send + 'static,
    {
        self.handle.spawn(f)
    }

    /// Asks the thread to end; its join handle, to wait for it (off any async runtime).
    pub(crate) fn stop(&mut self) -> Option<JoinHandle<()>> {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
        self.thread.take()
    }
}

/// Puts the calling thread (`name`, for the log) at SCHED_FIFO `priority` (0: leaves it as
/// it is). Refused (no `CAP_SYS_NICE`, an RT limit of 0): a warning, and the thread goes on at
/// ordinary priority. A real device does not share its CPU with its master; at ordinary
/// priority on a loaded host, the bench's threads were descheduled for tens of ms at a time,
/// holding the locks they share with each other, and every input of the service stopped.
pub(crate) fn raise_priority(priority: u8, name: &str) {
    if priority == 0 {
        return;
    }
    use thread_priority::{
        RealtimeThreadSchedulePolicy, ThreadPriority, ThreadPriorityValue, ThreadSchedulePolicy,
        set_thread_priority_and_policy, thread_native_id,
    };
    let value = match ThreadPriorityValue::try_from(priority) {
        Ok(v) => v,
        Err(e) => {
            tracing::warn!("{name}: realtime_priority {priority}: {e}; ordinary scheduling");
            return;
        }
    };
    if let Err(e) = set_thread_priority_and_policy(
        thread_native_id(),
        ThreadPriority::Crossplatform(value),
        ThreadSchedulePolicy::Realtime(RealtimeThreadSchedulePolicy::Fifo),
    ) {
        tracing::warn!(
            "{name}: SCHED_FIFO at {priority} refused ({e:?}); ordinary scheduling (set \
             realtime_priority = 0 in the virtual bench profile to not ask)"
        );
    }
}

impl Drop for DeviceThread {
    fn drop(&mut self) {
        // Ends the thread without waiting for it.
        drop(self.stop());
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::{Duration, Instant};

    /// A task on the devices' thread keeps running while the runtime that spawned it is held
    /// (its only thread blocked): its timer ticks on.
    #[test]
    fn its_tasks_run_while_the_caller_runtime_is_blocked() {
        let caller = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap();
        let mut dev = DeviceThread::start(0).unwrap();
        let ticks = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
        let t = ticks.clone();
        let _entered = caller.enter();
        let task = dev.spawn(async move {
            let mut iv = tokio::time::interval(Duration::from_millis(1));
            loop {
                iv.tick().await;
                t.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            }
        });
        // Let it start.
        std::thread::sleep(Duration::from_millis(20));
        let before = ticks.load(std::sync::atomic::Ordering::Relaxed);
        caller.block_on(async {
            // The caller's runtime thread blocked for 200 ms, as a stuck worker is.
            let start = Instant::now();
            std::thread::sleep(Duration::from_millis(200));
            assert!(start.elapsed() >= Duration::from_millis(200));
        });
        let during = ticks.load(std::sync::atomic::Ordering::Relaxed) - before;
        assert!(during >= 20, "only {during} ticks in 200 ms");
        task.abort();
        let join = dev.stop().unwrap();
        join.join().unwrap();
    }
}
