//! An SDO client (CiA 301 §7.2.4.3): expedited and segmented upload and download to one
//! server node, with a response timeout. A pure state machine: it has no IO and no clock; the
//! caller passes `now` (a [`Duration`] since its epoch) and the frames it receives, and sends
//! the frames the client returns.
//!
//! ```text
//! let first = client.start_upload(0x1008, 0, now)?;   // send `first`
//! // for every frame received:  client.on_frame(&frame, now)
//! // every few milliseconds:    client.poll(now)       (the timeout)
//! // both return a Step: a frame to send, and once the transfer ends its outcome
//! ```
//!
//! Errors name the node, the object and what went wrong, e.g.
//! `node 1: 0x1600 sub 1: SDO abort 0x06040041 (object cannot be mapped to the PDO)`.

use crate::sdo::{
    AbortCode, ExpeditedData, MAX_TRANSFER_LEN, SDO_REPLY_BASE, SdoRequest, SdoResponse,
    SegmentData,
};
use crate::{Error, NodeId, standard_data_id};
use embedded_can::Frame;
use std::time::Duration;

/// Why an SDO transfer failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum SdoErrorKind {
    /// The server aborted the transfer.
    #[error("SDO abort {0}")]
    Abort(AbortCode),
    /// No reply within the timeout; the client sent abort 0x05040000.
    #[error("SDO timeout: no reply within {timeout_ms} ms")]
    Timeout {
        /// The client's timeout.
        timeout_ms: u128,
    },
    /// The server broke the protocol; the client aborted with `code`.
    #[error("SDO protocol error: {what}; the client aborted with {code}")]
    Protocol {
        /// What the server sent that was wrong.
        what: String,
        /// The code the client aborted with.
        code: AbortCode,
    },
    /// The data does not fit: longer than [`MAX_TRANSFER_LEN`] or than a u32 size.
    #[error("SDO data of {len} bytes is too long, allowed at most {max}")]
    TooLong {
        /// Bytes given or received.
        len: usize,
        /// The limit.
        max: usize,
    },
    /// A transfer was started while another one is in progress.
    #[error("SDO client busy with {busy_index:#06x} sub {busy_subindex}")]
    Busy {
        /// Object of the transfer in progress.
        busy_index: u16,
        /// Its subindex.
        busy_subindex: u8,
    },
    /// A frame could not be built.
    #[error("SDO frame: {0}")]
    Frame(Error),
}

/// A failed SDO transfer: the node, the object and why.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("node {node}: {index:#06x} sub {subindex}: {kind}")]
pub struct SdoError {
    /// The server node.
    pub node: NodeId,
    /// Object index.
    pub index: u16,
    /// Object subindex.
    pub subindex: u8,
    /// What went wrong.
    pub kind: SdoErrorKind,
}

impl SdoError {
    /// The server's abort code if the server aborted.
    pub fn abort_code(&self) -> Option<AbortCode> {
        match self.kind {
            SdoErrorKind::Abort(c) => Some(c),
            _ => None,
        }
    }
}

/// A finished transfer.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Transferred {
    /// The bytes read (expedited with the size not indicated: all 4 bytes).
    Uploaded(Vec<u8>),
    /// The server confirmed the write.
    Downloaded,
}

/// What the caller does after handing the client a frame or the time: send `send` if any,
/// and if `done` is set the transfer has ended with that outcome.
#[derive(Debug, Clone, PartialEq)]
pub struct Step<F> {
    /// A frame to send to the server.
    pub send: Option<F>,
    /// The outcome, once the transfer has ended.
    pub done: Option<Result<Transferred, SdoError>>,
}

#[derive(Debug, Clone, PartialEq, Eq)]
enum State {
    Idle,
    /// Initiate upload sent.
    UploadInit,
    /// Segmented upload: waiting for the segment with toggle `toggle`.
    Uploading {
        toggle: bool,
        size: Option<usize>,
        data: Vec<u8>,
    },
    /// Expedited download sent.
    DownloadExpedited,
    /// Segmented initiate sent.
    DownloadInit {
        data: Vec<u8>,
    },
    /// Segment `sent..end` sent with toggle `toggle`, waiting for its confirmation.
    Downloading {
        data: Vec<u8>,
        end: usize,
        toggle: bool,
    },
}

/// An SDO client for one server node, one transfer at a time.
#[derive(Debug, Clone)]
pub struct SdoClient {
    node: NodeId,
    timeout: Duration,
    state: State,
    index: u16,
    subindex: u8,
    /// When the last request was sent (the timeout runs from it).
    sent_at: Duration,
    /// Request frames sent in this client's life (for round-trip counts).
    requests: u64,
}

