//! The CAN link: its reader sorts frames into samples, drive feedback, heartbeats and EMCYs;
//! its writer sends what the control loop queues (SYNC, RPDOs, NMT).
//!
//! # Time stamps
//! The encoder's and the accelerometer's TPDOs answer the SYNC: the nodes latch their readings
//! when they receive it. Their samples therefore take the time of the SYNC they answer
//! (`[service.can] stamp = "sync"`, the default; see [`crate::samples::SyncClock`] for which
//! SYNC that is), not the time the reader got the frame, which adds the nodes' reply time, the
//! bus and the host's scheduling to every sample.
//!
//! The SYNC's time is taken by the writer, under the store's lock, just before it hands the
//! frame to the bus ([`crate::samples::SyncClock::sent`], which also gives the frame its
//! counter when `sync_counter` is set), not when the control loop queued it: the queue and the
//! writer's wake-up are host jitter the node never sees, while the hand-over is followed by the
//! frame's fixed time on the wire. The reader stamps each frame under the same lock, so a TPDO
//! answering SYNC n, which can only be read after SYNC n went out, is never stamped with SYNC
//! n−1. A frame's receipt time is the link's (the kernel's stamp on SocketCAN, the send instant
//! on the memory bus), taken strictly after the end of the latest window cut; a TPDO whose
//! SYNC falls before that end came too late for its window and is dropped, counted in
//! `ratebench_link_late_frames_total` (the window lag, `[service.estimator] window_lag_s`,
//! gives the frames time to arrive; `ratebench_link_stamp_delay_seconds` is how late they
//! arrive). A TPDO whose round trip from its SYNC exceeds the least seen by more than
//! `round_trip_margin_s` was latched at an instant the service does not know: its samples are
//! rejected, counted in `ratebench_link_slow_round_trip_frames_total` (logged once), and kept by
//! their SYNC's time in the store ([`crate::samples::SampleStore::rejected_in`]). The link's
//! `latency_s` is subtracted from every stamp. The writer records the SYNC (with its time and
//! counter) and the reader each frame it read while they hold the lock, so the recording keeps
//! the order the stamps were decided in, and replay decides them again in that order, the cuts
//! found from the recorded window ends.
//!
//! # EMCYs, by the node that sent them
//! The reader sorts each EMCY by its node ([`emcy_source`]):
//! - a bench node's (the drive, the encoder, the accelerometer: `Settings::bus_nodes`) goes to
//!   the control loop, and one with a non-zero code is a quick stop (`emcy`);
//! - the device under test's (a node a sequence run declared through the tap,
//!   [`crate::dut_tap::CanTap::subscribe_node`], while that run's receiver lives) is not a fault
//!   of the table, and the table goes on: it is counted in `ratebench_dut_emcy_total{class}`,
//!   logged (warn), shown in `/status` (`dut_emcy`: how many, the last with its time) and passed
//!   on by the tap to the run, which records it against its time and step (`run.json`,
//!   `dut_emcy`);
//! - a node's that is neither (nobody configured it) is taken as a bench node's: a quick stop.
//!   An unknown node on the drive's bus is most likely a bench node with a wrong node-ID in the
//!   configuration (an encoder replaced, a drive re-addressed), whose fault is then the table's;
//!   or a DUT a run has not declared, or no longer declares (before `sequence run` subscribed,
//!   after it ended), or any other device that shares the drive's bus. None of these can be
//!   told from a harmless node, and stopping for a harmless one costs a `POST /reset`, while
//!   running through a bench node's fault can cost the table. It is counted in
//!   `ratebench_unknown_node_emcy_total`, logged (error, naming the node and the bench's
//!   nodes) and shown in `/status` (`unknown_node_emcy`).
//!
//! A bench node's ID wins over a DUT's declaration (a sequence's DUT node is checked against
//! the bench's before it runs, so the two do not meet in practice).

use std::sync::Arc;
use std::time::Duration;

use ratebench_link::{CanEvent, CanRx, CanTx};
use socketcan::CanFrame;
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;

use super::boot::{BootFrame, wanted};
use super::reconnect::{Session, reconnecting};
use embedded_can::Frame as _;
use ratebench_canopen::emcy::Emcy;
use ratebench_canopen::standard_data_id;
use ratebench_canopen::sync::{SYNC_COB_ID, Sync};

use super::shared::{Shared, lock};
use crate::links::{CanDispatch, CanMessage, CanOpener, stamp_samples};
use crate::samples::{Stamp, SyncClock, seconds};

/// How long the writer may take, at shutdown, to send what the control loop queued last.
const DRAIN_TIMEOUT: Duration = Duration::from_secs(1);

