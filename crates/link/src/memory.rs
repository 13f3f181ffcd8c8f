//! An in-memory CAN bus: every port sees every frame sent by the other ports, as on a wire.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use socketcan::CanFrame;
use tokio::sync::broadcast;

use crate::can::{CanRx, CanTx};

/// A frame on the memory bus, with the port that sent it (ports do not hear themselves, like a
/// SocketCAN raw socket without `CAN_RAW_RECV_OWN_MSGS`) and the instant it was sent: as on a
/// wire, every port receives it at that instant, however late its task reads it.
#[derive(Debug, Clone)]
pub(crate) struct BusFrame {
    pub(crate) from: u64,
    pub(crate) frame: CanFrame,
    pub(crate) at: tokio::time::Instant,
}

/// An in-memory CAN bus. Clone it to share; [`MemoryBus::open`] attaches a port.
///
/// A receiver that falls more than `capacity` frames behind loses the oldest; the loss is
/// reported as [`CanEvent::Lost`](crate::CanEvent::Lost), never hidden.
#[derive(Debug, Clone)]
pub struct MemoryBus {
    tx: broadcast::Sender<BusFrame>,
    next_port: Arc<AtomicU64>,
    name: Arc<str>,
}

impl MemoryBus {
    /// A bus named `name` (for logs) that buffers up to `capacity` frames per receiver.
    pub fn new(name: &str, capacity: usize) -> Self {
        let (tx, _) = broadcast::channel(capacity.max(1));
        MemoryBus {
            tx,
            next_port: Arc::new(AtomicU64::new(1)),
            name: name.into(),
        }
    }

    /// Attaches a port: its sending and receiving halves.
    pub fn open(&self) -> (CanTx, CanRx) {
        let id = self.next_port.fetch_add(1, Ordering::Relaxed);
        let name = format!("mem:{}#{id}", self.name);
        (
            CanTx::memory(id, self.tx.clone(), name.clone()),
            CanRx::memory(id, self.tx.subscribe(), name),
        )
    }

    /// A port that only listens (a bus monitor, like `candump`).
    pub fn monitor(&self) -> CanRx {
        let id = self.next_port.fetch_add(1, Ordering::Relaxed);
        CanRx::memory(id, self.tx.subscribe(), format!("mem:{}#{id}", self.name))
    }
}
