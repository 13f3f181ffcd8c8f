//! The CANopen master's own tasks on the CAN link: the boot-up of each configured node by SDO
//! (`[[service.can.node]]`, run by `ratebench_canopen::boot::BootSet`) and the master's
//! heartbeat (`service.can.master`).
//!
//! The CAN reader hands this task the frames a boot-up answers to (SDO replies 0x580 + n,
//! boot-up and heartbeat messages 0x700 + n); the task sends the requests and the heartbeat
//! through the CAN writer's queue, and publishes each node's state in the live state: the
//! control loop keeps the drive disabled while any node is not configured or verified
//! ([`BootView::ready`]), and `/status` shows each node's state and error. A node that
//! produces a heartbeat is ready only once its heartbeat says operational after NMT start
//! (`starting` until then), and only while it says so: a node whose heartbeat drops back to
//! pre-operational or stopped keeps its state (`configured`, its `nmt` showing where it is)
//! but the view is not `ready` until it is operational again. The drive's enable sequence
//! never goes to a node that is not running its PDOs; a drive that leaves operational once
//! enabled is a quick stop (`drive_not_operational`, from its own heartbeat in the control
//! loop).
//!
//! The same task reads the drive's error code 0x603F by SDO when the control loop asks
//! ([`Shared::read_error_code`], set when the drive's fault bit changes), once every node is
//! ready, and hands the value to the control loop ([`super::shared::Live::error_code`]).

use std::sync::Arc;
use std::time::Duration;

use embedded_can::{Frame, Id};
use ratebench_canopen::NodeId;
use ratebench_canopen::boot::{BootSet, NodeState};
use ratebench_canopen::client::{SdoClient, Step, Transferred};
use ratebench_canopen::master::MasterHeartbeat;
use ratebench_canopen::nmt::NmtState;
use serde::Serialize;
use socketcan::CanFrame;
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;

use super::shared::{Shared, lock};

/// How often the boot-up and the master heartbeat are polled.
const POLL: Duration = Duration::from_millis(2);

/// A frame the CAN reader hands to the boot-up, with its receipt time, µs since the epoch.
pub(crate) type BootFrame = (CanFrame, u64);

/// Whether a received frame matters to the boot-up: an SDO reply or an NMT error control
/// message (boot-up or heartbeat).
pub(crate) fn wanted(frame: &CanFrame) -> bool {
    match frame.id() {
        Id::Standard(id) => matches!(id.as_raw(), 0x581..=0x5FF | 0x701..=0x77F),
        Id::Extended(_) => false,
    }
}

/// One node's boot-up in `/status`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct NodeBootView {
    /// The node-ID.
    pub node: u8,
    /// waiting, configuring, starting (NMT start sent, its heartbeat not yet operational),
    /// configured, verified or failed.
    pub state: &'static str,
    /// The NMT state of the node's last heartbeat (boot_up, stopped, operational,
    /// pre_operational), `null` before one came.
    pub nmt: Option<&'static str>,
    /// Why it failed (names the node, the object, the abort or the values), `null` otherwise.
    pub error: Option<String>,
    /// SDO requests sent so far (round trips).
    pub sdo_requests: u64,
    /// From the node's first sign of life to the end of its boot-up, ms.
    pub elapsed_ms: Option<f64>,
}

/// The boot-up as the control loop and `/status` see it.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct BootView {
    /// Whether every configured node is configured or verified and, if it has a heartbeat,
    /// operational now (true without boot-up configuration): the drive may be enabled only
    /// then.
    pub ready: bool,
    /// Each configured node.
    pub nodes: Vec<NodeBootView>,
}

impl BootView {
    /// The view before the boot-up task ran: ready only when there is nothing to boot.
    pub(crate) fn initial(nodes: &[u8]) -> BootView {
        BootView {
            ready: nodes.is_empty(),
            nodes: nodes
                .iter()
                .map(|&node| NodeBootView {
                    node,
                    state: "waiting",
                    nmt: None,
                    error: None,
                    sdo_requests: 0,
                    elapsed_ms: None,
                })
                .collect(),
        }
    }

    fn of(set: &BootSet) -> BootView {
        BootView {
            ready: set.nodes().is_empty() || set.all_ready(),
            nodes: set
                .nodes()
                .iter()
                .map(|b| {
                    let (state, error) = match b.state() {
                        NodeState::Waiting => ("waiting", None),
                        NodeState::Configuring => ("configuring", None),
                        NodeState::Starting => ("starting", None),
                        NodeState::Configured => ("configured", None),
                        NodeState::Verified => ("verified", None),
                        NodeState::Failed(e) => ("failed", Some(e.to_string())),
                    };
                    let st = b.stats();
                    NodeBootView {
                        node: b.node().get(),
                        state,
                        nmt: b.nmt_state().map(nmt_label),
                        error,
                        sdo_requests: st.sdo_requests,
                        elapsed_ms: st.elapsed.map(|d| d.as_secs_f64() * 1e3),
                    }
                })
                .collect(),
        }
    }
}

/// The label of an NMT state in `/status`.
fn nmt_label(s: NmtState) -> &'static str {
    match s {
        NmtState::BootUp => "boot_up",
        NmtState::Stopped => "stopped",
        NmtState::Operational => "operational",
        NmtState::PreOperational => "pre_operational",
    }
}

/// The drive's error code object (CiA 402).
const ERROR_CODE: u16 = 0x603F;

