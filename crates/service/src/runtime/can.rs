//! The CAN link: its reader sorts frames into samples, drive feedback, heartbeats and EMCYs;
//! its writer sends what the control loop queues (SYNC, RPDOs, NMT).

use std::sync::Arc;
use std::time::Duration;

use ratebench_link::{CanEvent, CanRx, CanTx};
use socketcan::CanFrame;
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;

use super::boot::{BootFrame, wanted};
use super::reconnect::{Session, reconnecting};
use super::shared::{Shared, lock};
use crate::links::{CanDispatch, CanMessage, CanOpener};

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
    let mut reader = Reader {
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
        let mut writer = tokio::spawn(write(tx, self.out.clone(), name.to_string()));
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

/// Sends the frames of `out` until it is closed and empty, or the link fails.
async fn write(tx: CanTx, out: Arc<tokio::sync::Mutex<mpsc::Receiver<CanFrame>>>, name: String) {
    let mut out = out.lock().await;
    while let Some(f) = out.recv().await {
        if let Err(e) = tx.send(f).await {
            tracing::warn!(link = %name, "send failed: {e}");
            return;
        }
    }
}

/// The receiving side of the CAN link, kept across reopenings.
struct Reader<'a> {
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

    /// One frame read at `at`: stamped under the store's lock, its samples stored, the rest
    /// into the live state.
    fn frame(&mut self, frame: &CanFrame, at: tokio::time::Instant) {
        let shared = self.shared;
        let m = &shared.metrics;
        let l = [self.name];
        let (t_us, msg) = {
            let mut store = lock(&shared.store);
            let t_us = store.stamp(shared.us_since_epoch(at));
            let msg = self.dispatch.dispatch(frame, t_us);
            if let CanMessage::Samples(s) = &msg {
                for s in s {
                    store.push(*s);
                }
            }
            (t_us, msg)
        };
        if let Some(r) = &shared.recorder {
            r.can(t_us, frame, false);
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
