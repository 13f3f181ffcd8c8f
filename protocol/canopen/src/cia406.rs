//! CiA 406 encoder profile: the position value 0x6004 (u32, or i32 as configured) in TPDO1
//! (default mapping `0x60040020`), optional speed 0x6030, the units per revolution 0x6001 /
//! single-turn resolution 0x6501, and the node-side "when to transmit" rule (every n-th SYNC,
//! or the cyclic timer 0x6200 with time passed in).

use crate::pdo::{MappingEntry, PdoId, PdoMapping, TransmissionType, sign_extend, signed_raw};
use crate::sdo::{Access, ObjectDictionary, Value};
use crate::{Error, NodeId, Result};
use embedded_can::Frame;
use serde::Deserialize;
use std::time::Duration;

/// Measuring units per revolution (UNSIGNED32).
pub const UNITS_PER_REVOLUTION: u16 = 0x6001;
/// Total measuring range in measuring units (UNSIGNED32).
pub const TOTAL_MEASURING_RANGE: u16 = 0x6002;
/// Position value (UNSIGNED32 or INTEGER32).
pub const POSITION_VALUE: u16 = 0x6004;
/// Speed value, subindex 1 (INTEGER16).
pub const SPEED_VALUE: u16 = 0x6030;
/// Cyclic timer in ms (UNSIGNED16); 0 = off.
pub const CYCLIC_TIMER: u16 = 0x6200;
/// Single-turn resolution (UNSIGNED32).
pub const SINGLE_TURN_RESOLUTION: u16 = 0x6501;
/// The default TPDO1 mapping: position value, 32 bits.
pub const DEFAULT_TPDO1: u32 = 0x6004_0020;
/// The mapping entry of the speed value (0x6030:01, 16 bits).
pub const SPEED_ENTRY: u32 = 0x6030_0110;

/// How the position value is typed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PositionType {
    /// UNSIGNED32 (the default).
    #[default]
    U32,
    /// INTEGER32.
    I32,
}

fn default_units() -> u32 {
    1 << 17
}
fn default_tx() -> TransmissionType {
    TransmissionType::SyncCyclic(1)
}

/// An encoder's configuration, as in a config file.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EncoderConfig {
    /// Node-ID.
    pub node: NodeId,
    /// Position type (`u32` or `i32`).
    #[serde(default)]
    pub position_type: PositionType,
    /// Measuring units per revolution (0x6001, or 0x6501 on a single-turn encoder).
    #[serde(default = "default_units")]
    pub units_per_revolution: u32,
    /// Total measuring range (0x6002): the position counter's modulus; `None` = 2^32.
    #[serde(default)]
    pub total_range: Option<u64>,
    /// Whether the speed value 0x6030:01 follows the position in TPDO1.
    #[serde(default)]
    pub speed: bool,
    /// TPDO1 transmission type (default 1: every SYNC).
    #[serde(default = "default_tx")]
    pub transmission: TransmissionType,
    /// Cyclic timer in ms (0x6200), used by event-driven transmission types; 0 = off.
    #[serde(default)]
    pub cyclic_timer_ms: u16,
}

impl EncoderConfig {
    /// A configuration with the defaults: u32 position, 2^17 units/rev, no speed, every SYNC.
    pub fn new(node: NodeId) -> Self {
        Self {
            node,
            position_type: PositionType::U32,
            units_per_revolution: default_units(),
            total_range: None,
            speed: false,
            transmission: default_tx(),
            cyclic_timer_ms: 0,
        }
    }

    /// Checks the values; `Err` names the key.
    pub fn validate(&self) -> Result<()> {
        if self.units_per_revolution == 0 {
            return Err(Error::Config {
                key: "units_per_revolution".into(),
                value: "0".into(),
                allowed: "at least 1".into(),
            });
        }
        if let Some(r) = self.total_range
            && (r == 0 || r > 1 << 32)
        {
            return Err(Error::Config {
                key: "total_range".into(),
                value: r.to_string(),
                allowed: "1..=2^32".into(),
            });
        }
        Ok(())
    }

    /// The TPDO1 mapping this configuration implies.
    pub fn tpdo1_mapping(&self) -> Result<PdoMapping> {
        if self.speed {
            PdoMapping::from_raw(&[DEFAULT_TPDO1, SPEED_ENTRY])
        } else {
            PdoMapping::from_raw(&[DEFAULT_TPDO1])
        }
    }

