//! An accelerometer node: one PDO carries the tangential and centripetal readings, each field
//! described by its byte offset, raw type (i16/i32/f32), byte order, scale to g and offset, so a
//! bench's ADC or CAN accelerometer module is described in a config file without new code:
//!
//! ```toml
//! node = 0x20
//! tpdo = 1
//! tangential = { byte_offset = 0, type = "i16", byte_order = "little", scale = 0.001 }
//! centripetal = { byte_offset = 2, type = "i16", scale = 0.001, offset = -0.02 }
//! ```
//!
//! A reading in g is `raw * scale + offset`.

use crate::pdo::PdoId;
use crate::{Error, NodeId, Result, build_frame};
use embedded_can::Frame;
use serde::Deserialize;

/// The raw type of a field.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FieldType {
    /// Signed 16-bit integer.
    I16,
    /// Signed 32-bit integer.
    I32,
    /// IEEE 754 single.
    F32,
}

impl FieldType {
    /// Size in bytes.
    pub fn size(self) -> usize {
        match self {
            Self::I16 => 2,
            Self::I32 | Self::F32 => 4,
        }
    }

    fn name(self) -> &'static str {
        match self {
            Self::I16 => "i16",
            Self::I32 => "i32",
            Self::F32 => "f32",
        }
    }
}

/// Byte order of a field.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ByteOrder {
    /// Little-endian (CANopen's order, the default).
    #[default]
    Little,
    /// Big-endian.
    Big,
}

/// Where and how one reading sits in the PDO.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FieldLayout {
    /// First data byte of the field.
    pub byte_offset: u8,
    /// Raw type.
    #[serde(rename = "type")]
    pub kind: FieldType,
    /// Byte order (default little).
    #[serde(default)]
    pub byte_order: ByteOrder,
    /// g per raw unit.
    pub scale: f64,
    /// g added after scaling (default 0).
    #[serde(default)]
    pub offset: f64,
}

impl FieldLayout {
    fn end(&self) -> usize {
        usize::from(self.byte_offset) + self.kind.size()
    }

    /// Data bytes a PDO needs to carry this field: its offset plus its size.
    pub fn byte_end(&self) -> usize {
        self.end()
    }

    /// The range of values the field can carry, `raw · scale + offset` over its raw type's
    /// range, lowest first (a negative scale swaps the ends).
    pub fn range(&self) -> (f64, f64) {
        let (lo, hi) = match self.kind {
            FieldType::I16 => (f64::from(i16::MIN), f64::from(i16::MAX)),
            FieldType::I32 => (f64::from(i32::MIN), f64::from(i32::MAX)),
            FieldType::F32 => (f64::from(-f32::MAX), f64::from(f32::MAX)),
        };
        let (a, b) = (lo * self.scale + self.offset, hi * self.scale + self.offset);
        (a.min(b), a.max(b))
    }

    /// The value (`raw * scale + offset`) of this field in the data bytes `data` of the PDO
    /// `id` (for errors); `Err` if `data` ends before the field, or the value is not finite.
    pub fn decode_value(&self, id: u16, data: &[u8]) -> Result<f64> {
        if data.len() < self.end() {
            return Err(Error::PdoTooShort {
                id,
                len: data.len(),
                needed: self.end(),
            });
        }
        self.decode("value", data)
    }

    /// Writes `value` into this field's bytes of `out`; `Err` if it does not fit the raw type
    /// or the field does not fit the 8 bytes.
    pub fn encode_value(&self, value: f64, out: &mut [u8; 8]) -> Result<()> {
        if self.end() > 8 {
            return Err(Error::Config {
                key: "byte_offset".into(),
                value: self.byte_offset.to_string(),
                allowed: format!("0..={}", 8 - self.kind.size()),
            });
        }
        self.encode("value", value, out)
    }

    fn validate(&self, name: &str) -> Result<()> {
        let bad = |key: &str, value: String, allowed: &str| Error::Config {
            key: format!("{name}.{key}"),
            value,
            allowed: allowed.into(),
        };
        if self.end() > 8 {
            return Err(bad(
                "byte_offset",
                self.byte_offset.to_string(),
                &format!(
                    "a {} field must end within the 8 data bytes: 0..={}",
                    self.kind.name(),
                    8 - self.kind.size()
                ),
            ));
        }
        if !self.scale.is_finite() || self.scale == 0.0 {
            return Err(bad(
                "scale",
                self.scale.to_string(),
                "a finite, non-zero number",
            ));
        }
        if !self.offset.is_finite() {
            return Err(bad("offset", self.offset.to_string(), "a finite number"));
        }
        Ok(())
    }

    fn decode(&self, field: &'static str, data: &[u8]) -> Result<f64> {
        let start = usize::from(self.byte_offset);
        let mut b = [0u8; 4];
        let n = self.kind.size();
        // the caller checked data.len() >= end
        b[..n].copy_from_slice(&data[start..start + n]);
        if self.byte_order == ByteOrder::Big {
            b[..n].reverse();
        }
        let raw = match self.kind {
            FieldType::I16 => f64::from(i16::from_le_bytes([b[0], b[1]])),
            FieldType::I32 => f64::from(i32::from_le_bytes(b)),
            FieldType::F32 => f64::from(f32::from_le_bytes(b)),
        };
        let g = raw * self.scale + self.offset;
        if g.is_finite() {
            Ok(g)
        } else {
            Err(Error::NonFinite { field, value: g })
        }
    }

