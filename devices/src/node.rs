//! The CANopen nodes' common machinery (NMT, heartbeat producer and consumer, SDO server with
//! the CiA 301 communication objects and the PDO objects, EMCY, faults, the task loop) and the
//! encoder and accelerometer roles; the drive's role is in [`crate::drive`].
//!
//! Every node is one tokio task on its own port of the bus. It boots (boot-up message, then
//! pre-operational), sends its heartbeat every `0x1017` ms in every NMT state, serves SDO in
//! pre-operational and operational, and exchanges PDOs only when operational. Time (heartbeat,
//! cyclic timers, consumer heartbeat, RPDO deadline) is the task's monotonic clock since the
//! node booted; the consumer heartbeat and the RPDO deadline take each frame at its receipt
//! instant on the bus, not when the task got to it (see [`Node::handle_frame`]).
//!
//! Objects every node has (CiA 301): 0x1000 device type, 0x1001 error register, 0x1008 device
//! name, 0x1009 hardware version, 0x100A software version (VISIBLE_STRING, uploaded segmented
//! when longer than 4 bytes), 0x1005 COB-ID
//! SYNC, 0x1006 communication cycle period (µs, stored), 0x1019 synchronous counter overflow
//! value (0, or 2..=240; stored: a SYNC is taken with or without its counter byte), 0x1014
//! COB-ID EMCY, 0x1016 consumer
//! heartbeat time (4 entries), 0x1017 producer heartbeat time, 0x1018 identity (vendor-ID,
//! product code, revision, serial number), 0x1400–0x1403 / 0x1600–0x1603 RPDO and
//! 0x1800–0x1803 / 0x1A00–0x1A03 TPDO communication and mapping parameters (see
//! [`PdoSet`] for the dynamic mapping procedure and its aborts).
//!
//! The node checks a write against the mapping procedure (and its own rules: 0x1005, 0x1014,
//! 0x1016 one entry per node, the encoder's preset and range) before the dictionary takes it,
//! for expedited downloads: every object it checks is at most 4 bytes, which masters write
//! expedited. A segmented download of such an object is stored by the dictionary's rules only
//! (type, access, range), not these.
//!
//! The TPDOs a node sends are those of its PDO objects: valid ones, on their COB-ID, packed from
//! their mapping; synchronous types (0..=240) on every n-th SYNC (0: every SYNC), 254/255 on the
//! event timer (sub-index 5). An RPDO of a synchronous type takes effect at the next SYNC, one of
//! type 254/255 on receipt.
//!
//! Errors: the error register 0x1001 holds the bits of every error present (generic bit 0 and
//! the class bit of the code: current 0x2xxx, voltage 0x3xxx, temperature 0x4xxx,
//! communication 0x81xx/0x82xx, manufacturer 0xFFxx). An EMCY goes out when an error appears,
//! and EMCY 0x0000 when one is gone. The drive's fault stays (and with it its code in 0x603F
//! and the register) until the master resets it.

use std::time::{Duration, Instant};

use embedded_can::Frame as _;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use ratebench_canopen::cia406::TpdoScheduler;
use ratebench_canopen::emcy::Emcy;
use ratebench_canopen::heartbeat::{
    Heartbeat, HeartbeatConsumer, HeartbeatEvent, HeartbeatProducer,
};
use ratebench_canopen::nmt::{NmtMessage, NmtNode, NmtOutcome, NmtState};
use ratebench_canopen::pdo::{Mappable, PdoMapping, PdoSet};
use ratebench_canopen::sdo::{Access, ObjectDictionary, Value};
use ratebench_canopen::{NodeId, standard_data_id};
use ratebench_link::{CanEvent, CanFrame, CanRx, CanTx};
use tokio::sync::watch;

use crate::config::Identity;
use crate::drive::DriveRole;
use crate::faults::{DeviceFault, Fate, FaultHandle};
use crate::runner::TrueState;

mod accel;
mod encoder;
mod pdo;
mod sample;
mod sdo;
#[cfg(test)]
mod tests;

pub(crate) use accel::AccelRole;
pub(crate) use encoder::EncoderRole;
use pdo::scheduler_of;
pub(crate) use sample::NodeSampler;

