//! SDO (CiA 301 §7.2.4.3): expedited and segmented upload and download, request on COB-ID
//! 0x600 + node, reply on 0x580 + node, and abort with abort codes. Block transfers are not
//! supported: a server refuses them with abort 0x05040001 (command specifier not valid or
//! unknown), the codecs report them as an [`Error::SdoCommand`].
//!
//! [`SdoRequest`] and [`SdoResponse`] are the frame codecs. [`SdoTransaction`] is a one-frame
//! expedited client (build the request, match the reply); the full client, with segmented
//! transfers and timeouts, is [`crate::client::SdoClient`]. [`ObjectDictionary`] is the server
//! side that virtual nodes use: it serves expedited and segmented transfers of its values,
//! VISIBLE_STRING, OCTET_STRING and DOMAIN included.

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
            /// Every code CiA 301 names, in the order of its table.
            pub const ALL: &'static [AbortCode] = &[$( Self::$name, )*];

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
    /// 0x05040002.
    InvalidBlockSize = 0x0504_0002, "invalid block size (block mode only)";
    /// 0x05040003.
    InvalidSequence = 0x0504_0003, "invalid sequence number (block mode only)";
    /// 0x05040004.
    CrcError = 0x0504_0004, "CRC error (block mode only)";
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
    /// 0x06040047.
    InternalIncompatible = 0x0604_0047, "general internal incompatibility in the device";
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
    /// 0x06090036.
    MaxLessThanMin = 0x0609_0036, "maximum value is less than minimum value";
    /// 0x060A0023.
    ResourceNotAvailable = 0x060A_0023, "resource not available: SDO connection";
    /// 0x08000000.
    GeneralError = 0x0800_0000, "general error";
    /// 0x08000020.
    CannotStore = 0x0800_0020, "data cannot be transferred or stored to the application";
    /// 0x08000021.
    LocalControl = 0x0800_0021, "data cannot be transferred or stored to the application because of local control";
    /// 0x08000022.
    DeviceState = 0x0800_0022, "data cannot be transferred or stored to the application because of the present device state";
    /// 0x08000023.
    NoObjectDictionary = 0x0800_0023, "object dictionary dynamic generation fails or no object dictionary is present";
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

/// The 0 to 7 data bytes of one segment of a segmented transfer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct SegmentData {
    bytes: [u8; 7],
    len: u8,
}

impl SegmentData {
    /// Segment data of 0..=7 bytes.
    pub fn new(data: &[u8]) -> Result<Self> {
        if data.len() > 7 {
            return Err(Error::SdoDataLength(data.len()));
        }
        let mut bytes = [0; 7];
        bytes[..data.len()].copy_from_slice(data);
        Ok(Self {
            bytes,
            // at most 7, so the cast is exact
            len: data.len() as u8,
        })
    }

    /// The data bytes.
    pub fn as_bytes(&self) -> &[u8] {
        &self.bytes[..usize::from(self.len)]
    }

    /// Bits 3..1 of a segment's command byte: the number of bytes that hold no data.
    fn n_bits(&self) -> u8 {
        (7 - self.len) << 1
    }

    fn from_command(cmd: u8, d: &[u8; 8]) -> Self {
        let len = 7 - ((cmd >> 1) & 0b111);
        let mut bytes = [0; 7];
        bytes[..usize::from(len)].copy_from_slice(&d[1..1 + usize::from(len)]);
        Self { bytes, len }
    }
}

