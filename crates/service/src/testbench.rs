//! A small fake bench for the runtime's tests: a rigid platform, a KVH gyro on an in-memory
//! pipe, a CiA 406 encoder and a CiA 402 drive on a memory CAN bus, a simple estimator, and
//! fault switches. (The virtual bench of `ratebench-devices` is the full one; this one keeps
//! the service's unit tests self-contained and fast on tokio's paused clock.)

use std::f64::consts::TAU;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use embedded_can::Frame as _;
use ratebench_canopen::NodeId;
use ratebench_canopen::cia402::{self, Drive, DriveFeedback, DriveState, QuickStopOption};
use ratebench_canopen::cia406::{Encoder, EncoderConfig, EncoderReading};
use ratebench_canopen::emcy::Emcy;
use ratebench_canopen::heartbeat::Heartbeat;
use ratebench_canopen::nmt::{NmtMessage, NmtNode};
use ratebench_canopen::pdo::PdoMapping;
use ratebench_canopen::standard_data_id;
use ratebench_core::{BenchConfig, Channel, SampleRow};
use ratebench_estimator::{ChannelResult, ChannelStatus, Fused, RateEstimator, WindowEstimate};
use ratebench_kvh::{Frame, Sequence, Status};
use ratebench_link::{CanEvent, CanRx, LinkError, MemoryBus};
use socketcan::CanFrame;
use tokio::io::AsyncWriteExt;
use tokio::sync::mpsc;
use tokio::time::Instant;

use crate::config::Settings;
use crate::links::{BoxFuture, CanMemory, Links, SerialLink, SerialOpener, SerialStream};

/// The bench configuration of the tests.
pub const BENCH: &str = r#"
[bench]
radius_m = 0.15
sample_rate_hz = 1000
window_s = 0.01

[channels.gyro]
unit = "rad/s"
sigma = 1e-4

[channels.encoder]
sigma = 1e-5

[service]
heartbeat_timeout_s = 0.2

[service.estimator]
method = "mean"
rate_hz = 1000
# The quick-stop timing tests time a lost estimate from the last fused one: no lag, so that
# the last window's end is when it was cut.
window_lag_s = 0.0

[service.control]
rate_hz = 1000
timing = "tokio"
kp_nm_per_rad_s = 0.5
ki_nm_per_rad = 5.0
inertia_kg_m2 = 0.05
viscous_ff_nm_s = 0.01
max_rate_rad_s = 2.0
max_accel_rad_s2 = 2.0
max_torque_nm = 1.0
trip_rate_rad_s = 3.0
max_uncertainty_rad_s = 0.01
estimate_timeout_s = 0.02

[[service.serial]]
name = "kvh"
path = "(memory)"
verify = false

[service.can]
name = "can0"
encoder = { node = 5 }
"#;

/// Settings from [`BENCH`] plus `extra` TOML appended to `[service]`-level tables.
pub fn settings(replace: &[(&str, &str)]) -> Settings {
    let mut text = BENCH.to_string();
    for (a, b) in replace {
        assert!(text.contains(a), "{a}");
        text = text.replace(a, b);
    }
    let bench = BenchConfig::from_toml(&text, "test.toml", std::path::Path::new("/")).unwrap();
    Settings::from_bench(bench).unwrap()
}

/// Fault switches.
#[derive(Default)]
pub struct Faults {
    /// The gyro sends nothing (the pipe stays open).
    pub gyro_stall: AtomicBool,
    /// The gyro sends format B frames stamped with its device time (1 ms per frame), three
    /// at a time (so their receipt lags their device time by 0 to 2 ms).
    pub gyro_device_time: AtomicBool,
    /// With `gyro_device_time`: the next frame's device time is 0.5 s ahead (one frame, once).
    pub gyro_time_glitch: AtomicBool,
    /// With `gyro_device_time`: from the next frame on, the device clock is 0.5 s ahead (a
    /// step of the device's clock).
    pub gyro_time_step: AtomicBool,
    /// The gyro's pipe closes (the link vanishes; it comes back when cleared).
    pub gyro_vanish: AtomicBool,
    /// The encoder sends nothing.
    pub encoder_stall: AtomicBool,
    /// The drive stops its heartbeat.
    pub heartbeat_off: AtomicBool,
    /// The drive is gone from the bus: it sends nothing (no heartbeat, no TPDO) and hears
    /// nothing, and keeps its last torque (the encoder goes on).
    pub drive_gone: AtomicBool,
    /// The drive faults (and sends an EMCY unless `no_emcy`); cleared, the fault's cause is
    /// gone (a fault reset then takes the drive out of fault).
    pub drive_fault: AtomicBool,
    /// A drive fault comes without an EMCY.
    pub no_emcy: AtomicBool,
    /// The drive drops back to pre-operational by itself (its heartbeat says so; it takes no
    /// PDO and sends none).
    pub pre_operational: AtomicBool,
    /// A disturbance torque of 2 N·m on the platform.
    pub disturbance: AtomicBool,
    /// The estimator reports a large uncertainty.
    pub uncertain: AtomicBool,
}

