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
//! The adapters' tasks run on a runtime of their own (`virtual-slcan`): a read of a pty can
//! hold its thread in the kernel (see [`adapter_runtime`]).
//!
//! The adapter reads the host's side of the pty as soon as it is readable (a thread of its own
//! waits in `poll(2)` on a duplicate of the master and wakes the adapter's task), so a SYNC
//! goes on the bus, and the nodes latch their readings, right after the host wrote it; frames
//! from the bus are written to the host as they come. (It used to poll every millisecond, as
//! a USB full-speed frame would: that put every SYNC 0 to 1 ms, plus a scheduling tail, behind
//! the instant the host stamps it with, a delay the host cannot see, issue 14.) It also
//! checks every millisecond, which is what finds a host while none holds the pty (the master
//! then reads as hung up, which the watcher leaves to that check). When no host holds the pty open, the adapter closes its channel (as if the USB host had let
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
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use tokio::sync::{Notify, watch};
use tokio::time::Instant;

use crate::DeviceError;
use crate::faults::{Fate, FaultHandle, garbage};
use crate::pty::{StableLink, discard_pending, open_pty};

type Master = nix::pty::PtyMaster;

fn new_master(link: &StableLink) -> std::io::Result<Master> {
    let pty = open_pty()?;
    link.point_to(&pty.slave)?;
    Ok(pty.master)
}

/// What one non-blocking read of the host's side gave.
enum HostRead {
    Bytes(usize),
    /// Nothing to read now.
    Nothing,
    /// No host holds the pty open (EIO).
    Gone,
}

fn read_host(fd: &Master, buf: &mut [u8]) -> HostRead {
    let mut m: &Master = fd;
    match m.read(buf) {
        Ok(0) => HostRead::Gone,
        Ok(n) => HostRead::Bytes(n),
        Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => HostRead::Nothing,
        Err(e) if e.kind() == std::io::ErrorKind::Interrupted => HostRead::Nothing,
        Err(_) => HostRead::Gone,
    }
}

/// Reads what the host wrote until nothing is left (true) or no host holds the pty (false):
/// commands into `b`, frames for the bus into `to_bus`.
fn drain_host(
    f: &Master,
    b: &mut Bridge,
    buf: &mut [u8],
    to_bus: &mut Vec<CanFrame>,
    host_present: &mut bool,
) -> bool {
    loop {
        match read_host(f, buf) {
            HostRead::Bytes(n) => {
                *host_present = true;
                b.on_host_bytes(&buf[..n], to_bus);
            }
            HostRead::Nothing => return true,
            HostRead::Gone => {
                // No host holds the pty: the channel closes, as when a USB host lets go of
                // the adapter.
                if *host_present {
                    tracing::debug!(device = "slcan", "host gone; channel closed");
                    *host_present = false;
                }
                if b.adapter.open_mode().is_some() {
                    b.reset();
                }
                return false;
            }
        }
    }
}

/// A thread that wakes the adapter's task when the host has written to the pty: it waits in
/// `poll(2)` on a duplicate of the master; once woken, the task reads what is there and says
/// so ([`Watcher::drained`]) before the thread waits again (the master stays readable until
/// it is read). Hung up (no host), it leaves the pty to the task's millisecond check. It ends
/// when dropped.
struct Watcher {
    wake: Arc<Notify>,
    drained: std::sync::mpsc::SyncSender<()>,
    stop: Arc<AtomicBool>,
}

/// How long the watcher waits in one `poll(2)`, and for the task to have read, ms.
const WATCH_MS: u16 = 20;

impl Watcher {
    fn start(master: &Master) -> std::io::Result<Watcher> {
        use std::os::fd::AsFd;
        let fd = master.as_fd().try_clone_to_owned()?;
        let wake = Arc::new(Notify::new());
        let stop = Arc::new(AtomicBool::new(false));
        let (drained, read) = std::sync::mpsc::sync_channel(1);
        let (w, st) = (wake.clone(), stop.clone());
        std::thread::Builder::new()
            .name("slcan-watch".into())
            .spawn(move || watch_pty(&fd, &w, &st, &read))?;
        Ok(Watcher {
            wake,
            drained,
            stop,
        })
    }

    /// The task read the pty to the end.
    fn drained(&self) {
        let _ = self.drained.try_send(());
    }
}

impl Drop for Watcher {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
    }
}

/// When the watcher (if any) wakes the task.
async fn woken(w: Option<&Watcher>) {
    match w {
        Some(w) => w.wake.notified().await,
        None => std::future::pending().await,
    }
}

