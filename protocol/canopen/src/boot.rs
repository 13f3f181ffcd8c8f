//! Boot-up of a node by the master (CiA 302-2 style), as a pure state machine.
//!
//! A [`NodeSetup`] says what the master expects of a node (identity) and what it writes
//! (PDO communication and mapping parameters, heartbeats, abort connection option, SYNC,
//! mode). A [`BootUp`] runs it: it waits for the node's boot-up message or heartbeat, reads
//! 0x1000 and 0x1018 and compares them, puts the node in pre-operational if it is not there,
//! writes the configuration over SDO (mappings by CiA 301's procedure: disable the PDO by
//! setting the COB-ID's bit 31, set the mapping count to 0, write the entries, set the count,
//! enable the PDO), reads back every value written, and sends NMT start. A node that sends
//! heartbeats (or is set up to) is ready only once its heartbeat says operational
//! ([`NodeState::Starting`] until then, failed after the boot timeout). A node with
//! `configure = false` is only verified, by reading the same values.
//!
//! [`BootSet`] runs several nodes and answers the one question the drive enable depends on:
//! [`BootSet::all_ready`]. While any node is not configured or verified, the caller must not
//! enable the drive.
//!
//! No IO, no clock: the caller passes `now` and every received frame, and sends the frames
//! returned:
//!
//! ```text
//! let mut set = BootSet::new(&setups, &master_heartbeat, BootOptions::default(), now)?;
//! // for every frame received:   send(set.on_frame(&frame, now))
//! // every few milliseconds:     send(set.poll(now))
//! // before enabling the drive:  set.all_ready()  (false: log set.errors(), stay disabled)
//! ```
//!
//! A node that sends a boot-up message again, even after its boot-up ended, is booted again
//! (it lost its configuration), and is not ready until that ends. A node whose heartbeat
//! drops back to pre-operational or stopped after its boot-up keeps its configuration but is
//! not ready while its heartbeat says so ([`BootUp::is_ready`]).
//!
//! A setup as a TOML table (the keys of [`NodeSetup`] and [`PdoSetup`]):
//!
//! ```toml
//! node_id = 1
//! configure = true                 # false: only read and compare
//! heartbeat_producer_ms = 50       # 0x1017
//! heartbeat_consumer_ms = 250      # 0x1016 sub 1, watching the master (<= 3 periods)
//! abort_connection = "quick_stop"  # 0x6007: no_action, fault, disable_voltage, quick_stop
//! sync_period_us = 10000           # 0x1006, only if the node has it
//! mode = 10                        # 0x6060 (10: cyclic synchronous torque)
//!
//! [identity]                       # each key optional
//! vendor_id = 0x0000_0A1B
//! product_code = 0x1234
//!
//! [[rpdo]]
//! number = 1
//! transmission_type = 1            # synchronous, every SYNC
//! event_timer_ms = 300             # RPDO deadline monitoring
//! mapping = [0x60400010, 0x60710010]
//!
//! [[tpdo]]
//! number = 1
//! transmission_type = 1
//! mapping = [0x60410010, 0x606C0020, 0x60770010]
//! ```

mod plan;
mod setup;

use crate::client::{SdoClient, SdoError, Step, Transferred};
use crate::heartbeat::Heartbeat;
use crate::master::MasterHeartbeatSetup;
use crate::nmt::{NmtCommand, NmtMessage, NmtState, NmtTarget};
use crate::sdo::AbortCode;
use crate::{Error, NodeId, Result};
use embedded_can::Frame;
use std::time::Duration;

use plan::{Expect, Op, checks, identity_ops, writes};
use setup::config_err;
pub use setup::{AbortConnection, Identity, NodeSetup, PdoSetup};

/// How often NMT start is sent again while a started node's heartbeat does not say
/// operational.
pub const NMT_START_REPEAT: Duration = Duration::from_millis(500);