/// The platform: `J·dω/dt = τ − b·ω + τ_d`.
#[derive(Debug, Clone, Copy, Default)]
pub struct Plant {
    /// Rate, rad/s.
    pub w: f64,
    /// Angle, rad.
    pub angle: f64,
    /// Motor torque, N·m.
    pub torque: f64,
}

/// The running fake bench.
pub struct Bench {
    /// The platform.
    pub plant: Arc<Mutex<Plant>>,
    /// Fault switches.
    pub faults: Arc<Faults>,
    /// The bus.
    pub bus: MemoryBus,
    /// When the estimator first gave no estimate, a bad uncertainty, a rate above 3 rad/s.
    pub events: Arc<Mutex<Events>>,
    /// Largest |dω/dt| seen, rad/s² (1 ms differences).
    pub max_accel: Arc<Mutex<f64>>,
    /// Times of the drive's heartbeats.
    pub last_heartbeat: Arc<Mutex<Option<Instant>>>,
    /// When the drive faulted.
    pub fault_at: Arc<Mutex<Option<Instant>>>,
    gyro_pipes: mpsc::UnboundedSender<tokio::io::DuplexStream>,
    gyro_rx: Mutex<Option<mpsc::UnboundedReceiver<tokio::io::DuplexStream>>>,
}

struct MemorySerial {
    pipes: mpsc::UnboundedSender<tokio::io::DuplexStream>,
    faults: Arc<Faults>,
}

impl SerialOpener for MemorySerial {
    fn open(&self) -> BoxFuture<'_, Result<SerialStream, LinkError>> {
        Box::pin(async move {
            if self.faults.gyro_vanish.load(Ordering::SeqCst) {
                return Err(LinkError::Closed("memory gyro".into()));
            }
            let (a, b) = tokio::io::duplex(1 << 16);
            let _ = self.pipes.send(a);
            Ok(Box::new(b) as SerialStream)
        })
    }
    fn describe(&self) -> String {
        "memory pipe".into()
    }
}

impl Bench {
    /// A bench at rest.
    pub fn new() -> Bench {
        let (tx, rx) = mpsc::unbounded_channel();
        Bench {
            plant: Arc::default(),
            faults: Arc::default(),
            bus: MemoryBus::new("test", 4096),
            events: Arc::default(),
            max_accel: Arc::default(),
            last_heartbeat: Arc::default(),
            fault_at: Arc::default(),
            gyro_pipes: tx,
            gyro_rx: Mutex::new(Some(rx)),
        }
    }

    /// The service's links to this bench.
    pub fn links(&self, settings: &Settings) -> Links {
        Links {
            serial: vec![SerialLink {
                config: settings.service.serial[0].clone(),
                opener: Box::new(MemorySerial {
                    pipes: self.gyro_pipes.clone(),
                    faults: self.faults.clone(),
                }),
            }],
            can: Some(Box::new(CanMemory(self.bus.clone()))),
            truth: None,
            can_tap: None,
        }
    }

    /// The estimator.
    pub fn estimator(&self) -> Box<dyn RateEstimator> {
        Box::new(MeanEstimator {
            faults: self.faults.clone(),
            events: self.events.clone(),
            had_estimate: false,
        })
    }

