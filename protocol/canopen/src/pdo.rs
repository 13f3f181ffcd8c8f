//! PDOs: the standard COB-IDs of TPDO/RPDO 1–4, a configurable bit-level mapping (CiA 301 mapping
//! entries such as `0x60040020`), packing values into a frame and unpacking a frame into
//! `(index, subindex, raw value)`, and transmission types.
//!
//! Values are mapped little-endian, bit by bit, in the order of the entries (CiA 301 §7.4.7.1).
//! A received PDO shorter than its mapping is an error; a longer one is accepted and its extra
//! bytes ignored (CiA 301 allows the receiver to process it).

use crate::{Error, NodeId, Result, build_frame, cob_id};
use embedded_can::Frame;
use serde::Deserialize;

/// Which direction a PDO goes, seen from the node.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PdoKind {
    /// Transmit PDO: the node sends it.
    Tpdo,
    /// Receive PDO: the node receives it.
    Rpdo,
}

/// A PDO of the predefined connection set: kind, number 1..=4 and node.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct PdoId {
    kind: PdoKind,
    number: u8,
    node: NodeId,
}

impl PdoId {
    /// A PDO; `Err` unless `number` is 1..=4.
    pub fn new(kind: PdoKind, number: u8, node: NodeId) -> Result<Self> {
        if (1..=4).contains(&number) {
            Ok(Self { kind, number, node })
        } else {
            Err(Error::PdoNumber(number))
        }
    }

    /// TPDO `number` of `node`.
    pub fn tpdo(number: u8, node: NodeId) -> Result<Self> {
        Self::new(PdoKind::Tpdo, number, node)
    }

    /// RPDO `number` of `node`.
    pub fn rpdo(number: u8, node: NodeId) -> Result<Self> {
        Self::new(PdoKind::Rpdo, number, node)
    }

    /// The kind.
    pub fn kind(self) -> PdoKind {
        self.kind
    }

    /// The number, 1..=4.
    pub fn number(self) -> u8 {
        self.number
    }

    /// The node.
    pub fn node(self) -> NodeId {
        self.node
    }

    /// The default COB-ID: TPDOn = 0x080 + n·0x100 + node, RPDOn = 0x100 + n·0x100 + node.
    pub fn cob_id(self) -> u16 {
        let n = u16::from(self.number);
        let base = match self.kind {
            PdoKind::Tpdo => 0x080 + 0x100 * n,
            PdoKind::Rpdo => 0x100 + 0x100 * n,
        };
        base + u16::from(self.node.get())
    }

    /// The PDO of a default COB-ID, `None` if it is none (0x181..=0x57f minus the gaps).
    pub fn from_cob_id(id: u16) -> Option<Self> {
        let node = NodeId::new((id & 0x7F) as u8).ok()?;
        let (kind, number) = match id & 0x780 {
            0x180 => (PdoKind::Tpdo, 1),
            0x200 => (PdoKind::Rpdo, 1),
            0x280 => (PdoKind::Tpdo, 2),
            0x300 => (PdoKind::Rpdo, 2),
            0x380 => (PdoKind::Tpdo, 3),
            0x400 => (PdoKind::Rpdo, 3),
            0x480 => (PdoKind::Tpdo, 4),
            0x500 => (PdoKind::Rpdo, 4),
            _ => return None,
        };
        Some(Self { kind, number, node })
    }
}

/// One mapping entry: the object mapped and its length in bits.
///
/// In a config file it is either the CiA 301 32-bit form (`0x60040020` = index 0x6004,
/// subindex 0x00, 32 bits) or a table `{ index = 0x6004, subindex = 0, bits = 32 }`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct MappingEntry {
    /// Object index.
    pub index: u16,
    /// Object subindex.
    pub subindex: u8,
    /// Length in bits, 1..=64.
    pub bits: u8,
}

impl MappingEntry {
    /// An entry; `Err` unless `bits` is 1..=64.
    pub fn new(index: u16, subindex: u8, bits: u8) -> Result<Self> {
        if (1..=64).contains(&bits) {
            Ok(Self {
                index,
                subindex,
                bits,
            })
        } else {
            Err(Error::MappingBits {
                index,
                subindex,
                bits,
            })
        }
    }

    /// The entry of a CiA 301 mapping value `index << 16 | subindex << 8 | bits`.
    pub fn from_raw(raw: u32) -> Result<Self> {
        Self::new((raw >> 16) as u16, (raw >> 8) as u8, raw as u8)
    }

    /// The CiA 301 mapping value.
    pub fn to_raw(self) -> u32 {
        u32::from(self.index) << 16 | u32::from(self.subindex) << 8 | u32::from(self.bits)
    }

