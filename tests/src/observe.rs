//! What the tests watch from outside the service: the bench's truth and its CAN bus, each
//! collected by a task and stamped with the host's clock at receipt.

use std::sync::{Arc, Mutex};
use std::time::Instant;

use ratebench_devices::{TrueState, VirtualBench};
use ratebench_link::{CanEvent, CanRx};
use socketcan::CanFrame;
use tokio::task::JoinHandle;

/// One sample of the bench's truth, stamped with the host's clock at receipt.
#[derive(Debug, Clone, Copy)]
pub struct TruthSample {
    /// When the test saw it.
    pub at: Instant,
    /// The state.
    pub state: TrueState,
}

/// Every true state the bench published (one per physics step), collected by a task.
#[derive(Debug, Clone, Default)]
pub struct TruthLog(Arc<Mutex<Vec<TruthSample>>>);

impl TruthLog {
    pub(crate) fn start(bench: &VirtualBench) -> (TruthLog, JoinHandle<()>) {
        let log = TruthLog::default();
        let mut rx = bench.subscribe();
        let l = log.clone();
        let task = tokio::spawn(async move {
            while rx.changed().await.is_ok() {
                let state = *rx.borrow_and_update();
                let at = Instant::now();
                l.lock().push(TruthSample { at, state });
            }
        });
        (log, task)
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Vec<TruthSample>> {
        self.0.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// The samples seen in `[from, to)`.
    pub fn between(&self, from: Instant, to: Instant) -> Vec<TruthSample> {
        self.lock()
            .iter()
            .filter(|s| s.at >= from && s.at < to)
            .copied()
            .collect()
    }

    /// Every sample so far.
    pub fn all(&self) -> Vec<TruthSample> {
        self.lock().clone()
    }

    /// The samples of `[from, to)`, checked to be a fair picture of that span: the physics
    /// advanced in real time over it (its own clock covered at least 90 % of the wall-clock
    /// span: the bench resyncs, skipping time, when it falls 200 ms behind) and the test saw at
    /// least `min` steps of it (a starved test task sees only some of the 1 kHz steps; the
    /// others are lost to it, not to the bench).
    pub fn measured(
        &self,
        from: Instant,
        to: Instant,
        min: usize,
    ) -> Result<Vec<TruthSample>, String> {
        let got = self.between(from, to);
        let wall = to.duration_since(from).as_secs_f64();
        let span = match (got.first(), got.last()) {
            (Some(a), Some(b)) => b.state.true_time_s - a.state.true_time_s,
            _ => 0.0,
        };
        if got.len() < min || span < 0.9 * wall - 0.01 {
            return Err(format!(
                "the truth over {wall:.3} s: {} steps seen (need {min}), spanning {span:.3} s of the physics' time: the bench did not run in real time, or the test was starved",
                got.len()
            ));
        }
        Ok(got)
    }
}

/// A frame seen on the bench's CAN bus by a monitor, stamped at receipt.
#[derive(Debug, Clone, Copy)]
pub struct BusFrame {
    /// When the monitor got it.
    pub at: Instant,
    /// The frame.
    pub frame: CanFrame,
}

/// Every frame on the bench's bus (the memory bus behind the slcan adapter), collected by a
/// task: what the nodes send, and what the service's frames become once the adapter has put
/// them on the bus (what the drive receives).
#[derive(Debug, Clone, Default)]
pub struct BusLog(Arc<Mutex<Vec<BusFrame>>>);

impl BusLog {
    pub(crate) fn start(mut rx: CanRx) -> (BusLog, JoinHandle<()>) {
        let log = BusLog::default();
        let l = log.clone();
        let task = tokio::spawn(async move {
            while let Ok(ev) = rx.recv().await {
                if let CanEvent::Frame { frame, at } = ev {
                    l.0.lock()
                        .unwrap_or_else(|e| e.into_inner())
                        .push(BusFrame {
                            at: at.into_std(),
                            frame,
                        });
                }
            }
        });
        (log, task)
    }

    /// Every frame so far.
    pub fn all(&self) -> Vec<BusFrame> {
        self.0.lock().unwrap_or_else(|e| e.into_inner()).clone()
    }
}
