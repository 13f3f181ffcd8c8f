//! Expedited SDO (CiA 301 §7.2.4.3): upload and download of objects of up to 4 bytes, request on
//! COB-ID 0x600 + node, reply on 0x580 + node, and abort with abort codes. Segmented and block
//! transfers are not supported: a server answers them with an abort, a client reports them as
//! an error.
//!
//! [`SdoTransaction`] is the client side (build the request, match the reply, give the value or
//! the abort), [`ObjectDictionary`] the server side that virtual nodes use.

use crate::{Error, NodeId, Result, build_frame, cob_id};
use embedded_can::Frame;
use std::collections::BTreeMap;
use std::time::Duration;

/// Base COB-ID of SDO requests (client → server).
pub const SDO_REQUEST_BASE: u16 = 0x600;
/// Base COB-ID of SDO replies (server → client).
pub const SDO_REPLY_BASE: u16 = 0x580;

macro_rules! abort_codes {
    ($( $(#[$doc:meta])* $name:ident = $code:literal, $text:literal; )*) => {
        /// An SDO abort code (CiA 301 table 22).
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
        #[non_exhaustive]
        pub enum AbortCode {
            $( $(#[$doc])* $name, )*
            /// A code this crate does not name.
            Other(u32),
        }

        impl AbortCode {
            /// The 32-bit code.
            pub fn code(self) -> u32 {
                match self {
                    $( Self::$name => $code, )*
                    Self::Other(c) => c,
                }
            }

            /// The abort code of a 32-bit value.
            pub fn from_code(code: u32) -> Self {
                match code {
                    $( $code => Self::$name, )*
                    other => Self::Other(other),
                }
            }

            /// The meaning from CiA 301.
            pub fn description(self) -> &'static str {
                match self {
                    $( Self::$name => $text, )*
                    Self::Other(_) => "unknown abort code",
                }
            }
        }
    };
}

abort_codes! {
    /// 0x05030000.
    ToggleBit = 0x0503_0000, "toggle bit not alternated";
    /// 0x05040000.
    Timeout = 0x0504_0000, "SDO protocol timed out";
    /// 0x05040001.
    InvalidCommand = 0x0504_0001, "client/server command specifier not valid or unknown";
    /// 0x05040005.
    OutOfMemory = 0x0504_0005, "out of memory";
    /// 0x06010000.
    UnsupportedAccess = 0x0601_0000, "unsupported access to an object";
    /// 0x06010001.
    ReadWriteOnly = 0x0601_0001, "attempt to read a write only object";
    /// 0x06010002.
    WriteReadOnly = 0x0601_0002, "attempt to write a read only object";
    /// 0x06020000.
    ObjectDoesNotExist = 0x0602_0000, "object does not exist in the object dictionary";
    /// 0x06040041.
    CannotMap = 0x0604_0041, "object cannot be mapped to the PDO";
    /// 0x06040042.
    PdoLengthExceeded = 0x0604_0042, "the number and length of the objects to be mapped would exceed PDO length";
    /// 0x06040043.
    ParameterIncompatible = 0x0604_0043, "general parameter incompatibility reason";
    /// 0x06060000.
    HardwareError = 0x0606_0000, "access failed due to a hardware error";
    /// 0x06070010.
    LengthMismatch = 0x0607_0010, "data type does not match, length of service parameter does not match";
    /// 0x06070012.
    LengthTooHigh = 0x0607_0012, "data type does not match, length of service parameter too high";
    /// 0x06070013.
    LengthTooLow = 0x0607_0013, "data type does not match, length of service parameter too low";
    /// 0x06090011.
    SubindexDoesNotExist = 0x0609_0011, "sub-index does not exist";
    /// 0x06090030.
    ValueRangeExceeded = 0x0609_0030, "invalid value for parameter (value range of parameter exceeded)";
    /// 0x06090031.
    ValueTooHigh = 0x0609_0031, "value of parameter written too high";
    /// 0x06090032.
    ValueTooLow = 0x0609_0032, "value of parameter written too low";
    /// 0x08000000.
    GeneralError = 0x0800_0000, "general error";
    /// 0x08000020.
    CannotStore = 0x0800_0020, "data cannot be transferred or stored to the application";
    /// 0x08000021.
    LocalControl = 0x0800_0021, "data cannot be transferred or stored to the application because of local control";
    /// 0x08000022.
    DeviceState = 0x0800_0022, "data cannot be transferred or stored to the application because of the present device state";
    /// 0x08000024.
    NoData = 0x0800_0024, "no data available";
}

impl core::fmt::Display for AbortCode {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "{:#010x} ({})", self.code(), self.description())
    }
}

/// The 1 to 4 data bytes of an expedited transfer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct ExpeditedData {
    bytes: [u8; 4],
    len: u8,
    size_indicated: bool,
}

