//! The CANopen nodes' common machinery (NMT, heartbeat, SDO server, EMCY, faults, the task
//! loop) and the encoder and accelerometer roles; the drive's role is in [`crate::drive`].
//!
//! Every node is one tokio task on its own port of the bus. It boots (boot-up message, then
//! pre-operational), sends its heartbeat every `0x1017` ms in every NMT state, serves SDO in
//! pre-operational and operational, and exchanges PDOs only when operational. Time (heartbeat,
//! cyclic timers) is the task's monotonic clock since the node booted.

use std::f64::consts::TAU;
use std::time::{Duration, Instant};

use embedded_can::Frame as _;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use ratebench_canopen::accel::{AccelReading, FieldLayout, FieldType};
use ratebench_canopen::cia406::{self, EncoderConfig, EncoderReading, PositionType, TpdoScheduler};
use ratebench_canopen::emcy::Emcy;
use ratebench_canopen::heartbeat::{Heartbeat, HeartbeatProducer};
use ratebench_canopen::nmt::{NmtMessage, NmtNode, NmtOutcome};
use ratebench_canopen::sdo::{Access, ObjectDictionary, Value};
use ratebench_canopen::{NodeId, standard_data_id};
use ratebench_link::{CanEvent, CanFrame, CanRx, CanTx};
use tokio::sync::watch;

use crate::config::{AccelNodeConfig, EncoderNodeConfig};
use crate::drive::DriveRole;
use crate::faults::{DeviceFault, Fate, FaultHandle};
use crate::runner::TrueState;

/// Device type 0x1000: CiA 406 encoder, multi-turn absolute rotary (profile 406, type 2).
const DEVICE_TYPE_ENCODER: u32 = 0x0002_0196;
/// Device type 0x1000: a generic I/O-like analogue input device (profile 404, measuring).
const DEVICE_TYPE_ACCEL: u32 = 0x0000_0194;
/// Device type 0x1000: CiA 402 servo drive.
pub(crate) const DEVICE_TYPE_DRIVE: u32 = 0x0002_0192;

/// Error register bit 0: generic error.
const ERROR_GENERIC: u8 = 0x01;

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
            Role::Encoder(e) => e.config.object_dictionary(),
            Role::Accel(_) => ObjectDictionary::new(),
            Role::Drive(d) => d.object_dictionary(),
        }
    }

    fn has_timer(&self) -> bool {
        match self {
            Role::Encoder(e) => e.config.cyclic_timer_ms > 0,
            Role::Accel(a) => a.config.cyclic_timer_ms > 0,
            Role::Drive(_) => false,
        }
    }
}

/// The CiA 406 encoder.
pub(crate) struct EncoderRole {
    /// The profile's configuration, restored by a reset node.
    initial: EncoderConfig,
    config: EncoderConfig,
    codec: cia406::Encoder,
    scheduler: TpdoScheduler,
}

impl EncoderRole {
    pub(crate) fn new(cfg: &EncoderNodeConfig) -> ratebench_canopen::Result<Self> {
        Ok(EncoderRole {
            codec: cia406::Encoder::new(cfg.encoder.clone())?,
            scheduler: TpdoScheduler::for_config(&cfg.encoder),
            initial: cfg.encoder.clone(),
            config: cfg.encoder.clone(),
        })
    }

    /// The reading of the bench's encoder in this node's units, latched at the host instant
    /// `now` (see [`TrueState::encoder_at`]).
    pub(crate) fn reading(
        config: &EncoderConfig,
        state: &TrueState,
        now: Instant,
    ) -> EncoderReading {
        let upr = f64::from(config.units_per_revolution);
        let units = (state.encoder_at(now).unwrap_or(0.0) * upr / TAU).round() as i64;
        let range = config.total_range.unwrap_or(1 << 32) as i64;
        let wrapped = units.rem_euclid(range);
        let position = match config.position_type {
            PositionType::U32 => wrapped,
            // The counter's bit pattern read as a signed number.
            PositionType::I32 => i64::from(wrapped as u32 as i32),
        };
        let speed = (state.omega_rad_s * upr / TAU)
            .round()
            .clamp(f64::from(i16::MIN), f64::from(i16::MAX)) as i16;
        EncoderReading {
            position,
            speed: config.speed.then_some(speed),
        }
    }