/// Device type 0x1000: CiA 406 encoder, multi-turn absolute rotary (profile 406, type 2).
pub(crate) const DEVICE_TYPE_ENCODER: u32 = 0x0002_0196;
/// Device type 0x1000 of the accelerometer: 0, no standard profile; its readings are the
/// manufacturer objects 0x2000:01/02 (see [`AccelRole`]).
pub(crate) const DEVICE_TYPE_ACCEL: u32 = 0x0000_0000;
/// Device type 0x1000: CiA 402 servo drive.
pub(crate) const DEVICE_TYPE_DRIVE: u32 = 0x0002_0192;

/// The accelerometer's readings: 0x2000:01 tangential, 0x2000:02 centripetal, each the raw
/// value of its field (INTEGER16, INTEGER32 or REAL32 as the layout says; g = raw · scale +
/// offset).
pub(crate) const ACCEL_READINGS: u16 = 0x2000;
/// The accelerometer's scale and offset, REAL32 g per raw unit: 0x2001:01/02 tangential,
/// 0x2001:03/04 centripetal (read only).
pub(crate) const ACCEL_SCALING: u16 = 0x2001;

/// Entries of 0x1016.
pub(crate) const CONSUMER_ENTRIES: u8 = 4;

/// Error register bit 0: generic error.
const ERROR_GENERIC: u8 = 0x01;
/// EMCY: heartbeat consumer timeout (life guard / heartbeat error).
pub(crate) const EMCY_HEARTBEAT: u16 = 0x8130;
/// EMCY: RPDO timeout.
pub(crate) const EMCY_RPDO_TIMEOUT: u16 = 0x8250;

/// The error-register bits of an EMCY error code.
pub(crate) fn register_bits(code: u16) -> u8 {
    let class = match code >> 12 {
        0x2 => 0x02,
        0x3 => 0x04,
        0x4 => 0x08,
        0x8 if matches!(code >> 8, 0x81 | 0x82) => 0x10,
        0xF if code >> 8 == 0xFF => 0x80,
        _ => 0,
    };
    ERROR_GENERIC | class
}

/// What the node is.
pub(crate) enum Role {
    Encoder(EncoderRole),
    Accel(AccelRole),
    Drive(Box<DriveRole>),
}

impl Role {
    fn device_type(&self) -> u32 {
        match self {
            Role::Encoder(_) => DEVICE_TYPE_ENCODER,
            Role::Accel(_) => DEVICE_TYPE_ACCEL,
            Role::Drive(_) => DEVICE_TYPE_DRIVE,
        }
    }

    fn object_dictionary(&self) -> ObjectDictionary {
        match self {
            Role::Encoder(e) => e.object_dictionary(),
            Role::Accel(a) => a.object_dictionary(),
            Role::Drive(d) => d.object_dictionary(),
        }
    }

    fn pdo_set(&self, node: NodeId) -> Option<PdoSet> {
        let r = match self {
            Role::Encoder(e) => e.pdo_set(node).map_err(|e| e.to_string()),
            Role::Accel(a) => a.pdo_set(node).map_err(|e| e.to_string()),
            Role::Drive(d) => d.pdo_set(node).map_err(|e| e.to_string()),
        };
        match r {
            Ok(s) => Some(s),
            Err(e) => {
                tracing::warn!("a node's PDOs: {e}");
                None
            }
        }
    }

    /// A sensor's readings of the instant `at` (the drive latches nothing).
    fn latch(&mut self, at: Instant) {
        match self {
            Role::Encoder(e) => e.latch(at),
            Role::Accel(a) => a.latch(at),
            Role::Drive(_) => {}
        }
    }

    /// A TPDO's values: a sensor's latched readings, the drive's from `state`.
    fn tpdo_values(
        &self,
        mapping: &PdoMapping,
        state: &TrueState,
    ) -> ratebench_canopen::Result<Vec<u64>> {
        match self {
            Role::Encoder(e) => e.tpdo_values(mapping),
            Role::Accel(a) => a.tpdo_values(mapping),
            Role::Drive(d) => d.tpdo_values(mapping, state),
        }
    }
}