/// Timing of a boot-up.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BootOptions {
    /// How long to wait for the node's boot-up message or heartbeat.
    pub boot_timeout: Duration,
    /// How long to wait for each SDO reply.
    pub sdo_timeout: Duration,
    /// How many times an SDO transfer that timed out is tried again (every step is
    /// idempotent, so a lost frame costs a timeout, not the node).
    pub sdo_retries: u8,
}

impl Default for BootOptions {
    fn default() -> Self {
        Self {
            boot_timeout: Duration::from_secs(10),
            sdo_timeout: Duration::from_millis(500),
            sdo_retries: 2,
        }
    }
}

/// A value read back (or verified) that is not what was written (or configured).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Difference {
    /// Object index.
    pub index: u16,
    /// Object subindex.
    pub subindex: u8,
    /// What the object is.
    pub what: String,
    /// The value written or expected.
    pub expected: u64,
    /// The value read (`None`: the read failed, see `error`).
    pub actual: Option<u64>,
    /// Why the read failed, if it did.
    pub error: Option<String>,
}

impl core::fmt::Display for Difference {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(
            f,
            "{:#06x} sub {} ({}): expected {:#x}, ",
            self.index, self.subindex, self.what, self.expected
        )?;
        match (self.actual, &self.error) {
            (Some(a), _) => write!(f, "read {a:#x}"),
            (None, Some(e)) => write!(f, "read failed: {e}"),
            (None, None) => write!(f, "not read"),
        }
    }
}

fn list(d: &[Difference]) -> String {
    d.iter()
        .map(|d| d.to_string())
        .collect::<Vec<_>>()
        .join("; ")
}

/// A node's NMT state as a word, for messages (`None`: no heartbeat heard).
fn nmt_word(state: Option<NmtState>) -> &'static str {
    match state {
        None => "nothing (no heartbeat)",
        Some(NmtState::BootUp) => "boot-up",
        Some(NmtState::Stopped) => "stopped",
        Some(NmtState::Operational) => "operational",
        Some(NmtState::PreOperational) => "pre-operational",
    }
}

/// Why a node failed its boot-up; every variant names the node.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum BootError {
    /// Neither a boot-up message nor a heartbeat came.
    #[error("node {node}: no boot-up message or heartbeat within {waited_ms} ms")]
    NoBootUp {
        /// The node.
        node: NodeId,
        /// How long the master waited.
        waited_ms: u128,
    },
    /// An identity object does not hold the expected value: the node stays out.
    #[error(
        "node {node}: identity mismatch: {index:#06x} sub {subindex} ({what}) is {actual:#010x}, expected {expected:#010x}"
    )]
    Identity {
        /// The node.
        node: NodeId,
        /// Object index.
        index: u16,
        /// Object subindex.
        subindex: u8,
        /// Which identity value.
        what: &'static str,
        /// Expected.
        expected: u32,
        /// Read.
        actual: u32,
    },
    /// An SDO transfer failed (abort or timeout), e.g. `node 1: 0x1600 sub 1: SDO abort
    /// 0x06040041 (object cannot be mapped to the PDO)`.
    #[error("{error} [{what}]")]
    Sdo {
        /// The transfer's error, naming node and object.
        error: SdoError,
        /// What the object is.
        what: String,
    },
    /// Values read back differ from what was written.
    #[error("node {node}: read back differs from what was written: {}", list(.differences))]
    ReadBack {
        /// The node.
        node: NodeId,
        /// Every difference.
        differences: Vec<Difference>,
    },
    /// A node with `configure = false` does not hold the configured values.
    #[error("node {node}: does not match the configuration (verify only): {}", list(.differences))]
    Verify {
        /// The node.
        node: NodeId,
        /// Every difference.
        differences: Vec<Difference>,
    },
    /// NMT start was sent, but the node's heartbeat did not say operational in time.
    #[error(
        "node {node}: NMT start sent {waited_ms} ms ago, but its heartbeat still says {}, not operational",
        nmt_word(*.state)
    )]
    NotStarted {
        /// The node.
        node: NodeId,
        /// The state of its last heartbeat (`None`: none came).
        state: Option<NmtState>,
        /// How long the master waited since NMT start.
        waited_ms: u128,
    },
    /// The node booted again (boot-up message) while being configured, too often.
    #[error("node {node}: rebooted {count} times during its configuration")]
    Rebooted {
        /// The node.
        node: NodeId,
        /// How many boot-up messages came.
        count: u32,
    },
    /// A frame could not be built.
    #[error("node {node}: {error}")]
    Frame {
        /// The node.
        node: NodeId,
        /// The error.
        error: Error,
    },
}