/// The nodes on the bus, for the reader: their node-IDs (whose NMT states the control loop
/// checks), and where the frames their boot-up answers to go, when they are booted.
pub(super) struct BusNodes {
    pub(super) nodes: Vec<u8>,
    pub(super) boot: Option<mpsc::UnboundedSender<BootFrame>>,
    /// The DUT's tap: offered every frame with its stamp ([`crate::dut_tap`]).
    pub(super) tap: Option<crate::dut_tap::CanTap>,
}

/// Runs the CAN link until `cancel`, reopening it when it fails: reads frames into the store
/// and the live state, and sends the frames queued on `out`. `nodes` are the configured
/// node-IDs, whose NMT states the control loop checks. At `cancel` the writer sends what is
/// still queued (the control loop has ended, so the queue is closed) before the task ends.
pub(super) async fn can_task(
    shared: Arc<Shared>,
    opener: Box<dyn CanOpener>,
    name: String,
    dispatch: CanDispatch,
    out: mpsc::Receiver<CanFrame>,
    BusNodes { nodes, boot, tap }: BusNodes,
    cancel: CancellationToken,
) {
    lock(&shared.store).sync = SyncClock::new(dispatch.stamping.clone());
    let mut reader = Reader {
        owner: shared.clone(),
        late_logged: false,
        slow_logged: false,
        shared: &shared,
        name: &name,
        dispatch,
        nodes,
        boot,
        tap,
        out: Arc::new(tokio::sync::Mutex::new(out)),
        law_counts: None,
    };
    reconnecting(
        &name,
        &opener.describe(),
        &shared.metrics,
        &cancel,
        || opener.open(),
        &mut reader,
    )
    .await;
}

impl Session for Reader<'_> {
    type Conn = (CanTx, CanRx);

    /// Reads until the link fails, while a writer task sends the queued frames; at `cancel`,
    /// lets the writer send what is left before it ends.
    async fn run(&mut self, (tx, rx): (CanTx, CanRx), _reopened: bool, cancel: &CancellationToken) {
        let name = self.name;
        let mut writer = tokio::spawn(write(
            tx,
            self.out.clone(),
            name.to_string(),
            self.owner.clone(),
        ));
        self.read_until_failed(rx, cancel).await;
        if cancel.is_cancelled() {
            if tokio::time::timeout(DRAIN_TIMEOUT, &mut writer)
                .await
                .is_ok()
            {
                return;
            }
            tracing::warn!(link = %name, "the last frames were not sent in time");
        }
        writer.abort();
        let _ = writer.await;
    }
}

/// Sends the frames of `out` until it is closed and empty, or the link fails. A SYNC is
/// registered with the store's [`SyncClock`] (which gives its counter) and recorded, under the
/// store's lock, just before it is sent (see the module docs).
async fn write(
    tx: CanTx,
    out: Arc<tokio::sync::Mutex<mpsc::Receiver<CanFrame>>>,
    name: String,
    shared: Arc<Shared>,
) {
    let mut out = out.lock().await;
    while let Some(mut f) = out.recv().await {
        if is_sync(&f) {
            f = sync_sent(&shared, f);
        }
        if let Err(e) = tx.send(f).await {
            tracing::warn!(link = %name, "send failed: {e}");
            return;
        }
    }
}

/// Whether `f` is a SYNC (COB-ID 0x080, no counter byte yet: the control loop queues it so).
fn is_sync(f: &CanFrame) -> bool {
    standard_data_id(f) == Some(SYNC_COB_ID) && f.data().len() <= 1 && !f.is_remote_frame()
}

/// The SYNC `f` goes out now: registered with the clock under the store's lock, given its
/// counter, recorded with the time it is handed to the bus.
fn sync_sent(shared: &Shared, f: CanFrame) -> CanFrame {
    let mut store = lock(&shared.store);
    let t_us = shared.now_us();
    let counter = store.sync.sent(t_us);
    let f = match counter {
        Some(c) => Sync { counter: Some(c) }.encode().unwrap_or(f),
        None => f,
    };
    if let Some(r) = &shared.recorder {
        r.can(t_us, &f, true);
    }
    drop(store);
    f
}

/// The channels of the samples in `msg` (at most the accelerometer's two and the encoder).
fn sample_channels(msg: &CanMessage) -> [Option<ratebench_core::Channel>; 3] {
    let mut out = [None; 3];
    if let CanMessage::Samples(s) = msg {
        for (o, s) in out.iter_mut().zip(s) {
            *o = Some(s.channel);
        }
    }
    out
}