/// Raw values of a mapping from `lookup` (an object the node cannot send is an error).
fn raw_values(
    mapping: &PdoMapping,
    lookup: impl Fn(u16, u8) -> Option<u64>,
) -> ratebench_canopen::Result<Vec<u64>> {
    mapping
        .entries()
        .iter()
        .map(|e| {
            lookup(e.index, e.subindex).map(|v| v & e.max_raw()).ok_or(
                ratebench_canopen::Error::NoObject {
                    index: e.index,
                    subindex: e.subindex,
                },
            )
        })
        .collect()
}

/// Whether the node has a consumer entry: (node, timeout).
fn consumer_entry(raw: u32) -> Option<(NodeId, Duration)> {
    let ms = raw & 0xFFFF;
    let node = NodeId::new(((raw >> 16) & 0xFF) as u8).ok()?;
    (ms > 0).then(|| (node, Duration::from_millis(ms.into())))
}

/// One CANopen node.
pub(crate) struct Node {
    name: &'static str,
    id: NodeId,
    nmt: NmtNode,
    od: ObjectDictionary,
    heartbeat: HeartbeatProducer,
    heartbeat_ms: u16,
    heartbeat_ms_default: u16,
    identity: Identity,
    role: Role,
    pdos: PdoSet,
    schedulers: [TpdoScheduler; 4],
    sync_id: u16,
    emcy_cob: u32,
    consumer_default: Vec<u32>,
    consumer: HeartbeatConsumer,
    /// The time of the last RPDO, per RPDO, for the deadline (sub-index 5).
    last_rpdo: [Option<Duration>; 4],
    /// The errors present: a device fault, a lost master, the drive's latched fault.
    device_error: Option<u16>,
    comm_error: Option<u16>,
    latched: Option<u16>,
    /// Cached 0x6007 (the drive).
    abort_option: i16,
    pub(crate) faults: FaultHandle,
    rng: ChaCha8Rng,
    tx: CanTx,
    state: watch::Receiver<TrueState>,
    epoch: tokio::time::Instant,
    out: Vec<CanFrame>,
    send_error_logged: bool,
}