    fn tpdo(&self, state: &TrueState, now: Instant) -> Option<CanFrame> {
        let r = Self::reading(&self.config, state, now);
        match self.codec.encode(&r) {
            Ok(f) => Some(f),
            Err(e) => {
                tracing::warn!(device = "encoder", "cannot encode position: {e}");
                None
            }
        }
    }

    fn refresh(&self, od: &mut ObjectDictionary, state: &TrueState, now: Instant) {
        let r = Self::reading(&self.config, state, now);
        let pos = match self.config.position_type {
            PositionType::U32 => Value::U32(r.position as u32),
            PositionType::I32 => Value::I32(r.position as i32),
        };
        let _ = od.set(cia406::POSITION_VALUE, 0, pos);
        let speed = (state.omega_rad_s * f64::from(self.config.units_per_revolution) / TAU)
            .round()
            .clamp(f64::from(i16::MIN), f64::from(i16::MAX)) as i16;
        let _ = od.set(cia406::SPEED_VALUE, 1, Value::I16(speed));
    }

    fn written(&mut self, od: &ObjectDictionary, index: u16) {
        match (index, od.get(index, 0)) {
            (cia406::CYCLIC_TIMER, Some(Value::U16(ms))) => {
                self.config.cyclic_timer_ms = ms;
                self.scheduler = TpdoScheduler::for_config(&self.config);
            }
            (cia406::UNITS_PER_REVOLUTION, Some(Value::U32(upr))) if upr > 0 => {
                let mut c = self.config.clone();
                c.units_per_revolution = upr;
                if let Ok(codec) = cia406::Encoder::new(c.clone()) {
                    self.config = c;
                    self.codec = codec;
                }
            }
            _ => {}
        }
    }
}

/// The accelerometer node.
pub(crate) struct AccelRole {
    config: AccelNodeConfig,
    scheduler: TpdoScheduler,
}

/// The range of g a field can carry: `raw · scale + offset` over the raw type's range.
fn field_range(f: &FieldLayout) -> (f64, f64) {
    let (lo, hi) = match f.kind {
        FieldType::I16 => (f64::from(i16::MIN), f64::from(i16::MAX)),
        FieldType::I32 => (f64::from(i32::MIN), f64::from(i32::MAX)),
        FieldType::F32 => (f64::from(-f32::MAX), f64::from(f32::MAX)),
    };
    let (a, b) = (lo * f.scale + f.offset, hi * f.scale + f.offset);
    (a.min(b), a.max(b))
}

impl AccelRole {
    pub(crate) fn new(cfg: &AccelNodeConfig) -> Self {
        AccelRole {
            scheduler: TpdoScheduler::new(
                cfg.transmission,
                Duration::from_millis(cfg.cyclic_timer_ms.into()),
            ),
            config: cfg.clone(),
        }
    }