impl SdoClient {
    /// A client for `node`'s default SDO server, failing a transfer when a reply takes longer
    /// than `timeout`.
    pub fn new(node: NodeId, timeout: Duration) -> Self {
        Self {
            node,
            timeout,
            state: State::Idle,
            index: 0,
            subindex: 0,
            sent_at: Duration::ZERO,
            requests: 0,
        }
    }

    /// The server node.
    pub fn node(&self) -> NodeId {
        self.node
    }

    /// Whether a transfer is in progress.
    pub fn is_busy(&self) -> bool {
        self.state != State::Idle
    }

    /// The number of request frames sent so far (each one is a round trip).
    pub fn requests_sent(&self) -> u64 {
        self.requests
    }

    fn error(&self, kind: SdoErrorKind) -> SdoError {
        SdoError {
            node: self.node,
            index: self.index,
            subindex: self.subindex,
            kind,
        }
    }

    fn encode<F: Frame>(&mut self, req: SdoRequest, now: Duration) -> Result<F, SdoError> {
        let f = req
            .encode(self.node)
            .map_err(|e| self.error(SdoErrorKind::Frame(e)))?;
        self.sent_at = now;
        self.requests += 1;
        Ok(f)
    }

    fn start(&mut self, index: u16, subindex: u8) -> Result<(), SdoError> {
        if self.is_busy() {
            return Err(SdoError {
                node: self.node,
                index,
                subindex,
                kind: SdoErrorKind::Busy {
                    busy_index: self.index,
                    busy_subindex: self.subindex,
                },
            });
        }
        self.index = index;
        self.subindex = subindex;
        Ok(())
    }

    /// Starts a read of `index:subindex`; returns the request frame to send.
    pub fn start_upload<F: Frame>(
        &mut self,
        index: u16,
        subindex: u8,
        now: Duration,
    ) -> Result<F, SdoError> {
        self.start(index, subindex)?;
        let f = self.encode(SdoRequest::Upload { index, subindex }, now)?;
        self.state = State::UploadInit;
        Ok(f)
    }

    /// Starts a write of `data` to `index:subindex`, expedited for 1..=4 bytes, else
    /// segmented with the size indicated; returns the first request frame to send.
    pub fn start_download<F: Frame>(
        &mut self,
        index: u16,
        subindex: u8,
        data: &[u8],
        now: Duration,
    ) -> Result<F, SdoError> {
        self.start(index, subindex)?;
        if data.len() > MAX_TRANSFER_LEN {
            return Err(self.error(SdoErrorKind::TooLong {
                len: data.len(),
                max: MAX_TRANSFER_LEN,
            }));
        }
        if let Ok(exp) = ExpeditedData::new(data) {
            let f = self.encode(
                SdoRequest::Download {
                    index,
                    subindex,
                    data: exp,
                },
                now,
            )?;
            self.state = State::DownloadExpedited;
            return Ok(f);
        }
        // at most MAX_TRANSFER_LEN, so it fits a u32
        let size = u32::try_from(data.len()).unwrap_or(u32::MAX);
        let f = self.encode(
            SdoRequest::InitiateDownload {
                index,
                subindex,
                size: Some(size),
            },
            now,
        )?;
        self.state = State::DownloadInit {
            data: data.to_vec(),
        };
        Ok(f)
    }

    fn finish<F>(&mut self, send: Option<F>, done: Result<Transferred, SdoError>) -> Step<F> {
        self.state = State::Idle;
        Step {
            send,
            done: Some(done),
        }
    }

    /// Ends the transfer with a protocol error, aborting it towards the server with `code`.
    fn protocol<F: Frame>(&mut self, what: String, code: AbortCode) -> Step<F> {
        let abort = SdoRequest::Abort {
            index: self.index,
            subindex: self.subindex,
            code,
        };
        let send = abort.encode(self.node).ok();
        let err = self.error(SdoErrorKind::Protocol { what, code });
        self.finish(send, Err(err))
    }

    fn next<F: Frame>(&mut self, req: SdoRequest, state: State, now: Duration) -> Step<F> {
        match self.encode(req, now) {
            Ok(f) => {
                self.state = state;
                Step {
                    send: Some(f),
                    done: None,
                }
            }
            Err(e) => self.finish(None, Err(e)),
        }
    }

