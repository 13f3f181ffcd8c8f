//! Heartbeat (COB-ID 0x700 + node): the message, a producer schedule and a consumer that reports
//! nodes whose heartbeat stopped. Time is passed in as a [`Duration`] since the caller's epoch.

use crate::nmt::NmtState;
use crate::{Error, NodeId, Result, build_frame, cob_id, node_of};
use embedded_can::Frame;
use std::collections::BTreeMap;
use std::time::Duration;

/// Base COB-ID of heartbeats.
pub const HEARTBEAT_BASE: u16 = 0x700;

/// A heartbeat (or boot-up) message.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Heartbeat {
    /// The producing node.
    pub node: NodeId,
    /// Its NMT state.
    pub state: NmtState,
}

impl Heartbeat {
    /// Decodes a heartbeat frame (1 data byte).
    pub fn decode<F: Frame>(frame: &F) -> Result<Self> {
        const WHAT: &str = "heartbeat";
        let id = cob_id(frame, WHAT)?;
        let node = node_of(id, HEARTBEAT_BASE, WHAT, "0x701..=0x77f")?;
        let data = frame.data();
        if data.len() != 1 {
            return Err(Error::Length {
                what: WHAT,
                id,
                len: data.len(),
                expected: "1",
            });
        }
        let state = NmtState::from_code(data[0]).ok_or(Error::HeartbeatState {
            node: node.get(),
            state: data[0],
        })?;
        Ok(Self { node, state })
    }

    /// Encodes the heartbeat frame.
    pub fn encode<F: Frame>(&self) -> Result<F> {
        build_frame(
            HEARTBEAT_BASE + u16::from(self.node.get()),
            &[self.state.code()],
        )
    }
}

/// When to send the next heartbeat (object 0x1017, producer heartbeat time).
#[derive(Debug, Clone)]
pub struct HeartbeatProducer {
    period: Duration,
    next_due: Option<Duration>,
}

impl HeartbeatProducer {
    /// A producer with this period; a zero period never sends.
    pub fn new(period: Duration) -> Self {
        Self {
            period,
            next_due: None,
        }
    }

    /// Whether a heartbeat is due at `now`; if so the next one is scheduled one period later
    /// (or one period after `now` if the caller fell more than a period behind).
    pub fn poll(&mut self, now: Duration) -> bool {
        if self.period.is_zero() {
            return false;
        }
        crate::periodic_due(&mut self.next_due, self.period, now)
    }
}

/// What the consumer noticed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HeartbeatEvent {
    /// A node sent its boot-up message (it reset).
    BootUp(NodeId),
    /// A node's state changed (also its first heartbeat).
    StateChanged {
        /// The node.
        node: NodeId,
        /// The previous state, `None` for its first heartbeat.
        from: Option<NmtState>,
        /// The new state.
        to: NmtState,
    },
    /// A node's heartbeat stopped: nothing for longer than its timeout.
    Timeout {
        /// The node.
        node: NodeId,
        /// Time since its last heartbeat (or since it was watched, if it never sent one).
        silent_for: Duration,
    },
    /// A node that had timed out sends again.
    Recovered(NodeId),
}

/// What the consumer knows about one node.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct NodeStatus {
    /// The heartbeat timeout.
    pub timeout: Duration,
    /// When the last heartbeat arrived, `None` if none did.
    pub last_seen: Option<Duration>,
    /// The last reported state.
    pub state: Option<NmtState>,
    /// Whether the node is currently timed out.
    pub timed_out: bool,
    since: Duration,
}

/// Heartbeat consumer (object 0x1016): tracks the last heartbeat of each watched node and reports
/// a timeout once when a node falls silent, and a recovery when it sends again.
///
/// Unlike CiA 301, where monitoring starts with the first heartbeat, a node that never sends
/// one also times out, counted from when it was watched: a bench wants to know about a node
/// that never appeared.
#[derive(Debug, Clone, Default)]
pub struct HeartbeatConsumer {
    nodes: BTreeMap<NodeId, NodeStatus>,
}

impl HeartbeatConsumer {
    /// A consumer that watches no node.
    pub fn new() -> Self {
        Self::default()
    }

    /// Watches `node` with `timeout`, starting at `now`.
    pub fn watch(&mut self, node: NodeId, timeout: Duration, now: Duration) {
        self.nodes.insert(
            node,
            NodeStatus {
                timeout,
                last_seen: None,
                state: None,
                timed_out: false,
                since: now,
            },
        );
    }

    /// What is known about `node`, `None` if it is not watched.
    pub fn status(&self, node: NodeId) -> Option<&NodeStatus> {
        self.nodes.get(&node)
    }

    /// Records a heartbeat received at `now`; heartbeats of unwatched nodes are ignored
    /// (empty result). Returns boot-up, state-change and recovery events.
    pub fn on_heartbeat(&mut self, hb: &Heartbeat, now: Duration) -> Vec<HeartbeatEvent> {
        let mut events = Vec::new();
        let Some(st) = self.nodes.get_mut(&hb.node) else {
            return events;
        };
        if st.timed_out {
            st.timed_out = false;
            events.push(HeartbeatEvent::Recovered(hb.node));
        }
        if hb.state == NmtState::BootUp {
            events.push(HeartbeatEvent::BootUp(hb.node));
        }
        if st.state != Some(hb.state) {
            events.push(HeartbeatEvent::StateChanged {
                node: hb.node,
                from: st.state,
                to: hb.state,
            });
        }
        st.state = Some(hb.state);
        st.last_seen = Some(now);
        events
    }

    /// Decodes `frame` if it is a heartbeat and records it; other frames give an empty result,
    /// a malformed heartbeat gives an error.
    pub fn on_frame<F: Frame>(&mut self, frame: &F, now: Duration) -> Result<Vec<HeartbeatEvent>> {
        match crate::standard_data_id(frame) {
            Some(id) if id > HEARTBEAT_BASE && id <= HEARTBEAT_BASE + 127 => {
                let hb = Heartbeat::decode(frame)?;
                Ok(self.on_heartbeat(&hb, now))
            }
            _ => Ok(Vec::new()),
        }
    }

    /// Reports each watched node that has been silent for longer than its timeout at `now`,
    /// once per silence. Time running backwards counts as no time passed.
    pub fn poll(&mut self, now: Duration) -> Vec<HeartbeatEvent> {
        let mut events = Vec::new();
        for (node, st) in &mut self.nodes {
            let from = st.last_seen.unwrap_or(st.since);
            let silent_for = now.saturating_sub(from);
            if !st.timed_out && silent_for > st.timeout {
                st.timed_out = true;
                events.push(HeartbeatEvent::Timeout {
                    node: *node,
                    silent_for,
                });
            }
        }
        events
    }
}
