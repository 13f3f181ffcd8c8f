//! What a sensor node latches: the bench's truth at the node's instant (the SYNC it answers)
//! through the bench's error laws, a new draw at every latch.

use std::time::Instant;

use ratebench_sim::SensorBank;

use crate::imu::STEP_AHEAD;
use crate::truth::{TruthAt, TruthHistory};

/// How long a node about to latch waits for a late physics (its heartbeat and SDO wait too:
/// far below the consumers' timeouts).
pub(crate) const NODE_STEP_WAIT: std::time::Duration = std::time::Duration::from_millis(50);

/// A node's sensors: the truth at an instant (interpolated between the physics steps, carried
/// forward from the newest step when the physics is behind, [`TruthHistory::at_or_carried`])
/// and the bank that turns it into readings.
pub(crate) struct NodeSampler {
    truth: TruthHistory,
    pub(super) bank: SensorBank,
}

impl NodeSampler {
    pub(crate) fn new(truth: TruthHistory, bank: SensorBank) -> Self {
        NodeSampler { truth, bank }
    }

    /// Waits (asynchronously, 200 µs at a time, at most [`NODE_STEP_WAIT`]) until the physics
    /// has a step no earlier than [`STEP_AHEAD`] before `at`: a node about to latch at `at`
    /// does not carry a late physics' state far (on a loaded host the physics thread falls
    /// behind by tens of ms). Its TPDO goes out later, still answering its SYNC.
    pub(super) async fn wait_near(&self, at: Instant) {
        let from = at.checked_sub(STEP_AHEAD).unwrap_or(at);
        let deadline = tokio::time::Instant::now() + NODE_STEP_WAIT;
        while self.truth.newest().is_none_or(|n| n < from) && tokio::time::Instant::now() < deadline
        {
            tokio::time::sleep(std::time::Duration::from_micros(200)).await;
        }
    }

    /// The truth at `at` ([`TruthHistory::at_or_carried`]: `None` before the physics' first
    /// step only).
    pub(super) fn truth(&self, at: Instant) -> Option<TruthAt> {
        self.truth.at_or_carried(at)
    }
}
