//! A tap on the service's CAN link for a device under test: the frames of a set of COB-IDs,
//! each with the service's own receipt stamp, handed to one subscriber in the same process
//! (`ratebench sequence run` reading a `canopen-tpdo` DUT).
//!
//! The CAN reader offers every frame to the tap after it has stamped it (the stamp its own
//! samples get, under the store's lock, and the receipt instant it came from), whatever the
//! dispatcher made of it; the tap passes on
//! those whose standard COB-ID the subscriber asked for. It never blocks the reader: a
//! subscriber that falls [`TAP_CAPACITY`] frames behind loses the newest, counted in
//! [`TapReceiver::dropped`]. A tap with no subscriber costs one uncontended lock per frame.
//!
//! A subscriber that names the DUT's node ([`CanTap::subscribe_node`]) also gets the node's
//! EMCYs, and while its receiver lives the service takes that node's EMCYs as the DUT's: not a
//! fault of the table, so no quick stop; counted in `ratebench_dut_emcy_total{class}`, logged,
//! and shown in `/status` (`dut_emcy`). See the CAN reader (`runtime::can`) for the rules.
//!
//! ```no_run
//! # async fn f(mut links: ratebench_service::links::Links) {
//! use ratebench_service::dut_tap::CanTap;
//! let tap = CanTap::new();
//! links.can_tap = Some(tap.clone());
//! let mut rx = tap.subscribe([0x1B0]);
//! // ... start the service with `links` ...
//! while let Some(f) = rx.recv().await {
//!     let _ = (f.frame, f.t_us, f.at);
//! }
//! # }
//! ```

use std::collections::BTreeSet;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use socketcan::CanFrame;
use tokio::sync::mpsc;

/// Frames a subscriber may fall behind before the newest are dropped (and counted).
pub const TAP_CAPACITY: usize = 8192;

/// One frame the tap passed on.
#[derive(Debug, Clone, Copy)]
pub struct TappedFrame {
    /// The frame.
    pub frame: CanFrame,
    /// The service's stamp, µs since its epoch: the one its own CAN samples get (the receipt,
    /// but never before the end of a window the store has already cut).
    pub t_us: u64,
    /// The receipt instant the stamp was taken from (the link's, on the host's monotonic
    /// clock; increasing frame by frame), to place the frame on another time base of the
    /// same process.
    pub at: std::time::Instant,
}

struct Subscriber {
    ids: BTreeSet<u16>,
    /// The DUT's node-ID, when the subscriber declared it ([`CanTap::subscribe_node`]).
    node: Option<u8>,
    tx: mpsc::Sender<TappedFrame>,
    dropped: Arc<AtomicU64>,
}

/// The hook the service's CAN reader offers its frames to (put it in
/// [`crate::links::Links::can_tap`]); clone it to subscribe from elsewhere. One subscriber
/// at a time: a new subscription replaces the last.
#[derive(Clone, Default)]
pub struct CanTap {
    inner: Arc<Mutex<Option<Subscriber>>>,
}

impl std::fmt::Debug for CanTap {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let ids = self
            .lock()
            .as_ref()
            .map(|s| s.ids.iter().copied().collect::<Vec<_>>());
        f.debug_struct("CanTap").field("ids", &ids).finish()
    }
}

/// The subscriber's end: the frames of its COB-IDs, in the order the reader stamped them.
#[derive(Debug)]
pub struct TapReceiver {
    rx: mpsc::Receiver<TappedFrame>,
    dropped: Arc<AtomicU64>,
}

impl TapReceiver {
    /// The next frame (`None` once the tap is gone or the subscription replaced).
    pub async fn recv(&mut self) -> Option<TappedFrame> {
        self.rx.recv().await
    }

    /// A frame if one is waiting.
    pub fn try_recv(&mut self) -> Option<TappedFrame> {
        self.rx.try_recv().ok()
    }

    /// Frames dropped because this receiver fell [`TAP_CAPACITY`] behind.
    pub fn dropped(&self) -> u64 {
        self.dropped.load(Ordering::Relaxed)
    }
}

