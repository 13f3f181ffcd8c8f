//! Typed object-dictionary values and their little-endian encoding.

use super::ExpeditedData;

/// The longest value the server accepts in a segmented download (bytes); a longer one is
/// refused with abort 0x05040005 (out of memory).
pub const MAX_TRANSFER_LEN: usize = 4096;

/// A typed object-dictionary value.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub enum Value {
    /// BOOLEAN / UNSIGNED8.
    U8(u8),
    /// UNSIGNED16.
    U16(u16),
    /// UNSIGNED32.
    U32(u32),
    /// INTEGER8.
    I8(i8),
    /// INTEGER16.
    I16(i16),
    /// INTEGER32.
    I32(i32),
    /// VISIBLE_STRING: characters 0x20..=0x7E (a write may end in NUL padding, which is
    /// dropped); any length up to [`MAX_TRANSFER_LEN`], a write replaces the length too.
    VisibleString(String),
    /// OCTET_STRING: bytes of a fixed length; a write must have the same length.
    OctetString(Vec<u8>),
    /// DOMAIN: bytes of any length up to [`MAX_TRANSFER_LEN`].
    Domain(Vec<u8>),
}

/// Whether `b` is a VISIBLE_STRING: visible ISO 646 characters, then optional NUL padding.
fn visible_string(b: &[u8]) -> Option<String> {
    let end = b.iter().position(|&c| c == 0).unwrap_or(b.len());
    let (text, pad) = b.split_at(end);
    if text.iter().all(|c| (0x20..=0x7E).contains(c)) && pad.iter().all(|&c| c == 0) {
        // visible ASCII is UTF-8
        String::from_utf8(text.to_vec()).ok()
    } else {
        None
    }
}

impl Value {
    /// The type's name.
    pub fn type_name(&self) -> &'static str {
        match self {
            Self::U8(_) => "UNSIGNED8",
            Self::U16(_) => "UNSIGNED16",
            Self::U32(_) => "UNSIGNED32",
            Self::I8(_) => "INTEGER8",
            Self::I16(_) => "INTEGER16",
            Self::I32(_) => "INTEGER32",
            Self::VisibleString(_) => "VISIBLE_STRING",
            Self::OctetString(_) => "OCTET_STRING",
            Self::Domain(_) => "DOMAIN",
        }
    }

    /// Size in bytes.
    pub fn len(&self) -> usize {
        match self {
            Self::U8(_) | Self::I8(_) => 1,
            Self::U16(_) | Self::I16(_) => 2,
            Self::U32(_) | Self::I32(_) => 4,
            Self::VisibleString(s) => s.len(),
            Self::OctetString(b) | Self::Domain(b) => b.len(),
        }
    }

    /// Whether the value has no bytes (only a string or a domain can be empty).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Whether a write may change the length (VISIBLE_STRING, DOMAIN).
    pub fn is_variable_length(&self) -> bool {
        matches!(self, Self::VisibleString(_) | Self::Domain(_))
    }

    /// The value as a wide integer (for range checks); `None` for strings and domains.
    pub fn as_i64(&self) -> Option<i64> {
        Some(match *self {
            Self::U8(v) => v.into(),
            Self::U16(v) => v.into(),
            Self::U32(v) => v.into(),
            Self::I8(v) => v.into(),
            Self::I16(v) => v.into(),
            Self::I32(v) => v.into(),
            Self::VisibleString(_) | Self::OctetString(_) | Self::Domain(_) => return None,
        })
    }

    /// The little-endian bytes (a string's characters, an octet string's or domain's bytes).
    pub fn to_bytes(&self) -> Vec<u8> {
        match self {
            Self::U8(v) => vec![*v],
            Self::I8(v) => v.to_le_bytes().to_vec(),
            Self::U16(v) => v.to_le_bytes().to_vec(),
            Self::I16(v) => v.to_le_bytes().to_vec(),
            Self::U32(v) => v.to_le_bytes().to_vec(),
            Self::I32(v) => v.to_le_bytes().to_vec(),
            Self::VisibleString(s) => s.as_bytes().to_vec(),
            Self::OctetString(b) | Self::Domain(b) => b.clone(),
        }
    }

    /// The bytes as expedited data; `None` if the value has more than 4 bytes or none (it
    /// then needs a segmented transfer).
    pub fn to_expedited(&self) -> Option<ExpeditedData> {
        ExpeditedData::new(&self.to_bytes()).ok()
    }

    /// A value of the same type as `self` from little-endian bytes: exactly its size for a
    /// number or an OCTET_STRING, any length for a DOMAIN, visible characters (NUL padding
    /// dropped) for a VISIBLE_STRING; `None` otherwise.
    pub fn same_type_from(&self, b: &[u8]) -> Option<Self> {
        Some(match (self, b) {
            (Self::U8(_), &[a]) => Self::U8(a),
            (Self::I8(_), &[a]) => Self::I8(a as i8),
            (Self::U16(_), &[a, b]) => Self::U16(u16::from_le_bytes([a, b])),
            (Self::I16(_), &[a, b]) => Self::I16(i16::from_le_bytes([a, b])),
            (Self::U32(_), &[a, b, c, d]) => Self::U32(u32::from_le_bytes([a, b, c, d])),
            (Self::I32(_), &[a, b, c, d]) => Self::I32(i32::from_le_bytes([a, b, c, d])),
            (Self::VisibleString(_), b) => Self::VisibleString(visible_string(b)?),
            (Self::OctetString(o), b) if o.len() == b.len() => Self::OctetString(b.to_vec()),
            (Self::Domain(_), b) => Self::Domain(b.to_vec()),
            _ => return None,
        })
    }

    pub(super) fn same_type(&self, other: &Self) -> bool {
        core::mem::discriminant(self) == core::mem::discriminant(other)
            && match (self, other) {
                (Self::OctetString(a), Self::OctetString(b)) => a.len() == b.len(),
                _ => true,
            }
    }
}