    /// The largest raw value the entry holds.
    pub fn max_raw(self) -> u64 {
        if self.bits == 64 {
            u64::MAX
        } else {
            (1u64 << self.bits) - 1
        }
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct EntryTable {
    index: u16,
    #[serde(default)]
    subindex: u8,
    bits: u8,
}

impl<'de> Deserialize<'de> for MappingEntry {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> serde::de::Visitor<'de> for V {
            type Value = MappingEntry;
            fn expecting(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
                f.write_str("a PDO mapping entry: a u32 such as 0x60040020, or a table { index, subindex, bits }")
            }
            fn visit_u64<E: serde::de::Error>(self, v: u64) -> Result<MappingEntry, E> {
                let raw = u32::try_from(v).map_err(|_| {
                    E::custom(format!("mapping entry {v:#x} is wider than 32 bits"))
                })?;
                MappingEntry::from_raw(raw).map_err(E::custom)
            }
            fn visit_i64<E: serde::de::Error>(self, v: i64) -> Result<MappingEntry, E> {
                let v = u64::try_from(v)
                    .map_err(|_| E::custom(format!("mapping entry {v} is negative")))?;
                self.visit_u64(v)
            }
            fn visit_map<A: serde::de::MapAccess<'de>>(
                self,
                map: A,
            ) -> Result<MappingEntry, A::Error> {
                let t = EntryTable::deserialize(serde::de::value::MapAccessDeserializer::new(map))?;
                MappingEntry::new(t.index, t.subindex, t.bits).map_err(serde::de::Error::custom)
            }
        }
        d.deserialize_any(V)
    }
}

/// A raw value unpacked from a PDO.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct MappedValue {
    /// Object index.
    pub index: u16,
    /// Object subindex.
    pub subindex: u8,
    /// The bits, zero-extended; see [`sign_extend`] for signed objects.
    pub raw: u64,
}

/// A PDO mapping: an ordered list of entries of at most 64 bits in total.
#[derive(Debug, Clone, PartialEq, Eq, Deserialize)]
#[serde(try_from = "Vec<MappingEntry>")]
pub struct PdoMapping {
    entries: Vec<MappingEntry>,
    offsets: Vec<u8>,
    bits: u32,
}

impl TryFrom<Vec<MappingEntry>> for PdoMapping {
    type Error = Error;
    fn try_from(entries: Vec<MappingEntry>) -> Result<Self> {
        Self::new(entries)
    }
}

impl PdoMapping {
    /// A mapping; `Err` if the entries add up to more than 64 bits.
    pub fn new(entries: Vec<MappingEntry>) -> Result<Self> {
        let mut offsets = Vec::with_capacity(entries.len());
        let mut bits = 0u32;
        for e in &entries {
            if bits <= 64 {
                offsets.push(bits as u8);
            }
            bits += u32::from(e.bits);
        }
        if bits > 64 {
            return Err(Error::MappingTooLong { bits });
        }
        Ok(Self {
            entries,
            offsets,
            bits,
        })
    }

    /// A mapping from CiA 301 mapping values such as `0x60040020`.
    pub fn from_raw(raw: &[u32]) -> Result<Self> {
        Self::new(
            raw.iter()
                .map(|r| MappingEntry::from_raw(*r))
                .collect::<Result<_>>()?,
        )
    }

    /// The entries.
    pub fn entries(&self) -> &[MappingEntry] {
        &self.entries
    }

    /// Total mapped bits.
    pub fn bits(&self) -> u32 {
        self.bits
    }

    /// Data bytes the PDO needs: the mapped bits rounded up.
    pub fn byte_len(&self) -> usize {
        self.bits.div_ceil(8) as usize
    }

    /// Where `index:subindex` is in the mapping, if it is.
    pub fn position(&self, index: u16, subindex: u8) -> Option<usize> {
        self.entries
            .iter()
            .position(|e| e.index == index && e.subindex == subindex)
    }

    /// Packs raw values, one per entry in order, into data bytes (`byte_len` of them are
    /// meaningful). `Err` if the count differs or a value does not fit its entry.
    pub fn pack(&self, values: &[u64]) -> Result<([u8; 8], usize)> {
        if values.len() != self.entries.len() {
            return Err(Error::PdoValueCount {
                expected: self.entries.len(),
                found: values.len(),
            });
        }
        let mut word = 0u64;
        for ((e, off), v) in self.entries.iter().zip(&self.offsets).zip(values) {
            if *v > e.max_raw() {
                return Err(Error::PdoValueOverflow {
                    index: e.index,
                    subindex: e.subindex,
                    value: i128::from(*v),
                    bits: e.bits,
                });
            }
            // off < 64 since every entry has at least one bit and the total is at most 64
            word |= v << off;
        }
        Ok((word.to_le_bytes(), self.byte_len()))
    }

