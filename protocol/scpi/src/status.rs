//! The IEEE 488.2 status model: the Standard Event Status Register and its enable mask, the
//! Status Byte and the Service Request Enable mask, and SCPI's error queue.

use std::collections::VecDeque;

use crate::error::{Code, Error};

/// Standard Event Status Register bits (IEEE 488.2 §11.5.1).
pub mod esr {
    /// Operation complete (`*OPC`).
    pub const OPC: u8 = 0x01;
    /// Request control (unused here).
    pub const RQC: u8 = 0x02;
    /// Query error (-400..=-499).
    pub const QYE: u8 = 0x04;
    /// Device-dependent error (-300..=-399 and positive codes).
    pub const DDE: u8 = 0x08;
    /// Execution error (-200..=-299).
    pub const EXE: u8 = 0x10;
    /// Command error (-100..=-199).
    pub const CME: u8 = 0x20;
    /// User request (unused here).
    pub const URQ: u8 = 0x40;
    /// Power on.
    pub const PON: u8 = 0x80;
}

/// Status Byte bits (IEEE 488.2 §11.2, SCPI-99's use of bits 2, 3 and 7).
pub mod stb {
    /// Error/event queue not empty (SCPI).
    pub const EAV: u8 = 0x04;
    /// Questionable status summary (SCPI), from the device.
    pub const QUES: u8 = 0x08;
    /// Message available in the output queue.
    pub const MAV: u8 = 0x10;
    /// Event status: `ESR & ESE != 0`.
    pub const ESB: u8 = 0x20;
    /// Master summary status: `STB & SRE` (bit 6 excluded) is not 0.
    pub const MSS: u8 = 0x40;
    /// Operation status summary (SCPI), from the device.
    pub const OPER: u8 = 0x80;
    /// The bits a device may set itself (0, 1, 3, 7).
    pub const DEVICE: u8 = 0x01 | 0x02 | QUES | OPER;
}

/// The default error queue length (SCPI-99 asks for at least 2).
pub const DEFAULT_QUEUE: usize = 16;

/// Status registers and the error queue of one SCPI session.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Status {
    esr: u8,
    ese: u8,
    sre: u8,
    queue: VecDeque<Error>,
    capacity: usize,
    errors_total: u64,
}

impl Default for Status {
    fn default() -> Self {
        Status::new(DEFAULT_QUEUE)
    }
}

impl Status {
    /// Cleared registers and an empty queue of `capacity` entries (at least 2).
    pub fn new(capacity: usize) -> Self {
        let capacity = capacity.max(2);
        Status {
            esr: 0,
            ese: 0,
            sre: 0,
            queue: VecDeque::with_capacity(capacity),
            capacity,
            errors_total: 0,
        }
    }

    /// Queues an error and sets its class's ESR bit. A full queue keeps its oldest entries:
    /// its last entry becomes -350 "Queue overflow" and the newer errors are discarded
    /// (SCPI-99 §21.8.1).
    pub fn push_error(&mut self, e: Error) {
        if e.code == Code::NO_ERROR {
            return;
        }
        self.esr |= e.code.esr_bit();
        self.errors_total = self.errors_total.saturating_add(1);
        if self.queue.len() < self.capacity {
            self.queue.push_back(e);
            return;
        }
        if let Some(last) = self.queue.back_mut()
            && last.code != Code::QUEUE_OVERFLOW
        {
            *last = Error::bare(Code::QUEUE_OVERFLOW);
            self.esr |= Code::QUEUE_OVERFLOW.esr_bit();
        }
    }

    /// The oldest error, removed from the queue; 0, "No error" when it is empty.
    pub fn pop_error(&mut self) -> Error {
        self.queue
            .pop_front()
            .unwrap_or_else(|| Error::bare(Code::NO_ERROR))
    }

    /// Errors pushed since the session began, including those the queue discarded and
    /// those read or cleared since (for a server's error counter).
    pub fn errors_total(&self) -> u64 {
        self.errors_total
    }

    /// Errors in the queue.
    pub fn error_count(&self) -> usize {
        self.queue.len()
    }

    /// The queue's length.
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Sets event bits in the ESR (e.g. [`esr::OPC`]).
    pub fn set_event(&mut self, bits: u8) {
        self.esr |= bits;
    }

    /// The ESR, unchanged.
    pub fn esr(&self) -> u8 {
        self.esr
    }

    /// `*ESR?`: the ESR, then cleared.
    pub fn take_esr(&mut self) -> u8 {
        core::mem::take(&mut self.esr)
    }

    /// The Standard Event Status Enable mask (`*ESE`).
    pub fn ese(&self) -> u8 {
        self.ese
    }

    /// Sets the ESE mask.
    pub fn set_ese(&mut self, mask: u8) {
        self.ese = mask;
    }

    /// The Service Request Enable mask (`*SRE`); bit 6 is always 0.
    pub fn sre(&self) -> u8 {
        self.sre
    }

    /// Sets the SRE mask (bit 6 is ignored, IEEE 488.2 §11.3.2.3).
    pub fn set_sre(&mut self, mask: u8) {
        self.sre = mask & !stb::MSS;
    }

    /// The Status Byte with the device's own summary bits `device` (only
    /// [`stb::DEVICE`] bits are taken): EAV from the queue, ESB from ESR & ESE, MSS from the
    /// rest & SRE. MAV is 0: responses are returned, not queued.
    pub fn stb(&self, device: u8) -> u8 {
        let mut s = device & stb::DEVICE;
        if !self.queue.is_empty() {
            s |= stb::EAV;
        }
        if self.esr & self.ese != 0 {
            s |= stb::ESB;
        }
        if s & self.sre != 0 {
            s |= stb::MSS;
        }
        s
    }

    /// `*CLS`: clears the ESR and the error queue (not the enable masks).
    pub fn clear(&mut self) {
        self.esr = 0;
        self.queue.clear();
    }
}