    fn encode(&self, field: &'static str, g: f64, out: &mut [u8; 8]) -> Result<()> {
        let raw = (g - self.offset) / self.scale;
        let overflow = || Error::RawOverflow {
            field,
            value_g: g,
            raw,
            kind: self.kind.name(),
        };
        let mut b = match self.kind {
            FieldType::I16 => {
                let r = raw.round();
                if !(f64::from(i16::MIN)..=f64::from(i16::MAX)).contains(&r) {
                    return Err(overflow());
                }
                let [x, y] = (r as i16).to_le_bytes();
                [x, y, 0, 0]
            }
            FieldType::I32 => {
                let r = raw.round();
                if !(f64::from(i32::MIN)..=f64::from(i32::MAX)).contains(&r) {
                    return Err(overflow());
                }
                (r as i32).to_le_bytes()
            }
            FieldType::F32 => {
                let r = raw as f32;
                if !r.is_finite() {
                    return Err(overflow());
                }
                r.to_le_bytes()
            }
        };
        let n = self.kind.size();
        if self.byte_order == ByteOrder::Big {
            b[..n].reverse();
        }
        let start = usize::from(self.byte_offset);
        out[start..start + n].copy_from_slice(&b[..n]);
        Ok(())
    }
}

fn default_tpdo() -> u8 {
    1
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct AccelConfigRaw {
    node: NodeId,
    #[serde(default = "default_tpdo")]
    tpdo: u8,
    tangential: FieldLayout,
    centripetal: FieldLayout,
}

/// An accelerometer node's configuration: node, TPDO number (default 1) and the two fields.
/// Checked when built or deserialised: fields inside the 8 bytes, not overlapping, finite
/// non-zero scale.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(try_from = "AccelConfigRaw")]
pub struct AccelConfig {
    node: NodeId,
    pdo: PdoId,
    tangential: FieldLayout,
    centripetal: FieldLayout,
}

impl TryFrom<AccelConfigRaw> for AccelConfig {
    type Error = Error;
    fn try_from(r: AccelConfigRaw) -> Result<Self> {
        Self::new(r.node, r.tpdo, r.tangential, r.centripetal)
    }
}

/// One accelerometer reading in g.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AccelReading {
    /// Tangential acceleration, g.
    pub tangential: f64,
    /// Centripetal acceleration, g.
    pub centripetal: f64,
}

impl AccelConfig {
    /// A checked configuration.
    pub fn new(
        node: NodeId,
        tpdo: u8,
        tangential: FieldLayout,
        centripetal: FieldLayout,
    ) -> Result<Self> {
        let pdo = PdoId::tpdo(tpdo, node).map_err(|_| Error::Config {
            key: "tpdo".into(),
            value: tpdo.to_string(),
            allowed: "1..=4".into(),
        })?;
        tangential.validate("tangential")?;
        centripetal.validate("centripetal")?;
        let (a, b) = (tangential, centripetal);
        if usize::from(a.byte_offset) < b.end() && usize::from(b.byte_offset) < a.end() {
            return Err(Error::Config {
                key: "centripetal.byte_offset".into(),
                value: b.byte_offset.to_string(),
                allowed: format!(
                    "bytes not used by tangential ({}..{})",
                    a.byte_offset,
                    a.end()
                ),
            });
        }
        Ok(Self {
            node,
            pdo,
            tangential,
            centripetal,
        })
    }

    /// The node.
    pub fn node(&self) -> NodeId {
        self.node
    }

    /// The PDO's COB-ID.
    pub fn cob_id(&self) -> u16 {
        self.pdo.cob_id()
    }

    /// Data bytes the PDO needs.
    pub fn byte_len(&self) -> usize {
        self.tangential.end().max(self.centripetal.end())
    }

    /// Decodes the accelerometer PDO: `Ok(None)` for any other frame; `Err` if it is too short
    /// or a value is not finite.
    pub fn decode<F: Frame>(&self, frame: &F) -> Result<Option<AccelReading>> {
        if crate::standard_data_id(frame) != Some(self.cob_id()) {
            return Ok(None);
        }
        self.decode_data(frame.data()).map(Some)
    }

    /// Decodes the data bytes of the PDO.
    pub fn decode_data(&self, data: &[u8]) -> Result<AccelReading> {
        let needed = self.byte_len();
        if data.len() < needed {
            return Err(Error::PdoTooShort {
                id: self.cob_id(),
                len: data.len(),
                needed,
            });
        }
        Ok(AccelReading {
            tangential: self.tangential.decode("tangential", data)?,
            centripetal: self.centripetal.decode("centripetal", data)?,
        })
    }

    /// Encodes a reading (the virtual node's side); `Err` if a value does not fit its raw type.
    pub fn encode<F: Frame>(&self, reading: &AccelReading) -> Result<F> {
        let mut buf = [0u8; 8];
        self.tangential
            .encode("tangential", reading.tangential, &mut buf)?;
        self.centripetal
            .encode("centripetal", reading.centripetal, &mut buf)?;
        build_frame(self.cob_id(), &buf[..self.byte_len()])
    }
}
