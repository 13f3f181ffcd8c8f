//! The master's own heartbeat producer (CiA 301 §7.2.8.3.2.2): the master sends
//! `0x700 + node-ID` with its NMT state (operational) every period, so that nodes whose
//! consumer heartbeat (0x1016) watches it can act when the master is gone. Pure: the caller
//! passes `now` and sends the frames returned.

use crate::heartbeat::{Heartbeat, HeartbeatProducer};
use crate::nmt::NmtState;
use crate::{Error, NodeId, Result};
use embedded_can::Frame;
use serde::Deserialize;
use std::time::Duration;

/// The master's heartbeat settings: its node-ID and its producer period.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MasterHeartbeatSetup {
    /// The master's node-ID (its heartbeat goes out on 0x700 + this).
    pub node_id: NodeId,
    /// The producer period in ms, 1..=65535 (a node's consumer time is at most 3 of these).
    pub period_ms: u16,
}

impl MasterHeartbeatSetup {
    /// Checks the settings: a period of 0 would send no heartbeat, so nodes could not watch
    /// the master; `Err` names the key.
    pub fn validate(&self) -> Result<()> {
        if self.period_ms == 0 {
            return Err(Error::Config {
                key: "period_ms".into(),
                value: "0".into(),
                allowed: "1..=65535 ms (nodes watch the master's heartbeat)".into(),
            });
        }
        Ok(())
    }

    /// The period.
    pub fn period(&self) -> Duration {
        Duration::from_millis(u64::from(self.period_ms))
    }
}

/// The master's heartbeat producer.
#[derive(Debug, Clone)]
pub struct MasterHeartbeat {
    node: NodeId,
    state: NmtState,
    producer: HeartbeatProducer,
}

impl MasterHeartbeat {
    /// A producer for `setup` (validated), reporting the operational state.
    pub fn new(setup: &MasterHeartbeatSetup) -> Result<Self> {
        setup.validate()?;
        Ok(Self {
            node: setup.node_id,
            state: NmtState::Operational,
            producer: HeartbeatProducer::new(setup.period()),
        })
    }

    /// The master's node-ID.
    pub fn node(&self) -> NodeId {
        self.node
    }

    /// Sets the state the heartbeat reports (operational by default).
    pub fn set_state(&mut self, state: NmtState) {
        self.state = state;
    }

    /// At `now`: the heartbeat frame if one is due (the first call sends one), else `None`.
    pub fn poll<F: Frame>(&mut self, now: Duration) -> Option<Result<F>> {
        self.producer.poll(now).then(|| {
            Heartbeat {
                node: self.node,
                state: self.state,
            }
            .encode()
        })
    }
}
