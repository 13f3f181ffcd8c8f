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

// --- the PDO objects of a node (CiA 301 §7.5.2.35–38) -----------------------------------------

use crate::sdo::{AbortCode, Access, ObjectDictionary, Value};

/// RPDO communication parameters: 0x1400 + (n − 1).
pub const RPDO_COMM_BASE: u16 = 0x1400;
/// RPDO mapping parameters: 0x1600 + (n − 1).
pub const RPDO_MAP_BASE: u16 = 0x1600;
/// TPDO communication parameters: 0x1800 + (n − 1).
pub const TPDO_COMM_BASE: u16 = 0x1800;
/// TPDO mapping parameters: 0x1A00 + (n − 1).
pub const TPDO_MAP_BASE: u16 = 0x1A00;
/// COB-ID bit 31: the PDO does not exist (is not valid).
pub const COB_ID_INVALID: u32 = 1 << 31;
/// COB-ID bit 30: no RTR allowed on this PDO.
pub const COB_ID_NO_RTR: u32 = 1 << 30;
/// COB-ID bit 29: 29-bit CAN-ID (not supported: writing it is refused).
pub const COB_ID_EXTENDED: u32 = 1 << 29;
/// Entries a mapping object holds (sub-indices 1..=8).
pub const MAX_MAPPED: u8 = 8;

/// One PDO's communication and mapping parameters as the node holds them.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PdoParams {
    /// Sub-index 1: COB-ID with its flag bits (31 not valid, 30 no RTR).
    pub cob_id: u32,
    /// Sub-index 2: transmission type.
    pub transmission: u8,
    /// Sub-index 3 (TPDO only): inhibit time, multiples of 100 µs.
    pub inhibit_100us: u16,
    /// Sub-index 5: event timer, ms (TPDO: the cyclic timer of types 254/255; RPDO: the
    /// deadline within which the next RPDO must arrive, 0 = not monitored).
    pub event_timer_ms: u16,
    /// Sub-index 6 (TPDO only): SYNC start value.
    pub sync_start: u8,
    /// The mapping entries in force (sub-index 0 is their number).
    pub mapping: Vec<u32>,
}

impl PdoParams {
    /// A PDO that exists with `cob_id`, transmission type and mapping (no RTR on a TPDO).
    pub fn valid(cob_id: u16, transmission: u8, mapping: &[u32]) -> Self {
        Self {
            cob_id: u32::from(cob_id) | COB_ID_NO_RTR,
            transmission,
            inhibit_100us: 0,
            event_timer_ms: 0,
            sync_start: 0,
            mapping: mapping.to_vec(),
        }
    }

    /// A PDO that does not exist (bit 31 set) on `cob_id`, with no mapping.
    pub fn invalid(cob_id: u16) -> Self {
        Self {
            cob_id: u32::from(cob_id) | COB_ID_INVALID | COB_ID_NO_RTR,
            transmission: 255,
            inhibit_100us: 0,
            event_timer_ms: 0,
            sync_start: 0,
            mapping: Vec::new(),
        }
    }

    /// Whether the PDO exists (COB-ID bit 31 clear).
    pub fn is_valid(&self) -> bool {
        self.cob_id & COB_ID_INVALID == 0
    }

    /// The 11-bit CAN-ID.
    pub fn can_id(&self) -> u16 {
        (self.cob_id & 0x7FF) as u16
    }

    /// The mapping in force; `Err` if it is not a valid mapping (it cannot be: writes are
    /// checked).
    pub fn pdo_mapping(&self) -> Result<PdoMapping> {
        PdoMapping::from_raw(&self.mapping)
    }

    /// Whether the transmission type is synchronous (0..=240): an RPDO of such a type is applied
    /// at the next SYNC, a TPDO is sent on SYNC.
    pub fn is_synchronous(&self) -> bool {
        self.transmission <= 240
    }
}

/// An object a PDO may map: its index, sub-index, length in bits, and the directions allowed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Mappable {
    /// Object index.
    pub index: u16,
    /// Object sub-index.
    pub subindex: u8,
    /// Its length in bits (a mapping entry must have exactly this length).
    pub bits: u8,
    /// Whether a TPDO may map it (the node sends it).
    pub tpdo: bool,
    /// Whether an RPDO may map it (the node receives it).
    pub rpdo: bool,
}