    fn tpdo(&self, state: &TrueState) -> Option<CanFrame> {
        // An ADC saturates: a reading outside what a field can carry is sent at its limit.
        let sat = |v: Option<f64>, f: &FieldLayout| {
            let (lo, hi) = field_range(f);
            v.unwrap_or(0.0).clamp(lo, hi)
        };
        let r = AccelReading {
            tangential: sat(state.sample.accel_tangential, &self.config.fields[0]),
            centripetal: sat(state.sample.accel_centripetal, &self.config.fields[1]),
        };
        match self.config.layout.encode(&r) {
            Ok(f) => Some(f),
            Err(e) => {
                tracing::warn!(device = "accelerometer", "cannot encode reading: {e}");
                None
            }
        }
    }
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
    error_register: u8,
    role: Role,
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
        role: Role,
        faults: FaultHandle,
        seed: u64,
        stream: u64,
        tx: CanTx,
        state: watch::Receiver<TrueState>,
    ) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(stream);
        Node {
            name,
            id,
            nmt: NmtNode::new(id),
            od: ObjectDictionary::new(),
            heartbeat: HeartbeatProducer::new(Duration::ZERO),
            heartbeat_ms,
            heartbeat_ms_default: heartbeat_ms,
            error_register: 0,
            role,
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

    /// Power-on or reset: the object dictionary afresh (application values too if
    /// `application`), the boot-up message, pre-operational.
    fn boot(&mut self, application: bool) {
        // 0x1017 is a communication parameter: both resets restore it.
        self.heartbeat_ms = self.heartbeat_ms_default;
        if application {
            self.error_register = 0;
            match &mut self.role {
                Role::Drive(d) => d.reset(),
                Role::Encoder(e) => {
                    if let Ok(codec) = cia406::Encoder::new(e.initial.clone()) {
                        e.codec = codec;
                        e.config = e.initial.clone();
                    }
                }
                Role::Accel(_) => {}
            }
        }
        let mut od = self.role.object_dictionary();
        od.insert(
            0x1000,
            0,
            Value::U32(self.role.device_type()),
            Access::Const,
        )
        .insert(0x1001, 0, Value::U8(self.error_register), Access::ReadOnly)
        .insert(0x1017, 0, Value::U16(self.heartbeat_ms), Access::ReadWrite)
        .insert(0x1018, 0, Value::U8(1), Access::Const)
        .insert(0x1018, 1, Value::U32(0), Access::Const);
        self.od = od;
        self.epoch = tokio::time::Instant::now();
        self.heartbeat = HeartbeatProducer::new(Duration::from_millis(self.heartbeat_ms.into()));
        self.nmt = NmtNode::new(self.id);
        let bootup = self.nmt.boot();
        self.emit_frame(bootup.encode());
        if let Role::Encoder(e) = &mut self.role {
            e.scheduler = TpdoScheduler::for_config(&e.config);
        }
        if let Role::Accel(a) = &mut self.role {
            a.scheduler = TpdoScheduler::new(
                a.config.transmission,
                Duration::from_millis(a.config.cyclic_timer_ms.into()),
            );
        }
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
        for f in self.out.drain(..) {
            if let Err(e) = self.tx.send(f).await
                && !self.send_error_logged
            {
                tracing::warn!(device = self.name, "sending on the bus: {e}");
                self.send_error_logged = true;
            }
        }
    }

    fn handle_frame(&mut self, frame: &CanFrame) {
        let Some(id) = standard_data_id(frame) else {
            return;
        };
        let node = u16::from(self.id.get());
        if id == ratebench_canopen::nmt::NMT_COB_ID {
            if let Ok(msg) = NmtMessage::decode(frame) {
                match self.nmt.apply(&msg) {
                    NmtOutcome::Reset { application } => {
                        self.faults.count(|c| c.reboots += 1);
                        self.boot(application);
                    }
                    NmtOutcome::State(s) => {
                        tracing::debug!(device = self.name, "NMT state {s:?}");
                    }
                    NmtOutcome::NotAddressed => {}
                }
            }
        } else if id == ratebench_canopen::sync::SYNC_COB_ID {
            if ratebench_canopen::sync::Sync::decode(frame).is_ok() && self.nmt.pdo_allowed() {
                // The instant the SYNC is handled: what a synchronous TPDO's reading is latched at.
                let now = Instant::now();
                let state = *self.state.borrow();
                match &mut self.role {
                    Role::Encoder(e) => {
                        if e.scheduler.on_sync()
                            && let Some(f) = e.tpdo(&state, now)
                        {
                            self.emit(f);
                        }
                    }
                    Role::Accel(a) => {
                        if a.scheduler.on_sync()
                            && let Some(f) = a.tpdo(&state)
                        {
                            self.emit(f);
                        }
                    }
                    Role::Drive(d) => {
                        for f in d.on_sync(&state) {
                            self.emit(f);
                        }
                    }
                }
            }
        } else if id == ratebench_canopen::sdo::SDO_REQUEST_BASE + node {
            if self.nmt.sdo_allowed() {
                self.serve_sdo(frame);
            }
        } else if let Role::Drive(d) = &mut self.role
            && self.nmt.pdo_allowed()
        {
            d.on_frame(id, frame);
        }
    }

    fn serve_sdo(&mut self, frame: &CanFrame) {
        let state = *self.state.borrow();
        let _ = self.od.set(0x1001, 0, Value::U8(self.error_register));
        match &self.role {
            Role::Encoder(e) => e.refresh(&mut self.od, &state, Instant::now()),
            Role::Accel(_) => {}
            Role::Drive(d) => d.refresh(&mut self.od, &state),
        }
        match self.od.serve(self.id, frame) {
            None => {}
            Some(Err(e)) => tracing::debug!(device = self.name, "SDO request refused: {e}"),
            Some(Ok(action)) => {
                if let Some((index, sub)) = action.written {
                    self.written(index, sub);
                }
                self.emit(action.reply);
            }
        }
    }

    fn written(&mut self, index: u16, sub: u8) {
        if (index, sub) == (0x1017, 0)
            && let Some(Value::U16(ms)) = self.od.get(0x1017, 0)
        {
            self.heartbeat_ms = ms;
            self.heartbeat = HeartbeatProducer::new(Duration::from_millis(ms.into()));
        }
        match &mut self.role {
            Role::Encoder(e) => e.written(&self.od, index),
            Role::Accel(_) => {}
            Role::Drive(d) => d.written(&self.od, index, sub),
        }
    }

    /// Heartbeat and cyclic timers.
    fn poll(&mut self) {
        let now = self.now();
        if self.heartbeat.poll(now) {
            let hb = Heartbeat {
                node: self.id,
                state: self.nmt.state(),
            };
            self.emit_frame(hb.encode());
        }
        if !self.nmt.pdo_allowed() {
            return;
        }
        let state = *self.state.borrow();
        let frame = match &mut self.role {
            Role::Encoder(e) => e
                .scheduler
                .poll_timer(now)
                .then(|| e.tpdo(&state, Instant::now()))
                .flatten(),
            Role::Accel(a) => a
                .scheduler
                .poll_timer(now)
                .then(|| a.tpdo(&state))
                .flatten(),
            Role::Drive(_) => None,
        };
        if let Some(f) = frame {
            self.emit(f);
        }
    }

    fn device_fault(&mut self, f: DeviceFault) {
        let code = match f {
            DeviceFault::Raise(code) => {
                self.error_register |= ERROR_GENERIC;
                self.faults.count(|c| c.faults_raised += 1);
                if let Role::Drive(d) = &mut self.role {
                    d.raise_fault();
                }
                code
            }
            DeviceFault::Clear => {
                self.error_register = 0;
                if let Role::Drive(d) = &mut self.role {
                    d.clear_fault();
                }
                0x0000
            }
        };
        if self.nmt.sdo_allowed() {
            let emcy = Emcy {
                node: self.id,
                error_code: code,
                error_register: self.error_register,
                vendor: [0; 5],
            };
            self.faults.count(|c| c.emcy_sent += 1);
            self.emit_frame(emcy.encode());
        }
    }

    fn power(&mut self, on: bool) {
        if let Role::Drive(d) = &mut self.role {
            d.power(on);
        }
    }

    fn tick(&self) -> Duration {
        if self.role.has_timer() {
            Duration::from_millis(1)
        } else {
            Duration::from_millis(5)
        }
    }
}