impl Node {
    // Private: every argument is one of the node's parts.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn new(
        name: &'static str,
        id: NodeId,
        heartbeat_ms: u16,
        identity: Identity,
        role: Role,
        faults: FaultHandle,
        seed: u64,
        stream: u64,
        tx: CanTx,
        state: watch::Receiver<TrueState>,
    ) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(stream);
        let consumer_default = match &role {
            Role::Drive(d) => d.config().consumer_heartbeat,
            _ => Vec::new(),
        };
        let abort_option = match &role {
            Role::Drive(d) => d.config().abort_connection_option,
            _ => 0,
        };
        let pdos = role
            .pdo_set(id)
            .unwrap_or_else(|| PdoSet::new(id, Vec::new()));
        Node {
            name,
            id,
            nmt: NmtNode::new(id),
            od: ObjectDictionary::new(),
            heartbeat: HeartbeatProducer::new(Duration::ZERO),
            heartbeat_ms,
            heartbeat_ms_default: heartbeat_ms,
            identity,
            role,
            schedulers: std::array::from_fn(|k| scheduler_of(&pdos.tpdos()[k])),
            pdos,
            sync_id: ratebench_canopen::sync::SYNC_COB_ID,
            emcy_cob: 0x80 + u32::from(id.get()),
            consumer_default,
            consumer: HeartbeatConsumer::new(),
            last_rpdo: [None; 4],
            device_error: None,
            comm_error: None,
            latched: None,
            abort_option,
            faults,
            rng,
            tx,
            state,
            epoch: tokio::time::Instant::now(),
            out: Vec::new(),
            send_error_logged: false,
        }
    }

    fn now(&self) -> Duration {
        self.epoch.elapsed()
    }

    fn error_register(&self) -> u8 {
        [self.device_error, self.comm_error, self.latched]
            .into_iter()
            .flatten()
            .fold(0, |r, c| r | register_bits(c))
    }

    fn set_consumers(&mut self, entries: &[u32]) {
        let now = self.now();
        self.consumer = HeartbeatConsumer::new();
        for e in entries {
            if let Some((node, t)) = consumer_entry(*e) {
                self.consumer.watch(node, t, now);
            }
        }
    }

    /// Power-on or reset: the object dictionary afresh (application values too if
    /// `application`), the boot-up message, pre-operational.
    fn boot(&mut self, application: bool) {
        // Communication parameters: both resets restore them.
        self.heartbeat_ms = self.heartbeat_ms_default;
        self.sync_id = ratebench_canopen::sync::SYNC_COB_ID;
        self.emcy_cob = 0x80 + u32::from(self.id.get());
        self.comm_error = None;
        self.last_rpdo = [None; 4];
        if application {
            self.device_error = None;
            self.latched = None;
            match &mut self.role {
                Role::Drive(d) => {
                    d.reset();
                    self.abort_option = d.config().abort_connection_option;
                }
                Role::Encoder(e) => e.reset(),
                Role::Accel(a) => a.remapped = false,
            }
        }
        if let Some(p) = self.role.pdo_set(self.id) {
            self.pdos = p;
        }
        if let Role::Accel(a) = &mut self.role {
            a.remapped = false;
        }
        let mut od = self.role.object_dictionary();
        if let Role::Drive(_) = self.role {
            let _ = od.set(
                crate::drive::ABORT_CONNECTION_OPTION,
                0,
                Value::I16(self.abort_option),
            );
        }
        let id = u32::from(self.id.get());
        od.insert(
            0x1000,
            0,
            Value::U32(self.role.device_type()),
            Access::Const,
        )
        .insert(
            0x1001,
            0,
            Value::U8(self.error_register()),
            Access::ReadOnly,
        )
        .insert(0x1005, 0, Value::U32(0x80), Access::ReadWrite)
        .insert(0x1006, 0, Value::U32(0), Access::ReadWrite)
        .insert(0x1019, 0, Value::U8(0), Access::ReadWrite)
        .insert(0x1014, 0, Value::U32(0x80 + id), Access::ReadWrite)
        .insert(0x1016, 0, Value::U8(CONSUMER_ENTRIES), Access::Const)
        .insert(0x1017, 0, Value::U16(self.heartbeat_ms), Access::ReadWrite)
        .insert(
            0x1008,
            0,
            Value::VisibleString(self.identity.device_name.clone()),
            Access::Const,
        )
        .insert(
            0x1009,
            0,
            Value::VisibleString(self.identity.hardware_version.clone()),
            Access::Const,
        )
        .insert(
            0x100A,
            0,
            Value::VisibleString(self.identity.software_version.clone()),
            Access::Const,
        )
        .insert(0x1018, 0, Value::U8(4), Access::Const)
        .insert(
            0x1018,
            1,
            Value::U32(self.identity.vendor_id),
            Access::Const,
        )
        .insert(
            0x1018,
            2,
            Value::U32(self.identity.product_code),
            Access::Const,
        )
        .insert(0x1018, 3, Value::U32(self.identity.revision), Access::Const)
        .insert(0x1018, 4, Value::U32(self.identity.serial), Access::Const);
        let consumers = self.consumer_default.clone();
        for s in 1..=CONSUMER_ENTRIES {
            let v = consumers.get(usize::from(s - 1)).copied().unwrap_or(0);
            od.insert(0x1016, s, Value::U32(v), Access::ReadWrite);
        }
        self.pdos.insert_into(&mut od);
        self.od = od;
        self.set_consumers(&consumers);
        self.epoch = tokio::time::Instant::now();
        self.heartbeat = HeartbeatProducer::new(Duration::from_millis(self.heartbeat_ms.into()));
        self.schedulers = std::array::from_fn(|k| scheduler_of(&self.pdos.tpdos()[k]));
        self.nmt = NmtNode::new(self.id);
        let bootup = self.nmt.boot();
        self.emit_frame(bootup.encode());
    }

    fn emit_frame(&mut self, frame: ratebench_canopen::Result<CanFrame>) {
        match frame {
            Ok(f) => self.emit(f),
            Err(e) => tracing::warn!(device = self.name, "cannot build a frame: {e}"),
        }
    }

    /// Queues a frame through the fault filter.
    fn emit(&mut self, frame: CanFrame) {
        match self.faults.fate(&mut self.rng) {
            Fate::Drop | Fate::Stalled => {}
            Fate::Send { corrupt: false, .. } => self.out.push(frame),
            Fate::Send { corrupt: true, .. } => {
                // A damaged frame: its data one byte short (one more if it had none), so the
                // receiver's length check refuses it.
                let data = frame.data();
                let short: Vec<u8> = if data.is_empty() {
                    vec![0]
                } else {
                    data[..data.len() - 1].to_vec()
                };
                let id = standard_data_id(&frame).unwrap_or(0);
                if let Ok(f) = ratebench_canopen::build_frame::<CanFrame>(id, &short) {
                    self.out.push(f);
                }
            }
        }
    }

    async fn flush(&mut self) {
        if !self.out.is_empty() {
            crate::watch::beat(self.beats().1);
        }
        for f in self.out.drain(..) {
            if let Err(e) = self.tx.send(f).await
                && !self.send_error_logged
            {
                tracing::warn!(device = self.name, "sending on the bus: {e}");
                self.send_error_logged = true;
            }
        }
    }

    /// Sends an EMCY with `code` and the current error register (if EMCY is valid, 0x1014).
    fn send_emcy(&mut self, code: u16) {
        let _ = self.od.set(0x1001, 0, Value::U8(self.error_register()));
        if !self.nmt.sdo_allowed() || self.emcy_cob & (1 << 31) != 0 {
            return;
        }
        let emcy = Emcy {
            node: self.id,
            error_code: code,
            error_register: self.error_register(),
            vendor: [0; 5],
        };
        self.faults.count(|c| c.emcy_sent += 1);
        let [c0, c1] = code.to_le_bytes();
        let data = [c0, c1, emcy.error_register, 0, 0, 0, 0, 0];
        let id = (self.emcy_cob & 0x7FF) as u16;
        self.emit_frame(ratebench_canopen::build_frame(id, &data));
    }

    /// An error is gone: EMCY 0x0000 with what remains in the register.
    fn error_gone(&mut self) {
        self.send_emcy(0x0000);
    }

    /// The node's time (since it booted) of the host instant `at`; 0 before the boot.
    fn since_boot(&self, at: Instant) -> Duration {
        at.saturating_duration_since(self.epoch.into_std())
    }

    /// A frame received at `at` (the link's receipt instant).
    ///
    /// The master's watchdogs (consumer heartbeat, RPDO deadlines) are judged at the frame's
    /// receipt time, before the frame counts: a real drive watches the bus as the frames
    /// arrive, so a gap longer than the consumer time between two heartbeats is a lapse even
    /// when this task, held up, reads both at once (the later one then recovers the consumer;
    /// the drive's stop stays), and heartbeats that arrived in time are never late because
    /// the task read them late.
    fn handle_frame(&mut self, frame: &CanFrame, at: Instant) {
        let Some(id) = standard_data_id(frame) else {
            return;
        };
        let received = self.since_boot(at);
        self.judge_master(received);
        let node = u16::from(self.id.get());
        if id == ratebench_canopen::nmt::NMT_COB_ID {
            if let Ok(msg) = NmtMessage::decode(frame) {
                match self.nmt.apply(&msg) {
                    NmtOutcome::Reset { application } => {
                        self.faults.count(|c| c.reboots += 1);
                        self.boot(application);
                    }
                    NmtOutcome::State(s) => {
                        if s != NmtState::Operational {
                            self.last_rpdo = [None; 4];
                        }
                        tracing::debug!(device = self.name, "NMT state {s:?}");
                    }
                    NmtOutcome::NotAddressed => {}
                }
            }
        } else if id == self.sync_id {
            if frame.data().len() <= 1 && self.nmt.pdo_allowed() {
                self.on_sync(at);
            }
        } else if id == ratebench_canopen::sdo::SDO_REQUEST_BASE + node {
            if self.nmt.sdo_allowed() {
                self.serve_sdo(frame);
            }
        } else if (0x701..=0x77F).contains(&id) {
            if let Ok(events) = self.consumer.on_frame(frame, received) {
                for ev in events {
                    if let HeartbeatEvent::Recovered(_) = ev {
                        self.master_back();
                    }
                }
            }
        } else if let Role::Drive(d) = &mut self.role
            && self.nmt.pdo_allowed()
            && let Some(k) = d.on_frame(&self.pdos, id, frame)
        {
            let was_lost = self.comm_error == Some(EMCY_RPDO_TIMEOUT);
            self.last_rpdo[usize::from(k - 1)] = Some(received);
            if was_lost {
                self.master_back();
            }
        }
        self.after_drive();
    }

    /// A fault reset took the drive out of fault: the latched error is gone.
    fn after_drive(&mut self) {
        if let Role::Drive(d) = &mut self.role
            && d.take_fault_reset()
        {
            self.latched = None;
            self.error_gone();
        }
    }

    /// The master is gone (its heartbeat or the RPDOs stopped): EMCY, and the drive takes the
    /// 0x6007 action.
    fn master_lost(&mut self, code: u16) {
        if self.comm_error.is_some() {
            return;
        }
        self.comm_error = Some(code);
        tracing::info!(
            device = self.name,
            "master lost ({code:#06x}): abort connection option {}",
            self.abort_option
        );
        if let Role::Drive(d) = &mut self.role {
            d.abort_connection(self.abort_option);
            if self.abort_option == 1 {
                self.latched = Some(code);
            }
        }
        self.send_emcy(code);
    }

    fn master_back(&mut self) {
        if self.comm_error.take().is_some() {
            if let Role::Drive(d) = &mut self.role
                && self.latched.is_some()
                && self.device_error.is_none()
            {
                // The cause is gone: a fault reset may now succeed.
                d.clear_fault();
            }
            self.error_gone();
        }
    }

    /// The master's watchdogs at `t` (the node's time): a watched heartbeat silent for longer
    /// than its consumer time (0x1016), or an RPDO for longer than its deadline (sub-index
    /// 5), is a lost master. Called at each frame's receipt time and, once every frame
    /// received is handled, at the present.
    fn judge_master(&mut self, t: Duration) {
        for ev in self.consumer.poll(t) {
            if let HeartbeatEvent::Timeout { node, .. } = ev
                && self
                    .consumer
                    .status(node)
                    .is_some_and(|s| s.last_seen.is_some())
            {
                self.master_lost(EMCY_HEARTBEAT);
            }
        }
        if !self.nmt.pdo_allowed() {
            return;
        }
        if let Role::Drive(_) = self.role {
            for k in 0..4 {
                let p = &self.pdos.rpdos()[k];
                let deadline = Duration::from_millis(p.event_timer_ms.into());
                if p.is_valid()
                    && !deadline.is_zero()
                    && self.last_rpdo[k].is_some_and(|r| t.saturating_sub(r) > deadline)
                {
                    self.last_rpdo[k] = None;
                    self.master_lost(EMCY_RPDO_TIMEOUT);
                }
            }
        }
    }

    /// Heartbeat, cyclic timers and, if `caught_up` (every frame received so far is handled),
    /// the master's watchdogs at the present: with frames still waiting, the present says
    /// nothing about the master (those frames are judged at their receipt when handled).
    fn poll(&mut self, caught_up: bool) {
        let now = self.now();
        if self.heartbeat.poll(now) {
            let hb = Heartbeat {
                node: self.id,
                state: self.nmt.state(),
            };
            self.emit_frame(hb.encode());
        }
        if caught_up {
            self.judge_master(now);
        }
        if !self.nmt.pdo_allowed() {
            return;
        }
        let state = *self.state.borrow();
        for k in 0..4 {
            let p = &self.pdos.tpdos()[k];
            if p.is_valid() && !p.is_synchronous() && self.schedulers[k].poll_timer(now) {
                self.role.latch(Instant::now());
                if let Some(f) = self.tpdo_frame(k, &state) {
                    self.emit(f);
                }
            }
        }
        self.after_drive();
    }

    fn device_fault(&mut self, f: DeviceFault) {
        match f {
            DeviceFault::Raise(code) => {
                self.faults.count(|c| c.faults_raised += 1);
                self.device_error = Some(code);
                if let Role::Drive(d) = &mut self.role {
                    d.raise_fault();
                    self.latched = Some(code);
                }
                self.send_emcy(code);
            }
            DeviceFault::Clear => {
                if self.device_error.take().is_none() {
                    return;
                }
                if let Role::Drive(d) = &mut self.role {
                    if self.comm_error.is_none() || self.abort_option != 1 {
                        d.clear_fault();
                    }
                    if self.latched.is_some() {
                        // The drive stays in fault until the master resets it.
                        let _ = self.od.set(0x1001, 0, Value::U8(self.error_register()));
                        return;
                    }
                }
                self.error_gone();
            }
        }
    }

    fn power(&mut self, on: bool) {
        if let Role::Drive(d) = &mut self.role {
            d.power(on);
        }
    }

    /// Power on and boot, without a bus (to describe the node).
    pub(crate) fn power_on_boot(&mut self) {
        self.power(true);
        self.boot(true);
        self.out.clear();
    }

    /// The dictionary and the mappable objects.
    pub(crate) fn dictionary(&self) -> (ObjectDictionary, Vec<Mappable>) {
        (self.od.clone(), self.pdos.mappable().to_vec())
    }

    /// The stall watch's beats of this node: its loop's, its sending's.
    fn beats(&self) -> (crate::watch::Beat, crate::watch::Beat) {
        use crate::watch::Beat;
        match self.role {
            Role::Encoder(_) => (Beat::EncoderLoop, Beat::EncoderSent),
            Role::Accel(_) => (Beat::AccelLoop, Beat::AccelSent),
            Role::Drive(_) => (Beat::DriveLoop, Beat::DriveSent),
        }
    }

    fn tick(&self) -> Duration {
        Duration::from_millis(1)
    }
}

