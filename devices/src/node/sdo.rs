//! A node's SDO serving: its own checks of a write, the dictionary's reply, and what a
//! written object changes in the node.

use std::time::{Duration, Instant};

use ratebench_canopen::cia406;
use ratebench_canopen::heartbeat::HeartbeatProducer;
use ratebench_canopen::pdo::PdoKind;
use ratebench_canopen::sdo::{AbortCode, ObjectDictionary, SdoRequest, SdoResponse, Value};
use ratebench_link::CanFrame;

use super::{CONSUMER_ENTRIES, Node, Role, consumer_entry, scheduler_of};

impl Node {
    /// The node's own checks of a write, before the dictionary stores it.
    fn check_write(&self, index: u16, sub: u8, v: &Value) -> Result<(), AbortCode> {
        self.pdos.check_write(&self.od, index, sub, v)?;
        let raw = v.as_i64().unwrap_or(0) as u32;
        match (index, sub) {
            // A consumer, not a SYNC producer; 11-bit only.
            (0x1005, 0) if raw & 0xE000_0000 != 0 || raw & 0x1FFF_F800 != 0 => {
                Err(AbortCode::ValueRangeExceeded)
            }
            (0x1014, 0) if raw & 0x7FFF_F800 != 0 => Err(AbortCode::ValueRangeExceeded),
            // CiA 301: 0 (no counter) or the counter's overflow value 2..=240; 1 is reserved.
            (0x1019, 0) if raw == 1 || raw > 240 => Err(AbortCode::ValueRangeExceeded),
            (0x1016, s) if s >= 1 => {
                if raw >> 24 != 0 {
                    return Err(AbortCode::ValueRangeExceeded);
                }
                let Some((node, _)) = consumer_entry(raw) else {
                    return Ok(());
                };
                // CiA 301: one entry per node (a second one with a time is refused).
                for other in 1..=CONSUMER_ENTRIES {
                    if other != s
                        && let Some(Value::U32(o)) = self.od.get(0x1016, other)
                        && consumer_entry(o).is_some_and(|(n, _)| n == node)
                    {
                        return Err(AbortCode::ParameterIncompatible);
                    }
                }
                Ok(())
            }
            _ => match &self.role {
                Role::Encoder(e) => e.check_write(index, v),
                _ => Ok(()),
            },
        }
    }

    pub(super) fn serve_sdo(&mut self, frame: &CanFrame) {
        let state = *self.state.borrow();
        let _ = self.od.set(0x1001, 0, Value::U8(self.error_register()));
        let error_code = self.latched.or(self.device_error).or(self.comm_error);
        match &mut self.role {
            Role::Encoder(e) => e.refresh(&mut self.od, Instant::now()),
            Role::Accel(a) => a.refresh(&mut self.od, Instant::now()),
            Role::Drive(d) => d.refresh(&mut self.od, &state, error_code.unwrap_or(0)),
        }
        if let Ok((
            _,
            SdoRequest::Download {
                index,
                subindex,
                data,
            },
        )) = SdoRequest::decode(frame)
            && let Some(cur) = self.od.get(index, subindex)
        {
            let bytes = if data.size_indicated() {
                Some(data.as_bytes())
            } else {
                data.as_bytes().get(..cur.len())
            };
            if let Some(v) = bytes.and_then(|b| cur.same_type_from(b))
                && let Err(code) = self.check_write(index, subindex, &v)
            {
                let abort = SdoResponse::Abort {
                    index,
                    subindex,
                    code,
                };
                let reply = abort.encode(self.id);
                self.emit_frame(reply);
                return;
            }
        }
        match self.od.serve(self.id, frame) {
            None => {}
            Some(Err(e)) => tracing::debug!(device = self.name, "SDO request refused: {e}"),
            Some(Ok(action)) => {
                if let Some((index, sub)) = action.written {
                    self.written(index, sub);
                }
                self.emit(action.reply);
            }
        }
    }

    fn written(&mut self, index: u16, sub: u8) {
        let u32_of = |od: &ObjectDictionary, i, s| match od.get(i, s) {
            Some(Value::U32(v)) => v,
            _ => 0,
        };
        match index {
            0x1017 => {
                if let Some(Value::U16(ms)) = self.od.get(0x1017, 0) {
                    self.heartbeat_ms = ms;
                    self.heartbeat = HeartbeatProducer::new(Duration::from_millis(ms.into()));
                }
            }
            0x1005 => self.sync_id = (u32_of(&self.od, 0x1005, 0) & 0x7FF) as u16,
            0x1014 => self.emcy_cob = u32_of(&self.od, 0x1014, 0),
            0x1016 => {
                let entries: Vec<u32> = (1..=CONSUMER_ENTRIES)
                    .map(|s| u32_of(&self.od, 0x1016, s))
                    .collect();
                self.set_consumers(&entries);
            }
            crate::drive::ABORT_CONNECTION_OPTION => {
                if let (Role::Drive(_), Some(Value::I16(v))) = (&self.role, self.od.get(index, 0)) {
                    self.abort_option = v;
                }
            }
            _ => {}
        }
        if let Some((kind, n)) = self.pdos.written(&self.od, index) {
            if kind == PdoKind::Tpdo {
                let k = usize::from(n - 1);
                self.schedulers[k] = scheduler_of(&self.pdos.tpdos()[k]);
                if let Role::Accel(a) = &mut self.role
                    && n == a.tpdo_number()
                    && (index & 0xFF00) == 0x1A00
                {
                    a.remapped = true;
                }
            }
            // The encoder's cyclic timer 0x6200 is TPDO1's event timer.
            if let Role::Encoder(_) = self.role
                && index == 0x1800
                && let Some(p) = self.pdos.get(PdoKind::Tpdo, 1)
            {
                let _ = self
                    .od
                    .set(cia406::CYCLIC_TIMER, 0, Value::U16(p.event_timer_ms));
            }
        }
        match &mut self.role {
            Role::Encoder(e) => {
                e.written(&mut self.od, index, Instant::now());
                if index == cia406::CYCLIC_TIMER
                    && let Some(Value::U16(ms)) = self.od.get(index, 0)
                {
                    let _ = self.od.set(0x1800, 5, Value::U16(ms));
                    self.pdos.written(&self.od, 0x1800);
                    self.schedulers[0] = scheduler_of(&self.pdos.tpdos()[0]);
                }
            }
            Role::Accel(_) => {}
            Role::Drive(d) => d.written(&self.od, index, sub),
        }
    }
}