/// Runs a node until `shutdown` turns true or its link closes.
pub(crate) async fn run(mut node: Node, mut rx: CanRx, mut shutdown: watch::Receiver<bool>) {
    node.power(true);
    node.boot(true);
    node.flush().await;
    let mut tick = tokio::time::interval(node.tick());
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let faults = node.faults.clone();
    loop {
        tokio::select! {
            _ = shutdown.changed() => break,
            _ = faults.commanded() => {}
            ev = rx.recv() => match ev {
                Ok(CanEvent::Frame { frame, .. }) => node.handle_frame(&frame),
                Ok(_) => {}
                Err(e) => {
                    tracing::warn!(device = node.name, "bus link ended: {e}");
                    break;
                }
            },
            _ = tick.tick() => node.poll(),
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

#[cfg(test)]
mod tests {
    use super::*;
    use ratebench_canopen::accel::ByteOrder;

    #[test]
    fn encoder_position_wraps_and_scales() {
        let mut c = EncoderConfig::new(NodeId::new(5).unwrap());
        c.units_per_revolution = 1000;
        let s = TrueState {
            encoder_unwrapped_rad: Some(-TAU / 4.0),
            omega_rad_s: TAU,
            ..TrueState::default()
        };
        let r = EncoderRole::reading(&c, &s, Instant::now());
        assert_eq!(r.position, (1i64 << 32) - 250);
        c.position_type = PositionType::I32;
        c.speed = true;
        let r = EncoderRole::reading(&c, &s, Instant::now());
        assert_eq!(r.position, -250);
        assert_eq!(r.speed, Some(1000));
        c.total_range = Some(4000);
        c.position_type = PositionType::U32;
        assert_eq!(EncoderRole::reading(&c, &s, Instant::now()).position, 3750);
    }

    #[test]
    fn a_field_saturates_at_its_raw_range() {
        let f = FieldLayout {
            byte_offset: 0,
            kind: FieldType::I16,
            byte_order: ByteOrder::Little,
            scale: -0.001,
            offset: 0.5,
        };
        let (lo, hi) = field_range(&f);
        assert!((lo - (0.5 - 32.767)).abs() < 1e-9 && (hi - (0.5 + 32.768)).abs() < 1e-9);
    }
}
