//! The virtual DUT as a CANopen node on the bench's CAN bus: the error model of
//! [`super::DutConfig`] (the same code as the pty DUT's), its output sent in a TPDO with a
//! configured layout, one per SYNC.
//!
//! What the node does, as a CiA 301 node that a lab has set up beforehand (it has no SDO server:
//! the bench's master never configures a DUT):
//! - at start it sends its boot-up message (0x700 + node, `00`) and starts itself: it is
//!   self-starting (a CiA 302 "NMT start-up" of its own, as a lab sets a DUT up), since the
//!   bench's master starts only the nodes it boots (or all nodes, when it boots none);
//! - NMT (COB-ID 0) addressed to it or to all: start, stop, enter pre-operational; a reset
//!   sends the boot-up again, and it starts itself again;
//! - a heartbeat every [`HEARTBEAT_PERIOD`] in every state;
//! - on each SYNC (0x080) while operational: its output for the table's true rate at the
//!   SYNC's instant (the bench's [`TruthHistory`]), its noise stepped over the time since the
//!   last SYNC, written into the field `raw · scale + offset` (a reading outside what the raw
//!   type carries saturates at its limit, as an ADC does), sent on the TPDO's COB-ID with
//!   `length` data bytes (default: up to the field's end, the other bytes 0).
//!
//! The output's unit is [`super::DutConfig::unit`]; the data rate is the bench's SYNC rate
//! (`rate_hz` is not used).

use std::time::Duration;

use ratebench_canopen::NodeId;
use ratebench_canopen::accel::FieldLayout;
use ratebench_canopen::heartbeat::Heartbeat;
use ratebench_canopen::nmt::{NMT_COB_ID, NmtCommand, NmtMessage, NmtNode, NmtOutcome, NmtTarget};
use ratebench_canopen::sync::SYNC_COB_ID;
use ratebench_canopen::{build_frame, standard_data_id};
use ratebench_core::ConfigError;
use ratebench_link::{CanEvent, CanFrame, CanRx, CanTx, MemoryBus};

use super::{DutConfig, DutFormat, Noise, with_noise};
use crate::DeviceError;
use crate::truth::TruthHistory;

/// The node's heartbeat period.
pub const HEARTBEAT_PERIOD: Duration = Duration::from_secs(1);

/// Where the CAN DUT sends its output.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CanDutLink {
    /// Node-ID, 1..=127.
    pub node: u8,
    /// The TPDO's COB-ID.
    pub cob_id: u16,
    /// The data length sent (`None`: the field's end).
    pub length: Option<u8>,
    /// The output's field.
    pub layout: FieldLayout,
}

impl CanDutLink {
    pub(super) fn check(&self) -> Result<(NodeId, usize), ConfigError> {
        let bad = |key: &str, value: String, allowed: &str| ConfigError::Invalid {
            file: "(virtual CAN DUT)".into(),
            key: key.into(),
            value,
            allowed: allowed.into(),
        };
        let node =
            NodeId::new(self.node).map_err(|_| bad("node", self.node.to_string(), "1..=127"))?;
        if !(0x181..=0x57F).contains(&self.cob_id) {
            return Err(bad(
                "cob_id",
                format!("{:#05x}", self.cob_id),
                "0x181..=0x57F",
            ));
        }
        let end = self.layout.byte_end();
        let len = self.length.map_or(end, usize::from);
        if end > 8 || !(end.max(1)..=8).contains(&len) {
            return Err(bad(
                "length",
                len.to_string(),
                &format!("{end}..=8 (the field ends at byte {end}, within 8)"),
            ));
        }
        Ok((node, len))
    }
}

/// A running CAN DUT node (a task on the caller's tokio runtime).
#[derive(Debug)]
pub struct VirtualCanDut {
    task: tokio::task::JoinHandle<()>,
}

impl VirtualCanDut {
    /// Starts the node of `config` (checked; its format `canopen`) on a new port of `bus`,
    /// sending its output as `link` says, the true rate from `truth` (e.g.
    /// [`crate::VirtualBench::truth`]). Must be called within a tokio runtime.
    pub fn start(
        config: DutConfig,
        link: CanDutLink,
        bus: &MemoryBus,
        truth: TruthHistory,
    ) -> Result<VirtualCanDut, DeviceError> {
        Self::start_with(config, link, bus, move |t| {
            truth.at_or_carried(t).map(|a| a.omega_rad_s)
        })
    }

