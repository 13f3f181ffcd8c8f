//! Boot-up of a node by the master (CiA 302-2 style), as a pure state machine.
//!
//! A [`NodeSetup`] says what the master expects of a node (identity) and what it writes
//! (PDO communication and mapping parameters, heartbeats, abort connection option, SYNC,
//! mode). A [`BootUp`] runs it: it waits for the node's boot-up message or heartbeat, reads
//! 0x1000 and 0x1018 and compares them, puts the node in pre-operational if it is not there,
//! writes the configuration over SDO (mappings by CiA 301's procedure: disable the PDO by
//! setting the COB-ID's bit 31, set the mapping count to 0, write the entries, set the count,
//! enable the PDO), reads back every value written, and sends NMT start. A node with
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
//! (it lost its configuration), and is not ready until that ends.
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

use crate::client::{SdoClient, SdoError, Step, Transferred};
use crate::heartbeat::Heartbeat;
use crate::master::MasterHeartbeatSetup;
use crate::nmt::{NmtCommand, NmtMessage, NmtState, NmtTarget};
use crate::pdo::{PdoMapping, TransmissionType};
use crate::sdo::AbortCode;
use crate::{Error, NodeId, Result};
use embedded_can::Frame;
use serde::Deserialize;
use std::time::Duration;

/// The identity the master expects; each value is optional (unset: not checked).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Identity {
    /// 0x1000 device type.
    pub device_type: Option<u32>,
    /// 0x1018 sub 1 vendor-ID.
    pub vendor_id: Option<u32>,
    /// 0x1018 sub 2 product code.
    pub product_code: Option<u32>,
    /// 0x1018 sub 3 revision number.
    pub revision: Option<u32>,
    /// 0x1018 sub 4 serial number.
    pub serial_number: Option<u32>,
}

/// 0x6007 abort connection option code (CiA 402): what the drive does when the connection to
/// the master is lost (heartbeat or RPDO timeout, bus-off).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AbortConnection {
    /// 0: no action.
    NoAction,
    /// 1: fault.
    Fault,
    /// 2: disable voltage command.
    DisableVoltage,
    /// 3: quick stop command.
    QuickStop,
}

impl AbortConnection {
    /// The INTEGER16 value of 0x6007.
    pub fn code(self) -> i16 {
        match self {
            Self::NoAction => 0,
            Self::Fault => 1,
            Self::DisableVoltage => 2,
            Self::QuickStop => 3,
        }
    }
}

/// One PDO's communication (and optionally mapping) parameters.
#[derive(Debug, Clone, PartialEq, Eq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PdoSetup {
    /// The PDO number, 1..=4 (RPDO n: 0x1400/0x1600 + n - 1, TPDO n: 0x1800/0x1A00 + n - 1).
    pub number: u8,
    /// The 11-bit COB-ID; unset: the predefined connection set's (RPDO n 0x100 + 0x100 n,
    /// TPDO n 0x080 + 0x100 n, plus the node-ID).
    #[serde(default)]
    pub cob_id: Option<u16>,
    /// Whether the PDO is valid (COB-ID bit 31 clear) once configured.
    #[serde(default = "yes")]
    pub enabled: bool,
    /// Sub 2: the transmission type.
    pub transmission_type: TransmissionType,
    /// Sub 3, TPDO only: the inhibit time in 100 µs.
    #[serde(default)]
    pub inhibit_time_100us: Option<u16>,
    /// Sub 5: the event timer in ms (TPDO: cyclic send; RPDO: deadline monitoring).
    #[serde(default)]
    pub event_timer_ms: Option<u16>,
    /// The mapping; unset: the node's mapping is left alone (and not checked).
    #[serde(default)]
    pub mapping: Option<PdoMapping>,
}

fn yes() -> bool {
    true
}

