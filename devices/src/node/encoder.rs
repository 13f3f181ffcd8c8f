//! The CiA 406 encoder's role: its objects, readings and TPDO values.

use std::f64::consts::TAU;
use std::time::Instant;

use ratebench_canopen::NodeId;
use ratebench_canopen::cia406::{self, EncoderConfig, EncoderReading, PositionType};
use ratebench_canopen::pdo::{Mappable, PdoId, PdoKind, PdoMapping, PdoParams, PdoSet};
use ratebench_canopen::sdo::{AbortCode, Access, ObjectDictionary, Value};

use crate::config::EncoderNodeConfig;

use super::raw_values;
use super::sample::NodeSampler;

/// What the encoder latched: its reading unwrapped over turns (rad) and the true rate (rad/s,
/// for the speed object).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub(crate) struct Latched {
    pub(crate) angle_rad: Option<f64>,
    pub(crate) omega_rad_s: f64,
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

/// The CiA 406 encoder. Its position is latched at the instant of the SYNC it answers (or of
/// the SDO read, the preset, the timer's TPDO): the bench's encoder read at the true angle of
/// that instant, through its error law with a new draw per latch ([`EncoderRole::latch`]).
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
    sampler: NodeSampler,
    latched: Latched,
}

impl EncoderRole {
    pub(crate) fn new(
        cfg: &EncoderNodeConfig,
        sampler: NodeSampler,
    ) -> ratebench_canopen::Result<Self> {
        cia406::Encoder::new(cfg.encoder.clone())?;
        Ok(EncoderRole {
            initial: cfg.encoder.clone(),
            config: cfg.encoder.clone(),
            operating: SCALING_BIT,
            offset: 0,
            booted: Instant::now(),
            sampler,
            latched: Latched::default(),
        })
    }

    /// Latches the reading of the instant `at`: the encoder read at the true angle there (no
    /// reading, sent as 0, when the bench has no truth there).
    ///
    /// Traced (target `ratebench_devices::latch`, level trace; issue 14), so a run's latch
    /// instants can be set against the service's stamps: `behind_ns`, how long before the
    /// event `at` was (a subscriber takes the instant of the event, less that, for `at`);
    /// `theta` and `omega`, the true angle and rate there; `angle`, the reading latched (rad, unwrapped, before
    /// the counter's rounding); `position`, the position value the TPDO carries (the
    /// counter's bit pattern as unsigned 32 bits), which tells the frame of this latch.
    pub(super) fn latch(&mut self, at: Instant) {
        let truth = self.sampler.truth(at);
        self.latched = match truth {
            Some(t) => Latched {
                angle_rad: self.sampler.bank.encoder_unwrapped(t.theta_rad),
                omega_rad_s: t.omega_rad_s,
            },
            None => Latched::default(),
        };
        if tracing::enabled!(target: "ratebench_devices::latch", tracing::Level::TRACE) {
            let position = self.current().position as u32;
            tracing::trace!(
                target: "ratebench_devices::latch",
                behind_ns = Instant::now().saturating_duration_since(at).as_nanos() as u64,
                theta = truth.map(|t| t.theta_rad),
                omega = truth.map(|t| t.omega_rad_s),
                angle = self.latched.angle_rad,
                position,
                "encoder latch"
            );
        }
    }

    pub(super) fn reset(&mut self) {
        self.config = self.initial.clone();
        self.operating = SCALING_BIT;
        self.offset = 0;
    }

    fn range(&self) -> i64 {
        self.config.total_range.unwrap_or(1 << 32) as i64
    }

    /// A latched reading in this node's units.
    #[cfg(test)]
    pub(crate) fn reading(config: &EncoderConfig, latched: &Latched) -> EncoderReading {
        Self::reading_with(config, false, 0, latched)
    }

    fn counted(config: &EncoderConfig, ccw: bool, latched: &Latched) -> i64 {
        let upr = f64::from(config.units_per_revolution);
        let units = (latched.angle_rad.unwrap_or(0.0) * upr / TAU).round() as i64;
        if ccw { -units } else { units }
    }

