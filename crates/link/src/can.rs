//! CAN links: one API over SocketCAN, slcan and the memory bus.

use std::sync::Arc;

use serde::Deserialize;
use socketcan::CanFrame;
use tokio::sync::broadcast;
use tokio::time::Instant;

use crate::LinkError;
use crate::memory::BusFrame;
use crate::slcan::{SlcanRx, SlcanTx};

/// How to reach a CAN bus, as written in a config file (`transport = "socketcan"` or `"slcan"`).
/// The memory bus has no config form: it is made in code ([`crate::MemoryBus`]).
#[derive(Debug, Clone, PartialEq, Eq, Deserialize)]
#[serde(tag = "transport", rename_all = "lowercase", deny_unknown_fields)]
pub enum CanLinkConfig {
    /// A SocketCAN interface (`vcan0`, `can0`).
    Socketcan {
        /// Interface name.
        interface: String,
    },
    /// An slcan adapter (CANable, USBtin, CANUSB) on a serial port, or a virtual one on a pty.
    Slcan {
        /// Serial device path.
        path: String,
        /// CAN bit rate, bit/s: one of 10000, 20000, 50000, 100000, 125000, 250000, 500000,
        /// 800000, 1000000.
        #[serde(default = "default_bitrate")]
        bitrate: u32,
        /// Serial baud rate of the adapter's port (USB adapters ignore it).
        #[serde(default = "default_baud")]
        baud: u32,
    },
}

fn default_bitrate() -> u32 {
    500_000
}

fn default_baud() -> u32 {
    115_200
}

impl CanLinkConfig {
    /// A short description for logs (`socketcan vcan0`, `slcan /dev/ttyACM0 @ 500000 bit/s`).
    pub fn describe(&self) -> String {
        match self {
            CanLinkConfig::Socketcan { interface } => format!("socketcan {interface}"),
            CanLinkConfig::Slcan {
                path,
                bitrate,
                baud,
            } => {
                format!("slcan {path} @ {bitrate} bit/s (serial {baud} baud)")
            }
        }
    }
}

/// What a CAN receiver yields.
#[derive(Debug, Clone, PartialEq)]
pub enum CanEvent {
    /// A data or remote frame, with the host's monotonic time of receipt.
    Frame {
        /// The frame.
        frame: CanFrame,
        /// Receipt time: on SocketCAN the kernel's receive time stamp (SO_TIMESTAMPNS) where
        /// the kernel gives one, else the time it was read; on the memory bus the instant it was
        /// sent (a wire delivers a frame to every node at once); on slcan the time the read
        /// that completed its line returned, on the port's thread.
        at: Instant,
    },
    /// A bus error: a SocketCAN error frame, or an slcan adapter's error or state report.
    BusError {
        /// The error frame, where the transport gives one.
        frame: Option<CanFrame>,
        /// What the transport said.
        description: String,
        /// Receipt time.
        at: Instant,
    },
    /// Input that is not the protocol (an slcan line that does not parse): the caller counts
    /// and logs it; the link goes on.
    Rejected(String),
    /// Frames lost because this receiver fell behind (memory bus).
    Lost(u64),
}

#[derive(Debug, Clone)]
enum TxInner {
    Socket(Arc<socketcan::tokio::CanSocket>, Arc<str>),
    Slcan(SlcanTx),
    Memory {
        id: u64,
        tx: broadcast::Sender<BusFrame>,
        name: Arc<str>,
    },
}

/// The sending half of a CAN link; clone it to send from several tasks.
#[derive(Debug, Clone)]
pub struct CanTx(TxInner);

impl CanTx {
    pub(crate) fn memory(id: u64, tx: broadcast::Sender<BusFrame>, name: String) -> Self {
        CanTx(TxInner::Memory {
            id,
            tx,
            name: name.into(),
        })
    }

    /// The link's name for logs.
    pub fn name(&self) -> &str {
        match &self.0 {
            TxInner::Socket(_, n) => n,
            TxInner::Slcan(s) => s.name(),
            TxInner::Memory { name, .. } => name,
        }
    }