    /// Sends the segment of `data` that starts at `start` with toggle `toggle`.
    fn send_segment<F: Frame>(
        &mut self,
        data: Vec<u8>,
        start: usize,
        toggle: bool,
        now: Duration,
    ) -> Step<F> {
        let end = (start + 7).min(data.len());
        let seg = match SegmentData::new(data.get(start..end).unwrap_or(&[])) {
            Ok(s) => s,
            Err(e) => {
                let err = self.error(SdoErrorKind::Frame(e));
                return self.finish(None, Err(err));
            }
        };
        let last = end >= data.len();
        self.next(
            SdoRequest::DownloadSegment {
                toggle,
                last,
                data: seg,
            },
            State::Downloading { data, end, toggle },
            now,
        )
    }

    /// Handles a received frame at `now`: `None` if it is not an SDO reply from this server,
    /// no transfer is in progress, or it is a stale reply (an initiate reply or abort for
    /// another object than the one being initiated, or an initiate reply of the other kind:
    /// a download confirmed during an upload's initiation, or the reverse); else the next
    /// step. A reply of the wrong
    /// kind, a toggle bit not alternated or a length beyond the indicated size ends the
    /// transfer with a protocol error and an abort frame to send.
    pub fn on_frame<F: Frame>(&mut self, frame: &F, now: Duration) -> Option<Step<F>> {
        if standard_data_id(frame)? != SDO_REPLY_BASE + u16::from(self.node.get()) {
            return None;
        }
        if !self.is_busy() {
            return None;
        }
        let resp = match SdoResponse::decode(frame) {
            Ok((_, r)) => r,
            Err(e) => {
                return Some(self.protocol(e.to_string(), AbortCode::InvalidCommand));
            }
        };
        let (want_i, want_s) = (self.index, self.subindex);
        // waiting for an initiate reply: one for another object is a stale reply to a
        // transfer given up on (timeout, cancel), not an answer; the timeout still runs
        let initiating = matches!(
            self.state,
            State::UploadInit | State::DownloadExpedited | State::DownloadInit { .. }
        );
        let object = match resp {
            SdoResponse::Upload {
                index, subindex, ..
            }
            | SdoResponse::InitiateUpload {
                index, subindex, ..
            }
            | SdoResponse::Download { index, subindex }
            | SdoResponse::Abort {
                index, subindex, ..
            } => Some((index, subindex)),
            SdoResponse::UploadSegment { .. } | SdoResponse::DownloadSegment { .. } => None,
        };
        // ... and so is one of the other kind (a download confirmed while an upload is
        // initiated, or the reverse): the late reply to a write that timed out and was sent
        // again, whose first reply was taken, arriving during the read back of that object
        let other_kind = matches!(
            (&self.state, &resp),
            (State::UploadInit, SdoResponse::Download { .. })
                | (
                    State::DownloadExpedited | State::DownloadInit { .. },
                    SdoResponse::Upload { .. } | SdoResponse::InitiateUpload { .. },
                )
        );
        if initiating && (other_kind || object.is_some_and(|o| o != (want_i, want_s))) {
            return None;
        }
        Some(self.on_reply(resp, now))
    }