/// The receiving side of the CAN link, kept across reopenings.
struct Reader<'a> {
    /// The shared state, for the writer task.
    owner: Arc<Shared>,
    /// Whether a late TPDO was logged (once per run; each is counted).
    late_logged: bool,
    /// Whether a TPDO with a slow round trip was logged (once per run; each is counted).
    slow_logged: bool,
    shared: &'a Shared,
    name: &'a str,
    dispatch: CanDispatch,
    nodes: Vec<u8>,
    /// Where the frames the boot-up answers to go (SDO replies, boot-up and heartbeats).
    boot: Option<mpsc::UnboundedSender<BootFrame>>,
    tap: Option<crate::dut_tap::CanTap>,
    /// The frames the control loop queues, shared with each connection's writer.
    out: Arc<tokio::sync::Mutex<mpsc::Receiver<CanFrame>>>,
    /// The learned time law's counts the gauges were last set at (they change per block).
    law_counts: Option<crate::samples::latch::LatchCounts>,
}

impl Reader<'_> {
    /// Takes the link's events until it fails, or `cancel`.
    async fn read_until_failed(&mut self, mut rx: CanRx, cancel: &CancellationToken) {
        let m = &self.shared.metrics;
        let l = [self.name];
        loop {
            let ev = tokio::select! {
                ev = rx.recv() => ev,
                () = cancel.cancelled() => return,
            };
            match ev {
                Ok(CanEvent::Frame { frame, at }) => self.frame(&frame, at),
                Ok(CanEvent::BusError { description, .. }) => {
                    m.can_error_frames.with_label_values(&l).inc();
                    tracing::warn!(link = %self.name, "bus error: {description}");
                }
                Ok(CanEvent::Rejected(why)) => {
                    m.can_rejected_frames.with_label_values(&l).inc();
                    tracing::warn!(link = %self.name, "rejected input: {why}");
                }
                Ok(CanEvent::Lost(n)) => {
                    m.can_frames_lost.with_label_values(&l).inc_by(n);
                    tracing::warn!(link = %self.name, lost = n, "frames lost (receiver fell behind)");
                }
                Err(e) => {
                    tracing::warn!(link = %self.name, "receive failed: {e}");
                    return;
                }
            }
        }
    }

    /// One frame read at `at`: stamped and recorded under the store's lock, its samples (by
    /// the SYNC they answer) stored, the rest into the live state.
    fn frame(&mut self, frame: &CanFrame, at: tokio::time::Instant) {
        let shared = self.shared;
        let m = &shared.metrics;
        let l = [self.name];
        let (t_us, msg, stamp, arrived, law) = {
            let mut store = lock(&shared.store);
            // Strictly after the latest cut, so that replay tells the windows cut before this
            // frame from the recorded window ends (`crate::samples::cut_before`).
            // The link's receipt time is never after now (a clock mapped wrong would put it
            // there, and then a window cut later could count as cut before it in replay).
            let cut = store.cut_end();
            let arrived = shared.now_us();
            let t_us = store.receipt(shared.us_since_epoch(at).min(arrived));
            let mut msg = self.dispatch.dispatch(frame, t_us);
            let channels = sample_channels(&msg);
            let stamp = stamp_samples(&mut store.sync, frame, (t_us, cut), &mut msg);
            if let CanMessage::Samples(s) = &msg {
                for s in s {
                    store.push(*s);
                }
            }
            if let Some(Stamp::SlowRoundTrip { sync_us, .. }) = stamp {
                for c in channels.into_iter().flatten() {
                    store.reject(c, sync_us);
                }
            }
            if let Some(r) = &shared.recorder {
                r.can(t_us, frame, false);
            }
            let law = matches!(msg, CanMessage::Samples(_))
                .then(|| store.sync.time_law())
                .flatten();
            (t_us, msg, stamp, arrived, law)
        };
        if let Some(law) = law
            && self.law_counts != Some(law.1)
        {
            self.law_counts = Some(law.1);
            m.set_time_law(law);
        }
        if let Some(t) = stamp.and_then(|s| s.time_us()) {
            m.link_stamp_delay
                .with_label_values(&l)
                .observe(seconds(arrived.saturating_sub(t)));
        }
        if stamp == Some(Stamp::Late) {
            m.link_late_frames.with_label_values(&l).inc();
            if !self.late_logged {
                self.late_logged = true;
                tracing::warn!(
                    link = %self.name,
                    "a TPDO came after the window of the SYNC it answers was cut: its samples \
                     are dropped (counted in ratebench_link_late_frames_total; logged once; \
                     see service.estimator.window_lag_s)"
                );
            }
        }
        if let Some(Stamp::SlowRoundTrip {
            rtt_us, least_us, ..
        }) = stamp
        {
            m.link_slow_round_trip_frames.with_label_values(&l).inc();
            if !self.slow_logged {
                self.slow_logged = true;
                tracing::warn!(
                    link = %self.name,
                    cob_id = format!("{:#05x}", standard_data_id(frame).unwrap_or(0)),
                    rtt_us,
                    floor_us = least_us,
                    "a TPDO came back from its SYNC more than its round-trip margin \
                     (service.can.round_trip_margin_s, or encoder_round_trip_margin_s for the \
                     encoder's) after its round trips' floor, or skipped a SYNC: its node \
                     latched it at an instant not known, so its samples are rejected (counted \
                     in ratebench_link_slow_round_trip_frames_total; logged once)"
                );
            }
        }
        if let Some(tap) = &self.tap {
            tap.offer(frame, t_us, at.into_std());
        }
        if let Some(b) = &self.boot
            && wanted(frame)
        {
            let _ = b.send((*frame, t_us));
        }
        m.link_frames.with_label_values(&l).inc();
        match msg {
            CanMessage::Drive => {
                let mut live = lock(&shared.live);
                live.feedback = self.dispatch.feedback;
                live.feedback_us = Some(t_us);
            }
            CanMessage::Heartbeat(hb) => {
                let mut live = lock(&shared.live);
                let ev = live
                    .heartbeat
                    .on_heartbeat(&hb, Duration::from_micros(t_us));
                if self.nodes.contains(&hb.node.get()) {
                    live.nmt.insert(hb.node.get(), hb.state);
                }
                drop(live);
                for e in ev {
                    tracing::info!(link = %self.name, "heartbeat: {e:?}");
                }
            }
            CanMessage::Emcy(e) => self.emcy(e, t_us),
            CanMessage::Bad(why) => {
                m.can_rejected_frames.with_label_values(&l).inc();
                tracing::warn!(link = %self.name, "bad frame: {why}");
            }
            CanMessage::Samples(_) | CanMessage::Other => {}
        }
    }
}

