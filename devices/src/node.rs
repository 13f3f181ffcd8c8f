//! The CANopen nodes' common machinery (NMT, heartbeat producer and consumer, SDO server with
//! the CiA 301 communication objects and the PDO objects, EMCY, faults, the task loop) and the
//! encoder and accelerometer roles; the drive's role is in [`crate::drive`].
//!
//! Every node is one tokio task on its own port of the bus. It boots (boot-up message, then
//! pre-operational), sends its heartbeat every `0x1017` ms in every NMT state, serves SDO in
//! pre-operational and operational, and exchanges PDOs only when operational. Time (heartbeat,
//! cyclic timers, consumer heartbeat, RPDO deadline) is the task's monotonic clock since the
//! node booted.
//!
//! Objects every node has (CiA 301): 0x1000 device type, 0x1001 error register, 0x1008 device
//! name, 0x1009 hardware version, 0x100A software version (VISIBLE_STRING, uploaded segmented
//! when longer than 4 bytes), 0x1005 COB-ID
//! SYNC, 0x1006 communication cycle period (µs, stored), 0x1014 COB-ID EMCY, 0x1016 consumer
//! heartbeat time (4 entries), 0x1017 producer heartbeat time, 0x1018 identity (vendor-ID,
//! product code, revision, serial number), 0x1400–0x1403 / 0x1600–0x1603 RPDO and
//! 0x1800–0x1803 / 0x1A00–0x1A03 TPDO communication and mapping parameters (see
//! [`PdoSet`] for the dynamic mapping procedure and its aborts).
//!
//! The node checks a write against the mapping procedure (and its own rules: 0x1005, 0x1014,
//! 0x1016 one entry per node, the encoder's preset and range) before the dictionary takes it,
//! for expedited downloads: every object it checks is at most 4 bytes, which masters write
//! expedited. A segmented download of such an object is stored by the dictionary's rules only
//! (type, access, range), not these.
//!
//! The TPDOs a node sends are those of its PDO objects: valid ones, on their COB-ID, packed from
//! their mapping; synchronous types (0..=240) on every n-th SYNC (0: every SYNC), 254/255 on the
//! event timer (sub-index 5). An RPDO of a synchronous type takes effect at the next SYNC, one of
//! type 254/255 on receipt.
//!
//! Errors: the error register 0x1001 holds the bits of every error present (generic bit 0 and
//! the class bit of the code: current 0x2xxx, voltage 0x3xxx, temperature 0x4xxx,
//! communication 0x81xx/0x82xx, manufacturer 0xFFxx). An EMCY goes out when an error appears,
//! and EMCY 0x0000 when one is gone. The drive's fault stays (and with it its code in 0x603F
//! and the register) until the master resets it.

use std::f64::consts::TAU;
use std::time::{Duration, Instant};

use embedded_can::Frame as _;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use ratebench_canopen::accel::{AccelReading, ByteOrder, FieldLayout, FieldType};
use ratebench_canopen::cia406::{self, EncoderConfig, EncoderReading, PositionType, TpdoScheduler};
use ratebench_canopen::emcy::Emcy;
use ratebench_canopen::heartbeat::{
    Heartbeat, HeartbeatConsumer, HeartbeatEvent, HeartbeatProducer,
};
use ratebench_canopen::nmt::{NmtMessage, NmtNode, NmtOutcome, NmtState};
use ratebench_canopen::pdo::{
    Mappable, PdoId, PdoKind, PdoMapping, PdoParams, PdoSet, TransmissionType,
};
use ratebench_canopen::sdo::{AbortCode, Access, ObjectDictionary, SdoRequest, SdoResponse, Value};
use ratebench_canopen::{NodeId, standard_data_id};
use ratebench_link::{CanEvent, CanFrame, CanRx, CanTx};
use tokio::sync::watch;

use crate::config::{AccelNodeConfig, EncoderNodeConfig, Identity};
use crate::drive::DriveRole;
use crate::faults::{DeviceFault, Fate, FaultHandle};
use crate::runner::TrueState;

/// Device type 0x1000: CiA 406 encoder, multi-turn absolute rotary (profile 406, type 2).
pub(crate) const DEVICE_TYPE_ENCODER: u32 = 0x0002_0196;
/// Device type 0x1000 of the accelerometer: 0, no standard profile; its readings are the
/// manufacturer objects 0x2000:01/02 (see [`AccelRole`]).
pub(crate) const DEVICE_TYPE_ACCEL: u32 = 0x0000_0000;
/// Device type 0x1000: CiA 402 servo drive.
pub(crate) const DEVICE_TYPE_DRIVE: u32 = 0x0002_0192;

/// The accelerometer's readings: 0x2000:01 tangential, 0x2000:02 centripetal, each the raw
/// value of its field (INTEGER16, INTEGER32 or REAL32 as the layout says; g = raw · scale +
/// offset).
pub(crate) const ACCEL_READINGS: u16 = 0x2000;
/// The accelerometer's scale and offset, REAL32 g per raw unit: 0x2001:01/02 tangential,
/// 0x2001:03/04 centripetal (read only).
pub(crate) const ACCEL_SCALING: u16 = 0x2001;

/// Entries of 0x1016.
pub(crate) const CONSUMER_ENTRIES: u8 = 4;