impl CanTap {
    /// A tap with no subscriber.
    pub fn new() -> Self {
        Self::default()
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Option<Subscriber>> {
        self.inner.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Subscribes to the frames of the standard COB-IDs `ids` (replacing any earlier
    /// subscription, whose receiver then ends).
    pub fn subscribe(&self, ids: impl IntoIterator<Item = u16>) -> TapReceiver {
        self.subscribe_with(None, ids.into_iter().collect())
    }

    /// Subscribes, as [`CanTap::subscribe`], to `ids` and to the EMCY of the DUT's `node`
    /// (COB-ID 0x080 + node), and declares `node` the DUT's while the receiver lives: the
    /// service's CAN reader then takes that node's EMCYs as the DUT's (counted, logged and
    /// passed on, no quick stop; see [`CanTap::is_dut_node`]).
    pub fn subscribe_node(&self, node: u8, ids: impl IntoIterator<Item = u16>) -> TapReceiver {
        let mut ids: BTreeSet<u16> = ids.into_iter().collect();
        ids.insert(ratebench_canopen::emcy::EMCY_BASE + u16::from(node));
        self.subscribe_with(Some(node), ids)
    }

    fn subscribe_with(&self, node: Option<u8>, ids: BTreeSet<u16>) -> TapReceiver {
        let (tx, rx) = mpsc::channel(TAP_CAPACITY);
        let dropped = Arc::new(AtomicU64::new(0));
        *self.lock() = Some(Subscriber {
            ids,
            node,
            tx,
            dropped: dropped.clone(),
        });
        TapReceiver { rx, dropped }
    }

    /// Whether `node` is the DUT's: declared by a subscription ([`CanTap::subscribe_node`])
    /// whose receiver is still alive. Once the receiver is dropped (the sequence run is
    /// over) or the subscription replaced, the node is nobody's again.
    pub fn is_dut_node(&self, node: u8) -> bool {
        self.lock()
            .as_ref()
            .is_some_and(|s| s.node == Some(node) && !s.tx.is_closed())
    }

    /// Ends the subscription, if any.
    pub fn unsubscribe(&self) {
        *self.lock() = None;
    }

    /// Offers a frame stamped `t_us`, received at `at`: passed on if its COB-ID is
    /// subscribed to. Called by the service's CAN reader (public for tests and other
    /// in-process links); never blocks.
    pub fn offer(&self, frame: &CanFrame, t_us: u64, at: std::time::Instant) {
        let Some(id) = ratebench_canopen::standard_data_id(frame) else {
            return;
        };
        let mut g = self.lock();
        let Some(s) = g.as_ref() else { return };
        if !s.ids.contains(&id) {
            return;
        }
        let f = TappedFrame {
            frame: *frame,
            t_us,
            at,
        };
        match s.tx.try_send(f) {
            Ok(()) => {}
            Err(mpsc::error::TrySendError::Full(_)) => {
                s.dropped.fetch_add(1, Ordering::Relaxed);
            }
            // The subscriber is gone: forget it.
            Err(mpsc::error::TrySendError::Closed(_)) => *g = None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use embedded_can::{Frame, StandardId};

    fn frame(id: u16, byte: u8) -> CanFrame {
        CanFrame::new(StandardId::new(id).unwrap(), &[byte]).unwrap()
    }

    #[test]
    fn only_the_subscribed_ids_pass_with_their_stamps_and_overflow_is_counted() {
        let tap = CanTap::new();
        let at = std::time::Instant::now();
        // No subscriber: nothing happens.
        tap.offer(&frame(0x1B0, 0), 1, at);
        let mut rx = tap.subscribe([0x1B0, 0x2B0]);
        tap.offer(&frame(0x1B0, 1), 10, at);
        tap.offer(&frame(0x181, 2), 11, at);
        tap.offer(&frame(0x2B0, 3), 12, at);
        let a = rx.try_recv().unwrap();
        assert_eq!((a.frame.data(), a.t_us), (&[1u8][..], 10));
        let b = rx.try_recv().unwrap();
        assert_eq!((b.frame.data(), b.t_us), (&[3u8][..], 12));
        assert!(rx.try_recv().is_none(), "0x181 is not subscribed");
        for i in 0..TAP_CAPACITY + 5 {
            tap.offer(&frame(0x1B0, 0), i as u64, at);
        }
        assert_eq!(rx.dropped(), 5);
        // A new subscription ends the old receiver; a dropped receiver is forgotten.
        let rx2 = tap.subscribe([0x1B0]);
        let mut n = 0;
        while rx.try_recv().is_some() {
            n += 1;
        }
        assert_eq!(n, TAP_CAPACITY);
        drop(rx2);
        tap.offer(&frame(0x1B0, 0), 1, at);
        assert!(tap.lock().is_none());
    }

    #[test]
    fn a_node_subscription_passes_its_emcy_and_names_the_dut_while_it_lives() {
        let tap = CanTap::new();
        let at = std::time::Instant::now();
        assert!(!tap.is_dut_node(0x30));
        let mut rx = tap.subscribe_node(0x30, [0x1B0]);
        assert!(tap.is_dut_node(0x30));
        assert!(!tap.is_dut_node(0x31));
        tap.offer(&frame(0x0B0, 7), 5, at);
        tap.offer(&frame(0x0B1, 8), 6, at);
        let e = rx.try_recv().unwrap();
        assert_eq!((e.frame.data(), e.t_us), (&[7u8][..], 5));
        assert!(rx.try_recv().is_none(), "0x0B1 is another node's EMCY");
        // A plain subscription names no DUT; a dropped receiver ends the DUT's exemption.
        let rx2 = tap.subscribe([0x1B0]);
        assert!(!tap.is_dut_node(0x30));
        drop(rx2);
        let rx3 = tap.subscribe_node(0x30, []);
        assert!(tap.is_dut_node(0x30));
        drop(rx3);
        assert!(!tap.is_dut_node(0x30));
    }
}