impl ExpeditedData {
    /// Data of 1..=4 bytes, size indicated.
    pub fn new(data: &[u8]) -> Result<Self> {
        if !(1..=4).contains(&data.len()) {
            return Err(Error::SdoDataLength(data.len()));
        }
        let mut bytes = [0; 4];
        bytes[..data.len()].copy_from_slice(data);
        Ok(Self {
            bytes,
            len: data.len() as u8,
            size_indicated: true,
        })
    }

    /// The data bytes (all 4 if the sender did not indicate the size).
    pub fn as_bytes(&self) -> &[u8] {
        &self.bytes[..usize::from(self.len)]
    }

    /// Whether the sender indicated the size (bit `s` of the command byte).
    pub fn size_indicated(&self) -> bool {
        self.size_indicated
    }

    /// The bytes zero-extended to a little-endian u32.
    pub fn to_u32(&self) -> u32 {
        let mut b = [0; 4];
        b[..usize::from(self.len)].copy_from_slice(self.as_bytes());
        u32::from_le_bytes(b)
    }

    fn command_bits(&self) -> u8 {
        if self.size_indicated {
            ((4 - self.len) << 2) | 0b11
        } else {
            0b10
        }
    }

    fn from_command(cmd: u8, d: &[u8]) -> Self {
        let mut bytes = [0; 4];
        bytes.copy_from_slice(&d[4..8]);
        if cmd & 0b01 != 0 {
            let len = 4 - ((cmd >> 2) & 0b11);
            bytes[usize::from(len)..].fill(0);
            Self {
                bytes,
                len,
                size_indicated: true,
            }
        } else {
            Self {
                bytes,
                len: 4,
                size_indicated: false,
            }
        }
    }
}

/// A client's request (on 0x600 + node).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum SdoRequest {
    /// Initiate upload (read).
    Upload {
        /// Object index.
        index: u16,
        /// Object subindex.
        subindex: u8,
    },
    /// Expedited download (write).
    Download {
        /// Object index.
        index: u16,
        /// Object subindex.
        subindex: u8,
        /// The value.
        data: ExpeditedData,
    },
    /// The client aborts.
    Abort {
        /// Object index.
        index: u16,
        /// Object subindex.
        subindex: u8,
        /// Why.
        code: AbortCode,
    },
}

/// A server's reply (on 0x580 + node).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum SdoResponse {
    /// Expedited upload response with the value.
    Upload {
        /// Object index.
        index: u16,
        /// Object subindex.
        subindex: u8,
        /// The value.
        data: ExpeditedData,
    },
    /// Download confirmed.
    Download {
        /// Object index.
        index: u16,
        /// Object subindex.
        subindex: u8,
    },
    /// The server aborts.
    Abort {
        /// Object index.
        index: u16,
        /// Object subindex.
        subindex: u8,
        /// Why.
        code: AbortCode,
    },
}

