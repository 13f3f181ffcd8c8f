//! What a sensor node latches: the bench's truth at the node's instant (the SYNC it answers)
//! through the bench's error laws, a new draw at every latch.

use std::time::Instant;

use ratebench_sim::SensorBank;

use crate::truth::{TruthAt, TruthHistory};

/// A node's sensors: the truth at an instant (interpolated between the physics steps, carried
/// forward from the newest step when the physics is behind, [`TruthHistory::at_or_carried`])
/// and the bank that turns it into readings.
///
/// A node does not wait for a late physics before it latches: its TPDO would go out late, and
/// a receiver that stamps CAN frames at receipt would put the reading at the wrong instant (it
/// was tried: at load 12 on 2 cores, a wait of up to 50 ms for the physics to come within 2 ms
/// of the SYNC took the encoder's RMS(z) at 1 °/s from 2.0 to 9.6, the tangential's from 0.8
/// to 7.7, and the closed loop with them).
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

    /// The host instant of the physics' newest step (`None` before the first).
    pub(super) fn newest(&self) -> Option<Instant> {
        self.truth.newest()
    }
}