    /// Starts the devices and the plant.
    pub fn start(&self) {
        let plant = self.plant.clone();
        let faults = self.faults.clone();
        let max_accel = self.max_accel.clone();
        tokio::spawn(async move {
            let dt = 1e-4;
            let mut iv = tokio::time::interval(Duration::from_micros(1000));
            let mut last_w = 0.0;
            loop {
                iv.tick().await;
                let mut p = plant.lock().unwrap();
                let d = if faults.disturbance.load(Ordering::SeqCst) {
                    2.0
                } else {
                    0.0
                };
                for _ in 0..10 {
                    p.w += (p.torque - 0.01 * p.w + d) / 0.05 * dt;
                    p.angle += p.w * dt;
                }
                let a = (p.w - last_w) / 1e-3;
                last_w = p.w;
                let mut m = max_accel.lock().unwrap();
                *m = m.max(a.abs());
            }
        });
        // The gyro: a KVH frame every ms with the true rate.
        let plant = self.plant.clone();
        let faults = self.faults.clone();
        let mut pipes = self.gyro_rx.lock().unwrap().take().expect("started once");
        tokio::spawn(async move {
            let mut iv = tokio::time::interval(Duration::from_millis(1));
            let mut seq = 0u64;
            let mut buf = Vec::new();
            let mut pipe: Option<tokio::io::DuplexStream> = None;
            loop {
                iv.tick().await;
                while let Ok(p) = pipes.try_recv() {
                    pipe = Some(p);
                }
                if faults.gyro_vanish.load(Ordering::SeqCst) {
                    pipe = None;
                    continue;
                }
                if faults.gyro_stall.load(Ordering::SeqCst) {
                    continue;
                }
                let Some(p) = pipe.as_mut() else { continue };
                let w = plant.lock().unwrap().w;
                let device_time = faults.gyro_device_time.load(Ordering::SeqCst);
                let f = Frame {
                    gyro: [0.0, 0.0, w as f32],
                    accel: [0.0, 0.0, 1.0],
                    status: Status::NORMAL,
                    sequence: Sequence::wrapping(seq),
                    temperature: 20,
                    timestamp_us: device_time.then(|| {
                        let glitch = faults.gyro_time_glitch.swap(false, Ordering::SeqCst);
                        let step = faults.gyro_time_step.load(Ordering::SeqCst);
                        let ahead = if glitch || step { 500_000 } else { 0 };
                        (seq * 1000 + ahead) as u32
                    }),
                };
                seq += 1;
                f.encode(&mut buf);
                if device_time && !seq.is_multiple_of(3) {
                    continue;
                }
                if p.write_all(&buf).await.is_err() {
                    pipe = None;
                }
                buf.clear();
            }
        });
        self.start_nodes();
    }