    /// [`VirtualCanDut::start`] with the true rate (rad/s) at an instant from `rate`
    /// (`None`: no truth there, taken as 0).
    pub fn start_with(
        config: DutConfig,
        link: CanDutLink,
        bus: &MemoryBus,
        rate: impl Fn(std::time::Instant) -> Option<f64> + Send + Sync + 'static,
    ) -> Result<VirtualCanDut, DeviceError> {
        config.validate("(virtual DUT)")?;
        if config.format != DutFormat::Canopen {
            return Err(ConfigError::Invalid {
                file: "(virtual DUT)".into(),
                key: "format".into(),
                value: format!("{:?}", config.format),
                allowed: "canopen (for a DUT on the CAN bus)".into(),
            }
            .into());
        }
        let (node, len) = link.check()?;
        let (tx, rx) = bus.open();
        let node = Node {
            nmt: NmtNode::new(node),
            noise: Noise::new(&config),
            config,
            link,
            len,
            rate: Box::new(rate),
            last_sync: None,
            tx,
        };
        Ok(VirtualCanDut {
            task: tokio::spawn(node.run(rx)),
        })
    }

    /// Stops the node.
    pub fn shutdown(self) {
        self.task.abort();
    }
}

impl Drop for VirtualCanDut {
    fn drop(&mut self) {
        self.task.abort();
    }
}

/// The true rate, rad/s, at an instant.
type TrueRate = Box<dyn Fn(std::time::Instant) -> Option<f64> + Send + Sync>;

struct Node {
    nmt: NmtNode,
    noise: Noise,
    config: DutConfig,
    link: CanDutLink,
    len: usize,
    rate: TrueRate,
    last_sync: Option<std::time::Instant>,
    tx: CanTx,
}

impl Node {
    async fn send(&self, f: Option<CanFrame>) {
        if let Some(f) = f
            && let Err(e) = self.tx.send(f).await
        {
            tracing::warn!(device = "dut", "sending on the CAN bus: {e}");
        }
    }

    fn heartbeat(&self) -> Option<CanFrame> {
        Heartbeat {
            node: self.nmt.node(),
            state: self.nmt.state(),
        }
        .encode()
        .ok()
    }

    /// Boot-up, then its own start (self-starting).
    async fn boot(&mut self) {
        let hb = self.nmt.boot();
        self.send(hb.encode().ok()).await;
        self.nmt.apply(&NmtMessage {
            command: NmtCommand::Start,
            target: NmtTarget::Node(self.nmt.node()),
        });
    }

    async fn run(mut self, mut rx: CanRx) {
        self.boot().await;
        let mut hb = tokio::time::interval(HEARTBEAT_PERIOD);
        hb.tick().await;
        loop {
            let ev = tokio::select! {
                ev = rx.recv() => ev,
                _ = hb.tick() => {
                    self.send(self.heartbeat()).await;
                    continue;
                }
            };
            match ev {
                Ok(CanEvent::Frame { frame, at }) => self.on_frame(&frame, at.into_std()).await,
                Ok(_) => {}
                Err(_) => return,
            }
        }
    }

    async fn on_frame(&mut self, frame: &CanFrame, at: std::time::Instant) {
        match standard_data_id(frame) {
            Some(NMT_COB_ID) => {
                let Ok(msg) = NmtMessage::decode(frame) else {
                    return;
                };
                if let NmtOutcome::Reset { .. } = self.nmt.apply(&msg) {
                    self.last_sync = None;
                    self.boot().await;
                }
            }
            Some(SYNC_COB_ID) if self.nmt.pdo_allowed() => {
                let f = self.tpdo(at);
                self.send(f).await;
            }
            _ => {}
        }
    }