/// Where a node is in its boot-up.
#[derive(Debug, Clone, PartialEq)]
pub enum NodeState {
    /// Waiting for the boot-up message or heartbeat.
    Waiting,
    /// Reading, writing and reading back.
    Configuring,
    /// NMT start sent; waiting for the node's heartbeat to say operational (a node that
    /// produces a heartbeat is not ready before it reports operational).
    Starting,
    /// Configured, read back and started: ready.
    Configured,
    /// Verified by reading (`configure = false`) and started: ready.
    Verified,
    /// Failed: the node stays out.
    Failed(BootError),
}

impl NodeState {
    /// Whether the node may be used (configured or verified).
    pub fn is_ready(&self) -> bool {
        matches!(self, Self::Configured | Self::Verified)
    }

    /// Whether the boot-up has ended (ready or failed).
    pub fn is_finished(&self) -> bool {
        matches!(self, Self::Configured | Self::Verified | Self::Failed(_))
    }
}

/// A boot-up figure: how much it took.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct BootStats {
    /// SDO request frames sent (each is one round trip; retries included).
    pub sdo_requests: u64,
    /// From the first sign of the node (boot-up or heartbeat) to the end.
    pub elapsed: Option<Duration>,
    /// SDO transfers tried again after a timeout.
    pub retries: u32,
}

/// The boot-up of one node.
#[derive(Debug, Clone)]
pub struct BootUp {
    setup: NodeSetup,
    opts: BootOptions,
    /// The steps as built from the setup (a restart goes back to them).
    template: Vec<Op>,
    ops: Vec<Op>,
    pos: usize,
    client: SdoClient,
    state: NodeState,
    waiting_since: Duration,
    seen_at: Option<Duration>,
    nmt: Option<NmtState>,
    /// Whether a heartbeat (not only a boot-up message) came from the node.
    beats: bool,
    /// When NMT start was first sent (the wait for operational starts then).
    started_at: Option<Duration>,
    /// When NMT start was last sent (NMT is unconfirmed: it is sent again while the node's
    /// heartbeat says otherwise, every [`NMT_START_REPEAT`]).
    start_sent_at: Option<Duration>,
    tries: u8,
    retries: u32,
    reboots: u32,
    differences: Vec<Difference>,
    skipped: Vec<(u16, u8)>,
    finished_at: Option<Duration>,
}

impl BootUp {
    /// The boot-up of `setup`'s node, validated against the master's heartbeat, waiting from
    /// `now` for its boot-up message or heartbeat.
    pub fn new(
        setup: &NodeSetup,
        master: &MasterHeartbeatSetup,
        opts: BootOptions,
        now: Duration,
    ) -> Result<Self> {
        setup.validate(master)?;
        let w = writes(setup, master.node_id);
        let c = checks(&w);
        let mut ops = identity_ops(&setup.identity);
        if setup.configure {
            ops.extend(w);
        }
        ops.extend(c);
        ops.push(Op::Nmt(NmtCommand::Start));
        Ok(Self {
            setup: setup.clone(),
            opts,
            template: ops.clone(),
            ops,
            pos: 0,
            client: SdoClient::new(setup.node_id, opts.sdo_timeout),
            state: NodeState::Waiting,
            waiting_since: now,
            seen_at: None,
            nmt: None,
            beats: false,
            started_at: None,
            start_sent_at: None,
            tries: 0,
            retries: 0,
            reboots: 0,
            differences: Vec::new(),
            skipped: Vec::new(),
            finished_at: None,
        })
    }