/// What the master expects of one node and what it writes at boot-up.
#[derive(Debug, Clone, PartialEq, Eq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NodeSetup {
    /// The node's ID.
    pub node_id: NodeId,
    /// `true`: write the configuration, then read it back; `false`: only read and compare
    /// (a node set up with its vendor's tool).
    #[serde(default = "yes")]
    pub configure: bool,
    /// The identity expected in 0x1000 and 0x1018.
    #[serde(default)]
    pub identity: Identity,
    /// RPDOs (the master's commands to the node).
    #[serde(default)]
    pub rpdo: Vec<PdoSetup>,
    /// TPDOs (the node's data to the master).
    #[serde(default)]
    pub tpdo: Vec<PdoSetup>,
    /// 0x1017 producer heartbeat time, ms.
    #[serde(default)]
    pub heartbeat_producer_ms: Option<u16>,
    /// 0x1016 sub 1 consumer heartbeat time, ms, watching the master's node-ID; more than one
    /// and at most three master heartbeat periods.
    #[serde(default)]
    pub heartbeat_consumer_ms: Option<u16>,
    /// 0x6007 abort connection option (CiA 402 drives).
    #[serde(default)]
    pub abort_connection: Option<AbortConnection>,
    /// 0x1005 COB-ID SYNC, written only if the node has the object.
    #[serde(default)]
    pub sync_cob_id: Option<u32>,
    /// 0x1006 communication cycle period, µs, written only if the node has the object.
    #[serde(default)]
    pub sync_period_us: Option<u32>,
    /// 0x6060 modes of operation (CiA 402 drives).
    #[serde(default)]
    pub mode: Option<i8>,
}

fn config_err(key: String, value: impl ToString, allowed: impl Into<String>) -> Error {
    Error::Config {
        key,
        value: value.to_string(),
        allowed: allowed.into(),
    }
}

impl NodeSetup {
    /// Checks the setup against the master's heartbeat: the consumer heartbeat time must be
    /// more than one and at most three master periods (and the master must send one); PDO
    /// numbers 1..=4, each once per direction; COB-IDs 0x001..=0x7FF; the node-ID is not the
    /// master's. `Err` names the key, the value and what is allowed.
    pub fn validate(&self, master: &MasterHeartbeatSetup) -> Result<()> {
        let n = self.node_id;
        if n == master.node_id {
            return Err(config_err(
                format!("node {n}: node_id"),
                n,
                format!("any node-ID but the master's ({})", master.node_id),
            ));
        }
        if let Some(t) = self.heartbeat_consumer_ms {
            let p = u32::from(master.period_ms);
            if p == 0 || u32::from(t) <= p || u32::from(t) > 3 * p {
                return Err(config_err(
                    format!("node {n}: heartbeat_consumer_ms"),
                    t,
                    format!(
                        "more than one and at most 3 master heartbeat periods of {p} ms: {}..={} ms",
                        p + 1,
                        3 * p
                    ),
                ));
            }
        }
        for (kind, list) in [("rpdo", &self.rpdo), ("tpdo", &self.tpdo)] {
            let mut seen = [false; 4];
            for p in list {
                let key = |k: &str| format!("node {n}: {kind} {}: {k}", p.number);
                if !(1..=4).contains(&p.number) {
                    return Err(config_err(key("number"), p.number, "1..=4"));
                }
                let i = usize::from(p.number - 1);
                if seen[i] {
                    return Err(config_err(key("number"), p.number, "each PDO number once"));
                }
                seen[i] = true;
                if let Some(c) = p.cob_id
                    && !(0x001..=0x7FF).contains(&c)
                {
                    return Err(config_err(
                        key("cob_id"),
                        format!("{c:#x}"),
                        "0x001..=0x7ff",
                    ));
                }
                if kind == "rpdo" && p.inhibit_time_100us.is_some() {
                    return Err(config_err(
                        key("inhibit_time_100us"),
                        "set",
                        "only on a TPDO",
                    ));
                }
            }
        }
        if let Some(c) = self.sync_cob_id
            && c & 0x1FFF_F800 != 0
        {
            return Err(config_err(
                format!("node {n}: sync_cob_id"),
                format!("{c:#x}"),
                "an 11-bit COB-ID with flag bits 30/29 only",
            ));
        }
        Ok(())
    }
}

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

/// A value to compare: the number, its width in bytes, the bits that count.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Expect {
    value: u64,
    width: usize,
    mask: u64,
}