/// Error register bit 0: generic error.
const ERROR_GENERIC: u8 = 0x01;
/// EMCY: heartbeat consumer timeout (life guard / heartbeat error).
pub(crate) const EMCY_HEARTBEAT: u16 = 0x8130;
/// EMCY: RPDO timeout.
pub(crate) const EMCY_RPDO_TIMEOUT: u16 = 0x8250;

/// The error-register bits of an EMCY error code.
pub(crate) fn register_bits(code: u16) -> u8 {
    let class = match code >> 12 {
        0x2 => 0x02,
        0x3 => 0x04,
        0x4 => 0x08,
        0x8 if matches!(code >> 8, 0x81 | 0x82) => 0x10,
        0xF if code >> 8 == 0xFF => 0x80,
        _ => 0,
    };
    ERROR_GENERIC | class
}

/// What the node is.
pub(crate) enum Role {
    Encoder(EncoderRole),
    Accel(AccelRole),
    Drive(Box<DriveRole>),
}

impl Role {
    fn device_type(&self) -> u32 {
        match self {
            Role::Encoder(_) => DEVICE_TYPE_ENCODER,
            Role::Accel(_) => DEVICE_TYPE_ACCEL,
            Role::Drive(_) => DEVICE_TYPE_DRIVE,
        }
    }

    fn object_dictionary(&self) -> ObjectDictionary {
        match self {
            Role::Encoder(e) => e.object_dictionary(),
            Role::Accel(a) => a.object_dictionary(),
            Role::Drive(d) => d.object_dictionary(),
        }
    }

    fn pdo_set(&self, node: NodeId) -> Option<PdoSet> {
        let r = match self {
            Role::Encoder(e) => e.pdo_set(node).map_err(|e| e.to_string()),
            Role::Accel(a) => a.pdo_set(node).map_err(|e| e.to_string()),
            Role::Drive(d) => d.pdo_set(node).map_err(|e| e.to_string()),
        };
        match r {
            Ok(s) => Some(s),
            Err(e) => {
                tracing::warn!("a node's PDOs: {e}");
                None
            }
        }
    }

    fn tpdo_values(
        &self,
        mapping: &PdoMapping,
        state: &TrueState,
        now: Instant,
    ) -> ratebench_canopen::Result<Vec<u64>> {
        match self {
            Role::Encoder(e) => e.tpdo_values(mapping, state, now),
            Role::Accel(a) => a.tpdo_values(mapping, state),
            Role::Drive(d) => d.tpdo_values(mapping, state),
        }
    }
}

/// Raw values of a mapping from `lookup` (an object the node cannot send is an error).
fn raw_values(
    mapping: &PdoMapping,
    lookup: impl Fn(u16, u8) -> Option<u64>,
) -> ratebench_canopen::Result<Vec<u64>> {
    mapping
        .entries()
        .iter()
        .map(|e| {
            lookup(e.index, e.subindex).map(|v| v & e.max_raw()).ok_or(
                ratebench_canopen::Error::NoObject {
                    index: e.index,
                    subindex: e.subindex,
                },
            )
        })
        .collect()
}

/// CiA 406 operating parameters 0x6000 (UNSIGNED16): bit 0 code sequence (1: the position
/// counts down when the shaft turns the positive way), bit 2 scaling function (always on: the
/// position is in units of 0x6001).
pub(crate) const OPERATING_PARAMETERS: u16 = 0x6000;
/// Preset value 0x6003 (the position type): writing it makes the position read that value now.
pub(crate) const PRESET_VALUE: u16 = 0x6003;
/// 0x6500 operating status (UNSIGNED16, mirrors 0x6000).
pub(crate) const OPERATING_STATUS: u16 = 0x6500;
/// 0x6502 number of distinguishable revolutions (UNSIGNED16).
pub(crate) const REVOLUTIONS: u16 = 0x6502;
/// 0x6503 alarms (UNSIGNED16), 0x6504 supported alarms, 0x6505 warnings, 0x6506 supported
/// warnings: the virtual encoder has none (all 0).
pub(crate) const ALARMS: u16 = 0x6503;
/// 0x6507 profile and software version (UNSIGNED32): profile 3.2, software 1.0.
pub(crate) const PROFILE_SW_VERSION: u16 = 0x6507;
/// 0x6508 operating time (UNSIGNED32, 0.1 h since power-on).
pub(crate) const OPERATING_TIME: u16 = 0x6508;
/// 0x6509 offset value (INTEGER32): what the preset added to the position.
pub(crate) const OFFSET_VALUE: u16 = 0x6509;
const SCALING_BIT: u16 = 1 << 2;
const CODE_SEQUENCE_BIT: u16 = 1 << 0;

/// The CiA 406 encoder.
///
/// 0x6002 (total measuring range, UNSIGNED32) is the counter's modulus. A counter that wraps
/// at 2^32 has a range that does not fit in 32 bits: it reads 0 (2^32 modulo 2^32), and
/// writing 0 sets it; 1 is refused (0x06090032).
pub(crate) struct EncoderRole {
    /// The profile's configuration, restored by a reset node.
    initial: EncoderConfig,
    config: EncoderConfig,
    /// 0x6000.
    operating: u16,
    /// 0x6509: added to the counted position (preset).
    offset: i64,
    booted: Instant,
}

impl EncoderRole {
    pub(crate) fn new(cfg: &EncoderNodeConfig) -> ratebench_canopen::Result<Self> {
        cia406::Encoder::new(cfg.encoder.clone())?;
        Ok(EncoderRole {
            initial: cfg.encoder.clone(),
            config: cfg.encoder.clone(),
            operating: SCALING_BIT,
            offset: 0,
            booted: Instant::now(),
        })
    }