impl Reader<'_> {
    /// An EMCY read at `t_us`, sorted by its node (see the module docs): a bench node's or an
    /// unknown node's to the control loop (a quick stop), the DUT's counted, logged and shown.
    fn emcy(&self, e: Emcy, t_us: u64) {
        let shared = self.shared;
        let node = e.node.get();
        let dut = self.tap.as_ref().is_some_and(|t| t.is_dut_node(node));
        let code = format!("{:#06x}", e.error_code);
        match emcy_source(node, &self.nodes, dut) {
            EmcySource::Bench => lock(&shared.live).emcy.push(e),
            EmcySource::Dut => {
                let class = crate::metrics::emcy_class(e.error_code);
                shared.metrics.dut_emcy.with_label_values(&[class]).inc();
                tracing::warn!(
                    link = %self.name,
                    node,
                    code,
                    class,
                    what = e.description(),
                    register = e.error_register,
                    "EMCY from the device under test: recorded (ratebench_dut_emcy_total), \
                     not a fault of the table: no quick stop"
                );
                lock(&shared.live).status.dut_emcy.note(&e, t_us);
            }
            EmcySource::Unknown => {
                shared.metrics.unknown_node_emcy.inc();
                tracing::error!(
                    link = %self.name,
                    node,
                    code,
                    what = e.description(),
                    bench_nodes = ?self.nodes,
                    "EMCY from a node that is none of the bench's nor the DUT's: taken as a \
                     bench node's (a quick stop when its code is not 0); check the nodes' IDs"
                );
                let mut live = lock(&shared.live);
                live.status.unknown_node_emcy.note(&e, t_us);
                live.emcy.push(e);
            }
        }
    }
}

/// Where an EMCY came from, for the safety rules (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum EmcySource {
    /// One of the bench's nodes: a quick stop.
    Bench,
    /// The device under test: recorded, no quick stop.
    Dut,
    /// Nobody's: taken as a bench node's.
    Unknown,
}

/// The source of an EMCY from `node`, with the bench's nodes `bench` and whether a run
/// declared `node` the DUT's (`dut`). A bench node stays a bench node whatever is declared.
pub(super) fn emcy_source(node: u8, bench: &[u8], dut: bool) -> EmcySource {
    if bench.contains(&node) {
        EmcySource::Bench
    } else if dut {
        EmcySource::Dut
    } else {
        EmcySource::Unknown
    }
}

/// The EMCYs of one kind of source, for `/status`.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct EmcyTally {
    /// How many came since the service started.
    pub count: u64,
    /// The last one.
    pub last: Option<EmcyView>,
}

/// One EMCY, as `/status` shows it.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct EmcyView {
    /// The node that sent it.
    pub node: u8,
    /// Its error code, `0x....`.
    pub code: String,
    /// The code's class (the `class` label of `ratebench_dut_emcy_total`).
    pub class: &'static str,
    /// What the code means (CiA 301 / CiA 402).
    pub description: &'static str,
    /// The error register (0x1001), `0x..`.
    pub register: String,
    /// The manufacturer-specific bytes, hex.
    pub vendor: String,
    /// When it was read, s since the service started (the time base of `/estimates`).
    pub t_s: f64,
}