    /// Packs the values into a frame with COB-ID `id`.
    pub fn pack_frame<F: Frame>(&self, id: u16, values: &[u64]) -> Result<F> {
        let (buf, len) = self.pack(values)?;
        build_frame(id, &buf[..len])
    }

    /// Unpacks data bytes into `out`, one raw value per entry; `out` must have room for every
    /// entry. `id` is only used in the error. No allocation.
    pub fn unpack_into(&self, id: u16, data: &[u8], out: &mut [u64]) -> Result<()> {
        let needed = self.byte_len();
        if data.len() < needed {
            return Err(Error::PdoTooShort {
                id,
                len: data.len(),
                needed,
            });
        }
        if out.len() < self.entries.len() {
            return Err(Error::PdoValueCount {
                expected: self.entries.len(),
                found: out.len(),
            });
        }
        let mut buf = [0u8; 8];
        let n = data.len().min(8);
        buf[..n].copy_from_slice(&data[..n]);
        let word = u64::from_le_bytes(buf);
        for ((e, off), o) in self.entries.iter().zip(&self.offsets).zip(out.iter_mut()) {
            *o = (word >> off) & e.max_raw();
        }
        Ok(())
    }

    /// Unpacks a frame into `(index, subindex, raw)` values in mapping order.
    pub fn unpack<F: Frame>(&self, frame: &F) -> Result<Vec<MappedValue>> {
        let id = cob_id(frame, "PDO")?;
        let mut raw = [0u64; 64];
        self.unpack_into(id, frame.data(), &mut raw)?;
        Ok(self
            .entries
            .iter()
            .zip(raw)
            .map(|(e, raw)| MappedValue {
                index: e.index,
                subindex: e.subindex,
                raw,
            })
            .collect())
    }
}

/// Sign-extends the low `bits` of `raw` (two's complement), for signed objects.
pub fn sign_extend(raw: u64, bits: u8) -> i64 {
    if bits == 0 || bits >= 64 {
        return raw as i64;
    }
    let shift = 64 - u32::from(bits);
    ((raw << shift) as i64) >> shift
}

/// The raw bits of a signed value for an entry; `Err` if it does not fit.
pub fn signed_raw(e: MappingEntry, value: i64) -> Result<u64> {
    let bits = u32::from(e.bits);
    let fits = bits >= 64 || {
        let min = -(1i64 << (bits - 1));
        let max = (1i64 << (bits - 1)) - 1;
        (min..=max).contains(&value)
    };
    if !fits {
        return Err(Error::PdoValueOverflow {
            index: e.index,
            subindex: e.subindex,
            value: i128::from(value),
            bits: e.bits,
        });
    }
    Ok(value as u64 & e.max_raw())
}

/// PDO transmission type (sub-index 2 of the PDO communication parameter).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Deserialize)]
#[serde(try_from = "u8")]
pub enum TransmissionType {
    /// 0: synchronous, acyclic: sent on the SYNC after an event.
    SyncAcyclic,
    /// 1..=240: sent on every n-th SYNC.
    SyncCyclic(u8),
    /// 252: sampled at SYNC, sent on request (RTR) only.
    RtrSync,
    /// 253: sent on request (RTR) only.
    RtrEvent,
    /// 254: event-driven, manufacturer-specific event (e.g. the cyclic timer).
    EventManufacturer,
    /// 255: event-driven, device-profile event (e.g. the cyclic timer).
    EventProfile,
}

impl TryFrom<u8> for TransmissionType {
    type Error = Error;
    fn try_from(v: u8) -> Result<Self> {
        Ok(match v {
            0 => Self::SyncAcyclic,
            1..=240 => Self::SyncCyclic(v),
            252 => Self::RtrSync,
            253 => Self::RtrEvent,
            254 => Self::EventManufacturer,
            255 => Self::EventProfile,
            other => return Err(Error::TransmissionType(other)),
        })
    }
}

impl TransmissionType {
    /// The transmission type byte.
    pub fn code(self) -> u8 {
        match self {
            Self::SyncAcyclic => 0,
            Self::SyncCyclic(n) => n,
            Self::RtrSync => 252,
            Self::RtrEvent => 253,
            Self::EventManufacturer => 254,
            Self::EventProfile => 255,
        }
    }
}