    fn reading_with(
        config: &EncoderConfig,
        ccw: bool,
        offset: i64,
        latched: &Latched,
    ) -> EncoderReading {
        let upr = f64::from(config.units_per_revolution);
        let units = Self::counted(config, ccw, latched) + offset;
        let range = config.total_range.unwrap_or(1 << 32) as i64;
        let wrapped = units.rem_euclid(range);
        let position = match config.position_type {
            PositionType::U32 => wrapped,
            // The counter's bit pattern read as a signed number.
            PositionType::I32 => i64::from(wrapped as u32 as i32),
        };
        let sign = if ccw { -1.0 } else { 1.0 };
        let speed = (sign * latched.omega_rad_s * upr / TAU)
            .round()
            .clamp(f64::from(i16::MIN), f64::from(i16::MAX)) as i16;
        EncoderReading {
            position,
            speed: config.speed.then_some(speed),
        }
    }

    /// The latched reading, in this node's units and with its preset.
    fn current(&self) -> EncoderReading {
        let mut r = Self::reading_with(
            &self.config,
            self.operating & CODE_SEQUENCE_BIT != 0,
            self.offset,
            &self.latched,
        );
        if r.speed.is_none() {
            let c = EncoderConfig {
                speed: true,
                ..self.config.clone()
            };
            r.speed = Self::reading_with(&c, self.operating & 1 != 0, 0, &self.latched).speed;
        }
        r
    }

    pub(super) fn pdo_set(&self, node: NodeId) -> ratebench_canopen::Result<PdoSet> {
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

    /// The values of `mapping` from the latched reading.
    pub(super) fn tpdo_values(&self, mapping: &PdoMapping) -> ratebench_canopen::Result<Vec<u64>> {
        let r = self.current();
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

    pub(super) fn object_dictionary(&self) -> ObjectDictionary {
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

    /// The position objects as read by SDO at `now` (latched then).
    pub(super) fn refresh(&mut self, od: &mut ObjectDictionary, now: Instant) {
        self.latch(now);
        let r = self.current();
        let _ = od.set(cia406::POSITION_VALUE, 0, self.position_value(r.position));
        let _ = od.set(cia406::SPEED_VALUE, 1, Value::I16(r.speed.unwrap_or(0)));
        let tenths_h = (self.booted.elapsed().as_secs() / 360).min(u64::from(u32::MAX)) as u32;
        let _ = od.set(OPERATING_TIME, 0, Value::U32(tenths_h));
        let _ = od.set(OFFSET_VALUE, 0, Value::I32(self.offset as i32));
        let _ = od.set(OPERATING_STATUS, 0, Value::U16(self.operating));
    }

    pub(super) fn check_write(&self, index: u16, value: &Value) -> Result<(), AbortCode> {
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
    pub(super) fn written(&mut self, od: &mut ObjectDictionary, index: u16, now: Instant) {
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
                self.latch(now);
                let counted = Self::counted(
                    &self.config,
                    self.operating & CODE_SEQUENCE_BIT != 0,
                    &self.latched,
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn encoder_position_wraps_and_scales() {
        let mut c = EncoderConfig::new(NodeId::new(5).unwrap());
        c.units_per_revolution = 1000;
        let s = Latched {
            angle_rad: Some(-TAU / 4.0),
            omega_rad_s: TAU,
        };
        let r = EncoderRole::reading(&c, &s);
        assert_eq!(r.position, (1i64 << 32) - 250);
        c.position_type = PositionType::I32;
        c.speed = true;
        let r = EncoderRole::reading(&c, &s);
        assert_eq!(r.position, -250);
        assert_eq!(r.speed, Some(1000));
        c.total_range = Some(4000);
        c.position_type = PositionType::U32;
        assert_eq!(EncoderRole::reading(&c, &s).position, 3750);
    }
}
