//! What a sensor node latches: the bench's truth at the node's instant (the SYNC it answers)
//! through the bench's error laws, a new draw at every latch.

use std::time::Instant;

use ratebench_sim::SensorBank;

use crate::truth::{TruthAt, TruthHistory};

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

    /// The truth at `at` ([`TruthHistory::at_or_carried`]: `None` before the physics' first
    /// step only).
    pub(super) fn truth(&self, at: Instant) -> Option<TruthAt> {
        self.truth.at_or_carried(at)
    }
}