impl EmcyTally {
    /// Counts `e`, read at `t_us`, as the last.
    pub(super) fn note(&mut self, e: &Emcy, t_us: u64) {
        self.count += 1;
        self.last = Some(EmcyView {
            node: e.node.get(),
            code: format!("{:#06x}", e.error_code),
            class: crate::metrics::emcy_class(e.error_code),
            description: e.description(),
            register: format!("{:#04x}", e.error_register),
            vendor: e.vendor.iter().map(|b| format!("{b:02x}")).collect(),
            t_s: seconds(t_us),
        });
    }
}

#[cfg(test)]
mod tests {
    use embedded_can::{Frame, StandardId};
    use prometheus::Registry;
    use ratebench_canopen::heartbeat::HeartbeatConsumer;
    use ratebench_core::profile::Profile;
    use ratebench_link::MemoryBus;

    use super::*;
    use crate::links::CanMemory;
    use crate::metrics::Metrics;
    use crate::runtime::shared::Live;
    use crate::samples::SampleStore;

    fn frame(id: u16, byte: u8) -> CanFrame {
        CanFrame::new(StandardId::new(id).unwrap(), &[byte]).unwrap()
    }

    fn shared(can_text: &str) -> (Arc<Shared>, crate::config::Settings) {
        let settings = crate::testbench::settings(&[("[service.can]\n", can_text)]);
        let registry = Registry::new();
        let metrics = Metrics::new(&registry, &[], &["can0"]).unwrap();
        let (requests, _keep) = std::sync::mpsc::channel();
        let shared = Arc::new(Shared::new(
            SampleStore::new([50_000; 4], 10_000_000),
            Live::new(HeartbeatConsumer::new(), Profile::hold()),
            metrics,
            registry,
            None,
            requests,
        ));
        (shared, settings)
    }

    /// The CAN task for `shared` on `bus`, with the dispatch and the bench's nodes of
    /// `settings` and the DUT's tap `tap`: the control loop's queue, the cancel, the task.
    fn start(
        shared: &Arc<Shared>,
        settings: &crate::config::Settings,
        bus: &MemoryBus,
        tap: Option<crate::dut_tap::CanTap>,
    ) -> (
        mpsc::Sender<CanFrame>,
        CancellationToken,
        tokio::task::JoinHandle<()>,
    ) {
        let (out, queued) = mpsc::channel(16);
        let cancel = CancellationToken::new();
        let task = tokio::spawn(can_task(
            shared.clone(),
            Box::new(CanMemory(bus.clone())),
            "can0".into(),
            CanDispatch::from_settings(settings).unwrap(),
            queued,
            BusNodes {
                nodes: settings.bus_nodes(),
                boot: None,
                tap,
            },
            cancel.clone(),
        ));
        (out, cancel, task)
    }

    /// An encoder node on the bus that answers SYNC k (k = 1, 2, ...) `delay_us(k)` after it
    /// got it; returns the service times of each SYNC's instant on the bus.
    fn answering_node(
        bus: &MemoryBus,
        shared: Arc<Shared>,
        delay_us: fn(u64) -> u64,
    ) -> Arc<std::sync::Mutex<Vec<u64>>> {
        use ratebench_canopen::cia406::{Encoder, EncoderConfig, EncoderReading};
        let got = Arc::new(std::sync::Mutex::new(Vec::new()));
        let g = got.clone();
        let (tx, mut rx) = bus.open();
        let enc = Encoder::new(EncoderConfig::new(
            ratebench_canopen::NodeId::new(5).unwrap(),
        ))
        .unwrap();
        tokio::spawn(async move {
            let mut k = 0u64;
            while let Ok(ev) = rx.recv().await {
                let CanEvent::Frame { frame, at } = ev else {
                    continue;
                };
                if standard_data_id(&frame) != Some(SYNC_COB_ID) {
                    continue;
                }
                k += 1;
                // The SYNC's instant on the bus (the memory bus carries its send instant).
                g.lock().unwrap().push(shared.us_since_epoch(at));
                let f: CanFrame = enc
                    .encode(&EncoderReading {
                        position: k as i64,
                        speed: None,
                    })
                    .unwrap();
                let tx = tx.clone();
                let d = delay_us(k);
                tokio::spawn(async move {
                    tokio::time::sleep(Duration::from_micros(d)).await;
                    let _ = tx.send(f).await;
                });
            }
        });
        got
    }