/// The four RPDOs and four TPDOs of a node: their objects in the object dictionary, and the
/// checks of CiA 301's dynamic mapping procedure on SDO writes.
///
/// Writes are refused with the abort a master expects:
/// - a mapping entry or sub-index 0 while the PDO exists (COB-ID bit 31 clear): 0x06010000;
/// - a mapping entry while sub-index 0 is not 0: 0x06010000;
/// - a mapping entry of an object the node does not have: 0x06020000; of an object that cannot
///   be mapped in that direction, or with another length than the object's: 0x06040041;
/// - sub-index 0 above 8, or a count whose entries add up to more than 64 bits: 0x06040042; a
///   count that takes in an empty (0) or invalid entry: 0x06040041;
/// - a COB-ID whose CAN-ID changes while the PDO exists, with bit 29 (29-bit ID) set, or a
///   CAN-ID CANopen reserves: 0x06090030;
/// - a reserved transmission type (241..=251), or 252/253 on an RPDO: 0x06090030.
///
/// The inhibit time and the SYNC start value are stored as written; the node does not use them.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PdoSet {
    rpdo: [PdoParams; 4],
    tpdo: [PdoParams; 4],
    mappable: Vec<Mappable>,
}

fn comm_index(kind: PdoKind, n: usize) -> u16 {
    match kind {
        PdoKind::Rpdo => RPDO_COMM_BASE + n as u16,
        PdoKind::Tpdo => TPDO_COMM_BASE + n as u16,
    }
}

fn map_index(kind: PdoKind, n: usize) -> u16 {
    match kind {
        PdoKind::Rpdo => RPDO_MAP_BASE + n as u16,
        PdoKind::Tpdo => TPDO_MAP_BASE + n as u16,
    }
}

/// CAN-IDs CANopen restricts (CiA 301 table 43: NMT, the node-IDs' low range, TIME's
/// neighbourhood, SDO, LSS/NMT redundancy, heartbeat): a PDO may not use them.
pub fn is_restricted_can_id(id: u16) -> bool {
    matches!(
        id,
        0x000..=0x07F | 0x101..=0x180 | 0x581..=0x5FF | 0x601..=0x67F | 0x6E0..=0x6FF | 0x701..=0x7FF
    )
}

impl PdoSet {
    /// The predefined connection set of `node`: every PDO on its default COB-ID, not valid,
    /// nothing mapped; `mappable` lists what the node lets a PDO carry.
    pub fn new(node: NodeId, mappable: Vec<Mappable>) -> Self {
        let default = |kind, n: u8| {
            // 1..=4 is a valid PDO number
            let id = PdoId::new(kind, n, node).map_or(0, |p| p.cob_id());
            PdoParams::invalid(id)
        };
        Self {
            rpdo: [1, 2, 3, 4].map(|n| default(PdoKind::Rpdo, n)),
            tpdo: [1, 2, 3, 4].map(|n| default(PdoKind::Tpdo, n)),
            mappable,
        }
    }

    /// Replaces PDO `number` (1..=4) of `kind`; `Err` for another number or a mapping that is
    /// not valid.
    pub fn set(&mut self, kind: PdoKind, number: u8, params: PdoParams) -> Result<()> {
        if !(1..=4).contains(&number) {
            return Err(Error::PdoNumber(number));
        }
        if params.mapping.len() > usize::from(MAX_MAPPED) {
            return Err(Error::MappingTooLong {
                bits: params.mapping.len() as u32 * 8,
            });
        }
        params.pdo_mapping()?;
        let slot = match kind {
            PdoKind::Rpdo => &mut self.rpdo,
            PdoKind::Tpdo => &mut self.tpdo,
        };
        slot[usize::from(number - 1)] = params;
        Ok(())
    }

    /// PDO `number` (1..=4) of `kind`.
    pub fn get(&self, kind: PdoKind, number: u8) -> Option<&PdoParams> {
        let slot = match kind {
            PdoKind::Rpdo => &self.rpdo,
            PdoKind::Tpdo => &self.tpdo,
        };
        slot.get(usize::from(number).checked_sub(1)?)
    }