impl Expect {
    fn of(value: u64, width: usize) -> Self {
        Self {
            value,
            width,
            mask: u64::MAX,
        }
    }

    fn bytes(&self) -> Vec<u8> {
        self.value.to_le_bytes()[..self.width].to_vec()
    }

    /// The number in the first `width` bytes of `b`; `None` if `b` is shorter.
    fn read(&self, b: &[u8]) -> Option<u64> {
        let b = b.get(..self.width)?;
        let mut x = [0; 8];
        x[..self.width].copy_from_slice(b);
        Some(u64::from_le_bytes(x))
    }

    fn matches(&self, actual: u64) -> bool {
        actual & self.mask == self.value & self.mask
    }
}

/// One step of a boot-up.
#[derive(Debug, Clone, PartialEq, Eq)]
enum Op {
    /// Read an identity value and compare it (device type is read even if not checked).
    Identity {
        index: u16,
        subindex: u8,
        what: &'static str,
        expected: Option<u32>,
    },
    /// Write a value; `optional`: skip if the node does not have the object.
    Write {
        index: u16,
        subindex: u8,
        what: String,
        value: Expect,
        optional: bool,
    },
    /// Read a value back (or verify it) and compare; `optional` as for `Write`.
    Check {
        index: u16,
        subindex: u8,
        what: String,
        value: Expect,
        optional: bool,
    },
    /// Read a PDO's COB-ID (sub 1) and, if the PDO is valid, write it back with bit 31 set.
    DisablePdo { index: u16, what: String },
    /// Send an NMT command to the node.
    Nmt(NmtCommand),
}

/// The write steps a setup asks for, in order.
fn writes(s: &NodeSetup, master: NodeId) -> Vec<Op> {
    fn w(ops: &mut Vec<Op>, index: u16, subindex: u8, what: String, value: Expect, optional: bool) {
        ops.push(Op::Write {
            index,
            subindex,
            what,
            value,
            optional,
        })
    }
    let mut ops = Vec::new();
    if let Some(t) = s.heartbeat_producer_ms {
        w(
            &mut ops,
            0x1017,
            0,
            "producer heartbeat time".into(),
            Expect::of(t.into(), 2),
            false,
        );
    }
    if let Some(t) = s.heartbeat_consumer_ms {
        let v = u32::from(master.get()) << 16 | u32::from(t);
        w(
            &mut ops,
            0x1016,
            1,
            format!("consumer heartbeat of node {master}"),
            Expect::of(v.into(), 4),
            false,
        );
    }
    if let Some(c) = s.sync_cob_id {
        w(
            &mut ops,
            0x1005,
            0,
            "COB-ID SYNC".into(),
            Expect::of(c.into(), 4),
            true,
        );
    }
    if let Some(p) = s.sync_period_us {
        w(
            &mut ops,
            0x1006,
            0,
            "communication cycle period".into(),
            Expect::of(p.into(), 4),
            true,
        );
    }
    let node = u16::from(s.node_id.get());
    for (rx, list) in [(true, &s.rpdo), (false, &s.tpdo)] {
        for p in list {
            let k = u16::from(p.number - 1);
            let (name, comm, map, base) = if rx {
                ("RPDO", 0x1400 + k, 0x1600 + k, 0x200)
            } else {
                ("TPDO", 0x1800 + k, 0x1A00 + k, 0x180)
            };
            let name = format!("{name}{}", p.number);
            let cob = u32::from(p.cob_id.unwrap_or(base + 0x100 * k + node));
            // bit 30 (RTR not allowed) is the node's to fix; it is not compared
            let cob_expect = |valid: bool| Expect {
                value: (cob | if valid { 0 } else { 0x8000_0000 }).into(),
                width: 4,
                mask: !0x4000_0000,
            };
            // CiA 301: the COB-ID may not change while the PDO exists; disable the current one
            ops.push(Op::DisablePdo {
                index: comm,
                what: format!("{name} COB-ID"),
            });
            w(
                &mut ops,
                comm,
                1,
                format!("{name} COB-ID, disabled"),
                cob_expect(false),
                false,
            );
            w(
                &mut ops,
                comm,
                2,
                format!("{name} transmission type"),
                Expect::of(p.transmission_type.code().into(), 1),
                false,
            );
            if let Some(t) = p.inhibit_time_100us {
                w(
                    &mut ops,
                    comm,
                    3,
                    format!("{name} inhibit time"),
                    Expect::of(t.into(), 2),
                    false,
                );
            }
            if let Some(t) = p.event_timer_ms {
                w(
                    &mut ops,
                    comm,
                    5,
                    format!("{name} event timer"),
                    Expect::of(t.into(), 2),
                    false,
                );
            }
            if let Some(m) = &p.mapping {
                w(
                    &mut ops,
                    map,
                    0,
                    format!("{name} mapping count, 0"),
                    Expect::of(0, 1),
                    false,
                );
                for (j, e) in m.entries().iter().enumerate() {
                    // at most 64 one-bit entries, so the subindex fits
                    let sub = (j + 1) as u8;
                    w(
                        &mut ops,
                        map,
                        sub,
                        format!("{name} mapping entry {sub}"),
                        Expect::of(e.to_raw().into(), 4),
                        false,
                    );
                }
                w(
                    &mut ops,
                    map,
                    0,
                    format!("{name} mapping count"),
                    Expect::of(m.entries().len() as u64, 1),
                    false,
                );
            }
            if p.enabled {
                w(
                    &mut ops,
                    comm,
                    1,
                    format!("{name} COB-ID, enabled"),
                    cob_expect(true),
                    false,
                );
            }
        }
    }
    if let Some(a) = s.abort_connection {
        w(
            &mut ops,
            0x6007,
            0,
            "abort connection option code".into(),
            Expect::of(u64::from(a.code() as u16), 2),
            false,
        );
    }
    if let Some(m) = s.mode {
        w(
            &mut ops,
            0x6060,
            0,
            "modes of operation".into(),
            Expect::of(u64::from(m as u8), 1),
            false,
        );
    }
    ops
}