    fn start_nodes(&self) {
        let (tx, mut rx) = self.bus.open();
        let plant = self.plant.clone();
        let faults = self.faults.clone();
        let last_hb = self.last_heartbeat.clone();
        let fault_at = self.fault_at.clone();
        let drive_node = NodeId::new(1).unwrap();
        let enc = Encoder::new(EncoderConfig::new(NodeId::new(5).unwrap())).unwrap();
        tokio::spawn(async move {
            let rpdo1 = PdoMapping::from_raw(&cia402::DEFAULT_RPDO1).unwrap();
            let tpdo1 = PdoMapping::from_raw(&cia402::DEFAULT_TPDO1).unwrap();
            let tpdo2 = PdoMapping::from_raw(&cia402::DEFAULT_TPDO2).unwrap();
            let mut drive = Drive::new(QuickStopOption::default());
            drive.initialised();
            let mut nmt = NmtNode::new(drive_node);
            let _ = nmt.boot();
            let mut target_torque = 0i16;
            let mut hb = tokio::time::interval(Duration::from_millis(50));
            let mut faulted = false;
            loop {
                let mut send: Vec<CanFrame> = Vec::new();
                tokio::select! {
                    _ = hb.tick() => {
                        if faults.pre_operational.swap(false, Ordering::SeqCst) {
                            nmt.apply(&NmtMessage {
                                command: ratebench_canopen::nmt::NmtCommand::EnterPreOperational,
                                target: ratebench_canopen::nmt::NmtTarget::Node(drive_node),
                            });
                        }
                        if !faults.heartbeat_off.load(Ordering::SeqCst) {
                            let h = Heartbeat { node: drive_node, state: nmt.state() };
                            send.push(h.encode().unwrap());
                            *last_hb.lock().unwrap() = Some(Instant::now());
                        }
                        if faults.drive_fault.load(Ordering::SeqCst) && !faulted {
                            faulted = true;
                            drive.raise_fault();
                            drive.fault_reaction_done();
                            *fault_at.lock().unwrap() = Some(Instant::now());
                            let e = Emcy { node: drive_node, error_code: 0x2310, error_register: 0x03, vendor: [0; 5] };
                            if !faults.no_emcy.load(Ordering::SeqCst) {
                                send.push(e.encode().unwrap());
                            }
                        } else if faulted && !faults.drive_fault.load(Ordering::SeqCst) {
                            // The cause removed: a fault reset now takes the drive out.
                            faulted = false;
                            drive.clear_fault();
                        }
                    }
                    ev = rx.recv() => {
                        let Ok(CanEvent::Frame { frame, .. }) = ev else { continue };
                        let Some(id) = standard_data_id(&frame) else { continue };
                        match id {
                            0x000 => {
                                if let Ok(m) = NmtMessage::decode(&frame) {
                                    nmt.apply(&m);
                                }
                            }
                            0x201 if nmt.pdo_allowed() && !faults.drive_gone.load(Ordering::SeqCst) => {
                                if let Ok(v) = rpdo1.unpack(&frame) {
                                    let mut cmd = cia402::DriveCommand::default();
                                    cmd.apply(&rpdo1, &v);
                                    drive.apply_controlword(cmd.controlword);
                                    if drive.state() == DriveState::QuickStopActive {
                                        drive.quick_stop_done();
                                    }
                                    target_torque = cmd.target_torque;
                                }
                            }
                            // SDO: the error code 0x603F, 0x2310 while in fault (the only
                            // object the service reads after boot-up).
                            0x601 => {
                                use ratebench_canopen::sdo::{ExpeditedData, SdoRequest, SdoResponse};
                                if let Ok((_, SdoRequest::Upload { index: 0x603F, subindex: 0 })) =
                                    SdoRequest::decode(&frame)
                                {
                                    let code: u16 = if drive.state() == DriveState::Fault { 0x2310 } else { 0 };
                                    if let Ok(data) = ExpeditedData::new(&code.to_le_bytes()) {
                                        let r = SdoResponse::Upload { index: 0x603F, subindex: 0, data };
                                        send.extend(r.encode::<CanFrame>(drive_node).ok());
                                    }
                                }
                            }
                            0x080 if nmt.pdo_allowed() => {
                                let (w, angle) = {
                                    let mut p = plant.lock().unwrap();
                                    p.torque = if drive.torque_allowed() {
                                        cia402::torque_from_permille(target_torque, 2000)
                                    } else if drive.braking() || drive.state() == DriveState::QuickStopActive {
                                        (-5.0 * p.w).clamp(-1.0, 1.0)
                                    } else {
                                        0.0
                                    };
                                    (p.w, p.angle)
                                };
                                let fb = DriveFeedback {
                                    statusword: drive.statusword(),
                                    torque: cia402::torque_to_permille(plant.lock().unwrap().torque, 2000).unwrap_or(0),
                                    mode_display: 10,
                                    position: (angle * 1000.0) as i32,
                                    velocity: (w * 1000.0) as i32,
                                };
                                send.push(tpdo1.pack_frame(0x181, &fb.raw_values(&tpdo1).unwrap()).unwrap());
                                send.push(tpdo2.pack_frame(0x281, &fb.raw_values(&tpdo2).unwrap()).unwrap());
                                if !faults.encoder_stall.load(Ordering::SeqCst) {
                                    let units = (angle.rem_euclid(TAU) / TAU * f64::from(1u32 << 17)) as i64;
                                    send.push(enc.encode(&EncoderReading { position: units, speed: None }).unwrap());
                                }
                            }
                            _ => {}
                        }
                    }
                }
                let gone = faults.drive_gone.load(Ordering::SeqCst);
                for f in send {
                    let from_drive = matches!(
                        standard_data_id(&f),
                        Some(id) if id & 0x7F == u16::from(drive_node.get())
                    );
                    if !(gone && from_drive) {
                        let _ = tx.send(f).await;
                    }
                }
            }
        });
    }