fn sdo_payload<F: Frame>(
    frame: &F,
    base: u16,
    what: &'static str,
    expected: &'static str,
) -> Result<(NodeId, [u8; 8])> {
    let id = cob_id(frame, what)?;
    let node = crate::node_of(id, base, what, expected)?;
    let d = frame.data();
    let Ok(d) = <[u8; 8]>::try_from(d) else {
        return Err(Error::Length {
            what,
            id,
            len: d.len(),
            expected: "8",
        });
    };
    Ok((node, d))
}

fn multiplexer(d: &[u8; 8]) -> (u16, u8) {
    (u16::from_le_bytes([d[1], d[2]]), d[3])
}

/// Whether an initiate-transfer command byte asks for an expedited transfer (bit `e` set,
/// reserved bit 4 clear).
fn is_expedited(cmd: u8) -> bool {
    cmd & 0b10 != 0 && cmd & 0b1_0000 == 0
}

/// Decodes an SDO frame of either direction. `side` is (base COB-ID, what is decoded, the
/// COB-IDs allowed, `request` or `response`). An abort (command 0x80) is the same on both
/// sides and becomes `abort`; any other command goes to `classify`, whose `None` is an
/// unknown or unsupported command.
fn decode_sdo<F: Frame, T>(
    frame: &F,
    side: (u16, &'static str, &'static str, &'static str),
    abort: impl FnOnce(u16, u8, AbortCode) -> T,
    classify: impl FnOnce(u8, u16, u8, &[u8; 8]) -> Option<T>,
) -> Result<(NodeId, T)> {
    let (base, what, expected, direction) = side;
    let (node, d) = sdo_payload(frame, base, what, expected)?;
    let (index, subindex) = multiplexer(&d);
    let cmd = d[0];
    let decoded = if cmd == 0x80 {
        Some(abort(
            index,
            subindex,
            AbortCode::from_code(u32::from_le_bytes([d[4], d[5], d[6], d[7]])),
        ))
    } else {
        classify(cmd, index, subindex, &d)
    };
    decoded.map(|t| (node, t)).ok_or(Error::SdoCommand {
        direction,
        command: cmd,
        index,
        subindex,
    })
}

fn frame8(cmd: u8, index: u16, subindex: u8, payload: [u8; 4]) -> [u8; 8] {
    let [i0, i1] = index.to_le_bytes();
    [
        cmd, i0, i1, subindex, payload[0], payload[1], payload[2], payload[3],
    ]
}

impl SdoRequest {
    /// Decodes a request frame; returns the server's node and the request.
    pub fn decode<F: Frame>(frame: &F) -> Result<(NodeId, Self)> {
        decode_sdo(
            frame,
            (SDO_REQUEST_BASE, "SDO request", "0x601..=0x67f", "request"),
            |index, subindex, code| Self::Abort {
                index,
                subindex,
                code,
            },
            |cmd, index, subindex, d| match cmd >> 5 {
                1 if is_expedited(cmd) => Some(Self::Download {
                    index,
                    subindex,
                    data: ExpeditedData::from_command(cmd, d),
                }),
                2 if cmd & 0b1_1111 == 0 => Some(Self::Upload { index, subindex }),
                _ => None,
            },
        )
    }

    /// Encodes the request to `node`.
    pub fn encode<F: Frame>(&self, node: NodeId) -> Result<F> {
        let d = match *self {
            Self::Upload { index, subindex } => frame8(0x40, index, subindex, [0; 4]),
            Self::Download {
                index,
                subindex,
                data,
            } => frame8(0x20 | data.command_bits(), index, subindex, data.bytes),
            Self::Abort {
                index,
                subindex,
                code,
            } => frame8(0x80, index, subindex, code.code().to_le_bytes()),
        };
        build_frame(SDO_REQUEST_BASE + u16::from(node.get()), &d)
    }
}

impl SdoResponse {
    /// Decodes a reply frame; returns the server's node and the reply.
    pub fn decode<F: Frame>(frame: &F) -> Result<(NodeId, Self)> {
        decode_sdo(
            frame,
            (SDO_REPLY_BASE, "SDO response", "0x581..=0x5ff", "response"),
            |index, subindex, code| Self::Abort {
                index,
                subindex,
                code,
            },
            |cmd, index, subindex, d| match cmd >> 5 {
                2 if is_expedited(cmd) => Some(Self::Upload {
                    index,
                    subindex,
                    data: ExpeditedData::from_command(cmd, d),
                }),
                3 if cmd & 0b1_1111 == 0 => Some(Self::Download { index, subindex }),
                _ => None,
            },
        )
    }

    /// Encodes the reply from `node`.
    pub fn encode<F: Frame>(&self, node: NodeId) -> Result<F> {
        let d = match *self {
            Self::Upload {
                index,
                subindex,
                data,
            } => frame8(0x40 | data.command_bits(), index, subindex, data.bytes),
            Self::Download { index, subindex } => frame8(0x60, index, subindex, [0; 4]),
            Self::Abort {
                index,
                subindex,
                code,
            } => frame8(0x80, index, subindex, code.code().to_le_bytes()),
        };
        build_frame(SDO_REPLY_BASE + u16::from(node.get()), &d)
    }
}

/// The result of a finished client transaction.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SdoOutcome {
    /// The uploaded value.
    Uploaded(ExpeditedData),
    /// The download was confirmed.
    Downloaded,
}