/// The checks of the final values of `writes`: one per object, the last value written.
fn checks(writes: &[Op]) -> Vec<Op> {
    let mut out: Vec<Op> = Vec::new();
    for op in writes {
        let Op::Write {
            index,
            subindex,
            what,
            value,
            optional,
        } = op
        else {
            continue;
        };
        let check = Op::Check {
            index: *index,
            subindex: *subindex,
            what: what
                .trim_end_matches(", disabled")
                .trim_end_matches(", 0")
                .to_string(),
            value: *value,
            optional: *optional,
        };
        if let Some(pos) = out.iter().position(
            |o| matches!(o, Op::Check { index: i, subindex: s, .. } if (i, s) == (index, subindex)),
        ) {
            out[pos] = check;
        } else {
            out.push(check);
        }
    }
    out
}

fn identity_ops(id: &Identity) -> Vec<Op> {
    let mut ops = vec![Op::Identity {
        index: 0x1000,
        subindex: 0,
        what: "device type",
        expected: id.device_type,
    }];
    for (sub, what, v) in [
        (1, "vendor-ID", id.vendor_id),
        (2, "product code", id.product_code),
        (3, "revision number", id.revision),
        (4, "serial number", id.serial_number),
    ] {
        if v.is_some() {
            ops.push(Op::Identity {
                index: 0x1018,
                subindex: sub,
                what,
                expected: v,
            });
        }
    }
    ops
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
                NodeState::Configuring if hb.state == NmtState::BootUp => {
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
            _ => {}
        }
        out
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
        // all steps done
        self.state = if self.setup.configure {
            NodeState::Configured
        } else {
            NodeState::Verified
        };
        self.finished_at = Some(now);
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

    /// Whether every node is configured or verified: the only state in which the caller may
    /// enable the drive. `false` while any node is waiting, configuring or failed, and
    /// `false` for an empty set (nothing was checked).
    pub fn all_ready(&self) -> bool {
        !self.nodes.is_empty() && self.nodes.iter().all(|b| b.state().is_ready())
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
