//! A node's TPDOs: their schedulers, what a SYNC sends, and the frame of one TPDO.

use std::time::{Duration, Instant};

use ratebench_canopen::cia406::TpdoScheduler;
use ratebench_canopen::pdo::{PdoParams, TransmissionType};
use ratebench_link::CanFrame;

use crate::runner::TrueState;

use super::{Node, Role};

pub(super) fn scheduler_of(p: &PdoParams) -> TpdoScheduler {
    let t = TransmissionType::try_from(p.transmission).unwrap_or(TransmissionType::EventProfile);
    // Type 0 (synchronous acyclic) sends at every SYNC: the values always change.
    let t = match t {
        TransmissionType::SyncAcyclic => TransmissionType::SyncCyclic(1),
        other => other,
    };
    TpdoScheduler::new(t, Duration::from_millis(p.event_timer_ms.into()))
}

impl Node {
    /// A SYNC received at `at` (its instant on the bus, as the link reported it): the sensor
    /// roles latch their readings of that instant (once, for every TPDO it triggers), then
    /// the synchronous TPDOs due go out.
    pub(super) fn on_sync(&mut self, at: Instant) {
        let state = *self.state.borrow();
        match &mut self.role {
            Role::Drive(d) => d.on_sync(),
            role => role.latch(at),
        }
        for k in 0..4 {
            let p = &self.pdos.tpdos()[k];
            if p.is_valid()
                && p.is_synchronous()
                && self.schedulers[k].on_sync()
                && let Some(f) = self.tpdo_frame(k, &state)
            {
                self.emit(f);
            }
        }
    }

    /// TPDO `k + 1` from the latched readings (a sensor's) or `state` (the drive's).
    pub(super) fn tpdo_frame(&self, k: usize, state: &TrueState) -> Option<CanFrame> {
        let p = &self.pdos.tpdos()[k];
        if let Role::Accel(a) = &self.role
            && !a.remapped
            && usize::from(a.tpdo_number()) == k + 1
        {
            return a.layout_tpdo(p.can_id());
        }
        let m = p.pdo_mapping().ok()?;
        match self
            .role
            .tpdo_values(&m, state)
            .and_then(|v| m.pack_frame::<CanFrame>(p.can_id(), &v))
        {
            Ok(f) => Some(f),
            Err(e) => {
                tracing::warn!(device = self.name, "cannot build TPDO{}: {e}", k + 1);
                None
            }
        }
    }
}