    /// The next step on `resp`, a reply for the transfer in progress.
    fn on_reply<F: Frame>(&mut self, resp: SdoResponse, now: Duration) -> Step<F> {
        let (want_i, want_s) = (self.index, self.subindex);
        let state = core::mem::replace(&mut self.state, State::Idle);
        match (state, resp) {
            // an abort ends any transfer; the server names the object it was transferring
            (_, SdoResponse::Abort { code, .. }) => {
                let err = self.error(SdoErrorKind::Abort(code));
                self.finish(None, Err(err))
            }
            (
                State::UploadInit,
                SdoResponse::Upload {
                    index,
                    subindex,
                    data,
                },
            ) if (index, subindex) == (want_i, want_s) => {
                self.finish(None, Ok(Transferred::Uploaded(data.as_bytes().to_vec())))
            }
            (
                State::UploadInit,
                SdoResponse::InitiateUpload {
                    index,
                    subindex,
                    size,
                },
            ) if (index, subindex) == (want_i, want_s) => self.initiate_upload(size, now),
            (
                State::Uploading {
                    toggle,
                    size,
                    mut data,
                },
                SdoResponse::UploadSegment {
                    toggle: t,
                    last,
                    data: seg,
                },
            ) => {
                if t != toggle {
                    return self.protocol(
                        format!(
                            "upload segment with toggle {}, expected {}",
                            u8::from(t),
                            u8::from(toggle)
                        ),
                        AbortCode::ToggleBit,
                    );
                }
                data.extend_from_slice(seg.as_bytes());
                let limit = size.unwrap_or(MAX_TRANSFER_LEN);
                if data.len() > limit {
                    return self.protocol(
                        format!(
                            "{} bytes received, {limit} indicated or allowed",
                            data.len()
                        ),
                        AbortCode::LengthTooHigh,
                    );
                }
                if !last {
                    return self.next(
                        SdoRequest::UploadSegment { toggle: !toggle },
                        State::Uploading {
                            toggle: !toggle,
                            size,
                            data,
                        },
                        now,
                    );
                }
                if let Some(n) = size.filter(|&n| n != data.len()) {
                    return self.protocol(
                        format!("{} bytes received, {n} indicated", data.len()),
                        AbortCode::LengthTooLow,
                    );
                }
                self.finish(None, Ok(Transferred::Uploaded(data)))
            }
            (State::DownloadExpedited, SdoResponse::Download { index, subindex })
                if (index, subindex) == (want_i, want_s) =>
            {
                self.finish(None, Ok(Transferred::Downloaded))
            }
            (State::DownloadInit { data }, SdoResponse::Download { index, subindex })
                if (index, subindex) == (want_i, want_s) =>
            {
                self.send_segment(data, 0, false, now)
            }
            (
                State::Downloading { data, end, toggle },
                SdoResponse::DownloadSegment { toggle: t },
            ) => self.download_confirmed(data, end, toggle, t, now),
            (state, resp) => {
                let what = format!("unexpected reply {resp:?} in state {}", state_name(&state));
                self.protocol(what, AbortCode::InvalidCommand)
            }
        }
    }

    /// The reply to an initiate upload, `size` bytes indicated: upload the first segment.
    fn initiate_upload<F: Frame>(&mut self, size: Option<u32>, now: Duration) -> Step<F> {
        let size = size.map(|s| usize::try_from(s).unwrap_or(usize::MAX));
        if let Some(n) = size.filter(|&n| n > MAX_TRANSFER_LEN) {
            return self.protocol(
                format!("server announces {n} bytes, at most {MAX_TRANSFER_LEN} taken"),
                AbortCode::OutOfMemory,
            );
        }
        self.next(
            SdoRequest::UploadSegment { toggle: false },
            State::Uploading {
                toggle: false,
                size,
                data: Vec::new(),
            },
            now,
        )
    }

    /// The server confirmed a download segment with toggle `t`: send the next one after
    /// `end` of `data`, or end the transfer.
    fn download_confirmed<F: Frame>(
        &mut self,
        data: Vec<u8>,
        end: usize,
        toggle: bool,
        t: bool,
        now: Duration,
    ) -> Step<F> {
        if t != toggle {
            return self.protocol(
                format!(
                    "download segment confirmed with toggle {}, expected {}",
                    u8::from(t),
                    u8::from(toggle)
                ),
                AbortCode::ToggleBit,
            );
        }
        if end >= data.len() {
            self.finish(None, Ok(Transferred::Downloaded))
        } else {
            self.send_segment(data, end, !toggle, now)
        }
    }

    /// At `now`: if the reply is overdue, the transfer ends with a timeout and the client
    /// sends abort 0x05040000; else `None`.
    pub fn poll<F: Frame>(&mut self, now: Duration) -> Option<Step<F>> {
        if !self.is_busy() || now.saturating_sub(self.sent_at) <= self.timeout {
            return None;
        }
        let abort = SdoRequest::Abort {
            index: self.index,
            subindex: self.subindex,
            code: AbortCode::Timeout,
        };
        let send = abort.encode(self.node).ok();
        let err = self.error(SdoErrorKind::Timeout {
            timeout_ms: self.timeout.as_millis(),
        });
        Some(self.finish(send, Err(err)))
    }

    /// Gives up a transfer in progress (e.g. the node went away); the abort frame to send, with
    /// `code`, or `None` if idle.
    pub fn cancel<F: Frame>(&mut self, code: AbortCode) -> Option<F> {
        if !self.is_busy() {
            return None;
        }
        self.state = State::Idle;
        SdoRequest::Abort {
            index: self.index,
            subindex: self.subindex,
            code,
        }
        .encode(self.node)
        .ok()
    }
}

fn state_name(s: &State) -> &'static str {
    match s {
        State::Idle => "idle",
        State::UploadInit => "upload initiated",
        State::Uploading { .. } => "segmented upload",
        State::DownloadExpedited => "expedited download",
        State::DownloadInit { .. } => "segmented download initiated",
        State::Downloading { .. } => "segmented download",
    }
}
