//! A virtual slcan (Lawicel) USB–CAN adapter on a pty: the adapter side of the protocol,
//! bridged to an in-memory bus that the virtual nodes are on.
//!
//! The host (the service, through ratebench-link's slcan host side) sends commands on the pty;
//! the adapter answers each as a Lawicel CANUSB does ([`ratebench_slcan::Adapter`]) and puts the
//! frames it is asked to transmit on the bus. Every frame on the bus (from the nodes) goes to the
//! host as a `t…` line while the channel is open. Faults apply to those frame lines (the
//! acknowledgements carry no bus traffic): dropped, damaged (a hex digit replaced, so the line
//! does not parse) or preceded by a garbage line (`!` and random bytes, one line).
//!
//! When no host holds the pty open, the adapter closes its channel (as if the USB host had let
//! go) and waits for one. A host that does not read lets the pty fill: its contents are then
//! discarded (counted as overruns, and the adapter's data-overrun status flag is set).

use std::io::{Read, Write};
use std::path::PathBuf;
use std::time::Duration;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use ratebench_link::{CanEvent, MemoryBus};
use ratebench_slcan::{Adapter, AdapterDecoder, Decoded, Message, StatusFlags};
use socketcan::CanFrame;
use tokio::io::unix::AsyncFd;
use tokio::sync::watch;
use tokio::time::Instant;

use crate::DeviceError;
use crate::faults::{Fate, FaultHandle, garbage};
use crate::pty::{StableLink, discard_pending, open_pty};

type Master = AsyncFd<nix::pty::PtyMaster>;

fn new_master(link: &StableLink) -> std::io::Result<Master> {
    let pty = open_pty()?;
    link.point_to(&pty.slave)?;
    // `AsyncFd::new` is deprecated because a `T: AsRawFd` might not own its descriptor; a
    // `PtyMaster` owns it and closes it on drop, after the `AsyncFd` deregistered it, which is
    // the I/O safety `AsyncFd::register` asks for (and that one is `unsafe`, denied here).
    #[allow(deprecated)]
    AsyncFd::new(pty.master)
}

async fn read_some(fd: &Master, buf: &mut [u8]) -> std::io::Result<usize> {
    loop {
        let mut guard = fd.readable().await?;
        match guard.try_io(|inner| {
            let mut m: &nix::pty::PtyMaster = inner.get_ref();
            m.read(buf)
        }) {
            Ok(r) => return r,
            Err(_would_block) => continue,
        }
    }
}

/// The adapter's state on one pty.
struct Bridge {
    adapter: Adapter,
    decoder: AdapterDecoder<CanFrame>,
    faults: FaultHandle,
    rng: ChaCha8Rng,
    epoch: Instant,
    out: Vec<u8>,
}

impl Bridge {
    fn reset(&mut self) {
        self.adapter = Adapter::new("1013", "RB01");
        self.decoder = AdapterDecoder::new();
    }

    /// Writes `out` to the pty; a full pty is an overrun.
    fn write_out(&mut self, fd: &Master) {
        if self.out.is_empty() {
            return;
        }
        let mut m: &nix::pty::PtyMaster = fd.get_ref();
        match m.write(&self.out) {
            Ok(n) if n == self.out.len() => {}
            Ok(_) => self.overrun(fd),
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => self.overrun(fd),
            // No host: nothing to write to.
            Err(_) => {}
        }
        self.out.clear();
    }

    fn overrun(&mut self, fd: &Master) {
        discard_pending(fd.get_ref());
        self.adapter.raise_status(StatusFlags::DATA_OVERRUN);
        self.faults.count(|c| c.overruns += 1);
    }

    /// The host's bytes: commands in, replies out, frames to the bus.
    fn from_host(&mut self, mut bytes: &[u8], to_bus: &mut Vec<CanFrame>) {
        while !bytes.is_empty() {
            let (used, d) = self.decoder.decode(bytes);
            bytes = &bytes[used..];
            let reply = match d {
                Decoded::NeedMore => break,
                Decoded::Error(e) => {
                    tracing::debug!(device = "slcan", "bad command: {e}");
                    Message::Nack
                }
                Decoded::Item(cmd) => {
                    let r = self.adapter.handle(cmd);
                    if let Some(f) = r.transmit {
                        to_bus.push(f);
                    }
                    r.reply
                }
            };
            if let Err(e) = reply.encode(&mut self.out) {
                tracing::warn!(device = "slcan", "cannot encode a reply: {e}");
            }
        }
    }

