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
//! arrive). The link's `latency_s` is subtracted from every stamp. The writer records the SYNC (with its time and
//! counter) and the reader each frame it read while they hold the lock, so the recording keeps
//! the order the stamps were decided in, and replay decides them again in that order, the cuts
//! found from the recorded window ends.

use std::sync::Arc;
use std::time::Duration;

use ratebench_link::{CanEvent, CanRx, CanTx};
use socketcan::CanFrame;
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;

use super::boot::{BootFrame, wanted};
use super::reconnect::{Session, reconnecting};
use embedded_can::Frame as _;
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
        shared: &shared,
        name: &name,
        dispatch,
        nodes,
        boot,
        tap,
        out: Arc::new(tokio::sync::Mutex::new(out)),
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

/// The receiving side of the CAN link, kept across reopenings.
struct Reader<'a> {
    /// The shared state, for the writer task.
    owner: Arc<Shared>,
    /// Whether a late TPDO was logged (once per run; each is counted).
    late_logged: bool,
    shared: &'a Shared,
    name: &'a str,
    dispatch: CanDispatch,
    nodes: Vec<u8>,
    /// Where the frames the boot-up answers to go (SDO replies, boot-up and heartbeats).
    boot: Option<mpsc::UnboundedSender<BootFrame>>,
    tap: Option<crate::dut_tap::CanTap>,
    /// The frames the control loop queues, shared with each connection's writer.
    out: Arc<tokio::sync::Mutex<mpsc::Receiver<CanFrame>>>,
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
        let (t_us, msg, stamp, arrived) = {
            let mut store = lock(&shared.store);
            // Strictly after the latest cut, so that replay tells the windows cut before this
            // frame from the recorded window ends (`crate::samples::cut_before`).
            // The link's receipt time is never after now (a clock mapped wrong would put it
            // there, and then a window cut later could count as cut before it in replay).
            let cut = store.cut_end();
            let arrived = shared.now_us();
            let t_us = store.receipt(shared.us_since_epoch(at).min(arrived));
            let mut msg = self.dispatch.dispatch(frame, t_us);
            let stamp = stamp_samples(&mut store.sync, frame, (t_us, cut), &mut msg);
            if let CanMessage::Samples(s) = &msg {
                for s in s {
                    store.push(*s);
                }
            }
            if let Some(r) = &shared.recorder {
                r.can(t_us, frame, false);
            }
            (t_us, msg, stamp, arrived)
        };
        if let Some(Stamp::Sync(t) | Stamp::Receipt(t)) = stamp {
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
            CanMessage::Emcy(e) => lock(&shared.live).emcy.push(e),
            CanMessage::Bad(why) => {
                m.can_rejected_frames.with_label_values(&l).inc();
                tracing::warn!(link = %self.name, "bad frame: {why}");
            }
            CanMessage::Samples(_) | CanMessage::Other => {}
        }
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
        let (out, queued) = mpsc::channel(16);
        let cancel = CancellationToken::new();
        let task = tokio::spawn(can_task(
            shared.clone(),
            Box::new(CanMemory(bus.clone())),
            "can0".into(),
            CanDispatch::from_settings(&settings).unwrap(),
            queued,
            BusNodes {
                nodes: settings.bus_nodes(),
                boot: None,
                tap: None,
            },
            cancel.clone(),
        ));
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
        let (out, queued) = mpsc::channel(16);
        let cancel = CancellationToken::new();
        let task = tokio::spawn(can_task(
            shared,
            Box::new(CanMemory(bus.clone())),
            "can0".into(),
            CanDispatch::from_settings(&settings).unwrap(),
            queued,
            BusNodes {
                nodes: settings.bus_nodes(),
                boot: None,
                tap: None,
            },
            cancel.clone(),
        ));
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
        let settings = crate::testbench::settings(&[]);
        let registry = Registry::new();
        let metrics = Metrics::new(&registry, &[], &["can0"]).unwrap();
        let (requests, _keep) = std::sync::mpsc::channel();
        let shared = Arc::new(Shared::new(
            SampleStore::new([50_000; 4], 1_000_000),
            Live::new(HeartbeatConsumer::new(), Profile::hold()),
            metrics,
            registry,
            None,
            requests,
        ));
        let bus = MemoryBus::new("test", 64);
        let mut monitor = bus.monitor();
        let (out, queued) = mpsc::channel(16);
        let cancel = CancellationToken::new();
        let task = tokio::spawn(can_task(
            shared,
            Box::new(CanMemory(bus.clone())),
            "can0".into(),
            CanDispatch::from_settings(&settings).unwrap(),
            queued,
            BusNodes {
                nodes: settings.bus_nodes(),
                boot: None,
                tap: None,
            },
            cancel.clone(),
        ));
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