    /// Sends one frame.
    pub async fn send(&self, frame: CanFrame) -> Result<(), LinkError> {
        match &self.0 {
            TxInner::Socket(s, name) => {
                s.write_frame(frame).await.map_err(|source| LinkError::Io {
                    what: name.to_string(),
                    source,
                })
            }
            TxInner::Slcan(s) => s.send(frame).await,
            TxInner::Memory { id, tx, .. } => {
                // With no receiver attached the frame is simply not heard, as on a wire.
                let _ = tx.send(BusFrame {
                    from: *id,
                    frame,
                    at: Instant::now(),
                });
                Ok(())
            }
        }
    }
}

enum RxInner {
    Socket(Arc<socketcan::tokio::CanSocket>, Arc<str>),
    Slcan(SlcanRx),
    Memory {
        id: u64,
        rx: broadcast::Receiver<BusFrame>,
        name: Arc<str>,
    },
}

/// The receiving half of a CAN link.
pub struct CanRx(RxInner);

impl std::fmt::Debug for CanRx {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_tuple("CanRx").field(&self.name()).finish()
    }
}

impl CanRx {
    pub(crate) fn memory(id: u64, rx: broadcast::Receiver<BusFrame>, name: String) -> Self {
        CanRx(RxInner::Memory {
            id,
            rx,
            name: name.into(),
        })
    }

    /// The link's name for logs.
    pub fn name(&self) -> &str {
        match &self.0 {
            RxInner::Socket(_, n) => n,
            RxInner::Slcan(s) => s.name(),
            RxInner::Memory { name, .. } => name,
        }
    }

    /// Waits for the next event. An error means the link is gone: reopen it.
    pub async fn recv(&mut self) -> Result<CanEvent, LinkError> {
        match &mut self.0 {
            RxInner::Socket(s, name) => {
                let (frame, stamps) =
                    s.read_frame_with_timestamps()
                        .await
                        .map_err(|source| LinkError::Io {
                            what: name.to_string(),
                            source,
                        })?;
                let at = stamps
                    .socket
                    .and_then(|t| kernel_instant(t, std::time::SystemTime::now(), Instant::now()))
                    .unwrap_or_else(Instant::now);
                Ok(match frame {
                    CanFrame::Error(e) => CanEvent::BusError {
                        frame: Some(frame),
                        description: format!("error frame, class bits {:#010x}", e.error_bits()),
                        at,
                    },
                    _ => CanEvent::Frame { frame, at },
                })
            }
            RxInner::Slcan(s) => s.recv().await,
            RxInner::Memory { id, rx, name } => loop {
                match rx.recv().await {
                    Ok(f) if f.from == *id => continue,
                    Ok(f) => {
                        return Ok(CanEvent::Frame {
                            frame: f.frame,
                            at: f.at,
                        });
                    }
                    Err(broadcast::error::RecvError::Lagged(n)) => return Ok(CanEvent::Lost(n)),
                    Err(broadcast::error::RecvError::Closed) => {
                        return Err(LinkError::Closed(name.to_string()));
                    }
                }
            },
        }
    }
}

impl CanRx {
    /// The next event if one is already there, without waiting: `Ok(None)` when there is none.
    /// An error means the link is gone, as for [`CanRx::recv`].
    ///
    /// On the memory bus, a frame is there once it was sent; on slcan, once the port's thread
    /// has read its line (both are queues read directly). On SocketCAN, once the socket is
    /// readable as the runtime's reactor last saw it (the reactor runs the timers in the same
    /// turn, so a task woken by a timer sees every frame that came before the timer fired);
    /// the frame keeps its kernel time stamp, and the read does not wait. Never held back by
    /// the runtime's cooperative budget: a task that drains its queue must not take a frame
    /// that is there for one that is not.
    pub fn try_recv(&mut self) -> Result<Option<CanEvent>, LinkError> {
        match &mut self.0 {
            RxInner::Memory { id, rx, name } => loop {
                match rx.try_recv() {
                    Ok(f) if f.from == *id => continue,
                    Ok(f) => {
                        return Ok(Some(CanEvent::Frame {
                            frame: f.frame,
                            at: f.at,
                        }));
                    }
                    Err(broadcast::error::TryRecvError::Empty) => return Ok(None),
                    Err(broadcast::error::TryRecvError::Lagged(n)) => {
                        return Ok(Some(CanEvent::Lost(n)));
                    }
                    Err(broadcast::error::TryRecvError::Closed) => {
                        return Err(LinkError::Closed(name.to_string()));
                    }
                }
            },
            RxInner::Slcan(s) => s.try_recv(),
            RxInner::Socket(..) => {
                // One poll of `recv`, which is cancel safe (a read that is not ready takes
                // nothing). The waker does nothing: the future is dropped at once, and its
                // registration with the reactor with it.
                let mut next = std::pin::pin!(tokio::task::coop::unconstrained(self.recv()));
                let mut cx = std::task::Context::from_waker(std::task::Waker::noop());
                match std::future::Future::poll(next.as_mut(), &mut cx) {
                    std::task::Poll::Ready(ev) => ev.map(Some),
                    std::task::Poll::Pending => Ok(None),
                }
            }
        }
    }
}

