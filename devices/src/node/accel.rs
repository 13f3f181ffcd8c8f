//! The accelerometer's role: its manufacturer objects, layout and TPDO values.

use embedded_can::Frame as _;
use ratebench_canopen::NodeId;
use ratebench_canopen::accel::{AccelReading, ByteOrder, FieldLayout, FieldType};
use ratebench_canopen::pdo::{Mappable, PdoId, PdoKind, PdoMapping, PdoParams, PdoSet};
use ratebench_canopen::sdo::{Access, ObjectDictionary, Value};
use ratebench_link::CanFrame;

use std::time::Instant;

use crate::config::AccelNodeConfig;

use super::sample::NodeSampler;
use super::{ACCEL_READINGS, ACCEL_SCALING, raw_values};

/// The accelerometer node: device type 0, its readings in the manufacturer objects 0x2000:01
/// (tangential) and 0x2000:02 (centripetal), the raw field values of the configured layout, and
/// their scale and offset in 0x2001 (REAL32, read only). TPDO n (the `tpdo` key) is sent with the
/// configured layout; a master that maps it anew gets the objects it maps, packed as CiA 301 says.
///
/// Its readings are latched at the instant of the SYNC it answers (or of the SDO read, or of the
/// timer's TPDO): the bench's true acceleration and rate there, through the accelerometers'
/// error laws with a new noise draw per latch ([`AccelRole::latch`]). Two SYNCs never give the
/// same reading, however the physics steps fall between them.
pub(crate) struct AccelRole {
    config: AccelNodeConfig,
    /// The master changed the TPDO's mapping: send what the mapping says, not the layout.
    pub(super) remapped: bool,
    sampler: NodeSampler,
    /// The latest latched readings, g: (tangential, centripetal).
    latched: (Option<f64>, Option<f64>),
}

fn field_type_bits(f: &FieldLayout) -> u8 {
    (f.kind.size() * 8) as u8
}

impl AccelRole {
    pub(crate) fn new(cfg: &AccelNodeConfig, sampler: NodeSampler) -> Self {
        AccelRole {
            config: cfg.clone(),
            remapped: false,
            sampler,
            latched: (None, None),
        }
    }

    /// Latches the readings of the instant `at`: the truth there through the error laws (no
    /// reading when the bench has no truth there: sent as 0 g).
    ///
    /// Traced (target `ratebench_devices::latch`, level trace, as the encoder's latch), so a
    /// run's readings can be set against the truth at their instants: `behind_ns`, how long
    /// before the event `at` was; `epsilon` and `omega`, the truth the readings were made from;
    /// `tangential` and `centripetal`, the readings (g); `ahead_ns`, how far `at` was past the
    /// physics' newest step (0 when the physics had stepped past it), i.e. how far that truth
    /// was carried forward rather than interpolated.
    pub(super) fn latch(&mut self, at: Instant) {
        let truth = self.sampler.truth(at);
        self.latched = match truth {
            Some(t) => (
                self.sampler.bank.tangential(t.epsilon_rad_s2, 1.0),
                self.sampler.bank.centripetal(t.omega_rad_s, 1.0),
            ),
            None => (None, None),
        };
        if tracing::enabled!(target: "ratebench_devices::latch", tracing::Level::TRACE) {
            let ahead_ns = self
                .sampler
                .newest()
                .map_or(0, |n| at.saturating_duration_since(n).as_nanos() as u64);
            tracing::trace!(
                target: "ratebench_devices::latch",
                behind_ns = Instant::now().saturating_duration_since(at).as_nanos() as u64,
                epsilon = truth.map(|t| t.epsilon_rad_s2),
                omega = truth.map(|t| t.omega_rad_s),
                tangential = self.latched.0,
                centripetal = self.latched.1,
                ahead_ns,
                "accelerometer latch"
            );
        }
    }

    pub(super) fn tpdo_number(&self) -> u8 {
        PdoId::from_cob_id(self.config.layout.cob_id()).map_or(1, |p| p.number())
    }

    fn reading(&self) -> AccelReading {
        // An ADC saturates: a reading outside what a field can carry is sent at its limit.
        let sat = |v: Option<f64>, f: &FieldLayout| {
            let (lo, hi) = f.range();
            v.unwrap_or(0.0).clamp(lo, hi)
        };
        AccelReading {
            tangential: sat(self.latched.0, &self.config.fields[0]),
            centripetal: sat(self.latched.1, &self.config.fields[1]),
        }
    }

    /// The raw bits of a field's value (little-endian, as an object holds it).
    fn raw_of(f: &FieldLayout, g: f64) -> u64 {
        let at0 = FieldLayout {
            byte_offset: 0,
            byte_order: ByteOrder::Little,
            ..*f
        };
        let one = ratebench_canopen::accel::AccelConfig::new(
            NodeId::new(1).unwrap_or_else(|_| unreachable!()),
            1,
            at0,
            FieldLayout {
                byte_offset: 4,
                kind: FieldType::I16,
                byte_order: ByteOrder::Little,
                scale: 1.0,
                offset: 0.0,
            },
        );
        let Ok(one) = one else { return 0 };
        match one.encode::<CanFrame>(&AccelReading {
            tangential: g,
            centripetal: 0.0,
        }) {
            Ok(fr) => {
                let mut b = [0u8; 8];
                let d = fr.data();
                b[..d.len().min(8)].copy_from_slice(&d[..d.len().min(8)]);
                u64::from_le_bytes(b) & ((1u64 << (f.kind.size() * 8)) - 1)
            }
            Err(_) => 0,
        }
    }