/// A client-side expedited transfer: builds the request, matches the reply, and gives the value
/// or the abort as an error. Time is passed in.
#[derive(Debug, Clone)]
pub struct SdoTransaction {
    node: NodeId,
    request: SdoRequest,
    sent_at: Duration,
    timeout: Duration,
}

impl SdoTransaction {
    /// A read of `index:subindex` from `node`, sent at `now`, timing out after `timeout`.
    pub fn upload(
        node: NodeId,
        index: u16,
        subindex: u8,
        now: Duration,
        timeout: Duration,
    ) -> Self {
        Self {
            node,
            request: SdoRequest::Upload { index, subindex },
            sent_at: now,
            timeout,
        }
    }

    /// A write of `data` to `index:subindex` of `node`.
    pub fn download(
        node: NodeId,
        index: u16,
        subindex: u8,
        data: ExpeditedData,
        now: Duration,
        timeout: Duration,
    ) -> Self {
        Self {
            node,
            request: SdoRequest::Download {
                index,
                subindex,
                data,
            },
            sent_at: now,
            timeout,
        }
    }

    fn object(&self) -> (u16, u8) {
        match self.request {
            SdoRequest::Upload { index, subindex }
            | SdoRequest::Download {
                index, subindex, ..
            }
            | SdoRequest::Abort {
                index, subindex, ..
            } => (index, subindex),
        }
    }

    /// The request frame to send.
    pub fn request_frame<F: Frame>(&self) -> Result<F> {
        self.request.encode(self.node)
    }

    /// Handles a received frame: `None` if it is not an SDO reply from this server, else the
    /// outcome: the value, the confirmation, or an error for an abort, a reply for another
    /// object or of the wrong kind, or a malformed reply.
    pub fn on_frame<F: Frame>(&self, frame: &F) -> Option<Result<SdoOutcome>> {
        if crate::standard_data_id(frame)? != SDO_REPLY_BASE + u16::from(self.node.get()) {
            return None;
        }
        let (index, subindex) = self.object();
        let resp = match SdoResponse::decode(frame) {
            Ok((_, r)) => r,
            Err(e) => return Some(Err(e)),
        };
        let (kind, want) = match self.request {
            SdoRequest::Upload { .. } => ("upload", 0),
            _ => ("download", 1),
        };
        let mismatch = |fi, fs, fk| Error::SdoMismatch {
            index,
            subindex,
            kind,
            found_index: fi,
            found_subindex: fs,
            found_kind: fk,
        };
        Some(match resp {
            SdoResponse::Abort {
                index: i,
                subindex: s,
                code,
            } if (i, s) == (index, subindex) => Err(Error::SdoAbort {
                index,
                subindex,
                code,
            }),
            SdoResponse::Abort {
                index: i,
                subindex: s,
                ..
            } => Err(mismatch(i, s, "abort")),
            SdoResponse::Upload {
                index: i,
                subindex: s,
                data,
            } => {
                if (i, s, want) == (index, subindex, 0) {
                    Ok(SdoOutcome::Uploaded(data))
                } else {
                    Err(mismatch(i, s, "upload"))
                }
            }
            SdoResponse::Download {
                index: i,
                subindex: s,
            } => {
                if (i, s, want) == (index, subindex, 1) {
                    Ok(SdoOutcome::Downloaded)
                } else {
                    Err(mismatch(i, s, "download"))
                }
            }
        })
    }