    /// Runs the CAN task with `n` SYNCs queued every `period_us`; returns the encoder samples
    /// stored (time, position) and the times the node got each SYNC.
    async fn syncs_answered(
        can_text: &str,
        n: u64,
        period_us: u64,
        delay_us: fn(u64) -> u64,
    ) -> (Vec<(u64, u64)>, Vec<u64>) {
        let (shared, settings) = shared(can_text);
        let bus = MemoryBus::new("test", 256);
        let got = answering_node(&bus, shared.clone(), delay_us);
        let (out, cancel, task) = start(&shared, &settings, &bus, None);
        tokio::time::sleep(Duration::from_millis(1)).await;
        for _ in 0..n {
            // Queued by the control loop some time before the writer sends it.
            out.send(Sync { counter: None }.encode().unwrap())
                .await
                .unwrap();
            tokio::time::sleep(Duration::from_micros(period_us)).await;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
        cancel.cancel();
        drop(out);
        task.await.unwrap();
        let store = lock(&shared.store);
        let upr = f64::from(
            ratebench_canopen::cia406::EncoderConfig::new(
                ratebench_canopen::NodeId::new(5).unwrap(),
            )
            .units_per_revolution,
        );
        let samples = store
            .after(ratebench_core::Channel::Encoder, None)
            .map(|s| {
                let position = (s.value * upr / std::f64::consts::TAU).round() as u64;
                (s.t_us, position)
            })
            .collect();
        let got = got.lock().unwrap().clone();
        (samples, got)
    }

    fn emcy_frame(node: u8, code: u16) -> CanFrame {
        Emcy {
            node: ratebench_canopen::NodeId::new(node).unwrap(),
            error_code: code,
            error_register: 0x01,
            vendor: [1, 2, 3, 4, 5],
        }
        .encode()
        .unwrap()
    }

    /// The value of one series in `registry`'s text.
    fn metric(registry: &Registry, series: &str) -> f64 {
        crate::metrics::test_support::value(&crate::metrics::encode(registry), series)
    }

    /// The DUT's EMCY (node 0x30, declared through the tap) is counted, shown and passed to
    /// the run, not to the control loop; the drive's and an unknown node's go to the control
    /// loop (a quick stop); once the run's receiver is gone, node 0x30 is nobody's.
    #[tokio::test(start_paused = true)]
    async fn emcys_are_sorted_by_their_node() {
        let (shared, settings) = shared("[service.can]\n");
        assert_eq!(settings.bus_nodes(), [1, 5], "drive and encoder");
        let bus = MemoryBus::new("test", 64);
        let tap = crate::dut_tap::CanTap::new();
        let mut run = tap.subscribe_node(0x30, [0x1B0]);
        let (out, cancel, task) = start(&shared, &settings, &bus, Some(tap));
        let (tx, _rx) = bus.open();
        tokio::time::sleep(Duration::from_millis(1)).await;
        for (node, code) in [(0x30, 0x5000), (1, 0x2310), (0x31, 0x1000), (5, 0x7305)] {
            tx.send(emcy_frame(node, code)).await.unwrap();
            tokio::time::sleep(Duration::from_millis(1)).await;
        }
        let to_loop: Vec<(u8, u16)> = std::mem::take(&mut lock(&shared.live).emcy)
            .iter()
            .map(|e| (e.node.get(), e.error_code))
            .collect();
        assert_eq!(to_loop, [(1, 0x2310), (0x31, 0x1000), (5, 0x7305)]);
        let r = &shared.registry;
        assert_eq!(
            metric(r, "ratebench_dut_emcy_total{class=\"device_hardware\"}"),
            1.0
        );
        assert_eq!(
            metric(r, "ratebench_dut_emcy_total{class=\"current\"}"),
            0.0
        );
        assert_eq!(metric(r, "ratebench_unknown_node_emcy_total"), 1.0);
        let (dut, unknown) = {
            let live = lock(&shared.live);
            (
                live.status.dut_emcy.clone(),
                live.status.unknown_node_emcy.clone(),
            )
        };
        assert_eq!(dut.count, 1);
        let last = dut.last.unwrap();
        assert_eq!(
            (
                last.node,
                last.code.as_str(),
                last.class,
                last.register.as_str()
            ),
            (0x30, "0x5000", "device_hardware", "0x01")
        );
        assert_eq!(last.vendor, "0102030405");
        assert_eq!(unknown.count, 1);
        assert_eq!(unknown.last.unwrap().node, 0x31);
        // The run gets the DUT's EMCY with the stamp `/status` shows.
        let f = run.try_recv().expect("the DUT's EMCY on the tap");
        assert_eq!(standard_data_id(&f.frame), Some(0x0B0));
        assert_eq!(Emcy::decode(&f.frame).unwrap().error_code, 0x5000);
        assert!((seconds(f.t_us) - last.t_s).abs() < 1e-9);
        assert!(run.try_recv().is_none(), "only the DUT's frames");
        // The run is over: the same node's EMCY is now an unknown node's, a quick stop.
        drop(run);
        tx.send(emcy_frame(0x30, 0x5000)).await.unwrap();
        tokio::time::sleep(Duration::from_millis(1)).await;
        assert_eq!(lock(&shared.live).emcy.len(), 1);
        assert_eq!(metric(r, "ratebench_unknown_node_emcy_total"), 2.0);
        cancel.cancel();
        drop(out);
        task.await.unwrap();
    }

    /// The whole service on the test bench, running 1 rad/s: the DUT's EMCY leaves the table
    /// running (no quick stop, counted), the drive's then quick-stops it.
    #[tokio::test(start_paused = true)]
    async fn a_dut_emcy_does_not_stop_the_table_a_drive_emcy_does() {
        let bench = crate::testbench::Bench::new();
        bench.start();
        let mut settings = crate::testbench::settings(&[]);
        settings.profile = Profile::constant(1.0);
        let mut links = bench.links(&settings);
        let tap = crate::dut_tap::CanTap::new();
        links.can_tap = Some(tap.clone());
        let mut run = tap.subscribe_node(0x30, [0x1B0]);
        let registry = Registry::new();
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let r = registry.clone();
        let est = bench.estimator();
        let svc = tokio::spawn(async move {
            crate::run(
                settings,
                links,
                est,
                r,
                crate::RunOptions {
                    listener: Some(tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap()),
                    record: None,
                },
                async move {
                    let _ = stopped.await;
                },
            )
            .await
        });
        let quick = |r: &Registry| metric(r, "ratebench_quick_stops_total{reason=\"emcy\"}");
        tokio::time::sleep(Duration::from_secs(2)).await;
        let w = bench.plant.lock().unwrap().w;
        assert!((w - 1.0).abs() < 1e-2, "running at 1 rad/s: {w}");
        let (tx, _rx) = bench.bus.open();
        tx.send(emcy_frame(0x30, 0x5000)).await.unwrap();
        tokio::time::sleep(Duration::from_millis(500)).await;
        assert_eq!(quick(&registry), 0.0, "the DUT's EMCY stops nothing");
        assert_eq!(
            metric(
                &registry,
                "ratebench_dut_emcy_total{class=\"device_hardware\"}"
            ),
            1.0
        );
        assert_eq!(
            metric(
                &registry,
                "ratebench_drive_state{state=\"operation_enabled\"}"
            ),
            1.0
        );
        let w = bench.plant.lock().unwrap().w;
        assert!((w - 1.0).abs() < 1e-2, "still at 1 rad/s: {w}");
        assert!(run.try_recv().is_some(), "the run got the DUT's EMCY");
        // The drive's EMCY (node 1) is a quick stop within two cycles.
        tx.send(emcy_frame(1, 0x2310)).await.unwrap();
        tokio::time::sleep(Duration::from_millis(3)).await;
        assert_eq!(quick(&registry), 1.0, "the drive's EMCY is a quick stop");
        assert_eq!(
            metric(
                &registry,
                "ratebench_quick_stops_total{reason=\"no_estimate\"}"
            ),
            0.0
        );
        let _ = stop.send(());
        let report = svc.await.unwrap().unwrap();
        assert_eq!(report.quick_stops, 1);
    }

    /// The TPDO answering SYNC k, sent 1 ms after it, takes the time SYNC k went out (the
    /// node got it at that very time: the memory bus delivers at once), not its receipt.
    #[tokio::test(start_paused = true)]
    async fn a_tpdo_is_stamped_with_the_sync_it_answers() {
        let (samples, got) = syncs_answered("[service.can]\n", 20, 4000, |_| 1000).await;
        assert_eq!(samples.len(), 20, "{samples:?}");
        assert_eq!(got.len(), 20);
        for (t, k) in &samples {
            let k = *k as usize;
            assert_eq!(*t, got[k - 1], "SYNC {k}: stamped {t}, sent {}", got[k - 1]);
        }
    }

    /// On receipt stamps, the same TPDOs take their receipt time, 1 ms after their SYNC.
    #[tokio::test(start_paused = true)]
    async fn receipt_stamps_are_the_receipt_time() {
        let (samples, got) =
            syncs_answered("[service.can]\nstamp = \"receipt\"\n", 10, 4000, |_| 1000).await;
        assert_eq!(samples.len(), 10);
        for (t, k) in &samples {
            assert_eq!(*t, got[*k as usize - 1] + 1000, "{samples:?} {got:?}");
        }
    }

    /// Without a counter, a TPDO read after the next SYNC went out takes the next SYNC's time
    /// (documented in `SyncClock`): SYNC 5's answer comes 5 ms late, after SYNC 6 (4 ms on).
    #[tokio::test(start_paused = true)]
    async fn without_a_counter_a_late_tpdo_takes_the_next_sync() {
        let late = |k| if k == 5 { 5000 } else { 1000 };
        let (samples, got) = syncs_answered("[service.can]\n", 10, 4000, late).await;
        let five = samples
            .iter()
            .find(|(_, k)| *k == 5)
            .expect("SYNC 5's answer");
        assert_eq!(five.0, got[5], "SYNC 6's time");
        for (t, k) in samples.iter().filter(|(_, k)| *k != 5) {
            assert_eq!(*t, got[*k as usize - 1]);
        }
    }

    /// In real time, on the memory bus: each TPDO's stamp is its SYNC's registration, taken
    /// just before the hand-over, so it is at or before the instant the SYNC was on the bus
    /// (the node's `at`) and close to it. Prints the hand-over's delay. Without a counter, a
    /// TPDO the reader takes only after the next SYNC went out has that SYNC's time (the
    /// documented rule, `without_a_counter_a_late_tpdo_takes_the_next_sync`): on a loaded
    /// host a few do, and each must then be stamped no later than the next SYNC's bus instant.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn in_real_time_the_stamp_is_the_syncs_instant_on_the_bus() {
        let (samples, got) = syncs_answered("[service.can]\n", 200, 2000, |_| 0).await;
        assert!(samples.len() >= 150, "{} of 200 answered", samples.len());
        let mut next = 0;
        let mut d: Vec<u64> = samples
            .iter()
            .filter_map(|(t, k)| {
                let on_bus = got[*k as usize - 1];
                if *t <= on_bus {
                    return Some(on_bus - t);
                }
                let following = got.get(*k as usize).copied();
                assert!(
                    following.is_some_and(|f| *t <= f),
                    "SYNC {k}: stamped {t} after its bus instant {on_bus} and after the next \
                     SYNC's {following:?}"
                );
                next += 1;
                None
            })
            .collect();
        assert!(
            next * 20 <= samples.len(),
            "{next} of {} TPDOs took the next SYNC's time (read late)",
            samples.len()
        );
        d.sort_unstable();
        let (med, max) = (d[d.len() / 2], d[d.len() - 1]);
        println!(
            "SYNC stamp to bus instant: median {med} µs, max {max} µs over {} SYNCs; {next} \
             read after the next SYNC",
            d.len()
        );
        assert!(med <= 200, "median hand-over {med} µs");
    }

