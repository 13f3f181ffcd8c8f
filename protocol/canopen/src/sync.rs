//! The SYNC message (COB-ID 0x080), with the optional counter byte of CiA 301.

use crate::{Error, Result, build_frame, cob_id};
use embedded_can::Frame;

/// COB-ID of SYNC.
pub const SYNC_COB_ID: u16 = 0x080;

/// A SYNC message.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Sync {
    /// The counter, 1..=240, if the producer sends one.
    pub counter: Option<u8>,
}

impl Sync {
    /// Decodes a SYNC frame (0 data bytes, or 1 with the counter).
    pub fn decode<F: Frame>(frame: &F) -> Result<Self> {
        const WHAT: &str = "SYNC";
        let id = cob_id(frame, WHAT)?;
        if id != SYNC_COB_ID {
            return Err(Error::WrongId {
                what: WHAT,
                id,
                expected: "0x080",
            });
        }
        match frame.data() {
            [] => Ok(Self { counter: None }),
            [c] if (1..=240).contains(c) => Ok(Self { counter: Some(*c) }),
            [c] => Err(Error::SyncCounter(*c)),
            d => Err(Error::Length {
                what: WHAT,
                id,
                len: d.len(),
                expected: "0 or 1",
            }),
        }
    }

    /// Encodes the SYNC frame.
    pub fn encode<F: Frame>(&self) -> Result<F> {
        match self.counter {
            None => build_frame(SYNC_COB_ID, &[]),
            Some(c) if (1..=240).contains(&c) => build_frame(SYNC_COB_ID, &[c]),
            Some(c) => Err(Error::SyncCounter(c)),
        }
    }
}