/// At most this many frames are handled in one go before the node's own timers run (a
/// backlog of a few hundred milliseconds of a busy bus).
const DRAIN_MAX: usize = 2048;

impl Node {
    /// One event of the link; `false` when the link is gone.
    fn take_event(&mut self, ev: Result<CanEvent, ratebench_link::LinkError>) -> bool {
        match ev {
            Ok(CanEvent::Frame { frame, at }) => self.handle_frame(&frame, at.into_std()),
            Ok(CanEvent::Lost(n)) => {
                tracing::warn!(device = self.name, "{n} frames lost: the node fell behind");
            }
            Ok(_) => {}
            Err(e) => {
                tracing::warn!(device = self.name, "bus link ended: {e}");
                return false;
            }
        }
        true
    }
}

/// Handles the frames already received, without waiting for more (at most [`DRAIN_MAX`]):
/// `Some(true)` if none is left, `Some(false)` if the cap left some, `None` if the link is gone.
/// A task held up finds its frames queued; each is judged at its receipt, and only once none is
/// left may the present judge the master (a real drive hears them as they come).
fn drain(node: &mut Node, rx: &mut CanRx) -> Option<bool> {
    for _ in 0..DRAIN_MAX {
        match rx.try_recv() {
            Ok(Some(ev)) => {
                if !node.take_event(Ok(ev)) {
                    return None;
                }
            }
            Ok(None) => return Some(true),
            Err(e) => {
                node.take_event(Err(e));
                return None;
            }
        }
    }
    Some(false)
}