    /// The SYNC goes out with its counter when `sync_counter` is set.
    #[tokio::test(start_paused = true)]
    async fn the_writer_gives_each_sync_its_counter() {
        let (shared, settings) = shared("[service.can]\nsync_counter = 3\n");
        let bus = MemoryBus::new("test", 64);
        let mut monitor = bus.monitor();
        let (out, cancel, task) = start(&shared, &settings, &bus, None);
        for _ in 0..5 {
            out.send(Sync { counter: None }.encode().unwrap())
                .await
                .unwrap();
        }
        let mut counters = Vec::new();
        for _ in 0..5 {
            let ev = tokio::time::timeout(Duration::from_secs(1), monitor.recv())
                .await
                .unwrap()
                .unwrap();
            if let CanEvent::Frame { frame, .. } = ev {
                counters.push(Sync::decode(&frame).unwrap().counter);
            }
        }
        assert_eq!(counters, [1, 2, 3, 1, 2].map(Some));
        cancel.cancel();
        drop(out);
        task.await.unwrap();
    }

    #[tokio::test(start_paused = true)]
    async fn at_cancel_the_writer_sends_what_the_ended_control_loop_queued() {
        let (shared, settings) = shared("[service.can]\n");
        let bus = MemoryBus::new("test", 64);
        let mut monitor = bus.monitor();
        let (out, cancel, task) = start(&shared, &settings, &bus, None);
        tokio::time::sleep(Duration::from_millis(10)).await;
        // The control loop's last frames are still queued (the writer has not run since) when
        // the task sees the cancel: they go out all the same, and the task ends once the queue,
        // closed with the control loop, is empty.
        cancel.cancel();
        for i in 0..3 {
            out.try_send(frame(0x201, i)).unwrap();
        }
        drop(out);
        tokio::time::timeout(Duration::from_secs(5), task)
            .await
            .expect("the CAN task ends at cancel")
            .unwrap();
        for i in 0..3 {
            let received = tokio::time::timeout(Duration::from_secs(1), monitor.recv())
                .await
                .unwrap_or_else(|_| panic!("frame {i} was not sent"));
            match received.unwrap() {
                CanEvent::Frame { frame, .. } => assert_eq!(frame.data(), &[i]),
                other => panic!("expected frame {i}, got {other:?}"),
            }
        }
    }
}