    fn reset(&mut self) {
        self.config = self.initial.clone();
        self.operating = SCALING_BIT;
        self.offset = 0;
    }

    fn range(&self) -> i64 {
        self.config.total_range.unwrap_or(1 << 32) as i64
    }

    /// The reading of the bench's encoder in this node's units, latched at the host instant
    /// `now` (see [`TrueState::encoder_at`]).
    #[cfg(test)]
    pub(crate) fn reading(
        config: &EncoderConfig,
        state: &TrueState,
        now: Instant,
    ) -> EncoderReading {
        Self::reading_with(config, false, 0, state, now)
    }

    fn counted(config: &EncoderConfig, ccw: bool, state: &TrueState, now: Instant) -> i64 {
        let upr = f64::from(config.units_per_revolution);
        let units = (state.encoder_at(now).unwrap_or(0.0) * upr / TAU).round() as i64;
        if ccw { -units } else { units }
    }

    fn reading_with(
        config: &EncoderConfig,
        ccw: bool,
        offset: i64,
        state: &TrueState,
        now: Instant,
    ) -> EncoderReading {
        let upr = f64::from(config.units_per_revolution);
        let units = Self::counted(config, ccw, state, now) + offset;
        let range = config.total_range.unwrap_or(1 << 32) as i64;
        let wrapped = units.rem_euclid(range);
        let position = match config.position_type {
            PositionType::U32 => wrapped,
            // The counter's bit pattern read as a signed number.
            PositionType::I32 => i64::from(wrapped as u32 as i32),
        };
        let sign = if ccw { -1.0 } else { 1.0 };
        let speed = (sign * state.omega_rad_s * upr / TAU)
            .round()
            .clamp(f64::from(i16::MIN), f64::from(i16::MAX)) as i16;
        EncoderReading {
            position,
            speed: config.speed.then_some(speed),
        }
    }

    fn current(&self, state: &TrueState, now: Instant) -> EncoderReading {
        let mut r = Self::reading_with(
            &self.config,
            self.operating & CODE_SEQUENCE_BIT != 0,
            self.offset,
            state,
            now,
        );
        if r.speed.is_none() {
            let c = EncoderConfig {
                speed: true,
                ..self.config.clone()
            };
            r.speed = Self::reading_with(&c, self.operating & 1 != 0, 0, state, now).speed;
        }
        r
    }

    fn pdo_set(&self, node: NodeId) -> ratebench_canopen::Result<PdoSet> {
        let mappable = vec![
            Mappable {
                index: cia406::POSITION_VALUE,
                subindex: 0,
                bits: 32,
                tpdo: true,
                rpdo: false,
            },
            Mappable {
                index: cia406::SPEED_VALUE,
                subindex: 1,
                bits: 16,
                tpdo: true,
                rpdo: false,
            },
        ];
        let mut set = PdoSet::new(node, mappable);
        let raw: Vec<u32> = self
            .config
            .tpdo1_mapping()?
            .entries()
            .iter()
            .map(|e| e.to_raw())
            .collect();
        let mut p = PdoParams::valid(
            PdoId::tpdo(1, node)?.cob_id(),
            self.config.transmission.code(),
            &raw,
        );
        p.event_timer_ms = self.config.cyclic_timer_ms;
        set.set(PdoKind::Tpdo, 1, p)?;
        Ok(set)
    }

    fn tpdo_values(
        &self,
        mapping: &PdoMapping,
        state: &TrueState,
        now: Instant,
    ) -> ratebench_canopen::Result<Vec<u64>> {
        let r = self.current(state, now);
        raw_values(mapping, |i, s| match (i, s) {
            (cia406::POSITION_VALUE, 0) => Some(r.position as u32 as u64),
            (cia406::SPEED_VALUE, 1) => Some(u64::from(r.speed.unwrap_or(0) as u16)),
            _ => None,
        })
    }

    fn position_value(&self, v: i64) -> Value {
        match self.config.position_type {
            PositionType::U32 => Value::U32(v as u32),
            PositionType::I32 => Value::I32(v as i32),
        }
    }

