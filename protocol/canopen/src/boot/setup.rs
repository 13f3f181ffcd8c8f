//! What the master expects of a node and writes to it ([`NodeSetup`]), read from TOML, and
//! its validation.

use crate::master::MasterHeartbeatSetup;
use crate::pdo::{PdoMapping, TransmissionType};
use crate::{Error, NodeId, Result};
use serde::Deserialize;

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

pub(super) fn config_err(key: String, value: impl ToString, allowed: impl Into<String>) -> Error {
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
