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
    pub(super) fn on_sync(&mut self) {
        // The instant the SYNC is handled: what a synchronous TPDO's reading is latched at.
        let now = Instant::now();
        let state = *self.state.borrow();
        if let Role::Drive(d) = &mut self.role {
            d.on_sync();
        }
        for k in 0..4 {
            let p = &self.pdos.tpdos()[k];
            if p.is_valid()
                && p.is_synchronous()
                && self.schedulers[k].on_sync()
                && let Some(f) = self.tpdo_frame(k, &state, now)
            {
                self.emit(f);
            }
        }
    }

    pub(super) fn tpdo_frame(&self, k: usize, state: &TrueState, now: Instant) -> Option<CanFrame> {
        let p = &self.pdos.tpdos()[k];
        if let Role::Accel(a) = &self.role
            && !a.remapped
            && usize::from(a.tpdo_number()) == k + 1
        {
            return a.layout_tpdo(state, p.can_id());
        }
        let m = p.pdo_mapping().ok()?;
        match self
            .role
            .tpdo_values(&m, state, now)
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