fn watch_pty(
    fd: &std::os::fd::OwnedFd,
    wake: &Notify,
    stop: &AtomicBool,
    read: &std::sync::mpsc::Receiver<()>,
) {
    use nix::poll::{PollFd, PollFlags, poll};
    use std::os::fd::AsFd;
    while !stop.load(Ordering::Relaxed) {
        let mut fds = [PollFd::new(fd.as_fd(), PollFlags::POLLIN)];
        let ready = poll(&mut fds, WATCH_MS).unwrap_or(0) > 0;
        let ev = fds[0].revents().unwrap_or(PollFlags::empty());
        if !ready {
            continue;
        }
        if ev.intersects(PollFlags::POLLHUP | PollFlags::POLLERR | PollFlags::POLLNVAL) {
            // No host: the task's millisecond check finds one when it comes.
            std::thread::sleep(Duration::from_millis(u64::from(WATCH_MS)));
            continue;
        }
        if ev.contains(PollFlags::POLLIN) {
            wake.notify_one();
            let _ = read.recv_timeout(Duration::from_millis(u64::from(WATCH_MS)));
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
        let mut m: &Master = fd;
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
        discard_pending(fd);
        self.adapter.raise_status(StatusFlags::DATA_OVERRUN);
        self.faults.count(|c| c.overruns += 1);
    }

    /// The host's bytes: commands in, replies out, frames to the bus.
    fn on_host_bytes(&mut self, mut bytes: &[u8], to_bus: &mut Vec<CanFrame>) {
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
    fn on_bus_frame(&mut self, frame: CanFrame) {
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
    let task = match adapter_runtime() {
        Some(rt) => rt.spawn(run(bridge, fd, link, bus, shutdown)),
        None => tokio::spawn(run(bridge, fd, link, bus, shutdown)),
    };
    Ok(SlcanTask { task, link: path })
}

/// The runtime the adapters' tasks run on: a thread of its own (`virtual-slcan`), not the
/// caller's. A read of the pty that finds no input can hold its thread in the kernel for as
/// long as the tty's flip-buffer work waits for a CPU (seconds, on a loaded host): on the
/// caller's runtime that held up every task on it, the service's and the nodes'. `None` (the
/// caller's runtime then) if the thread cannot be started.
fn adapter_runtime() -> Option<&'static tokio::runtime::Handle> {
    static RUNTIME: std::sync::OnceLock<Option<tokio::runtime::Handle>> =
        std::sync::OnceLock::new();
    RUNTIME
        .get_or_init(|| {
            let rt = tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
                .map_err(|e| tracing::warn!(device = "slcan", "no runtime of its own: {e}"))
                .ok()?;
            let handle = rt.handle().clone();
            std::thread::Builder::new()
                .name("virtual-slcan".into())
                .spawn(move || rt.block_on(std::future::pending::<()>()))
                .map_err(|e| tracing::warn!(device = "slcan", "no thread of its own: {e}"))
                .ok()?;
            Some(handle)
        })
        .as_ref()
}

/// A second slcan adapter on the bench's bus, for a third-party host (python-can's `slcan`
/// interface, a CANopen tool): frames it transmits go on the bus beside the nodes' and the
/// first adapter's, and it receives every frame on the bus, as a second USB adapter plugged
/// into the same bus would. No faults apply to it. It stops when dropped.
#[derive(Debug)]
pub struct SlcanTap {
    path: PathBuf,
    stop: watch::Sender<bool>,
    task: tokio::task::JoinHandle<()>,
}

impl SlcanTap {
    /// Opens the tap's pty with a stable link at `path` and starts its adapter on `bus`. Needs
    /// a tokio runtime.
    ///
    /// # Errors
    /// When the pty or its link cannot be created (the path named).
    pub fn open(bus: &MemoryBus, path: PathBuf) -> Result<SlcanTap, DeviceError> {
        let (stop, stop_rx) = watch::channel(false);
        let faults = FaultHandle::new(
            "slcan-tap",
            crate::faults::FaultSettings::default(),
            crate::faults::Caps {
                garbage: false,
                device_fault: false,
            },
        );
        let t = spawn(StableLink::new(path), faults, bus.clone(), stop_rx, 0)?;
        Ok(SlcanTap {
            path: t.link,
            stop,
            task: t.task,
        })
    }

    /// The tap's stable path (python-can: `interface="slcan", channel=<path>`).
    pub fn path(&self) -> &std::path::Path {
        &self.path
    }
}

impl Drop for SlcanTap {
    fn drop(&mut self) {
        let _ = self.stop.send(true);
        self.task.abort();
        let _ = std::fs::remove_file(&self.path);
    }
}

async fn run(
    mut b: Bridge,
    fd: Master,
    link: StableLink,
    bus: MemoryBus,
    mut shutdown: watch::Receiver<bool>,
) {
    let (bus_tx, mut bus_rx) = bus.open();
    let watcher = |f: &Master| {
        Watcher::start(f)
            .map_err(|e| tracing::warn!(device = "slcan", "cannot watch the pty: {e}"))
            .ok()
    };
    let mut watch = watcher(&fd);
    let mut fd = Some(fd);
    let mut buf = vec![0u8; 4096];
    let mut to_bus = Vec::new();
    let mut host_present = false;
    let mut back_at: Option<Instant> = None;
    let faults = b.faults.clone();
    let mut poll = tokio::time::interval(Duration::from_millis(1));
    poll.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    loop {
        tokio::select! {
            _ = shutdown.changed() => break,
            _ = faults.commanded() => {}
            () = woken(watch.as_ref()) => {
                if let Some(f) = fd.as_ref() {
                    drain_host(f, &mut b, &mut buf, &mut to_bus, &mut host_present);
                }
                if let Some(w) = &watch {
                    w.drained();
                }
            }
            _ = poll.tick() => {
                if let Some(f) = fd.as_ref() {
                    drain_host(f, &mut b, &mut buf, &mut to_bus, &mut host_present);
                } else if back_at.is_some_and(|t| Instant::now() >= t) {
                    match new_master(&link) {
                        Ok(f) => {
                            watch = watcher(&f);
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
            }
            ev = bus_rx.recv() => match ev {
                Ok(CanEvent::Frame { frame, .. }) => {
                    if fd.is_some() {
                        b.on_bus_frame(frame);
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
            watch = None;
            host_present = false;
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

#[cfg(test)]
mod tests {
    use std::io::Write as _;
    use std::time::Duration;

    use ratebench_link::{CanEvent, MemoryBus};

    use super::SlcanTap;

    /// A SYNC the host writes to the pty reaches the bus (where the nodes latch on it) within
    /// a scheduling delay, not at the next millisecond poll: the forward delay the service's
    /// SYNC stamps cannot see (issue 14). Prints the delays' percentiles.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_sync_written_to_the_pty_is_on_the_bus_at_once() {
        let dir = tempfile::tempdir().unwrap();
        let bus = MemoryBus::new("test", 256);
        let mut monitor = bus.monitor();
        let tap = SlcanTap::open(&bus, dir.path().join("slcan")).unwrap();
        let mut host = serialport::new(tap.path().to_string_lossy(), 115_200)
            .timeout(Duration::from_millis(100))
            .open_native()
            .unwrap();
        host.write_all(b"C\rS6\rO\r").unwrap();
        tokio::time::sleep(Duration::from_millis(50)).await;
        let mut delays = Vec::new();
        for k in 0..200u32 {
            // Spread the writes over the millisecond, as the service's are.
            tokio::time::sleep(Duration::from_micros(2000 + u64::from(k % 7) * 137)).await;
            let sent = tokio::time::Instant::now();
            host.write_all(b"t0800\r").unwrap();
            let on_bus = loop {
                match tokio::time::timeout(Duration::from_secs(1), monitor.recv()).await {
                    Ok(Ok(CanEvent::Frame { at, .. })) => break at,
                    Ok(Ok(_)) => {}
                    other => panic!("SYNC {k} never reached the bus: {other:?}"),
                }
            };
            delays.push(on_bus.saturating_duration_since(sent).as_micros() as u64);
        }
        delays.sort_unstable();
        let p = |q: usize| delays[(delays.len() - 1) * q / 100];
        println!(
            "pty write to bus: median {} µs, p90 {} µs, p99 {} µs, max {} µs over {} SYNCs",
            p(50),
            p(90),
            p(99),
            p(100),
            delays.len()
        );
        // A 1 ms poll cannot give a median below 500 µs (the mean wait for the next poll, with
        // the writes spread over the millisecond), plus its own scheduling delay: measured about
        // 500 µs here before the watcher thread. Woken by the pty, the median was 203 µs near
        // idle and 304 µs in CI among the crate's other tests; 450 µs tells the two apart with
        // room on both sides (a bound of 300 µs failed in CI by 4 µs).
        assert!(p(50) < 450, "median {} µs: as slow as a 1 ms poll", p(50));
    }
}
