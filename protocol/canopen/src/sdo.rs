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

mod abort;
mod server;
mod value;

use crate::{Error, NodeId, Result, build_frame, cob_id};
use embedded_can::Frame;
use std::time::Duration;

/// Base COB-ID of SDO requests (client → server).
pub const SDO_REQUEST_BASE: u16 = 0x600;
/// Base COB-ID of SDO replies (server → client).
pub const SDO_REPLY_BASE: u16 = 0x580;

pub use abort::AbortCode;
pub use server::{Access, ObjectDictionary, ServerAction};
pub use value::{MAX_TRANSFER_LEN, Value};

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

fn abort(index: u16, subindex: u8, code: AbortCode) -> SdoResponse {
    SdoResponse::Abort {
        index,
        subindex,
        code,
    }
}