/// The host instant of a kernel receive time stamp `stamp` (wall clock), given the wall clock
/// `now_wall` and the monotonic clock `now` read together: `now` less the stamp's age. `None`
/// for a stamp in the future or more than 10 s old (the wall clock was stepped): the frame then
/// takes its read time.
pub(crate) fn kernel_instant(
    stamp: std::time::SystemTime,
    now_wall: std::time::SystemTime,
    now: Instant,
) -> Option<Instant> {
    let age = now_wall.duration_since(stamp).ok()?;
    if age > std::time::Duration::from_secs(10) {
        return None;
    }
    now.checked_sub(age)
}

/// Opens a CAN link from its config.
pub async fn open_can(config: &CanLinkConfig) -> Result<(CanTx, CanRx), LinkError> {
    match config {
        CanLinkConfig::Socketcan { interface } => {
            use socketcan::SocketOptions;
            let s =
                socketcan::tokio::CanSocket::open(interface).map_err(|source| LinkError::Open {
                    what: format!("socketcan {interface}"),
                    source,
                })?;
            s.set_error_filter_accept_all()
                .map_err(|source| LinkError::Open {
                    what: format!("socketcan {interface} (error filter)"),
                    source,
                })?;
            // The kernel's receive time stamp of each frame (SO_TIMESTAMPNS), where the kernel
            // gives one; without it, frames take the time they are read.
            let _ = s.set_recv_timestamp(true);
            let s = Arc::new(s);
            let name: Arc<str> = format!("socketcan:{interface}").into();
            Ok((
                CanTx(TxInner::Socket(s.clone(), name.clone())),
                CanRx(RxInner::Socket(s, name)),
            ))
        }
        CanLinkConfig::Slcan {
            path,
            bitrate,
            baud,
        } => {
            let (tx, rx) = crate::slcan::open(path, *bitrate, *baud).await?;
            Ok((CanTx(TxInner::Slcan(tx)), CanRx(RxInner::Slcan(rx))))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::MemoryBus;
    use embedded_can::{Frame as _, StandardId};

    fn frame(id: u16, data: &[u8]) -> CanFrame {
        CanFrame::new(StandardId::new(id).unwrap(), data).unwrap()
    }

    #[test]
    fn a_kernel_stamp_becomes_the_instant_its_age_ago() {
        use std::time::{Duration, SystemTime};
        let wall = SystemTime::UNIX_EPOCH + Duration::from_secs(1_800_000_000);
        let now = Instant::now();
        let at = kernel_instant(wall - Duration::from_micros(250), wall, now).unwrap();
        assert_eq!(now - at, Duration::from_micros(250));
        // From the future, or older than 10 s (a stepped wall clock): none.
        assert_eq!(
            kernel_instant(wall + Duration::from_micros(1), wall, now),
            None
        );
        assert_eq!(
            kernel_instant(wall - Duration::from_secs(11), wall, now),
            None
        );
    }

    /// A frame on the memory bus is received at the instant it was sent, however late the
    /// receiver reads it (as on a wire).
    #[tokio::test]
    async fn memory_frames_carry_the_instant_they_were_sent() {
        let bus = MemoryBus::new("t", 8);
        let (a_tx, _a_rx) = bus.open();
        let (_b_tx, mut b_rx) = bus.open();
        let before = Instant::now();
        a_tx.send(frame(0x80, &[])).await.unwrap();
        let sent = Instant::now();
        tokio::time::sleep(std::time::Duration::from_millis(3)).await;
        match b_rx.recv().await.unwrap() {
            CanEvent::Frame { at, .. } => {
                assert!(at >= before && at <= sent, "{at:?} not in the send");
                assert!(Instant::now() - at >= std::time::Duration::from_millis(3));
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn config_parses_and_refuses_unknown_keys() {
        let c: CanLinkConfig =
            toml::from_str("transport = \"slcan\"\npath = \"/dev/ttyACM0\"").unwrap();
        assert_eq!(
            c,
            CanLinkConfig::Slcan {
                path: "/dev/ttyACM0".into(),
                bitrate: 500_000,
                baud: 115_200
            }
        );
        assert!(
            toml::from_str::<CanLinkConfig>(
                "transport = \"socketcan\"\ninterface = \"vcan0\"\nbaud = 1"
            )
            .is_err()
        );
        assert!(toml::from_str::<CanLinkConfig>("transport = \"usb\"").is_err());
    }

    #[tokio::test]
    async fn memory_bus_delivers_to_others_not_to_self() {
        let bus = MemoryBus::new("test", 16);
        let (a_tx, mut a_rx) = bus.open();
        let (_b_tx, mut b_rx) = bus.open();
        let mut mon = bus.monitor();
        a_tx.send(frame(0x181, &[1, 2, 3])).await.unwrap();
        for rx in [&mut b_rx, &mut mon] {
            match rx.recv().await.unwrap() {
                CanEvent::Frame { frame: f, .. } => assert_eq!(f, frame(0x181, &[1, 2, 3])),
                other => panic!("{other:?}"),
            }
        }
        // `a` does not hear itself: the next thing it gets is b's frame.
        _b_tx.send(frame(0x701, &[5])).await.unwrap();
        match a_rx.recv().await.unwrap() {
            CanEvent::Frame { frame: f, .. } => assert_eq!(f.id(), frame(0x701, &[5]).id()),
            other => panic!("{other:?}"),
        }
    }

    #[tokio::test]
    async fn a_receiver_that_falls_behind_is_told_how_much_it_lost() {
        let bus = MemoryBus::new("test", 4);
        let (tx, _) = bus.open();
        let mut rx = bus.monitor();
        for i in 0..10u8 {
            tx.send(frame(0x100, &[i])).await.unwrap();
        }
        assert_eq!(rx.recv().await.unwrap(), CanEvent::Lost(6));
        match rx.recv().await.unwrap() {
            CanEvent::Frame { frame: f, .. } => assert_eq!(f.data(), &[6]),
            other => panic!("{other:?}"),
        }
    }

    /// `try_recv` on the memory bus: nothing before a frame is sent, the frame once it is (with
    /// its instant of sending), never the port's own frames, the loss of a receiver that fell
    /// behind, and an error once every port and the bus are gone.
    #[tokio::test]
    async fn memory_try_recv_takes_what_is_there_and_never_waits() {
        let bus = MemoryBus::new("t", 4);
        let (a_tx, mut a_rx) = bus.open();
        let (b_tx, mut b_rx) = bus.open();
        assert_eq!(b_rx.try_recv().unwrap(), None);
        let before = Instant::now();
        a_tx.send(frame(0x181, &[7, 8])).await.unwrap();
        match b_rx.try_recv().unwrap() {
            Some(CanEvent::Frame { frame: f, at }) => {
                assert_eq!(f, frame(0x181, &[7, 8]));
                assert!(at >= before && at <= Instant::now());
            }
            other => panic!("{other:?}"),
        }
        assert_eq!(b_rx.try_recv().unwrap(), None);
        // `a` hears none of its own frame, then b's.
        assert_eq!(a_rx.try_recv().unwrap(), None);
        b_tx.send(frame(0x701, &[5])).await.unwrap();
        match a_rx.try_recv().unwrap() {
            Some(CanEvent::Frame { frame: f, .. }) => assert_eq!(f, frame(0x701, &[5])),
            other => panic!("{other:?}"),
        }
        // Ten frames into a queue of four: six lost, then the last four in order.
        let mut mon = bus.monitor();
        for i in 0..10u8 {
            a_tx.send(frame(0x100, &[i])).await.unwrap();
        }
        assert_eq!(mon.try_recv().unwrap(), Some(CanEvent::Lost(6)));
        for i in 6..10u8 {
            match mon.try_recv().unwrap() {
                Some(CanEvent::Frame { frame: f, .. }) => assert_eq!(f.data(), &[i]),
                other => panic!("{other:?}"),
            }
        }
        assert_eq!(mon.try_recv().unwrap(), None);
        drop((a_tx, b_tx, bus));
        let err = mon.try_recv().unwrap_err().to_string();
        assert!(err.contains("mem:t#3") && err.contains("closed"), "{err}");
    }
}