    fn object_dictionary(&self) -> ObjectDictionary {
        let c = &self.config;
        let range = c.total_range.map_or(0, |r| r as u32);
        let revolutions = (c.total_range.unwrap_or(1 << 32) / u64::from(c.units_per_revolution))
            .min(u64::from(u16::MAX)) as u16;
        let mut od = ObjectDictionary::new();
        od.insert(
            OPERATING_PARAMETERS,
            0,
            Value::U16(self.operating),
            Access::ReadWrite,
        )
        .insert(
            cia406::UNITS_PER_REVOLUTION,
            0,
            Value::U32(c.units_per_revolution),
            Access::ReadWrite,
        )
        .insert(
            cia406::TOTAL_MEASURING_RANGE,
            0,
            Value::U32(range),
            Access::ReadWrite,
        )
        .insert(PRESET_VALUE, 0, self.position_value(0), Access::ReadWrite)
        .insert(
            cia406::POSITION_VALUE,
            0,
            self.position_value(0),
            Access::ReadOnly,
        )
        .insert(cia406::SPEED_VALUE, 0, Value::U8(1), Access::Const)
        .insert(cia406::SPEED_VALUE, 1, Value::I16(0), Access::ReadOnly)
        .insert(
            cia406::CYCLIC_TIMER,
            0,
            Value::U16(c.cyclic_timer_ms),
            Access::ReadWrite,
        )
        .insert(
            OPERATING_STATUS,
            0,
            Value::U16(self.operating),
            Access::ReadOnly,
        )
        .insert(
            cia406::SINGLE_TURN_RESOLUTION,
            0,
            Value::U32(c.units_per_revolution),
            Access::ReadOnly,
        )
        .insert(REVOLUTIONS, 0, Value::U16(revolutions), Access::ReadOnly)
        .insert(
            PROFILE_SW_VERSION,
            0,
            Value::U32(0x0100_0302),
            Access::Const,
        )
        .insert(OPERATING_TIME, 0, Value::U32(0), Access::ReadOnly)
        .insert(
            OFFSET_VALUE,
            0,
            Value::I32(self.offset as i32),
            Access::ReadOnly,
        );
        for i in 0..4 {
            od.insert(ALARMS + i, 0, Value::U16(0), Access::ReadOnly);
        }
        let _ = od.set_allowed(
            OPERATING_PARAMETERS,
            0,
            &[
                i64::from(SCALING_BIT),
                i64::from(SCALING_BIT | CODE_SEQUENCE_BIT),
            ],
        );
        let _ = od.set_range(cia406::UNITS_PER_REVOLUTION, 0, 1, i64::from(u32::MAX));
        od
    }

    fn refresh(&self, od: &mut ObjectDictionary, state: &TrueState, now: Instant) {
        let r = self.current(state, now);
        let _ = od.set(cia406::POSITION_VALUE, 0, self.position_value(r.position));
        let _ = od.set(cia406::SPEED_VALUE, 1, Value::I16(r.speed.unwrap_or(0)));
        let tenths_h = (self.booted.elapsed().as_secs() / 360).min(u64::from(u32::MAX)) as u32;
        let _ = od.set(OPERATING_TIME, 0, Value::U32(tenths_h));
        let _ = od.set(OFFSET_VALUE, 0, Value::I32(self.offset as i32));
        let _ = od.set(OPERATING_STATUS, 0, Value::U16(self.operating));
    }

    fn check_write(&self, index: u16, value: &Value) -> Result<(), AbortCode> {
        match index {
            cia406::TOTAL_MEASURING_RANGE if value.as_i64() == Some(1) => {
                Err(AbortCode::ValueTooLow)
            }
            PRESET_VALUE => {
                let v = value.as_i64().unwrap_or(0);
                let raw = v.rem_euclid(1 << 32);
                if raw >= self.range() {
                    Err(AbortCode::ValueTooHigh)
                } else {
                    Ok(())
                }
            }
            _ => Ok(()),
        }
    }

    /// Returns the new TPDO1 event timer if 0x6200 changed.
    fn written(&mut self, od: &mut ObjectDictionary, index: u16, state: &TrueState, now: Instant) {
        match (index, od.get(index, 0)) {
            (cia406::UNITS_PER_REVOLUTION, Some(Value::U32(upr))) if upr > 0 => {
                self.config.units_per_revolution = upr;
                let _ = od.set(cia406::SINGLE_TURN_RESOLUTION, 0, Value::U32(upr));
            }
            (cia406::TOTAL_MEASURING_RANGE, Some(Value::U32(r))) => {
                self.config.total_range = Some(if r == 0 { 1 << 32 } else { u64::from(r) });
                self.offset = self.offset.rem_euclid(self.range());
            }
            (OPERATING_PARAMETERS, Some(Value::U16(v))) => self.operating = v,
            (PRESET_VALUE, Some(v)) => {
                let preset = v.as_i64().unwrap_or(0).rem_euclid(1 << 32);
                let counted = Self::counted(
                    &self.config,
                    self.operating & CODE_SEQUENCE_BIT != 0,
                    state,
                    now,
                );
                self.offset = (preset - counted).rem_euclid(self.range());
                if self.offset >= 1 << 31 {
                    self.offset -= self.range();
                }
            }
            _ => {}
        }
    }
}

/// The accelerometer node: device type 0, its readings in the manufacturer objects 0x2000:01
/// (tangential) and 0x2000:02 (centripetal), the raw field values of the configured layout, and
/// their scale and offset in 0x2001 (REAL32, read only). TPDO n (the `tpdo` key) is sent with the
/// configured layout; a master that maps it anew gets the objects it maps, packed as CiA 301 says.
pub(crate) struct AccelRole {
    config: AccelNodeConfig,
    /// The master changed the TPDO's mapping: send what the mapping says, not the layout.
    remapped: bool,
}

fn field_type_bits(f: &FieldLayout) -> u8 {
    (f.kind.size() * 8) as u8
}

/// The range of g a field can carry: `raw · scale + offset` over the raw type's range.
fn field_range(f: &FieldLayout) -> (f64, f64) {
    let (lo, hi) = match f.kind {
        FieldType::I16 => (f64::from(i16::MIN), f64::from(i16::MAX)),
        FieldType::I32 => (f64::from(i32::MIN), f64::from(i32::MAX)),
        FieldType::F32 => (f64::from(-f32::MAX), f64::from(f32::MAX)),
    };
    let (a, b) = (lo * f.scale + f.offset, hi * f.scale + f.offset);
    (a.min(b), a.max(b))
}

impl AccelRole {
    pub(crate) fn new(cfg: &AccelNodeConfig) -> Self {
        AccelRole {
            config: cfg.clone(),
            remapped: false,
        }
    }