/// Reads the drive's 0x603F when the control loop asks.
struct ErrorCodeReader {
    client: SdoClient,
}

impl ErrorCodeReader {
    /// Starts a read when one is asked for and every node is `ready` (no boot-up transfer
    /// is then under way on the drive's SDO server).
    fn poll(&mut self, shared: &Shared, ready: bool, now: Duration, frames: &mut Vec<CanFrame>) {
        use std::sync::atomic::Ordering;
        if let Some(step) = self.client.poll(now) {
            self.step(shared, step, frames);
        }
        if self.client.is_busy() || !ready || !shared.read_error_code.swap(false, Ordering::Relaxed)
        {
            return;
        }
        match self.client.start_upload(ERROR_CODE, 0, now) {
            Ok(f) => frames.push(f),
            Err(e) => tracing::warn!("reading the drive's error code: {e}"),
        }
    }

    fn on_frame(&mut self, shared: &Shared, f: &CanFrame, now: Duration, out: &mut Vec<CanFrame>) {
        if let Some(step) = self.client.on_frame(f, now) {
            self.step(shared, step, out);
        }
    }

    fn step(&mut self, shared: &Shared, step: Step<CanFrame>, frames: &mut Vec<CanFrame>) {
        frames.extend(step.send);
        match step.done {
            Some(Ok(Transferred::Uploaded(b))) if b.len() >= 2 => {
                lock(&shared.live).error_code = Some(u16::from_le_bytes([b[0], b[1]]));
            }
            Some(Ok(other)) => {
                tracing::warn!("the drive's 0x603F: not a UNSIGNED16: {other:?}");
            }
            Some(Err(e)) => tracing::warn!("reading the drive's error code failed: {e}"),
            None => {}
        }
    }
}

/// Runs the boot-up of `set` and the master heartbeat until `cancel`: frames from `rx`, time
/// from the run's clock; requests and heartbeats go out on `out`. `drive` (its node-ID and
/// the SDO timeout): whose 0x603F to read when the control loop asks.
pub(super) async fn boot_task(
    shared: Arc<Shared>,
    (mut set, mut heartbeat): (BootSet, Option<MasterHeartbeat>),
    drive: Option<(NodeId, Duration)>,
    mut rx: mpsc::UnboundedReceiver<BootFrame>,
    out: mpsc::Sender<CanFrame>,
    cancel: CancellationToken,
) {
    let mut reader = drive.map(|(node, timeout)| ErrorCodeReader {
        client: SdoClient::new(node, timeout),
    });
    let mut tick = tokio::time::interval(POLL);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let mut shown = BootView::of(&set);
    let mut frames: Vec<CanFrame> = Vec::new();
    let mut full_logged = false;
    loop {
        let now_us = tokio::select! {
            () = cancel.cancelled() => return,
            f = rx.recv() => match f {
                Some((frame, t_us)) => {
                    let at = Duration::from_micros(t_us);
                    frames.extend(set.on_frame(&frame, at));
                    if let Some(r) = &mut reader {
                        r.on_frame(&shared, &frame, at, &mut frames);
                    }
                    t_us
                }
                None => return,
            },
            _ = tick.tick() => shared.now_us(),
        };
        let now = Duration::from_micros(now_us);
        frames.extend(set.poll::<CanFrame>(now));
        if let Some(r) = &mut reader {
            r.poll(&shared, shown.ready, now, &mut frames);
        }
        if let Some(hb) = &mut heartbeat {
            match hb.poll::<CanFrame>(now) {
                Some(Ok(f)) => frames.push(f),
                Some(Err(e)) => tracing::error!("master heartbeat not encodable: {e}"),
                None => {}
            }
        }
        for f in frames.drain(..) {
            if let Some(r) = &shared.recorder {
                r.can(now_us, &f, true);
            }
            if out.try_send(f).is_err() && !full_logged {
                full_logged = true;
                tracing::warn!("CAN send queue full or closed: boot-up frames dropped");
            }
        }
        let view = BootView::of(&set);
        if view != shown {
            log_changes(&shown, &view);
            lock(&shared.live).status.boot = view.clone();
            shown = view;
        }
    }
}

/// One log line per node whose state changed.
fn log_changes(before: &BootView, after: &BootView) {
    for n in &after.nodes {
        let was = before.nodes.iter().find(|b| b.node == n.node);
        if was.is_some_and(|w| w.state == n.state) {
            continue;
        }
        match (&n.error, n.state) {
            (Some(e), _) => tracing::error!(node = n.node, "boot-up failed, node kept out: {e}"),
            (None, "configured" | "verified") => tracing::info!(
                node = n.node,
                state = n.state,
                sdo_round_trips = n.sdo_requests,
                elapsed_ms = n.elapsed_ms,
                "node booted"
            ),
            (None, s) => tracing::info!(node = n.node, state = s, "boot-up"),
        }
    }
    if after.ready && !before.ready {
        tracing::info!("every node booted: the drive may be enabled");
    }
    if before.ready && !after.ready {
        for n in after.nodes.iter().filter(|n| n.error.is_none()) {
            if n.nmt.is_some_and(|s| s != "operational") {
                tracing::warn!(
                    node = n.node,
                    state = n.state,
                    nmt = n.nmt,
                    "node left operational: not ready until its heartbeat says operational"
                );
            }
        }
    }
}