    /// The TPDO answering a SYNC received at `at`.
    fn tpdo(&mut self, at: std::time::Instant) -> Option<CanFrame> {
        let dt = self.last_sync.map_or(1.0 / self.config.rate_hz, |l| {
            at.saturating_duration_since(l).as_secs_f64()
        });
        self.last_sync = Some(at);
        let omega = (self.rate)(at).unwrap_or(0.0);
        let rate = omega * self.config.unit.per_rad_s();
        let n = self.noise.next_after(dt);
        let (lo, hi) = self.link.layout.range();
        let y = with_noise(&self.config, rate, n).clamp(lo, hi);
        let mut buf = [0u8; 8];
        if let Err(e) = self.link.layout.encode_value(y, &mut buf) {
            tracing::warn!(device = "dut", "cannot encode the output {y}: {e}");
            return None;
        }
        build_frame(self.link.cob_id, &buf[..self.len]).ok()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use embedded_can::Frame as _;
    use ratebench_canopen::accel::{ByteOrder, FieldType};

    fn layout() -> FieldLayout {
        FieldLayout {
            byte_offset: 2,
            kind: FieldType::I32,
            byte_order: ByteOrder::Big,
            scale: 1e-6,
            offset: 0.0,
        }
    }

    async fn next_frame(rx: &mut CanRx, id: u16) -> CanFrame {
        loop {
            let ev = tokio::time::timeout(Duration::from_secs(5), rx.recv())
                .await
                .expect("a frame in time")
                .expect("the bus is open");
            if let CanEvent::Frame { frame, .. } = ev
                && standard_data_id(&frame) == Some(id)
            {
                return frame;
            }
        }
    }

    /// The node boots and starts itself, answers each SYNC with its model's output for the
    /// true rate in the configured layout and length; an NMT stop silences it, a start brings
    /// it back, a reset sends its boot-up again and it starts itself again.
    #[tokio::test]
    async fn the_node_answers_sync_with_its_output_once_started() {
        let bus = MemoryBus::new("dut-test", 256);
        let mut mon = bus.monitor();
        let truth = TruthHistory::default();
        let now = std::time::Instant::now();
        truth.push(now, 0.0, 0.5, 0.0);
        truth.push(now + Duration::from_secs(4), 2.0, 0.5, 0.0);
        let c = DutConfig {
            white_noise: 0.0,
            bias_instability: 0.0,
            format: DutFormat::Canopen,
            ..DutConfig::default()
        };
        let link = CanDutLink {
            node: 0x30,
            cob_id: 0x1B0,
            length: Some(8),
            layout: layout(),
        };
        let dut = VirtualCanDut::start(c.clone(), link, &bus, truth).unwrap();
        let boot = next_frame(&mut mon, 0x730).await;
        assert_eq!(boot.data(), &[0]);
        let (master, _mrx) = bus.open();
        let sync: CanFrame = build_frame(SYNC_COB_ID, &[]).unwrap();
        master.send(sync).await.unwrap();
        let f = next_frame(&mut mon, 0x1B0).await;
        assert_eq!(f.data().len(), 8);
        let got = layout().decode_value(0x1B0, f.data()).unwrap();
        let want = c.output(0.5 * 180.0 / std::f64::consts::PI);
        assert!((got - want).abs() <= 1e-6, "{got} vs {want}");
        assert_eq!(&f.data()[..2], &[0, 0]);
        // Stopped: SYNCs go unanswered.
        let stop = NmtMessage {
            command: NmtCommand::Stop,
            target: NmtTarget::Node(NodeId::new(0x30).unwrap()),
        };
        master.send(stop.encode().unwrap()).await.unwrap();
        tokio::time::sleep(Duration::from_millis(20)).await;
        master.send(sync).await.unwrap();
        let late = tokio::time::timeout(Duration::from_millis(200), next_frame(&mut mon, 0x1B0));
        assert!(late.await.is_err(), "a TPDO while stopped");
        let nmt = |command| NmtMessage {
            command,
            target: NmtTarget::All,
        };
        master
            .send(nmt(NmtCommand::Start).encode().unwrap())
            .await
            .unwrap();
        tokio::time::sleep(Duration::from_millis(20)).await;
        master.send(sync).await.unwrap();
        next_frame(&mut mon, 0x1B0).await;
        master
            .send(nmt(NmtCommand::ResetCommunication).encode().unwrap())
            .await
            .unwrap();
        assert_eq!(
            next_frame(&mut mon, 0x730).await.data(),
            &[0],
            "boot-up again"
        );
        master.send(sync).await.unwrap();
        next_frame(&mut mon, 0x1B0).await;
        dut.shutdown();
    }

    #[test]
    fn a_bad_link_or_format_is_refused_naming_the_key() {
        let mut link = CanDutLink {
            node: 0,
            cob_id: 0x1B0,
            length: None,
            layout: layout(),
        };
        assert!(link.check().unwrap_err().to_string().contains("node"));
        link.node = 0x30;
        link.length = Some(4);
        let e = link.check().unwrap_err().to_string();
        assert!(e.contains("length") && e.contains("6..=8"), "{e}");
        link.length = None;
        link.cob_id = 0x080;
        assert!(link.check().unwrap_err().to_string().contains("cob_id"));
    }
}