    /// The node.
    pub fn node(&self) -> NodeId {
        self.setup.node_id
    }

    /// Where the boot-up is.
    pub fn state(&self) -> &NodeState {
        &self.state
    }

    /// Objects the node does not have that were written only where present (0x1005/0x1006).
    pub fn skipped(&self) -> &[(u16, u8)] {
        &self.skipped
    }

    /// How much the boot-up took so far.
    pub fn stats(&self) -> BootStats {
        BootStats {
            sdo_requests: self.client.requests_sent(),
            elapsed: self
                .seen_at
                .zip(self.finished_at)
                .map(|(a, b)| b.saturating_sub(a)),
            retries: self.retries,
        }
    }

    /// The NMT state of the node's last heartbeat.
    pub fn nmt_state(&self) -> Option<NmtState> {
        self.nmt
    }

    /// Whether the node may be used now: configured (or verified) and, for a node that
    /// reports its NMT state, its last heartbeat says operational. A node that drops back to
    /// pre-operational (or stopped) after its boot-up is not ready until its heartbeat says
    /// operational again; its boot-up state stays what it was.
    pub fn is_ready(&self) -> bool {
        self.state.is_ready() && (!self.reports_state() || self.nmt == Some(NmtState::Operational))
    }

    fn fail(&mut self, e: BootError, now: Duration) {
        self.state = NodeState::Failed(e);
        self.finished_at = Some(now);
    }

    /// Handles a received frame at `now`; returns the frames to send.
    pub fn on_frame<F: Frame>(&mut self, frame: &F, now: Duration) -> Vec<F> {
        let mut out = Vec::new();
        if self.state.is_finished() {
            if let Ok(hb) = Heartbeat::decode(frame)
                && hb.node == self.node()
            {
                self.nmt = Some(hb.state);
                if hb.state == NmtState::BootUp {
                    // the node reset after its boot-up ended: whatever it had is gone (or it
                    // was replaced), so it is not ready until booted again
                    self.reboots = 0;
                    self.seen_at = Some(now);
                    self.finished_at = None;
                    self.state = NodeState::Configuring;
                    self.restart(now, &mut out);
                }
            }
            return out;
        }
        if let Ok(hb) = Heartbeat::decode(frame)
            && hb.node == self.node()
        {
            self.nmt = Some(hb.state);
            self.beats |= hb.state != NmtState::BootUp;
            match self.state {
                NodeState::Waiting => {
                    self.seen_at = Some(now);
                    self.state = NodeState::Configuring;
                    // configuring needs pre-operational, so a node already running is sent
                    // there; a stopped node has no SDO, so it is sent there even to verify
                    if hb.state == NmtState::Stopped
                        || (self.setup.configure && hb.state == NmtState::Operational)
                    {
                        self.ops.insert(0, Op::Nmt(NmtCommand::EnterPreOperational));
                    }
                    self.advance(now, &mut out);
                }
                NodeState::Starting if hb.state == NmtState::Operational => self.ready(now),
                NodeState::Configuring | NodeState::Starting if hb.state == NmtState::BootUp => {
                    self.state = NodeState::Configuring;
                    // the node reset: its configuration is gone, start again
                    self.reboots += 1;
                    if self.reboots > 3 {
                        let node = self.node();
                        self.fail(
                            BootError::Rebooted {
                                node,
                                count: self.reboots,
                            },
                            now,
                        );
                    } else {
                        self.restart(now, &mut out);
                    }
                }
                _ => {}
            }
            return out;
        }
        if let Some(step) = self.client.on_frame(frame, now) {
            self.on_step(step, now, &mut out);
        }
        out
    }

