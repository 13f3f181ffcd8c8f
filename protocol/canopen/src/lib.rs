//! CANopen for ratebench: a CiA 301 subset (NMT, SYNC, heartbeat, EMCY, PDO, expedited and
//! segmented SDO), the CiA 406 encoder profile, an accelerometer PDO described by
//! configuration, and the CiA 402 drive profile, both the drive side and the master side.
//!
//! The crate does no IO and has no clock: frames go in and out as any
//! [`embedded_can::Frame`] (SocketCAN, slcan, a replayed log or an in-memory bus), and time,
//! where a rule needs it (heartbeat timeout, cyclic PDO timer, SDO timeout), is passed in by the
//! caller as a [`std::time::Duration`] since an epoch of the caller's choice.
//!
//! Decoders never panic on bad frames: a frame with the wrong COB-ID, length or content is an
//! [`Error`] that names the COB-ID, the value found and what was allowed.
//!
//! Modules:
//! - [`nmt`]: NMT commands and the node-side NMT state machine.
//! - [`sync`]: the SYNC message.
//! - [`heartbeat`]: heartbeat producer and consumer.
//! - [`emcy`]: emergency messages and error-code descriptions.
//! - [`pdo`]: PDO COB-IDs, configurable mappings, transmission types, and a node's PDO
//!   communication and mapping objects with CiA 301's dynamic mapping procedure
//!   ([`pdo::PdoSet`]).
//! - [`sdo`]: SDO codecs (expedited and segmented), abort codes, an [`sdo::ObjectDictionary`]
//!   server.
//! - [`client`]: an SDO client (expedited and segmented, with a timeout).
//! - [`boot`]: boot-up of nodes by the master (identity check, configuration, read-back).
//! - [`master`]: the master's own heartbeat producer.
//! - [`cia406`]: encoder profile.
//! - [`accel`]: accelerometer node with a configurable PDO layout.
//! - [`cia402`]: drive profile, drive-side and master-side state machines.
//!
//! # Crate features
//! None.

#![deny(missing_docs)]

pub mod accel;
pub mod boot;
pub mod cia402;
pub mod cia406;
pub mod client;
pub mod emcy;
mod error;
pub mod heartbeat;
pub mod master;
pub mod nmt;
pub mod pdo;
pub mod sdo;
pub mod sync;

pub use error::{Error, Result};

use embedded_can::{Frame, Id, StandardId};

/// A CANopen node-ID, 1..=127.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, serde::Deserialize)]
#[serde(try_from = "u8")]
pub struct NodeId(u8);

impl NodeId {
    /// A node-ID; `Err` unless `id` is in 1..=127.
    pub fn new(id: u8) -> Result<Self> {
        if (1..=127).contains(&id) {
            Ok(Self(id))
        } else {
            Err(Error::NodeId(id))
        }
    }

    /// The raw node-ID.
    pub fn get(self) -> u8 {
        self.0
    }
}

impl TryFrom<u8> for NodeId {
    type Error = Error;
    fn try_from(id: u8) -> Result<Self> {
        Self::new(id)
    }
}

impl core::fmt::Display for NodeId {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "{}", self.0)
    }
}

/// The 11-bit COB-ID of a data frame; `Err` for extended or remote frames.
pub fn cob_id<F: Frame>(frame: &F, what: &'static str) -> Result<u16> {
    match frame.id() {
        Id::Extended(id) => Err(Error::ExtendedId {
            what,
            id: id.as_raw(),
        }),
        Id::Standard(id) => {
            let id = id.as_raw();
            if frame.is_remote_frame() {
                Err(Error::RemoteFrame { what, id })
            } else {
                Ok(id)
            }
        }
    }
}

/// The COB-ID of a frame if it is a standard data frame, else `None` (for quick dispatch).
pub fn standard_data_id<F: Frame>(frame: &F) -> Option<u16> {
    match frame.id() {
        Id::Standard(id) if !frame.is_remote_frame() => Some(id.as_raw()),
        _ => None,
    }
}

/// Builds a standard data frame; `Err` if the id is above 0x7FF or the frame type refuses.
pub fn build_frame<F: Frame>(id: u16, data: &[u8]) -> Result<F> {
    let sid = StandardId::new(id).ok_or(Error::FrameBuild {
        id,
        len: data.len(),
    })?;
    F::new(sid, data).ok_or(Error::FrameBuild {
        id,
        len: data.len(),
    })
}

/// The node-ID in the low 7 bits of a COB-ID `base + node`, checked to be 1..=127.
pub(crate) fn node_of(
    id: u16,
    base: u16,
    what: &'static str,
    expected: &'static str,
) -> Result<NodeId> {
    if id > base && id <= base + 127 {
        // in range 1..=127, so the cast is exact
        NodeId::new((id - base) as u8)
    } else {
        Err(Error::WrongId { what, id, expected })
    }
}

/// One tick of a periodic timer (heartbeat producer, TPDO cyclic timer): whether it fires at
/// `now`. The first call fires; then it fires when `now` reaches the due time, and the next
/// one is due a period later, or a period after `now` if the caller fell a period behind.
/// Saturates instead of overflowing near [`std::time::Duration::MAX`].
pub(crate) fn periodic_due(
    next_due: &mut Option<std::time::Duration>,
    period: std::time::Duration,
    now: std::time::Duration,
) -> bool {
    match *next_due {
        Some(due) if now < due => false,
        Some(due) => {
            let next = due.saturating_add(period);
            *next_due = Some(if next <= now {
                now.saturating_add(period)
            } else {
                next
            });
            true
        }
        None => {
            *next_due = Some(now.saturating_add(period));
            true
        }
    }
}