    /// An object dictionary with the encoder's objects, for a virtual encoder's SDO server.
    pub fn object_dictionary(&self) -> ObjectDictionary {
        let mut od = ObjectDictionary::new();
        let pos = match self.position_type {
            PositionType::U32 => Value::U32(0),
            PositionType::I32 => Value::I32(0),
        };
        od.insert(
            UNITS_PER_REVOLUTION,
            0,
            Value::U32(self.units_per_revolution),
            Access::ReadWrite,
        )
        .insert(
            SINGLE_TURN_RESOLUTION,
            0,
            Value::U32(self.units_per_revolution),
            Access::ReadOnly,
        )
        .insert(
            TOTAL_MEASURING_RANGE,
            0,
            Value::U32(
                self.total_range
                    .map_or(u32::MAX, |r| u32::try_from(r).unwrap_or(u32::MAX)),
            ),
            Access::ReadWrite,
        )
        .insert(POSITION_VALUE, 0, pos, Access::ReadOnly)
        .insert(SPEED_VALUE, 1, Value::I16(0), Access::ReadOnly)
        .insert(
            CYCLIC_TIMER,
            0,
            Value::U16(self.cyclic_timer_ms),
            Access::ReadWrite,
        );
        od
    }
}

/// One encoder reading.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EncoderReading {
    /// Position in measuring units (sign-extended if the position is INTEGER32).
    pub position: i64,
    /// Speed value 0x6030:01, if mapped.
    pub speed: Option<i16>,
}

/// Encodes and decodes an encoder's TPDO1.
#[derive(Debug, Clone)]
pub struct Encoder {
    config: EncoderConfig,
    mapping: PdoMapping,
    cob_id: u16,
}