    /// At `now`, `Some` with the timeout error and the abort frame (code 0x05040000) to send to
    /// the server if the reply is overdue, else `None`.
    pub fn poll_timeout<F: Frame>(&self, now: Duration) -> Option<(Error, Result<F>)> {
        let waited = now.saturating_sub(self.sent_at);
        if waited <= self.timeout {
            return None;
        }
        let (index, subindex) = self.object();
        let abort = SdoRequest::Abort {
            index,
            subindex,
            code: AbortCode::Timeout,
        };
        Some((
            Error::SdoTimeout {
                index,
                subindex,
                waited_ms: waited.as_millis(),
            },
            abort.encode(self.node),
        ))
    }
}

/// A typed object-dictionary value of at most 4 bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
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
}

impl Value {
    /// The type's name.
    pub fn type_name(self) -> &'static str {
        match self {
            Self::U8(_) => "UNSIGNED8",
            Self::U16(_) => "UNSIGNED16",
            Self::U32(_) => "UNSIGNED32",
            Self::I8(_) => "INTEGER8",
            Self::I16(_) => "INTEGER16",
            Self::I32(_) => "INTEGER32",
        }
    }

    /// Size in bytes.
    pub fn len(self) -> usize {
        match self {
            Self::U8(_) | Self::I8(_) => 1,
            Self::U16(_) | Self::I16(_) => 2,
            Self::U32(_) | Self::I32(_) => 4,
        }
    }

    /// Always `false`: every value has at least one byte (for clippy's `len` rule).
    pub fn is_empty(self) -> bool {
        false
    }

    /// The value as a wide integer (for range checks).
    pub fn as_i64(self) -> i64 {
        match self {
            Self::U8(v) => v.into(),
            Self::U16(v) => v.into(),
            Self::U32(v) => v.into(),
            Self::I8(v) => v.into(),
            Self::I16(v) => v.into(),
            Self::I32(v) => v.into(),
        }
    }

    /// The little-endian bytes.
    pub fn to_expedited(self) -> ExpeditedData {
        let b = match self {
            Self::U8(v) => [v, 0, 0, 0],
            Self::I8(v) => [v as u8, 0, 0, 0],
            Self::U16(v) => {
                let [a, b] = v.to_le_bytes();
                [a, b, 0, 0]
            }
            Self::I16(v) => {
                let [a, b] = v.to_le_bytes();
                [a, b, 0, 0]
            }
            Self::U32(v) => v.to_le_bytes(),
            Self::I32(v) => v.to_le_bytes(),
        };
        ExpeditedData {
            bytes: b,
            len: self.len() as u8,
            size_indicated: true,
        }
    }

    /// A value of the same type as `self` from little-endian bytes of exactly its size.
    pub fn same_type_from(self, b: &[u8]) -> Option<Self> {
        Some(match (self, b) {
            (Self::U8(_), &[a]) => Self::U8(a),
            (Self::I8(_), &[a]) => Self::I8(a as i8),
            (Self::U16(_), &[a, b]) => Self::U16(u16::from_le_bytes([a, b])),
            (Self::I16(_), &[a, b]) => Self::I16(i16::from_le_bytes([a, b])),
            (Self::U32(_), &[a, b, c, d]) => Self::U32(u32::from_le_bytes([a, b, c, d])),
            (Self::I32(_), &[a, b, c, d]) => Self::I32(i32::from_le_bytes([a, b, c, d])),
            _ => return None,
        })
    }

    fn same_type(self, other: Self) -> bool {
        core::mem::discriminant(&self) == core::mem::discriminant(&other)
    }
}

