//! NMT (network management): the master's commands on COB-ID 0x000 and the node-side NMT state
//! machine (CiA 301 §7.3.2).

use crate::{Error, NodeId, Result, build_frame, cob_id};
use embedded_can::Frame;

/// COB-ID of NMT commands.
pub const NMT_COB_ID: u16 = 0x000;

/// An NMT command specifier.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum NmtCommand {
    /// Start remote node (0x01): to operational.
    Start,
    /// Stop remote node (0x02): to stopped.
    Stop,
    /// Enter pre-operational (0x80).
    EnterPreOperational,
    /// Reset node (0x81): application and communication parameters.
    ResetNode,
    /// Reset communication (0x82): communication parameters only.
    ResetCommunication,
}

impl NmtCommand {
    /// The command specifier byte.
    pub fn code(self) -> u8 {
        match self {
            Self::Start => 0x01,
            Self::Stop => 0x02,
            Self::EnterPreOperational => 0x80,
            Self::ResetNode => 0x81,
            Self::ResetCommunication => 0x82,
        }
    }

    /// The command of a specifier byte.
    pub fn from_code(code: u8) -> Result<Self> {
        Ok(match code {
            0x01 => Self::Start,
            0x02 => Self::Stop,
            0x80 => Self::EnterPreOperational,
            0x81 => Self::ResetNode,
            0x82 => Self::ResetCommunication,
            other => return Err(Error::NmtCommand(other)),
        })
    }
}

/// Which nodes an NMT command addresses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum NmtTarget {
    /// Node-ID 0: every node.
    All,
    /// One node.
    Node(NodeId),
}

impl NmtTarget {
    /// Whether `node` is addressed.
    pub fn addresses(self, node: NodeId) -> bool {
        match self {
            Self::All => true,
            Self::Node(n) => n == node,
        }
    }
}

/// An NMT command frame: `[command, node]` on COB-ID 0x000.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct NmtMessage {
    /// The command.
    pub command: NmtCommand,
    /// The addressed node(s).
    pub target: NmtTarget,
}

impl NmtMessage {
    /// Decodes an NMT frame.
    pub fn decode<F: Frame>(frame: &F) -> Result<Self> {
        const WHAT: &str = "NMT";
        let id = cob_id(frame, WHAT)?;
        if id != NMT_COB_ID {
            return Err(Error::WrongId {
                what: WHAT,
                id,
                expected: "0x000",
            });
        }
        let data = frame.data();
        if data.len() != 2 {
            return Err(Error::Length {
                what: WHAT,
                id,
                len: data.len(),
                expected: "2",
            });
        }
        let command = NmtCommand::from_code(data[0])?;
        let target = match data[1] {
            0 => NmtTarget::All,
            n => NmtTarget::Node(NodeId::new(n)?),
        };
        Ok(Self { command, target })
    }

    /// Encodes the NMT frame.
    pub fn encode<F: Frame>(&self) -> Result<F> {
        let node = match self.target {
            NmtTarget::All => 0,
            NmtTarget::Node(n) => n.get(),
        };
        build_frame(NMT_COB_ID, &[self.command.code(), node])
    }
}

/// The NMT state of a node, as reported in its heartbeat.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum NmtState {
    /// Boot-up (0x00): sent once after initialisation.
    BootUp,
    /// Stopped (0x04).
    Stopped,
    /// Operational (0x05).
    Operational,
    /// Pre-operational (0x7F).
    PreOperational,
}

impl NmtState {
    /// The heartbeat state byte.
    pub fn code(self) -> u8 {
        match self {
            Self::BootUp => 0x00,
            Self::Stopped => 0x04,
            Self::Operational => 0x05,
            Self::PreOperational => 0x7F,
        }
    }

    /// The state of a heartbeat state byte, `None` if unknown.
    pub fn from_code(code: u8) -> Option<Self> {
        Some(match code {
            0x00 => Self::BootUp,
            0x04 => Self::Stopped,
            0x05 => Self::Operational,
            0x7F => Self::PreOperational,
            _ => return None,
        })
    }
}

/// What an NMT command did to a node.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NmtOutcome {
    /// The command addressed another node, or the node is still initialising.
    NotAddressed,
    /// The node is now in this state (it may have been in it before).
    State(NmtState),
    /// The node must reset: reload its application parameters too if `application`, then call
    /// [`NmtNode::boot`] and send the boot-up heartbeat it returns.
    Reset {
        /// `true` for reset node, `false` for reset communication.
        application: bool,
    },
}

/// The node-side NMT state machine: initialising (boot-up) → pre-operational → operational or
/// stopped, with resets back to initialising.
#[derive(Debug, Clone)]
pub struct NmtNode {
    node: NodeId,
    state: NmtState,
}

impl NmtNode {
    /// A node that is initialising; call [`boot`](Self::boot) to finish.
    pub fn new(node: NodeId) -> Self {
        Self {
            node,
            state: NmtState::BootUp,
        }
    }

    /// The node's ID.
    pub fn node(&self) -> NodeId {
        self.node
    }

    /// The current state ([`NmtState::BootUp`] while initialising).
    pub fn state(&self) -> NmtState {
        self.state
    }

    /// Ends initialisation: the node enters pre-operational, and the caller sends the boot-up
    /// message returned here.
    pub fn boot(&mut self) -> crate::heartbeat::Heartbeat {
        self.state = NmtState::PreOperational;
        crate::heartbeat::Heartbeat {
            node: self.node,
            state: NmtState::BootUp,
        }
    }

    /// Applies an NMT command.
    pub fn apply(&mut self, msg: &NmtMessage) -> NmtOutcome {
        if !msg.target.addresses(self.node) || self.state == NmtState::BootUp {
            return NmtOutcome::NotAddressed;
        }
        match msg.command {
            NmtCommand::Start => self.state = NmtState::Operational,
            NmtCommand::Stop => self.state = NmtState::Stopped,
            NmtCommand::EnterPreOperational => self.state = NmtState::PreOperational,
            NmtCommand::ResetNode | NmtCommand::ResetCommunication => {
                self.state = NmtState::BootUp;
                return NmtOutcome::Reset {
                    application: msg.command == NmtCommand::ResetNode,
                };
            }
        }
        NmtOutcome::State(self.state)
    }

    /// PDOs are exchanged only when operational.
    pub fn pdo_allowed(&self) -> bool {
        self.state == NmtState::Operational
    }

    /// SDO, SYNC and EMCY are served in pre-operational and operational.
    pub fn sdo_allowed(&self) -> bool {
        matches!(self.state, NmtState::Operational | NmtState::PreOperational)
    }
}