impl Encoder {
    /// An encoder codec; `Err` if the configuration is invalid.
    pub fn new(config: EncoderConfig) -> Result<Self> {
        config.validate()?;
        let mapping = config.tpdo1_mapping()?;
        let cob_id = PdoId::tpdo(1, config.node)?.cob_id();
        Ok(Self {
            config,
            mapping,
            cob_id,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &EncoderConfig {
        &self.config
    }

    /// The TPDO1 COB-ID.
    pub fn cob_id(&self) -> u16 {
        self.cob_id
    }

    /// Decodes TPDO1 of this encoder: `Ok(None)` for any other frame.
    pub fn decode<F: Frame>(&self, frame: &F) -> Result<Option<EncoderReading>> {
        if crate::standard_data_id(frame) != Some(self.cob_id) {
            return Ok(None);
        }
        let mut raw = [0u64; 2];
        self.mapping
            .unpack_into(self.cob_id, frame.data(), &mut raw)?;
        let position = match self.config.position_type {
            PositionType::U32 => raw[0] as i64,
            PositionType::I32 => sign_extend(raw[0], 32),
        };
        let speed = self.config.speed.then(|| sign_extend(raw[1], 16) as i16);
        Ok(Some(EncoderReading { position, speed }))
    }

    /// Encodes TPDO1; `Err` if the position does not fit the position type.
    pub fn encode<F: Frame>(&self, reading: &EncoderReading) -> Result<F> {
        let e = MappingEntry::from_raw(DEFAULT_TPDO1)?;
        let pos = match self.config.position_type {
            PositionType::U32 => u32::try_from(reading.position)
                .map(u64::from)
                .map_err(|_| Error::PdoValueOverflow {
                    index: e.index,
                    subindex: e.subindex,
                    value: reading.position.into(),
                    bits: 32,
                })?,
            PositionType::I32 => signed_raw(e, reading.position)?,
        };
        if self.config.speed {
            let s = signed_raw(
                MappingEntry::from_raw(SPEED_ENTRY)?,
                reading.speed.unwrap_or(0).into(),
            )?;
            self.mapping.pack_frame(self.cob_id, &[pos, s])
        } else {
            self.mapping.pack_frame(self.cob_id, &[pos])
        }
    }
}

/// The angle in rad, in [0, 2π), of a position on a counter with `units_per_revolution`.
pub fn position_to_angle(position: i64, units_per_revolution: u32) -> f64 {
    let upr = i64::from(units_per_revolution.max(1));
    let st = position.rem_euclid(upr);
    st as f64 / upr as f64 * core::f64::consts::TAU
}

/// Turns successive raw positions of a wrapping counter into a continuous angle, counting the
/// wraps. The counter's modulus is the total measuring range (the single-turn resolution for a
/// single-turn encoder, 2^32 by default). Correct as long as the encoder moves less than half
/// the range between two readings.
#[derive(Debug, Clone)]
pub struct PositionUnwrapper {
    range: u64,
    units_per_revolution: u32,
    last: Option<u64>,
    total: i128,
}

impl PositionUnwrapper {
    /// An unwrapper for a counter of modulus `range` with `units_per_revolution`.
    pub fn new(range: u64, units_per_revolution: u32) -> Result<Self> {
        if range < 2 {
            return Err(Error::Config {
                key: "total_range".into(),
                value: range.to_string(),
                allowed: "at least 2".into(),
            });
        }
        if units_per_revolution == 0 {
            return Err(Error::Config {
                key: "units_per_revolution".into(),
                value: "0".into(),
                allowed: "at least 1".into(),
            });
        }
        Ok(Self {
            range,
            units_per_revolution,
            last: None,
            total: 0,
        })
    }

    /// The unwrapper for an encoder configuration.
    pub fn for_config(config: &EncoderConfig) -> Result<Self> {
        Self::new(
            config.total_range.unwrap_or(1 << 32),
            config.units_per_revolution,
        )
    }

    /// Feeds a raw counter value (a u32 position, or an i32 position read as its bit pattern);
    /// returns the continuous angle in rad since the first reading's zero.
    pub fn update(&mut self, position: i64) -> Result<f64> {
        let raw = position.rem_euclid(1 << 32) as u64;
        if raw >= self.range {
            return Err(Error::PositionRange {
                raw,
                range: self.range,
            });
        }
        match self.last {
            None => self.total = i128::from(raw),
            Some(last) => {
                let r = i128::from(self.range);
                let mut d = (i128::from(raw) - i128::from(last)).rem_euclid(r);
                if d > r / 2 {
                    d -= r;
                }
                self.total += d;
            }
        }
        self.last = Some(raw);
        Ok(self.angle())
    }

    /// The continuous angle in rad.
    pub fn angle(&self) -> f64 {
        self.total as f64 / f64::from(self.units_per_revolution) * core::f64::consts::TAU
    }

    /// The continuous position in measuring units.
    pub fn units(&self) -> i128 {
        self.total
    }
}

/// Decides when a node sends a TPDO: on every n-th SYNC for synchronous types, on the cyclic
/// timer for event-driven types. Time is passed in.
#[derive(Debug, Clone)]
pub struct TpdoScheduler {
    transmission: TransmissionType,
    period: Duration,
    syncs: u8,
    event: bool,
    next_due: Option<Duration>,
}

impl TpdoScheduler {
    /// A scheduler for a transmission type and a cyclic timer (zero = off).
    pub fn new(transmission: TransmissionType, cyclic_timer: Duration) -> Self {
        Self {
            transmission,
            period: cyclic_timer,
            syncs: 0,
            event: false,
            next_due: None,
        }
    }

    /// The scheduler of an encoder configuration.
    pub fn for_config(config: &EncoderConfig) -> Self {
        Self::new(
            config.transmission,
            Duration::from_millis(config.cyclic_timer_ms.into()),
        )
    }

    /// Marks an application event (for type 0, synchronous acyclic: sent at the next SYNC).
    pub fn mark_event(&mut self) {
        self.event = true;
    }

    /// A SYNC arrived: whether to send now.
    pub fn on_sync(&mut self) -> bool {
        match self.transmission {
            TransmissionType::SyncCyclic(n) => {
                self.syncs = self.syncs.saturating_add(1);
                if self.syncs >= n.max(1) {
                    self.syncs = 0;
                    true
                } else {
                    false
                }
            }
            TransmissionType::SyncAcyclic => core::mem::take(&mut self.event),
            _ => false,
        }
    }

    /// Whether the cyclic timer fires at `now` (event-driven types 254/255 only); the next one
    /// is due a period later, or a period after `now` if the caller fell a period behind.
    pub fn poll_timer(&mut self, now: Duration) -> bool {
        if self.period.is_zero()
            || !matches!(
                self.transmission,
                TransmissionType::EventManufacturer | TransmissionType::EventProfile
            )
        {
            return false;
        }
        crate::periodic_due(&mut self.next_due, self.period, now)
    }
}