    fn tpdo_number(&self) -> u8 {
        PdoId::from_cob_id(self.config.layout.cob_id()).map_or(1, |p| p.number())
    }

    fn reading(&self, state: &TrueState) -> AccelReading {
        // An ADC saturates: a reading outside what a field can carry is sent at its limit.
        let sat = |v: Option<f64>, f: &FieldLayout| {
            let (lo, hi) = field_range(f);
            v.unwrap_or(0.0).clamp(lo, hi)
        };
        AccelReading {
            tangential: sat(state.sample.accel_tangential, &self.config.fields[0]),
            centripetal: sat(state.sample.accel_centripetal, &self.config.fields[1]),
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

    fn pdo_set(&self, node: NodeId) -> ratebench_canopen::Result<PdoSet> {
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

    fn tpdo_values(
        &self,
        mapping: &PdoMapping,
        state: &TrueState,
    ) -> ratebench_canopen::Result<Vec<u64>> {
        let r = self.reading(state);
        let f = self.config.fields;
        raw_values(mapping, |i, s| match (i, s) {
            (ACCEL_READINGS, 1) => Some(Self::raw_of(&f[0], r.tangential)),
            (ACCEL_READINGS, 2) => Some(Self::raw_of(&f[1], r.centripetal)),
            (0x0005, 0) => Some(0),
            _ => None,
        })
    }

    /// The TPDO with the configured layout (byte order and offsets as configured).
    fn layout_tpdo(&self, state: &TrueState, cob_id: u16) -> Option<CanFrame> {
        match self.config.layout.encode::<CanFrame>(&self.reading(state)) {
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

    fn object_dictionary(&self) -> ObjectDictionary {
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

    fn refresh(&self, od: &mut ObjectDictionary, state: &TrueState) {
        let r = self.reading(state);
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

/// Whether the node has a consumer entry: (node, timeout).
fn consumer_entry(raw: u32) -> Option<(NodeId, Duration)> {
    let ms = raw & 0xFFFF;
    let node = NodeId::new(((raw >> 16) & 0xFF) as u8).ok()?;
    (ms > 0).then(|| (node, Duration::from_millis(ms.into())))
}

/// One CANopen node.
pub(crate) struct Node {
    name: &'static str,
    id: NodeId,
    nmt: NmtNode,
    od: ObjectDictionary,
    heartbeat: HeartbeatProducer,
    heartbeat_ms: u16,
    heartbeat_ms_default: u16,
    identity: Identity,
    role: Role,
    pdos: PdoSet,
    schedulers: [TpdoScheduler; 4],
    sync_id: u16,
    emcy_cob: u32,
    consumer_default: Vec<u32>,
    consumer: HeartbeatConsumer,
    /// The time of the last RPDO, per RPDO, for the deadline (sub-index 5).
    last_rpdo: [Option<Duration>; 4],
    /// The errors present: a device fault, a lost master, the drive's latched fault.
    device_error: Option<u16>,
    comm_error: Option<u16>,
    latched: Option<u16>,
    /// Cached 0x6007 (the drive).
    abort_option: i16,
    pub(crate) faults: FaultHandle,
    rng: ChaCha8Rng,
    tx: CanTx,
    state: watch::Receiver<TrueState>,
    epoch: tokio::time::Instant,
    out: Vec<CanFrame>,
    send_error_logged: bool,
}

fn scheduler_of(p: &PdoParams) -> TpdoScheduler {
    let t = TransmissionType::try_from(p.transmission).unwrap_or(TransmissionType::EventProfile);
    // Type 0 (synchronous acyclic) sends at every SYNC: the values always change.
    let t = match t {
        TransmissionType::SyncAcyclic => TransmissionType::SyncCyclic(1),
        other => other,
    };
    TpdoScheduler::new(t, Duration::from_millis(p.event_timer_ms.into()))
}

impl Node {
    // Private: every argument is one of the node's parts.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn new(
        name: &'static str,
        id: NodeId,
        heartbeat_ms: u16,
        identity: Identity,
        role: Role,
        faults: FaultHandle,
        seed: u64,
        stream: u64,
        tx: CanTx,
        state: watch::Receiver<TrueState>,
    ) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(stream);
        let consumer_default = match &role {
            Role::Drive(d) => d.config().consumer_heartbeat,
            _ => Vec::new(),
        };
        let abort_option = match &role {
            Role::Drive(d) => d.config().abort_connection_option,
            _ => 0,
        };
        let pdos = role
            .pdo_set(id)
            .unwrap_or_else(|| PdoSet::new(id, Vec::new()));
        Node {
            name,
            id,
            nmt: NmtNode::new(id),
            od: ObjectDictionary::new(),
            heartbeat: HeartbeatProducer::new(Duration::ZERO),
            heartbeat_ms,
            heartbeat_ms_default: heartbeat_ms,
            identity,
            role,
            schedulers: std::array::from_fn(|k| scheduler_of(&pdos.tpdos()[k])),
            pdos,
            sync_id: ratebench_canopen::sync::SYNC_COB_ID,
            emcy_cob: 0x80 + u32::from(id.get()),
            consumer_default,
            consumer: HeartbeatConsumer::new(),
            last_rpdo: [None; 4],
            device_error: None,
            comm_error: None,
            latched: None,
            abort_option,
            faults,
            rng,
            tx,
            state,
            epoch: tokio::time::Instant::now(),
            out: Vec::new(),
            send_error_logged: false,
        }
    }

    fn now(&self) -> Duration {
        self.epoch.elapsed()
    }

    fn error_register(&self) -> u8 {
        [self.device_error, self.comm_error, self.latched]
            .into_iter()
            .flatten()
            .fold(0, |r, c| r | register_bits(c))
    }

    fn set_consumers(&mut self, entries: &[u32]) {
        let now = self.now();
        self.consumer = HeartbeatConsumer::new();
        for e in entries {
            if let Some((node, t)) = consumer_entry(*e) {
                self.consumer.watch(node, t, now);
            }
        }
    }

    /// Power-on or reset: the object dictionary afresh (application values too if
    /// `application`), the boot-up message, pre-operational.
    fn boot(&mut self, application: bool) {
        // Communication parameters: both resets restore them.
        self.heartbeat_ms = self.heartbeat_ms_default;
        self.sync_id = ratebench_canopen::sync::SYNC_COB_ID;
        self.emcy_cob = 0x80 + u32::from(self.id.get());
        self.comm_error = None;
        self.last_rpdo = [None; 4];
        if application {
            self.device_error = None;
            self.latched = None;
            match &mut self.role {
                Role::Drive(d) => {
                    d.reset();
                    self.abort_option = d.config().abort_connection_option;
                }
                Role::Encoder(e) => e.reset(),
                Role::Accel(a) => a.remapped = false,
            }
        }
        if let Some(p) = self.role.pdo_set(self.id) {
            self.pdos = p;
        }
        if let Role::Accel(a) = &mut self.role {
            a.remapped = false;
        }
        let mut od = self.role.object_dictionary();
        if let Role::Drive(_) = self.role {
            let _ = od.set(
                crate::drive::ABORT_CONNECTION_OPTION,
                0,
                Value::I16(self.abort_option),
            );
        }
        let id = u32::from(self.id.get());
        od.insert(
            0x1000,
            0,
            Value::U32(self.role.device_type()),
            Access::Const,
        )
        .insert(
            0x1001,
            0,
            Value::U8(self.error_register()),
            Access::ReadOnly,
        )
        .insert(0x1005, 0, Value::U32(0x80), Access::ReadWrite)
        .insert(0x1006, 0, Value::U32(0), Access::ReadWrite)
        .insert(0x1014, 0, Value::U32(0x80 + id), Access::ReadWrite)
        .insert(0x1016, 0, Value::U8(CONSUMER_ENTRIES), Access::Const)
        .insert(0x1017, 0, Value::U16(self.heartbeat_ms), Access::ReadWrite)
        .insert(
            0x1008,
            0,
            Value::VisibleString(self.identity.device_name.clone()),
            Access::Const,
        )
        .insert(
            0x1009,
            0,
            Value::VisibleString(self.identity.hardware_version.clone()),
            Access::Const,
        )
        .insert(
            0x100A,
            0,
            Value::VisibleString(self.identity.software_version.clone()),
            Access::Const,
        )
        .insert(0x1018, 0, Value::U8(4), Access::Const)
        .insert(
            0x1018,
            1,
            Value::U32(self.identity.vendor_id),
            Access::Const,
        )
        .insert(
            0x1018,
            2,
            Value::U32(self.identity.product_code),
            Access::Const,
        )
        .insert(0x1018, 3, Value::U32(self.identity.revision), Access::Const)
        .insert(0x1018, 4, Value::U32(self.identity.serial), Access::Const);
        let consumers = self.consumer_default.clone();
        for s in 1..=CONSUMER_ENTRIES {
            let v = consumers.get(usize::from(s - 1)).copied().unwrap_or(0);
            od.insert(0x1016, s, Value::U32(v), Access::ReadWrite);
        }
        self.pdos.insert_into(&mut od);
        self.od = od;
        self.set_consumers(&consumers);
        self.epoch = tokio::time::Instant::now();
        self.heartbeat = HeartbeatProducer::new(Duration::from_millis(self.heartbeat_ms.into()));
        self.schedulers = std::array::from_fn(|k| scheduler_of(&self.pdos.tpdos()[k]));
        self.nmt = NmtNode::new(self.id);
        let bootup = self.nmt.boot();
        self.emit_frame(bootup.encode());
    }

    fn emit_frame(&mut self, frame: ratebench_canopen::Result<CanFrame>) {
        match frame {
            Ok(f) => self.emit(f),
            Err(e) => tracing::warn!(device = self.name, "cannot build a frame: {e}"),
        }
    }

    /// Queues a frame through the fault filter.
    fn emit(&mut self, frame: CanFrame) {
        match self.faults.fate(&mut self.rng) {
            Fate::Drop | Fate::Stalled => {}
            Fate::Send { corrupt: false, .. } => self.out.push(frame),
            Fate::Send { corrupt: true, .. } => {
                // A damaged frame: its data one byte short (one more if it had none), so the
                // receiver's length check refuses it.
                let data = frame.data();
                let short: Vec<u8> = if data.is_empty() {
                    vec![0]
                } else {
                    data[..data.len() - 1].to_vec()
                };
                let id = standard_data_id(&frame).unwrap_or(0);
                if let Ok(f) = ratebench_canopen::build_frame::<CanFrame>(id, &short) {
                    self.out.push(f);
                }
            }
        }
    }

    async fn flush(&mut self) {
        for f in self.out.drain(..) {
            if let Err(e) = self.tx.send(f).await
                && !self.send_error_logged
            {
                tracing::warn!(device = self.name, "sending on the bus: {e}");
                self.send_error_logged = true;
            }
        }
    }

    /// Sends an EMCY with `code` and the current error register (if EMCY is valid, 0x1014).
    fn send_emcy(&mut self, code: u16) {
        let _ = self.od.set(0x1001, 0, Value::U8(self.error_register()));
        if !self.nmt.sdo_allowed() || self.emcy_cob & (1 << 31) != 0 {
            return;
        }
        let emcy = Emcy {
            node: self.id,
            error_code: code,
            error_register: self.error_register(),
            vendor: [0; 5],
        };
        self.faults.count(|c| c.emcy_sent += 1);
        let [c0, c1] = code.to_le_bytes();
        let data = [c0, c1, emcy.error_register, 0, 0, 0, 0, 0];
        let id = (self.emcy_cob & 0x7FF) as u16;
        self.emit_frame(ratebench_canopen::build_frame(id, &data));
    }

    /// An error is gone: EMCY 0x0000 with what remains in the register.
    fn error_gone(&mut self) {
        self.send_emcy(0x0000);
    }

    fn handle_frame(&mut self, frame: &CanFrame) {
        let Some(id) = standard_data_id(frame) else {
            return;
        };
        let node = u16::from(self.id.get());
        if id == ratebench_canopen::nmt::NMT_COB_ID {
            if let Ok(msg) = NmtMessage::decode(frame) {
                match self.nmt.apply(&msg) {
                    NmtOutcome::Reset { application } => {
                        self.faults.count(|c| c.reboots += 1);
                        self.boot(application);
                    }
                    NmtOutcome::State(s) => {
                        if s != NmtState::Operational {
                            self.last_rpdo = [None; 4];
                        }
                        tracing::debug!(device = self.name, "NMT state {s:?}");
                    }
                    NmtOutcome::NotAddressed => {}
                }
            }
        } else if id == self.sync_id {
            if frame.data().len() <= 1 && self.nmt.pdo_allowed() {
                self.on_sync();
            }
        } else if id == ratebench_canopen::sdo::SDO_REQUEST_BASE + node {
            if self.nmt.sdo_allowed() {
                self.serve_sdo(frame);
            }
        } else if (0x701..=0x77F).contains(&id) {
            let now = self.now();
            if let Ok(events) = self.consumer.on_frame(frame, now) {
                for ev in events {
                    if let HeartbeatEvent::Recovered(_) = ev {
                        self.master_back();
                    }
                }
            }
        } else if let Role::Drive(d) = &mut self.role
            && self.nmt.pdo_allowed()
            && let Some(k) = d.on_frame(&self.pdos, id, frame)
        {
            let now = self.epoch.elapsed();
            let was_lost = self.comm_error == Some(EMCY_RPDO_TIMEOUT);
            self.last_rpdo[usize::from(k - 1)] = Some(now);
            if was_lost {
                self.master_back();
            }
        }
        self.after_drive();
    }

    /// A fault reset took the drive out of fault: the latched error is gone.
    fn after_drive(&mut self) {
        if let Role::Drive(d) = &mut self.role
            && d.take_fault_reset()
        {
            self.latched = None;
            self.error_gone();
        }
    }

    fn on_sync(&mut self) {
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

    fn tpdo_frame(&self, k: usize, state: &TrueState, now: Instant) -> Option<CanFrame> {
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

    fn serve_sdo(&mut self, frame: &CanFrame) {
        let state = *self.state.borrow();
        let _ = self.od.set(0x1001, 0, Value::U8(self.error_register()));
        let error_code = self.latched.or(self.device_error).or(self.comm_error);
        match &self.role {
            Role::Encoder(e) => e.refresh(&mut self.od, &state, Instant::now()),
            Role::Accel(a) => a.refresh(&mut self.od, &state),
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
        let state = *self.state.borrow();
        match &mut self.role {
            Role::Encoder(e) => {
                e.written(&mut self.od, index, &state, Instant::now());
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

    /// The master is gone (its heartbeat or the RPDOs stopped): EMCY, and the drive takes the
    /// 0x6007 action.
    fn master_lost(&mut self, code: u16) {
        if self.comm_error.is_some() {
            return;
        }
        self.comm_error = Some(code);
        tracing::info!(
            device = self.name,
            "master lost ({code:#06x}): abort connection option {}",
            self.abort_option
        );
        if let Role::Drive(d) = &mut self.role {
            d.abort_connection(self.abort_option);
            if self.abort_option == 1 {
                self.latched = Some(code);
            }
        }
        self.send_emcy(code);
    }

    fn master_back(&mut self) {
        if self.comm_error.take().is_some() {
            if let Role::Drive(d) = &mut self.role
                && self.latched.is_some()
                && self.device_error.is_none()
            {
                // The cause is gone: a fault reset may now succeed.
                d.clear_fault();
            }
            self.error_gone();
        }
    }

    /// Heartbeat, consumer heartbeat, RPDO deadlines and cyclic timers.
    fn poll(&mut self) {
        let now = self.now();
        if self.heartbeat.poll(now) {
            let hb = Heartbeat {
                node: self.id,
                state: self.nmt.state(),
            };
            self.emit_frame(hb.encode());
        }
        for ev in self.consumer.poll(now) {
            if let HeartbeatEvent::Timeout { node, .. } = ev
                && self
                    .consumer
                    .status(node)
                    .is_some_and(|s| s.last_seen.is_some())
            {
                self.master_lost(EMCY_HEARTBEAT);
            }
        }
        if !self.nmt.pdo_allowed() {
            return;
        }
        if let Role::Drive(_) = self.role {
            for k in 0..4 {
                let p = &self.pdos.rpdos()[k];
                let deadline = Duration::from_millis(p.event_timer_ms.into());
                if p.is_valid()
                    && !deadline.is_zero()
                    && self.last_rpdo[k].is_some_and(|t| now.saturating_sub(t) > deadline)
                {
                    self.last_rpdo[k] = None;
                    self.master_lost(EMCY_RPDO_TIMEOUT);
                }
            }
        }
        let state = *self.state.borrow();
        for k in 0..4 {
            let p = &self.pdos.tpdos()[k];
            if p.is_valid()
                && !p.is_synchronous()
                && self.schedulers[k].poll_timer(now)
                && let Some(f) = self.tpdo_frame(k, &state, Instant::now())
            {
                self.emit(f);
            }
        }
        self.after_drive();
    }

    fn device_fault(&mut self, f: DeviceFault) {
        match f {
            DeviceFault::Raise(code) => {
                self.faults.count(|c| c.faults_raised += 1);
                self.device_error = Some(code);
                if let Role::Drive(d) = &mut self.role {
                    d.raise_fault();
                    self.latched = Some(code);
                }
                self.send_emcy(code);
            }
            DeviceFault::Clear => {
                if self.device_error.take().is_none() {
                    return;
                }
                if let Role::Drive(d) = &mut self.role {
                    if self.comm_error.is_none() || self.abort_option != 1 {
                        d.clear_fault();
                    }
                    if self.latched.is_some() {
                        // The drive stays in fault until the master resets it.
                        let _ = self.od.set(0x1001, 0, Value::U8(self.error_register()));
                        return;
                    }
                }
                self.error_gone();
            }
        }
    }

    fn power(&mut self, on: bool) {
        if let Role::Drive(d) = &mut self.role {
            d.power(on);
        }
    }

    /// Power on and boot, without a bus (to describe the node).
    pub(crate) fn power_on_boot(&mut self) {
        self.power(true);
        self.boot(true);
        self.out.clear();
    }

    /// The dictionary and the mappable objects.
    pub(crate) fn dictionary(&self) -> (ObjectDictionary, Vec<Mappable>) {
        (self.od.clone(), self.pdos.mappable().to_vec())
    }

    fn tick(&self) -> Duration {
        Duration::from_millis(1)
    }
}

/// Runs a node until `shutdown` turns true or its link closes.
pub(crate) async fn run(mut node: Node, mut rx: CanRx, mut shutdown: watch::Receiver<bool>) {
    node.power(true);
    node.boot(true);
    node.flush().await;
    let mut tick = tokio::time::interval(node.tick());
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let faults = node.faults.clone();
    loop {
        tokio::select! {
            _ = shutdown.changed() => break,
            _ = faults.commanded() => {}
            ev = rx.recv() => match ev {
                Ok(CanEvent::Frame { frame, .. }) => node.handle_frame(&frame),
                Ok(_) => {}
                Err(e) => {
                    tracing::warn!(device = node.name, "bus link ended: {e}");
                    break;
                }
            },
            _ = tick.tick() => node.poll(),
        }
        if let Some(d) = faults.take_vanish() {
            node.out.clear();
            node.power(false);
            faults.set_vanished(true);
            tracing::info!(device = node.name, "vanished for {d:?}");
            let back = tokio::time::Instant::now() + d;
            // Silent: hear nothing, say nothing.
            loop {
                tokio::select! {
                    _ = shutdown.changed() => return,
                    _ = tokio::time::sleep_until(back) => break,
                    ev = rx.recv() => if ev.is_err() { return },
                }
            }
            faults.set_vanished(false);
            faults.count(|c| c.reboots += 1);
            node.power(true);
            node.boot(true);
            tracing::info!(device = node.name, "back: boot-up, pre-operational");
        }
        while let Some(f) = faults.take_fault() {
            node.device_fault(f);
        }
        node.flush().await;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ratebench_canopen::accel::ByteOrder;

    #[test]
    fn encoder_position_wraps_and_scales() {
        let mut c = EncoderConfig::new(NodeId::new(5).unwrap());
        c.units_per_revolution = 1000;
        let s = TrueState {
            encoder_unwrapped_rad: Some(-TAU / 4.0),
            omega_rad_s: TAU,
            ..TrueState::default()
        };
        let r = EncoderRole::reading(&c, &s, Instant::now());
        assert_eq!(r.position, (1i64 << 32) - 250);
        c.position_type = PositionType::I32;
        c.speed = true;
        let r = EncoderRole::reading(&c, &s, Instant::now());
        assert_eq!(r.position, -250);
        assert_eq!(r.speed, Some(1000));
        c.total_range = Some(4000);
        c.position_type = PositionType::U32;
        assert_eq!(EncoderRole::reading(&c, &s, Instant::now()).position, 3750);
    }

    #[test]
    fn a_field_saturates_at_its_raw_range() {
        let f = FieldLayout {
            byte_offset: 0,
            kind: FieldType::I16,
            byte_order: ByteOrder::Little,
            scale: -0.001,
            offset: 0.5,
        };
        let (lo, hi) = field_range(&f);
        assert!((lo - (0.5 - 32.767)).abs() < 1e-9 && (hi - (0.5 + 32.768)).abs() < 1e-9);
    }
}