/// Access rights of an object.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Access {
    /// Read only (the application may change it).
    ReadOnly,
    /// Write only.
    WriteOnly,
    /// Read and write.
    ReadWrite,
    /// Constant.
    Const,
}

impl Access {
    fn readable(self) -> bool {
        !matches!(self, Self::WriteOnly)
    }
    fn writable(self) -> bool {
        matches!(self, Self::WriteOnly | Self::ReadWrite)
    }
}

/// One object-dictionary entry.
#[derive(Debug, Clone, PartialEq, Eq)]
struct Entry {
    value: Value,
    access: Access,
    min: Option<i64>,
    max: Option<i64>,
    allowed: Option<Vec<i64>>,
}

/// What a server did with a request.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ServerAction<F> {
    /// The reply frame to send.
    pub reply: F,
    /// The object written, if a download succeeded (so the node can act on it).
    pub written: Option<(u16, u8)>,
}

/// A small object dictionary: index/subindex → typed value with access rights and an optional
/// allowed range or value list, served over expedited SDO.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ObjectDictionary {
    entries: BTreeMap<(u16, u8), Entry>,
}

impl ObjectDictionary {
    /// An empty dictionary.
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds (or replaces) an object.
    pub fn insert(&mut self, index: u16, subindex: u8, value: Value, access: Access) -> &mut Self {
        self.entries.insert(
            (index, subindex),
            Entry {
                value,
                access,
                min: None,
                max: None,
                allowed: None,
            },
        );
        self
    }

    /// Limits SDO writes of an existing object to `min..=max` (0x06090031/32 outside).
    pub fn set_range(&mut self, index: u16, subindex: u8, min: i64, max: i64) -> Result<()> {
        let e = self
            .entries
            .get_mut(&(index, subindex))
            .ok_or(Error::NoObject { index, subindex })?;
        e.min = Some(min);
        e.max = Some(max);
        Ok(())
    }

    /// Limits SDO writes of an existing object to a list of values (0x06090030 otherwise).
    pub fn set_allowed(&mut self, index: u16, subindex: u8, allowed: &[i64]) -> Result<()> {
        let e = self
            .entries
            .get_mut(&(index, subindex))
            .ok_or(Error::NoObject { index, subindex })?;
        e.allowed = Some(allowed.to_vec());
        Ok(())
    }

    /// The value of an object, ignoring access rights (the application's view).
    pub fn get(&self, index: u16, subindex: u8) -> Option<Value> {
        self.entries.get(&(index, subindex)).map(|e| e.value)
    }

    /// Sets an object from the application, ignoring access rights; `Err` if it does not exist
    /// or the type differs.
    pub fn set(&mut self, index: u16, subindex: u8, value: Value) -> Result<()> {
        let e = self
            .entries
            .get_mut(&(index, subindex))
            .ok_or(Error::NoObject { index, subindex })?;
        if !e.value.same_type(value) {
            return Err(Error::ValueType {
                index,
                subindex,
                expected: e.value.type_name(),
                found: value.type_name(),
            });
        }
        e.value = value;
        Ok(())
    }

    fn lookup(&self, index: u16, subindex: u8) -> Result<&Entry, AbortCode> {
        self.entries.get(&(index, subindex)).ok_or_else(|| {
            if self
                .entries
                .range((index, 0)..=(index, u8::MAX))
                .next()
                .is_some()
            {
                AbortCode::SubindexDoesNotExist
            } else {
                AbortCode::ObjectDoesNotExist
            }
        })
    }