    /// The RPDOs, 1 to 4.
    pub fn rpdos(&self) -> &[PdoParams; 4] {
        &self.rpdo
    }

    /// The TPDOs, 1 to 4.
    pub fn tpdos(&self) -> &[PdoParams; 4] {
        &self.tpdo
    }

    /// The objects a PDO may map.
    pub fn mappable(&self) -> &[Mappable] {
        &self.mappable
    }

    /// Adds the 16 PDO objects to `od` with the current parameters.
    pub fn insert_into(&self, od: &mut ObjectDictionary) {
        for (kind, set) in [(PdoKind::Rpdo, &self.rpdo), (PdoKind::Tpdo, &self.tpdo)] {
            for (n, p) in set.iter().enumerate() {
                let c = comm_index(kind, n);
                let tpdo = kind == PdoKind::Tpdo;
                od.insert(c, 0, Value::U8(if tpdo { 6 } else { 5 }), Access::Const)
                    .insert(c, 1, Value::U32(p.cob_id), Access::ReadWrite)
                    .insert(c, 2, Value::U8(p.transmission), Access::ReadWrite);
                if tpdo {
                    od.insert(c, 3, Value::U16(p.inhibit_100us), Access::ReadWrite);
                }
                od.insert(c, 5, Value::U16(p.event_timer_ms), Access::ReadWrite);
                if tpdo {
                    od.insert(c, 6, Value::U8(p.sync_start), Access::ReadWrite);
                }
                let m = map_index(kind, n);
                od.insert(m, 0, Value::U8(p.mapping.len() as u8), Access::ReadWrite);
                for s in 1..=MAX_MAPPED {
                    let raw = p.mapping.get(usize::from(s - 1)).copied().unwrap_or(0);
                    od.insert(m, s, Value::U32(raw), Access::ReadWrite);
                }
            }
        }
    }

    /// Which PDO an index belongs to: (kind, 0-based number, is the mapping object).
    fn locate(index: u16) -> Option<(PdoKind, usize, bool)> {
        let (kind, mapping, base) = match index {
            0x1400..=0x1403 => (PdoKind::Rpdo, false, RPDO_COMM_BASE),
            0x1600..=0x1603 => (PdoKind::Rpdo, true, RPDO_MAP_BASE),
            0x1800..=0x1803 => (PdoKind::Tpdo, false, TPDO_COMM_BASE),
            0x1A00..=0x1A03 => (PdoKind::Tpdo, true, TPDO_MAP_BASE),
            _ => return None,
        };
        Some((kind, usize::from(index - base), mapping))
    }

    /// Whether `index` is one of the 16 PDO objects.
    pub fn covers(index: u16) -> bool {
        Self::locate(index).is_some()
    }

    fn params(&self, kind: PdoKind, n: usize) -> &PdoParams {
        match kind {
            PdoKind::Rpdo => &self.rpdo[n],
            PdoKind::Tpdo => &self.tpdo[n],
        }
    }

    fn check_entry(&self, od: &ObjectDictionary, kind: PdoKind, raw: u32) -> Result<(), AbortCode> {
        if raw == 0 {
            return Ok(());
        }
        let (index, subindex, bits) = ((raw >> 16) as u16, (raw >> 8) as u8, raw as u8);
        let known = self.mappable.iter().find(|m| {
            m.index == index
                && m.subindex == subindex
                && match kind {
                    PdoKind::Tpdo => m.tpdo,
                    PdoKind::Rpdo => m.rpdo,
                }
        });
        match known {
            Some(m) if m.bits == bits => Ok(()),
            Some(_) => Err(AbortCode::CannotMap),
            None if od.get(index, subindex).is_none() => Err(AbortCode::ObjectDoesNotExist),
            None => Err(AbortCode::CannotMap),
        }
    }