/// Runs a node until `shutdown` turns true or its link closes.
pub(crate) async fn run(mut node: Node, mut rx: CanRx, mut shutdown: watch::Receiver<bool>) {
    node.power(true);
    node.boot(true);
    node.flush().await;
    let mut tick = tokio::time::interval(node.tick());
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let faults = node.faults.clone();
    let loop_beat = node.beats().0;
    loop {
        crate::watch::beat(loop_beat);
        tokio::select! {
            _ = shutdown.changed() => break,
            _ = faults.commanded() => {}
            ev = rx.recv() => if !node.take_event(ev) {
                break;
            },
            _ = tick.tick() => match drain(&mut node, &mut rx) {
                Some(caught_up) => node.poll(caught_up),
                None => break,
            },
        }
        if let Some(d) = faults.take_vanish() {
            node.out.clear();
            node.power(false);
            faults.set_vanished(true);
            tracing::info!(device = node.name, "vanished for {d:?}");
            let back = tokio::time::Instant::now() + d;
            // Silent: hear nothing, say nothing.
            loop {
                tokio::select! {
                    _ = shutdown.changed() => return,
                    _ = tokio::time::sleep_until(back) => break,
                    ev = rx.recv() => if ev.is_err() { return },
                }
            }
            faults.set_vanished(false);
            faults.count(|c| c.reboots += 1);
            node.power(true);
            node.boot(true);
            tracing::info!(device = node.name, "back: boot-up, pre-operational");
        }
        while let Some(f) = faults.take_fault() {
            node.device_fault(f);
        }
        node.flush().await;
    }
}