    /// Starts the boot-up again from its first step (the node sent a boot-up message).
    fn restart<F: Frame>(&mut self, now: Duration, out: &mut Vec<F>) {
        if let Some(f) = self.client.cancel(AbortCode::GeneralError) {
            out.push(f);
        }
        // a node that just booted is pre-operational: no NMT command first
        self.ops = self.template.clone();
        self.pos = 0;
        self.tries = 0;
        self.differences.clear();
        self.skipped.clear();
        self.advance(now, out);
    }

    /// Handles the passing of time at `now` (boot-up wait and SDO timeouts); returns the
    /// frames to send.
    pub fn poll<F: Frame>(&mut self, now: Duration) -> Vec<F> {
        let mut out = Vec::new();
        match self.state {
            NodeState::Waiting => {
                let waited = now.saturating_sub(self.waiting_since);
                if waited > self.opts.boot_timeout {
                    let node = self.node();
                    self.fail(
                        BootError::NoBootUp {
                            node,
                            waited_ms: waited.as_millis(),
                        },
                        now,
                    );
                }
            }
            NodeState::Configuring => {
                if let Some(step) = self.client.poll(now) {
                    self.on_step(step, now, &mut out);
                }
            }
            NodeState::Starting => self.poll_starting(now, &mut out),
            _ => {}
        }
        out
    }

    /// While waiting for operational: NMT start again every [`NMT_START_REPEAT`] (an NMT
    /// command is unconfirmed, one lost frame must not cost the node), and the node fails
    /// after the boot timeout.
    fn poll_starting<F: Frame>(&mut self, now: Duration, out: &mut Vec<F>) {
        let waited = now.saturating_sub(self.started_at.unwrap_or(now));
        if waited > self.opts.boot_timeout {
            let e = BootError::NotStarted {
                node: self.node(),
                state: self.nmt,
                waited_ms: waited.as_millis(),
            };
            self.fail(e, now);
            return;
        }
        let last = self.start_sent_at.unwrap_or(now);
        if now.saturating_sub(last) >= NMT_START_REPEAT {
            let start = NmtMessage {
                command: NmtCommand::Start,
                target: NmtTarget::Node(self.node()),
            };
            match start.encode() {
                Ok(f) => out.push(f),
                Err(error) => {
                    let node = self.node();
                    self.fail(BootError::Frame { node, error }, now);
                    return;
                }
            }
            self.start_sent_at = Some(now);
        }
    }

    /// Whether the node says its NMT state: it sent heartbeats, or it is set up to.
    fn reports_state(&self) -> bool {
        self.beats || self.setup.heartbeat_producer_ms.is_some_and(|t| t > 0)
    }

    /// The boot-up ended well: configured (or verified) and started.
    fn ready(&mut self, now: Duration) {
        self.state = if self.setup.configure {
            NodeState::Configured
        } else {
            NodeState::Verified
        };
        self.finished_at = Some(now);
    }

    fn current_what(&self) -> String {
        match self.ops.get(self.pos) {
            Some(Op::Identity { what, .. }) => (*what).to_string(),
            Some(Op::Write { what, .. } | Op::Check { what, .. }) => what.clone(),
            Some(Op::DisablePdo { what, .. }) => format!("{what}, read to disable the PDO"),
            _ => String::new(),
        }
    }