    /// Checks an SDO write of `value` to `index:subindex` against the mapping procedure, before
    /// the dictionary stores it; `Ok` for objects that are not PDO objects. `od` is the node's
    /// dictionary as it is (the mapping entries already written are read from it).
    pub fn check_write(
        &self,
        od: &ObjectDictionary,
        index: u16,
        subindex: u8,
        value: &Value,
    ) -> Result<(), AbortCode> {
        let Some((kind, n, is_map)) = Self::locate(index) else {
            return Ok(());
        };
        let p = self.params(kind, n);
        // Every PDO object is an integer; another type is the dictionary's to refuse.
        let Some(v) = value.as_i64() else {
            return Ok(());
        };
        if is_map {
            if p.is_valid() {
                return Err(AbortCode::UnsupportedAccess);
            }
            if subindex == 0 {
                let count = u8::try_from(v).unwrap_or(u8::MAX);
                if count > MAX_MAPPED {
                    return Err(AbortCode::PdoLengthExceeded);
                }
                let mut bits = 0u32;
                for s in 1..=count {
                    let Some(Value::U32(raw)) = od.get(index, s) else {
                        return Err(AbortCode::CannotMap);
                    };
                    if raw == 0 {
                        return Err(AbortCode::CannotMap);
                    }
                    self.check_entry(od, kind, raw)?;
                    bits += raw & 0xFF;
                }
                if bits > 64 {
                    return Err(AbortCode::PdoLengthExceeded);
                }
                return Ok(());
            }
            if od.get(index, 0) != Some(Value::U8(0)) {
                return Err(AbortCode::UnsupportedAccess);
            }
            return self.check_entry(od, kind, v as u32);
        }
        match subindex {
            1 => {
                let new = v as u32;
                if new & COB_ID_EXTENDED != 0 {
                    return Err(AbortCode::ValueRangeExceeded);
                }
                let id = (new & 0x7FF) as u16;
                if new & 0x1FFF_F800 != 0 {
                    return Err(AbortCode::ValueRangeExceeded);
                }
                let both_valid = p.is_valid() && new & COB_ID_INVALID == 0;
                if both_valid && id != p.can_id() {
                    return Err(AbortCode::ValueRangeExceeded);
                }
                if new & COB_ID_INVALID == 0 && is_restricted_can_id(id) {
                    return Err(AbortCode::ValueRangeExceeded);
                }
                Ok(())
            }
            2 => {
                let t = v as u8;
                let reserved =
                    (241..=251).contains(&t) || (kind == PdoKind::Rpdo && (t == 252 || t == 253));
                if reserved {
                    Err(AbortCode::ValueRangeExceeded)
                } else {
                    Ok(())
                }
            }
            _ => Ok(()),
        }
    }

    /// After a write to `index` succeeded: reads the PDO's parameters back from `od`. Returns
    /// the PDO that changed, if `index` is a PDO object.
    pub fn written(&mut self, od: &ObjectDictionary, index: u16) -> Option<(PdoKind, u8)> {
        let (kind, n, _) = Self::locate(index)?;
        let c = comm_index(kind, n);
        let m = map_index(kind, n);
        let u32_of = |i, s| match od.get(i, s) {
            Some(Value::U32(v)) => Some(v),
            _ => None,
        };
        let u16_of = |i, s| match od.get(i, s) {
            Some(Value::U16(v)) => Some(v),
            _ => None,
        };
        let u8_of = |i, s| match od.get(i, s) {
            Some(Value::U8(v)) => Some(v),
            _ => None,
        };
        let count = u8_of(m, 0).unwrap_or(0).min(MAX_MAPPED);
        let mapping = (1..=count).filter_map(|s| u32_of(m, s)).collect();
        let p = match kind {
            PdoKind::Rpdo => &mut self.rpdo[n],
            PdoKind::Tpdo => &mut self.tpdo[n],
        };
        p.cob_id = u32_of(c, 1).unwrap_or(p.cob_id);
        p.transmission = u8_of(c, 2).unwrap_or(p.transmission);
        p.inhibit_100us = u16_of(c, 3).unwrap_or(p.inhibit_100us);
        p.event_timer_ms = u16_of(c, 5).unwrap_or(p.event_timer_ms);
        p.sync_start = u8_of(c, 6).unwrap_or(p.sync_start);
        p.mapping = mapping;
        Some((kind, n as u8 + 1))
    }
}