/// A client's request (on 0x600 + node).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum SdoRequest {
    /// Initiate upload (read); the server answers expedited or starts a segmented upload.
    Upload {
        /// Object index.
        index: u16,
        /// Object subindex.
        subindex: u8,
    },
    /// Expedited download (write) of up to 4 bytes.
    Download {
        /// Object index.
        index: u16,
        /// Object subindex.
        subindex: u8,
        /// The value.
        data: ExpeditedData,
    },
    /// Initiate a segmented download; the data follows in [`SdoRequest::DownloadSegment`]s.
    InitiateDownload {
        /// Object index.
        index: u16,
        /// Object subindex.
        subindex: u8,
        /// The number of bytes to come, if the client indicates it.
        size: Option<u32>,
    },
    /// One segment of a segmented download.
    DownloadSegment {
        /// The toggle bit: clear on the first segment, then alternating.
        toggle: bool,
        /// Whether this is the last segment (bit `c`).
        last: bool,
        /// The segment's data.
        data: SegmentData,
    },
    /// Asks for the next segment of a segmented upload.
    UploadSegment {
        /// The toggle bit: clear on the first request, then alternating.
        toggle: bool,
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
    /// The server starts a segmented upload; the data follows in
    /// [`SdoResponse::UploadSegment`]s.
    InitiateUpload {
        /// Object index.
        index: u16,
        /// Object subindex.
        subindex: u8,
        /// The number of bytes to come, if the server indicates it.
        size: Option<u32>,
    },
    /// One segment of a segmented upload.
    UploadSegment {
        /// The toggle bit of the request it answers.
        toggle: bool,
        /// Whether this is the last segment (bit `c`).
        last: bool,
        /// The segment's data.
        data: SegmentData,
    },
    /// Download confirmed (expedited), or segmented download initiated.
    Download {
        /// Object index.
        index: u16,
        /// Object subindex.
        subindex: u8,
    },
    /// A download segment confirmed.
    DownloadSegment {
        /// The toggle bit of the segment it confirms.
        toggle: bool,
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

/// Whether an initiate-transfer command byte asks for a segmented transfer (bit `e` clear,
/// reserved bit 4 clear; bits `n` are ignored, they only count for an expedited transfer).
fn is_segmented(cmd: u8) -> bool {
    cmd & 0b1_0010 == 0
}

/// The size of a segmented initiate: bytes 4..8 if bit `s` is set.
fn indicated_size(cmd: u8, d: &[u8; 8]) -> Option<u32> {
    (cmd & 1 != 0).then(|| u32::from_le_bytes([d[4], d[5], d[6], d[7]]))
}

fn toggle_bit(cmd: u8) -> bool {
    cmd & 0b1_0000 != 0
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

fn segment8(cmd: u8, data: &SegmentData) -> [u8; 8] {
    let mut d = [0; 8];
    d[0] = cmd;
    d[1..].copy_from_slice(&data.bytes);
    d
}

fn initiate8(base: u8, index: u16, subindex: u8, size: Option<u32>) -> [u8; 8] {
    match size {
        Some(n) => frame8(base | 1, index, subindex, n.to_le_bytes()),
        None => frame8(base, index, subindex, [0; 4]),
    }
}

fn toggle_cmd(toggle: bool) -> u8 {
    if toggle { 0b1_0000 } else { 0 }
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
                0 => Some(Self::DownloadSegment {
                    toggle: toggle_bit(cmd),
                    last: cmd & 1 != 0,
                    data: SegmentData::from_command(cmd, d),
                }),
                1 if is_expedited(cmd) => Some(Self::Download {
                    index,
                    subindex,
                    data: ExpeditedData::from_command(cmd, d),
                }),
                1 if is_segmented(cmd) => Some(Self::InitiateDownload {
                    index,
                    subindex,
                    size: indicated_size(cmd, d),
                }),
                2 if cmd & 0b1_1111 == 0 => Some(Self::Upload { index, subindex }),
                3 if cmd & 0b1111 == 0 => Some(Self::UploadSegment {
                    toggle: toggle_bit(cmd),
                }),
                // 5 and 6 are block upload and download, not supported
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
            Self::InitiateDownload {
                index,
                subindex,
                size,
            } => initiate8(0x20, index, subindex, size),
            Self::DownloadSegment { toggle, last, data } => {
                segment8(toggle_cmd(toggle) | data.n_bits() | u8::from(last), &data)
            }
            Self::UploadSegment { toggle } => frame8(0x60 | toggle_cmd(toggle), 0, 0, [0; 4]),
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
                0 => Some(Self::UploadSegment {
                    toggle: toggle_bit(cmd),
                    last: cmd & 1 != 0,
                    data: SegmentData::from_command(cmd, d),
                }),
                1 if cmd & 0b1111 == 0 => Some(Self::DownloadSegment {
                    toggle: toggle_bit(cmd),
                }),
                2 if is_expedited(cmd) => Some(Self::Upload {
                    index,
                    subindex,
                    data: ExpeditedData::from_command(cmd, d),
                }),
                2 if is_segmented(cmd) => Some(Self::InitiateUpload {
                    index,
                    subindex,
                    size: indicated_size(cmd, d),
                }),
                3 if cmd & 0b1_1111 == 0 => Some(Self::Download { index, subindex }),
                // 5 and 6 are block download and upload, not supported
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
            Self::InitiateUpload {
                index,
                subindex,
                size,
            } => initiate8(0x40, index, subindex, size),
            Self::UploadSegment { toggle, last, data } => {
                segment8(toggle_cmd(toggle) | data.n_bits() | u8::from(last), &data)
            }
            Self::Download { index, subindex } => frame8(0x60, index, subindex, [0; 4]),
            Self::DownloadSegment { toggle } => frame8(0x20 | toggle_cmd(toggle), 0, 0, [0; 4]),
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
            | SdoRequest::InitiateDownload {
                index, subindex, ..
            }
            | SdoRequest::Abort {
                index, subindex, ..
            } => (index, subindex),
            // the constructors make only uploads and downloads
            SdoRequest::DownloadSegment { .. } | SdoRequest::UploadSegment { .. } => (0, 0),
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
            // this one-frame client does not do segmented transfers: see client::SdoClient
            SdoResponse::InitiateUpload {
                index: i,
                subindex: s,
                ..
            } => Err(mismatch(i, s, "segmented upload")),
            SdoResponse::UploadSegment { .. } => Err(mismatch(index, subindex, "upload segment")),
            SdoResponse::DownloadSegment { .. } => {
                Err(mismatch(index, subindex, "download segment"))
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

    fn same_type(&self, other: &Self) -> bool {
        core::mem::discriminant(self) == core::mem::discriminant(other)
            && match (self, other) {
                (Self::OctetString(a), Self::OctetString(b)) => a.len() == b.len(),
                _ => true,
            }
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
    /// The object written, if a download succeeded (so the node can act on it). A segmented
    /// download reports it with the reply to its last segment.
    pub written: Option<(u16, u8)>,
}

/// A segmented transfer the server is in the middle of.
#[derive(Debug, Clone, PartialEq, Eq)]
enum Transfer {
    /// Upload of `data`, `sent` bytes of it sent, the next request's toggle bit `toggle`.
    Upload {
        index: u16,
        subindex: u8,
        data: Vec<u8>,
        sent: usize,
        toggle: bool,
    },
    /// Download into `data`, `size` if the client indicated it, next toggle bit `toggle`.
    Download {
        index: u16,
        subindex: u8,
        size: Option<usize>,
        data: Vec<u8>,
        toggle: bool,
    },
}

impl Transfer {
    fn object(&self) -> (u16, u8) {
        match *self {
            Self::Upload {
                index, subindex, ..
            }
            | Self::Download {
                index, subindex, ..
            } => (index, subindex),
        }
    }
}

/// A small object dictionary: index/subindex → typed value with access rights and an optional
/// allowed range or value list, served over expedited and segmented SDO (one transfer at a
/// time, as CiA 301's single default SDO server channel).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ObjectDictionary {
    entries: BTreeMap<(u16, u8), Entry>,
    transfer: Option<Transfer>,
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
        self.entries
            .get(&(index, subindex))
            .map(|e| e.value.clone())
    }

    /// Sets an object from the application, ignoring access rights; `Err` if it does not exist
    /// or the type differs (for an OCTET_STRING, the length too).
    pub fn set(&mut self, index: u16, subindex: u8, value: Value) -> Result<()> {
        let e = self
            .entries
            .get_mut(&(index, subindex))
            .ok_or(Error::NoObject { index, subindex })?;
        if !e.value.same_type(&value) {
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
            Ok(e.value.clone())
        } else {
            Err(AbortCode::ReadWriteOnly)
        }
    }

    /// The checks of a write that do not need the data: the object exists and is writable.
    fn writable(&self, index: u16, subindex: u8) -> Result<&Entry, AbortCode> {
        let e = self.lookup(index, subindex)?;
        if e.access.writable() {
            Ok(e)
        } else {
            Err(AbortCode::WriteReadOnly)
        }
    }

    /// An expedited SDO write: stores the value, or gives the abort code a server sends.
    pub fn write(
        &mut self,
        index: u16,
        subindex: u8,
        data: &ExpeditedData,
    ) -> Result<Value, AbortCode> {
        let e = self.writable(index, subindex)?;
        let bytes = data.as_bytes();
        let bytes = if data.size_indicated() || e.value.is_variable_length() {
            bytes
        } else {
            // size not indicated: the object's own size decides (CiA 301)
            bytes
                .get(..e.value.len())
                .ok_or(AbortCode::LengthMismatch)?
        };
        self.write_bytes(index, subindex, bytes)
    }

    /// An SDO write of `bytes` (expedited or the whole of a segmented download): stores the
    /// value, or gives the abort code a server sends (length too high/low for a fixed-size
    /// object, value range, out of memory above [`MAX_TRANSFER_LEN`]).
    pub fn write_bytes(
        &mut self,
        index: u16,
        subindex: u8,
        bytes: &[u8],
    ) -> Result<Value, AbortCode> {
        let e = self.writable(index, subindex)?;
        if e.value.is_variable_length() {
            if bytes.len() > MAX_TRANSFER_LEN {
                return Err(AbortCode::OutOfMemory);
            }
        } else {
            match bytes.len().cmp(&e.value.len()) {
                core::cmp::Ordering::Greater => return Err(AbortCode::LengthTooHigh),
                core::cmp::Ordering::Less => return Err(AbortCode::LengthTooLow),
                core::cmp::Ordering::Equal => {}
            }
        }
        let v =
            e.value
                .same_type_from(bytes)
                .ok_or(if matches!(e.value, Value::VisibleString(_)) {
                    AbortCode::ValueRangeExceeded
                } else {
                    AbortCode::LengthMismatch
                })?;
        if let Some(x) = v.as_i64() {
            if e.max.is_some_and(|m| x > m) {
                return Err(AbortCode::ValueTooHigh);
            }
            if e.min.is_some_and(|m| x < m) {
                return Err(AbortCode::ValueTooLow);
            }
            if e.allowed.as_ref().is_some_and(|a| !a.contains(&x)) {
                return Err(AbortCode::ValueRangeExceeded);
            }
        }
        if let Some(e) = self.entries.get_mut(&(index, subindex)) {
            e.value = v.clone();
        }
        Ok(v)
    }

    /// Every object in index/sub-index order, with its value and access (to describe the
    /// dictionary, e.g. in an EDS file).
    pub fn objects(&self) -> impl Iterator<Item = (u16, u8, &Value, Access)> + '_ {
        self.entries
            .iter()
            .map(|((i, s), e)| (*i, *s, &e.value, e.access))
    }

    /// Whether a segmented transfer is in progress (for tests and diagnostics).
    pub fn transfer_in_progress(&self) -> bool {
        self.transfer.is_some()
    }

    /// Serves an SDO request frame for `node`: `None` if the frame is not an SDO request to
    /// `node` or is a client abort (which gets no reply and ends any segmented transfer);
    /// else the reply, which is an abort when the request fails. Values of more than 4 bytes
    /// (and empty ones) are uploaded segmented; a download may be expedited or segmented.
    /// Abort codes: a segment out of turn or without a transfer 0x05040001, a toggle bit not
    /// alternated 0x05030000, block transfers 0x05040001, more data than indicated
    /// 0x06070012, less 0x06070013, a download longer than [`MAX_TRANSFER_LEN`] 0x05040005,
    /// a frame of the wrong length 0x08000000 (for object 0:0); the rest as
    /// [`ObjectDictionary::read`] and [`ObjectDictionary::write_bytes`].
    pub fn serve<F: Frame>(&mut self, node: NodeId, frame: &F) -> Option<Result<ServerAction<F>>> {
        if crate::standard_data_id(frame)? != SDO_REQUEST_BASE + u16::from(node.get()) {
            return None;
        }
        let (resp, written) = match SdoRequest::decode(frame) {
            Ok((_, SdoRequest::Abort { .. })) => {
                self.transfer = None;
                return None;
            }
            Ok((_, req)) => self.serve_request(req),
            Err(Error::SdoCommand {
                index, subindex, ..
            }) => {
                self.transfer = None;
                (abort(index, subindex, AbortCode::InvalidCommand), None)
            }
            // wrong length: no multiplexer can be trusted, answer for object 0:0
            Err(Error::Length { .. }) => {
                self.transfer = None;
                (abort(0, 0, AbortCode::GeneralError), None)
            }
            Err(e) => return Some(Err(e)),
        };
        Some(
            resp.encode(node)
                .map(|reply| ServerAction { reply, written }),
        )
    }

    /// Answers one decoded request (not an abort): the reply and the object written.
    fn serve_request(&mut self, req: SdoRequest) -> (SdoResponse, Option<(u16, u8)>) {
        // any initiate ends a transfer in progress (the client gave up on it)
        let transfer = self.transfer.take();
        match req {
            SdoRequest::Upload { index, subindex } => (self.initiate_upload(index, subindex), None),
            SdoRequest::Download {
                index,
                subindex,
                data,
            } => match self.write(index, subindex, &data) {
                Ok(_) => (
                    SdoResponse::Download { index, subindex },
                    Some((index, subindex)),
                ),
                Err(code) => (abort(index, subindex, code), None),
            },
            SdoRequest::InitiateDownload {
                index,
                subindex,
                size,
            } => (self.initiate_download(index, subindex, size), None),
            SdoRequest::UploadSegment { toggle } => (self.upload_segment(transfer, toggle), None),
            SdoRequest::DownloadSegment { toggle, last, data } => {
                self.download_segment(transfer, toggle, last, &data)
            }
            // handled by serve
            SdoRequest::Abort {
                index, subindex, ..
            } => (abort(index, subindex, AbortCode::GeneralError), None),
        }
    }

    fn initiate_upload(&mut self, index: u16, subindex: u8) -> SdoResponse {
        match self.read(index, subindex) {
            Ok(v) => match v.to_expedited() {
                Some(data) => SdoResponse::Upload {
                    index,
                    subindex,
                    data,
                },
                None => {
                    let data = v.to_bytes();
                    // at most MAX_TRANSFER_LEN for written values; an application value
                    // longer than 4 GiB cannot exist in practice, saturate anyway
                    let size = u32::try_from(data.len()).unwrap_or(u32::MAX);
                    self.transfer = Some(Transfer::Upload {
                        index,
                        subindex,
                        data,
                        sent: 0,
                        toggle: false,
                    });
                    SdoResponse::InitiateUpload {
                        index,
                        subindex,
                        size: Some(size),
                    }
                }
            },
            Err(code) => abort(index, subindex, code),
        }
    }

    fn initiate_download(&mut self, index: u16, subindex: u8, size: Option<u32>) -> SdoResponse {
        let e = match self.writable(index, subindex) {
            Ok(e) => e,
            Err(code) => return abort(index, subindex, code),
        };
        let size = size.map(|s| usize::try_from(s).unwrap_or(usize::MAX));
        if let Some(n) = size {
            if e.value.is_variable_length() {
                if n > MAX_TRANSFER_LEN {
                    return abort(index, subindex, AbortCode::OutOfMemory);
                }
            } else if n > e.value.len() {
                return abort(index, subindex, AbortCode::LengthTooHigh);
            } else if n < e.value.len() {
                return abort(index, subindex, AbortCode::LengthTooLow);
            }
        }
        self.transfer = Some(Transfer::Download {
            index,
            subindex,
            size,
            data: Vec::new(),
            toggle: false,
        });
        SdoResponse::Download { index, subindex }
    }

    fn upload_segment(&mut self, transfer: Option<Transfer>, toggle: bool) -> SdoResponse {
        let Some(Transfer::Upload {
            index,
            subindex,
            data,
            sent,
            toggle: expected,
        }) = transfer
        else {
            let (index, subindex) = transfer.map_or((0, 0), |t| t.object());
            return abort(index, subindex, AbortCode::InvalidCommand);
        };
        if toggle != expected {
            return abort(index, subindex, AbortCode::ToggleBit);
        }
        let end = (sent + 7).min(data.len());
        let chunk = data.get(sent..end).unwrap_or(&[]);
        let seg = SegmentData::new(chunk).unwrap_or(SegmentData {
            bytes: [0; 7],
            len: 0,
        });
        let last = end >= data.len();
        if !last {
            self.transfer = Some(Transfer::Upload {
                index,
                subindex,
                data,
                sent: end,
                toggle: !toggle,
            });
        }
        SdoResponse::UploadSegment {
            toggle,
            last,
            data: seg,
        }
    }

    fn download_segment(
        &mut self,
        transfer: Option<Transfer>,
        toggle: bool,
        last: bool,
        seg: &SegmentData,
    ) -> (SdoResponse, Option<(u16, u8)>) {
        let Some(Transfer::Download {
            index,
            subindex,
            size,
            mut data,
            toggle: expected,
        }) = transfer
        else {
            let (index, subindex) = transfer.map_or((0, 0), |t| t.object());
            return (abort(index, subindex, AbortCode::InvalidCommand), None);
        };
        if toggle != expected {
            return (abort(index, subindex, AbortCode::ToggleBit), None);
        }
        data.extend_from_slice(seg.as_bytes());
        if size.is_some_and(|n| data.len() > n) {
            return (abort(index, subindex, AbortCode::LengthTooHigh), None);
        }
        if data.len() > MAX_TRANSFER_LEN {
            return (abort(index, subindex, AbortCode::OutOfMemory), None);
        }
        if !last {
            self.transfer = Some(Transfer::Download {
                index,
                subindex,
                size,
                data,
                toggle: !toggle,
            });
            return (SdoResponse::DownloadSegment { toggle }, None);
        }
        if size.is_some_and(|n| data.len() < n) {
            return (abort(index, subindex, AbortCode::LengthTooLow), None);
        }
        match self.write_bytes(index, subindex, &data) {
            Ok(_) => (
                SdoResponse::DownloadSegment { toggle },
                Some((index, subindex)),
            ),
            Err(code) => (abort(index, subindex, code), None),
        }
    }
}

fn abort(index: u16, subindex: u8, code: AbortCode) -> SdoResponse {
    SdoResponse::Abort {
        index,
        subindex,
        code,
    }
}