    fn on_step<F: Frame>(&mut self, step: Step<F>, now: Duration, out: &mut Vec<F>) {
        out.extend(step.send);
        let Some(done) = step.done else { return };
        match done {
            Ok(t) => {
                self.tries = 0;
                if let Err(e) = self.complete(t) {
                    self.fail(e, now);
                    return;
                }
                self.pos += 1;
                self.advance(now, out);
            }
            Err(e) => {
                let timed_out = matches!(e.kind, crate::client::SdoErrorKind::Timeout { .. });
                if timed_out && self.tries < self.opts.sdo_retries {
                    self.tries += 1;
                    self.retries += 1;
                    self.advance(now, out);
                    return;
                }
                self.tries = 0;
                let missing = matches!(
                    e.abort_code(),
                    Some(AbortCode::ObjectDoesNotExist | AbortCode::SubindexDoesNotExist)
                );
                match self.ops.get(self.pos).cloned() {
                    Some(Op::Write {
                        optional: true,
                        index,
                        subindex,
                        ..
                    })
                    | Some(Op::Check {
                        optional: true,
                        index,
                        subindex,
                        ..
                    }) if missing => {
                        if !self.skipped.contains(&(index, subindex)) {
                            self.skipped.push((index, subindex));
                        }
                        self.pos += 1;
                        self.advance(now, out);
                    }
                    Some(Op::Check {
                        index,
                        subindex,
                        what,
                        value,
                        ..
                    }) => {
                        // a failed read is a difference; go on to report them all
                        self.differences.push(Difference {
                            index,
                            subindex,
                            what,
                            expected: value.value,
                            actual: None,
                            error: Some(e.to_string()),
                        });
                        self.pos += 1;
                        self.advance(now, out);
                    }
                    _ => {
                        let what = self.current_what();
                        self.fail(BootError::Sdo { error: e, what }, now);
                    }
                }
            }
        }
    }

    /// Takes the result of the current step's transfer.
    fn complete(&mut self, t: Transferred) -> Result<(), BootError> {
        let node = self.node();
        let bytes = match t {
            Transferred::Uploaded(b) => b,
            Transferred::Downloaded => return Ok(()),
        };
        match self.ops.get(self.pos).cloned() {
            Some(Op::Identity {
                index,
                subindex,
                what,
                expected,
            }) => {
                // UNSIGNED32; a shorter answer is zero-extended, a longer one is cut
                let mut b = [0; 4];
                let n = bytes.len().min(4);
                b[..n].copy_from_slice(&bytes[..n]);
                let actual = u32::from_le_bytes(b);
                match expected {
                    Some(x) if x != actual => Err(BootError::Identity {
                        node,
                        index,
                        subindex,
                        what,
                        expected: x,
                        actual,
                    }),
                    _ => Ok(()),
                }
            }
            Some(Op::DisablePdo { index, what }) => {
                let Some(cob) = Expect::of(0, 4).read(&bytes) else {
                    return Err(BootError::ReadBack {
                        node,
                        differences: vec![Difference {
                            index,
                            subindex: 1,
                            what,
                            expected: 0,
                            actual: None,
                            error: Some(format!("{} bytes read, a COB-ID has 4", bytes.len())),
                        }],
                    });
                };
                if cob & 0x8000_0000 == 0 {
                    self.ops.insert(
                        self.pos + 1,
                        Op::Write {
                            index,
                            subindex: 1,
                            what: format!("{what}, the current one disabled"),
                            value: Expect::of(cob | 0x8000_0000, 4),
                            optional: false,
                        },
                    );
                }
                Ok(())
            }
            Some(Op::Check {
                index,
                subindex,
                what,
                value,
                ..
            }) => {
                let actual = value.read(&bytes);
                if !actual.is_some_and(|a| value.matches(a)) {
                    self.differences.push(Difference {
                        index,
                        subindex,
                        what,
                        expected: value.value,
                        actual,
                        error: actual.is_none().then(|| {
                            format!("{} bytes read, {} expected", bytes.len(), value.width)
                        }),
                    });
                }
                Ok(())
            }
            _ => Ok(()),
        }
    }