    /// The mapping entries of the configured layout, in byte order with dummy entries (the
    /// UNSIGNED8 type, 0x0005) over gaps.
    fn layout_mapping(&self) -> Vec<u32> {
        let mut fields: Vec<(u8, u8, u8)> = self
            .config
            .fields
            .iter()
            .enumerate()
            .map(|(i, f)| (f.byte_offset, i as u8 + 1, field_type_bits(f)))
            .collect();
        fields.sort();
        let mut out = Vec::new();
        let mut at = 0u8;
        for (offset, sub, bits) in fields {
            while at < offset {
                out.push(0x0005_0008);
                at += 1;
            }
            out.push(u32::from(ACCEL_READINGS) << 16 | u32::from(sub) << 8 | u32::from(bits));
            at += bits / 8;
        }
        out
    }

    pub(super) fn pdo_set(&self, node: NodeId) -> ratebench_canopen::Result<PdoSet> {
        let f = &self.config.fields;
        let mut mappable: Vec<Mappable> = (0..2)
            .map(|i| Mappable {
                index: ACCEL_READINGS,
                subindex: i as u8 + 1,
                bits: field_type_bits(&f[i]),
                tpdo: true,
                rpdo: false,
            })
            .collect();
        mappable.push(Mappable {
            index: 0x0005,
            subindex: 0,
            bits: 8,
            tpdo: true,
            rpdo: false,
        });
        let mut set = PdoSet::new(node, mappable);
        let mut p = PdoParams::valid(
            self.config.layout.cob_id(),
            self.config.transmission.code(),
            &self.layout_mapping(),
        );
        p.event_timer_ms = self.config.cyclic_timer_ms;
        set.set(PdoKind::Tpdo, self.tpdo_number(), p)?;
        Ok(set)
    }

    /// The values of `mapping` from the latched readings.
    pub(super) fn tpdo_values(&self, mapping: &PdoMapping) -> ratebench_canopen::Result<Vec<u64>> {
        let r = self.reading();
        let f = self.config.fields;
        raw_values(mapping, |i, s| match (i, s) {
            (ACCEL_READINGS, 1) => Some(Self::raw_of(&f[0], r.tangential)),
            (ACCEL_READINGS, 2) => Some(Self::raw_of(&f[1], r.centripetal)),
            (0x0005, 0) => Some(0),
            _ => None,
        })
    }

    /// The TPDO with the configured layout (byte order and offsets as configured), from the
    /// latched readings.
    pub(super) fn layout_tpdo(&self, cob_id: u16) -> Option<CanFrame> {
        match self.config.layout.encode::<CanFrame>(&self.reading()) {
            Ok(f) => ratebench_canopen::build_frame(cob_id, f.data()).ok(),
            Err(e) => {
                tracing::warn!(device = "accelerometer", "cannot encode reading: {e}");
                None
            }
        }
    }

    fn raw_value(f: &FieldLayout, raw: u64) -> Value {
        match f.kind {
            FieldType::I16 => Value::I16(raw as u16 as i16),
            FieldType::I32 => Value::I32(raw as u32 as i32),
            FieldType::F32 => Value::U32(raw as u32),
        }
    }

    pub(super) fn object_dictionary(&self) -> ObjectDictionary {
        let f = &self.config.fields;
        let mut od = ObjectDictionary::new();
        od.insert(ACCEL_READINGS, 0, Value::U8(2), Access::Const)
            .insert(
                ACCEL_READINGS,
                1,
                Self::raw_value(&f[0], 0),
                Access::ReadOnly,
            )
            .insert(
                ACCEL_READINGS,
                2,
                Self::raw_value(&f[1], 0),
                Access::ReadOnly,
            )
            .insert(ACCEL_SCALING, 0, Value::U8(4), Access::Const);
        for (i, v) in [f[0].scale, f[0].offset, f[1].scale, f[1].offset]
            .into_iter()
            .enumerate()
        {
            od.insert(
                ACCEL_SCALING,
                i as u8 + 1,
                Value::U32((v as f32).to_bits()),
                Access::Const,
            );
        }
        od
    }

    /// The reading objects as read by SDO at `now` (latched then).
    pub(super) fn refresh(&mut self, od: &mut ObjectDictionary, now: Instant) {
        self.latch(now);
        let r = self.reading();
        let f = &self.config.fields;
        let _ = od.set(
            ACCEL_READINGS,
            1,
            Self::raw_value(&f[0], Self::raw_of(&f[0], r.tangential)),
        );
        let _ = od.set(
            ACCEL_READINGS,
            2,
            Self::raw_value(&f[1], Self::raw_of(&f[1], r.centripetal)),
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ratebench_canopen::accel::ByteOrder;

    #[test]
    fn a_field_saturates_at_its_raw_range() {
        let f = FieldLayout {
            byte_offset: 0,
            kind: FieldType::I16,
            byte_order: ByteOrder::Little,
            scale: -0.001,
            offset: 0.5,
        };
        let (lo, hi) = f.range();
        assert!((lo - (0.5 - 32.767)).abs() < 1e-9 && (hi - (0.5 + 32.768)).abs() < 1e-9);
    }
}
