//! Shared helpers of the fuzz targets: a minimal `embedded_can::Frame` built from fuzz bytes,
//! so every identifier kind (standard, extended, remote) and every length reaches the decoders.

use embedded_can::{ExtendedId, Frame, Id, StandardId};

/// An in-memory CAN frame.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FuzzFrame {
    id: Id,
    remote: bool,
    data: [u8; 8],
    len: usize,
}

impl Frame for FuzzFrame {
    fn new(id: impl Into<Id>, data: &[u8]) -> Option<Self> {
        if data.len() > 8 {
            return None;
        }
        let mut d = [0; 8];
        d[..data.len()].copy_from_slice(data);
        Some(Self {
            id: id.into(),
            remote: false,
            data: d,
            len: data.len(),
        })
    }
    fn new_remote(id: impl Into<Id>, dlc: usize) -> Option<Self> {
        if dlc > 8 {
            return None;
        }
        Some(Self {
            id: id.into(),
            remote: true,
            data: [0; 8],
            len: dlc,
        })
    }
    fn is_extended(&self) -> bool {
        matches!(self.id, Id::Extended(_))
    }
    fn is_remote_frame(&self) -> bool {
        self.remote
    }
    fn id(&self) -> Id {
        self.id
    }
    fn dlc(&self) -> usize {
        self.len
    }
    fn data(&self) -> &[u8] {
        if self.remote {
            &[]
        } else {
            &self.data[..self.len]
        }
    }
}

/// Splits fuzz input into frames: per frame a flags byte (bit 7 extended, bit 6 remote, bits
/// 0–3 length), two id bytes (11 bits, or the low 16 of 29 with the flags' bits 4–5 on top),
/// then the data bytes. `base_id` is added to the 11-bit id (modulo 0x800) so that a target
/// sees its own COB-IDs often.
pub fn frames(mut data: &[u8], base_id: u16) -> Vec<FuzzFrame> {
    let mut out = Vec::new();
    while data.len() >= 3 {
        let flags = data[0];
        let raw = u16::from_le_bytes([data[1], data[2]]);
        data = &data[3..];
        let len = usize::from(flags & 0x0F).min(8).min(data.len());
        let id: Id = if flags & 0x80 != 0 {
            let r = u32::from(raw) | (u32::from(flags & 0x30) << 12);
            match ExtendedId::new(r) {
                Some(e) => e.into(),
                None => continue,
            }
        } else {
            match StandardId::new(base_id.wrapping_add(raw & 0xFF) & 0x7FF) {
                Some(s) => s.into(),
                None => continue,
            }
        };
        let f = if flags & 0x40 != 0 {
            FuzzFrame::new_remote(id, len)
        } else {
            FuzzFrame::new(id, &data[..len])
        };
        data = &data[len..];
        out.extend(f);
    }
    out
}