    /// A bus monitor that collects the controlwords the service sends (COB-ID 0x201) and the
    /// statuswords the drive reports (0x181), with their times.
    pub fn watch(&self) -> Arc<Mutex<Vec<(Instant, u16, u16)>>> {
        let seen = Arc::new(Mutex::new(Vec::new()));
        let mut rx: CanRx = self.bus.monitor();
        let out = seen.clone();
        tokio::spawn(async move {
            while let Ok(ev) = rx.recv().await {
                if let CanEvent::Frame { frame, .. } = ev
                    && let Some(id @ (0x201 | 0x181)) = standard_data_id(&frame)
                    && frame.data().len() >= 2
                {
                    let w = u16::from_le_bytes([frame.data()[0], frame.data()[1]]);
                    out.lock().unwrap().push((Instant::now(), id, w));
                }
            }
        });
        seen
    }
}

/// A simple estimator: the gyro's mean, the encoder's slope, inverse-variance fused.
struct MeanEstimator {
    faults: Arc<Faults>,
    events: Arc<Mutex<Events>>,
    had_estimate: bool,
}

/// First times of the estimator's bad outputs.
#[derive(Debug, Default, Clone, Copy)]
pub struct Events {
    /// No fused estimate (after having had one).
    pub none: Option<Instant>,
    /// The last fused estimate.
    pub last_good: Option<Instant>,
    /// Uncertainty above the bound.
    pub uncertain: Option<Instant>,
    /// |rate| above the trip limit (3 rad/s).
    pub trip: Option<Instant>,
}

impl RateEstimator for MeanEstimator {
    fn name(&self) -> &'static str {
        "test-mean"
    }

    fn estimate(&mut self, t_start: f64, t_end: f64, rows: &[SampleRow]) -> WindowEstimate {
        let gyro: Vec<f64> = rows.iter().filter_map(|r| r.gyro).collect();
        let enc: Vec<(f64, f64)> = rows
            .iter()
            .filter_map(|r| r.encoder.map(|e| (r.t, e)))
            .collect();
        let mut channels: [Option<ChannelResult>; 4] = Default::default();
        let result = |channel, omega, u, n| ChannelResult {
            channel,
            omega,
            u,
            weight: 0.0,
            n,
            iterations: 0,
            converged: true,
            status: ChannelStatus::Used,
        };
        if gyro.len() >= 2 {
            let m = gyro.iter().sum::<f64>() / gyro.len() as f64;
            channels[0] = Some(result(Channel::Gyro, m, 1e-4, gyro.len()));
        }
        if enc.len() >= 3 {
            let mut total = 0.0;
            for w in enc.windows(2) {
                let mut d = w[1].1 - w[0].1;
                if d > TAU / 2.0 {
                    d -= TAU;
                } else if d < -TAU / 2.0 {
                    d += TAU;
                }
                total += d;
            }
            let dt = enc[enc.len() - 1].0 - enc[0].0;
            if dt > 0.0 {
                channels[3] = Some(result(Channel::Encoder, total / dt, 5e-3, enc.len()));
            }
        }
        let wsum: f64 = channels.iter().flatten().map(|c| 1.0 / (c.u * c.u)).sum();
        let fused = (wsum > 0.0).then(|| {
            let mut omega = 0.0;
            for c in channels.iter_mut().flatten() {
                c.weight = 1.0 / (c.u * c.u) / wsum;
                omega += c.weight * c.omega;
            }
            let mut u = (1.0 / wsum).sqrt();
            let mut ev = self.events.lock().unwrap();
            if self.faults.uncertain.load(Ordering::SeqCst) {
                u = 1.0;
                ev.uncertain.get_or_insert_with(Instant::now);
            }
            if omega.abs() > 3.0 {
                ev.trip.get_or_insert_with(Instant::now);
            }
            Fused { omega, u }
        });
        if fused.is_some() {
            self.had_estimate = true;
            self.events.lock().unwrap().last_good = Some(Instant::now());
        } else if self.had_estimate {
            self.events
                .lock()
                .unwrap()
                .none
                .get_or_insert_with(Instant::now);
        }
        for c in Channel::ALL {
            if channels[c.index()].is_none() && (c == Channel::Gyro || c == Channel::Encoder) {
                channels[c.index()] = Some(ChannelResult {
                    channel: c,
                    omega: 0.0,
                    u: 0.0,
                    weight: 0.0,
                    n: 0,
                    iterations: 0,
                    converged: true,
                    status: ChannelStatus::Missing,
                });
            }
        }
        WindowEstimate {
            t_start,
            t_end,
            fused,
            channels,
            split: Default::default(),
        }
    }
}