    /// An SDO read: the value, or the abort code a server sends.
    pub fn read(&self, index: u16, subindex: u8) -> Result<Value, AbortCode> {
        let e = self.lookup(index, subindex)?;
        if e.access.readable() {
            Ok(e.value)
        } else {
            Err(AbortCode::ReadWriteOnly)
        }
    }

    /// An SDO write: stores the value, or gives the abort code a server sends.
    pub fn write(
        &mut self,
        index: u16,
        subindex: u8,
        data: &ExpeditedData,
    ) -> Result<Value, AbortCode> {
        let e = self.lookup(index, subindex)?;
        if !e.access.writable() {
            return Err(AbortCode::WriteReadOnly);
        }
        let bytes = data.as_bytes();
        let n = e.value.len();
        let bytes = if data.size_indicated() {
            match bytes.len().cmp(&n) {
                core::cmp::Ordering::Greater => return Err(AbortCode::LengthTooHigh),
                core::cmp::Ordering::Less => return Err(AbortCode::LengthTooLow),
                core::cmp::Ordering::Equal => bytes,
            }
        } else {
            // size not indicated: the object's own size decides (CiA 301)
            bytes.get(..n).ok_or(AbortCode::LengthMismatch)?
        };
        let v = e
            .value
            .same_type_from(bytes)
            .ok_or(AbortCode::LengthMismatch)?;
        let x = v.as_i64();
        if e.max.is_some_and(|m| x > m) {
            return Err(AbortCode::ValueTooHigh);
        }
        if e.min.is_some_and(|m| x < m) {
            return Err(AbortCode::ValueTooLow);
        }
        if e.allowed.as_ref().is_some_and(|a| !a.contains(&x)) {
            return Err(AbortCode::ValueRangeExceeded);
        }
        if let Some(e) = self.entries.get_mut(&(index, subindex)) {
            e.value = v;
        }
        Ok(v)
    }

    /// Serves an SDO request frame for `node`: `None` if the frame is not an SDO request to
    /// `node` or is a client abort (which gets no reply); else the reply, which is an abort
    /// when the request fails (unknown command: 0x05040001).
    pub fn serve<F: Frame>(&mut self, node: NodeId, frame: &F) -> Option<Result<ServerAction<F>>> {
        if crate::standard_data_id(frame)? != SDO_REQUEST_BASE + u16::from(node.get()) {
            return None;
        }
        let abort = |index, subindex, code| SdoResponse::Abort {
            index,
            subindex,
            code,
        };
        let (resp, written) = match SdoRequest::decode(frame) {
            Ok((_, SdoRequest::Abort { .. })) => return None,
            Ok((_, SdoRequest::Upload { index, subindex })) => match self.read(index, subindex) {
                Ok(v) => (
                    SdoResponse::Upload {
                        index,
                        subindex,
                        data: v.to_expedited(),
                    },
                    None,
                ),
                Err(code) => (abort(index, subindex, code), None),
            },
            Ok((
                _,
                SdoRequest::Download {
                    index,
                    subindex,
                    data,
                },
            )) => match self.write(index, subindex, &data) {
                Ok(_) => (
                    SdoResponse::Download { index, subindex },
                    Some((index, subindex)),
                ),
                Err(code) => (abort(index, subindex, code), None),
            },
            Err(Error::SdoCommand {
                index, subindex, ..
            }) => (abort(index, subindex, AbortCode::InvalidCommand), None),
            // wrong length: no multiplexer can be trusted, answer for object 0:0
            Err(Error::Length { .. }) => (abort(0, 0, AbortCode::GeneralError), None),
            Err(e) => return Some(Err(e)),
        };
        Some(
            resp.encode(node)
                .map(|reply| ServerAction { reply, written }),
        )
    }
}