    /// A frame from the bus, to the host if the channel is open.
    fn from_bus(&mut self, frame: CanFrame) {
        let ms = self.epoch.elapsed().as_millis() as u64;
        let Some(msg) = self.adapter.received(frame, ms) else {
            return;
        };
        match self.faults.fate(&mut self.rng) {
            Fate::Drop | Fate::Stalled => {}
            Fate::Send {
                garbage: burst,
                corrupt,
            } => {
                if let Some(n) = burst {
                    let at = self.out.len();
                    garbage(&mut self.rng, n, b'\r', &mut self.out);
                    // Not a command letter: the line cannot parse as a message.
                    self.out[at] = b'!';
                    self.out.push(b'\r');
                }
                let at = self.out.len();
                if let Err(e) = msg.encode(&mut self.out) {
                    tracing::warn!(device = "slcan", "cannot encode a frame: {e}");
                    return;
                }
                if corrupt && self.out.len() >= at + 2 {
                    // The character before CR: not a hex digit any more.
                    let i = self.out.len() - 2;
                    self.out[i] = b'G';
                }
            }
        }
    }
}

/// What the bench keeps of the adapter.
pub(crate) struct SlcanTask {
    pub(crate) task: tokio::task::JoinHandle<()>,
    pub(crate) link: PathBuf,
}

/// Creates the pty and its stable link and starts the adapter's task on `bus`.
pub(crate) fn spawn(
    link: StableLink,
    faults: FaultHandle,
    bus: MemoryBus,
    shutdown: watch::Receiver<bool>,
    seed: u64,
) -> Result<SlcanTask, DeviceError> {
    let fd = new_master(&link).map_err(|e| {
        DeviceError::io(
            format!("creating the slcan pty at {}", link.path().display()),
            e,
        )
    })?;
    let path = link.path().to_path_buf();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(crate::stream::SLCAN);
    let bridge = Bridge {
        adapter: Adapter::new("1013", "RB01"),
        decoder: AdapterDecoder::new(),
        faults,
        rng,
        epoch: Instant::now(),
        out: Vec::with_capacity(256),
    };
    let task = tokio::spawn(run(bridge, fd, link, bus, shutdown));
    Ok(SlcanTask { task, link: path })
}

async fn run(
    mut b: Bridge,
    fd: Master,
    link: StableLink,
    bus: MemoryBus,
    mut shutdown: watch::Receiver<bool>,
) {
    let (bus_tx, mut bus_rx) = bus.open();
    let mut fd = Some(fd);
    let mut buf = vec![0u8; 4096];
    let mut to_bus = Vec::new();
    // While no host holds the pty, read again only after this instant.
    let mut host_wait: Option<Instant> = None;
    let mut back_at: Option<Instant> = None;
    let faults = b.faults.clone();
    loop {
        let reading = fd.is_some() && host_wait.is_none();
        tokio::select! {
            _ = shutdown.changed() => break,
            _ = faults.commanded() => {}
            _ = tokio::time::sleep_until(host_wait.unwrap_or_else(Instant::now)), if host_wait.is_some() => {
                host_wait = None;
            }
            _ = tokio::time::sleep_until(back_at.unwrap_or_else(Instant::now)), if back_at.is_some() => {
                match new_master(&link) {
                    Ok(f) => {
                        fd = Some(f);
                        back_at = None;
                        b.reset();
                        faults.set_vanished(false);
                        tracing::info!(device = "slcan", "back at {}", link.path().display());
                    }
                    Err(e) => {
                        tracing::warn!(device = "slcan", "cannot re-create the pty: {e}; retrying");
                        back_at = Some(Instant::now() + Duration::from_millis(100));
                    }
                }
            }
            r = async {
                match fd.as_ref() {
                    Some(f) => read_some(f, &mut buf).await,
                    None => std::future::pending().await,
                }
            }, if reading => match r {
                Ok(0) | Err(_) => {
                    // No host holds the pty (EIO): close the channel, look again later.
                    if b.adapter.open_mode().is_some() {
                        tracing::debug!(device = "slcan", "host gone; channel closed");
                    }
                    b.reset();
                    host_wait = Some(Instant::now() + Duration::from_millis(20));
                }
                Ok(n) => b.from_host(&buf[..n], &mut to_bus),
            },
            ev = bus_rx.recv() => match ev {
                Ok(CanEvent::Frame { frame, .. }) => {
                    if fd.is_some() {
                        b.from_bus(frame);
                    } else {
                        faults.count(|c| c.vanished += 1);
                    }
                }
                Ok(_) => {}
                Err(_) => break,
            },
        }
        if let Some(d) = faults.take_vanish() {
            fd = None;
            link.remove();
            b.out.clear();
            faults.set_vanished(true);
            back_at = Some(Instant::now() + d);
            tracing::info!(device = "slcan", "vanished for {d:?}");
        }
        // Device faults do not apply to an adapter; take and drop them.
        while faults.take_fault().is_some() {}
        if let Some(f) = fd.as_ref() {
            b.write_out(f);
        }
        for frame in to_bus.drain(..) {
            let _ = bus_tx.send(frame).await;
        }
    }
    link.remove();
}
