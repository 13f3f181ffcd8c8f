//! The SDO server side: an object dictionary of typed values with access rights and ranges,
//! serving expedited and segmented transfers.

use super::{
    AbortCode, ExpeditedData, MAX_TRANSFER_LEN, SDO_REQUEST_BASE, SdoRequest, SdoResponse,
    SegmentData, Value, abort,
};
use crate::{Error, NodeId, Result};
use embedded_can::Frame;
use std::collections::BTreeMap;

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