    /// Starts the current step and the ones after it that need no reply.
    fn advance<F: Frame>(&mut self, now: Duration, out: &mut Vec<F>) {
        let node = self.node();
        while let Some(op) = self.ops.get(self.pos).cloned() {
            let started = match op {
                Op::Identity {
                    index, subindex, ..
                }
                | Op::Check {
                    index, subindex, ..
                } => self.client.start_upload(index, subindex, now),
                Op::DisablePdo { index, .. } => self.client.start_upload(index, 1, now),
                Op::Write {
                    index,
                    subindex,
                    value,
                    ..
                } => self
                    .client
                    .start_download(index, subindex, &value.bytes(), now),
                Op::Nmt(command) => {
                    if command == NmtCommand::Start && !self.differences.is_empty() {
                        let differences = core::mem::take(&mut self.differences);
                        let e = if self.setup.configure {
                            BootError::ReadBack { node, differences }
                        } else {
                            BootError::Verify { node, differences }
                        };
                        self.fail(e, now);
                        return;
                    }
                    match (NmtMessage {
                        command,
                        target: NmtTarget::Node(node),
                    })
                    .encode()
                    {
                        Ok(f) => out.push(f),
                        Err(error) => {
                            self.fail(BootError::Frame { node, error }, now);
                            return;
                        }
                    }
                    self.pos += 1;
                    continue;
                }
            };
            match started {
                Ok(f) => out.push(f),
                Err(error) => {
                    let what = self.current_what();
                    self.fail(BootError::Sdo { error, what }, now);
                }
            }
            return;
        }
        // all steps done, NMT start sent: a node that reports its state is ready once it
        // says operational (until then its PDOs and its CiA 402 state machine are not
        // running); one that never sends a heartbeat is taken at its word
        if self.reports_state() {
            self.state = NodeState::Starting;
            self.started_at = Some(now);
            self.start_sent_at = Some(now);
        } else {
            self.ready(now);
        }
    }
}

/// The boot-up of several nodes, run side by side (one SDO transfer per node at a time).
#[derive(Debug, Clone)]
pub struct BootSet {
    nodes: Vec<BootUp>,
}

impl BootSet {
    /// Boot-ups of `setups` (each validated; node-IDs must differ), waiting from `now`.
    pub fn new(
        setups: &[NodeSetup],
        master: &MasterHeartbeatSetup,
        opts: BootOptions,
        now: Duration,
    ) -> Result<Self> {
        let mut nodes: Vec<BootUp> = Vec::with_capacity(setups.len());
        for s in setups {
            if nodes.iter().any(|b| b.node() == s.node_id) {
                return Err(config_err(
                    format!("node {}: node_id", s.node_id),
                    s.node_id,
                    "each node-ID once",
                ));
            }
            nodes.push(BootUp::new(s, master, opts, now)?);
        }
        Ok(Self { nodes })
    }

    /// Hands a received frame to every node's boot-up; the frames to send.
    pub fn on_frame<F: Frame>(&mut self, frame: &F, now: Duration) -> Vec<F> {
        self.nodes
            .iter_mut()
            .flat_map(|b| b.on_frame(frame, now))
            .collect()
    }

    /// Passes the time to every node's boot-up; the frames to send.
    pub fn poll<F: Frame>(&mut self, now: Duration) -> Vec<F> {
        self.nodes.iter_mut().flat_map(|b| b.poll(now)).collect()
    }

    /// Whether every node is configured or verified and, if it reports its NMT state,
    /// operational now ([`BootUp::is_ready`]): the only state in which the caller may enable
    /// the drive. `false` while any node is waiting, configuring, failed or no longer
    /// operational, and `false` for an empty set (nothing was checked).
    pub fn all_ready(&self) -> bool {
        !self.nodes.is_empty() && self.nodes.iter().all(BootUp::is_ready)
    }

    /// Whether every boot-up has ended (ready or failed).
    pub fn finished(&self) -> bool {
        self.nodes.iter().all(|b| b.state().is_finished())
    }

    /// The nodes' boot-ups.
    pub fn nodes(&self) -> &[BootUp] {
        &self.nodes
    }

    /// The boot-up of `node`.
    pub fn node(&self, node: NodeId) -> Option<&BootUp> {
        self.nodes.iter().find(|b| b.node() == node)
    }

    /// The failures, one per failed node.
    pub fn errors(&self) -> Vec<&BootError> {
        self.nodes
            .iter()
            .filter_map(|b| match b.state() {
                NodeState::Failed(e) => Some(e),
                _ => None,
            })
            .collect()
    }
}
