//! [`VirtualBench`]: the whole bench started from a profile, and the handles to it.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use ratebench_canopen::NodeId;
use ratebench_link::{CanLinkConfig, CanRx, CanTx, LinkError, MemoryBus, open_can};
use ratebench_sim::{SensorBank, Simulator};
use tokio::sync::watch;

use crate::config::{
    CanBusConfig, CanConfig, DriveNodeConfig, EventFault, FaultEvent, Identity, ImuConfig,
    VirtualBenchConfig,
};
use crate::drive::{DriveCore, DriveRole};
use crate::faults::{Caps, FaultHandle, FaultSettings};
use crate::node::{AccelRole, EncoderRole, Node, Role};
use crate::pty::StableLink;
use crate::runner::TrueState;
use crate::truth::TruthHistory;
use crate::{DeviceError, stream};

/// Frames a memory bus holds per receiver before a slow one loses the oldest (and is told).
pub const MEMORY_BUS_CAPACITY: usize = 4096;

/// Where the CANopen nodes go, chosen by the caller of [`VirtualBench::start`].
#[derive(Debug, Clone)]
pub enum CanBusChoice {
    /// As the profile's `[can] bus` says (`memory`: the bench makes a bus and returns it in
    /// [`VirtualBench::can`]).
    FromConfig,
    /// On this in-memory bus (e.g. the one the in-process service uses); the caller keeps a
    /// clone and opens its own port with [`MemoryBus::open`].
    Memory(MemoryBus),
    /// On this SocketCAN interface (`vcan0`), whatever the profile says.
    Socketcan(String),
    /// Behind a virtual slcan adapter on a pty, whatever the profile says.
    SlcanPty,
}

/// How to reach the bench's CAN bus.
#[derive(Debug, Clone)]
pub enum CanEndpoint {
    /// An in-memory bus: open a port on it.
    Memory(MemoryBus),
    /// A SocketCAN interface.
    Socketcan {
        /// Interface name.
        interface: String,
    },
    /// A virtual slcan adapter at `path` (a stable link to its pty); `bus` is the memory bus
    /// behind the adapter (the nodes are on it; a test may listen there too).
    Slcan {
        /// The adapter's stable path.
        path: PathBuf,
        /// The bus behind the adapter.
        bus: MemoryBus,
    },
}

impl CanEndpoint {
    /// The link config a client opens with [`ratebench_link::open_can`] (`None` for a memory
    /// bus, which has no config form: use [`MemoryBus::open`]).
    pub fn link_config(&self) -> Option<CanLinkConfig> {
        match self {
            CanEndpoint::Memory(_) => None,
            CanEndpoint::Socketcan { interface } => Some(CanLinkConfig::Socketcan {
                interface: interface.clone(),
            }),
            CanEndpoint::Slcan { path, .. } => Some(CanLinkConfig::Slcan {
                path: path.display().to_string(),
                bitrate: 500_000,
                baud: 115_200,
            }),
        }
    }
}

/// The fault handles of every device the bench has.
#[derive(Debug, Clone, Default)]
pub struct BenchFaults {
    /// The KVH IMU.
    pub imu: Option<FaultHandle>,
    /// The slcan adapter (its pty's byte stream).
    pub slcan: Option<FaultHandle>,
    /// The encoder node.
    pub encoder: Option<FaultHandle>,
    /// The accelerometer node.
    pub accelerometer: Option<FaultHandle>,
    /// The drive node.
    pub drive: Option<FaultHandle>,
}

impl BenchFaults {
    /// The handle of a device by name (`imu`, `slcan`, `encoder`, `accelerometer`, `drive`).
    pub fn get(&self, device: &str) -> Option<&FaultHandle> {
        match device {
            "imu" => self.imu.as_ref(),
            "slcan" => self.slcan.as_ref(),
            "encoder" => self.encoder.as_ref(),
            "accelerometer" => self.accelerometer.as_ref(),
            "drive" => self.drive.as_ref(),
            _ => None,
        }
    }
}

/// One CANopen node's identity, for [`VirtualBench::describe`] and clients.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct NodeInfo {
    /// `encoder`, `accelerometer` or `drive`.
    pub device: &'static str,
    /// Its node-ID.
    pub node: NodeId,
}

/// A running virtual bench: the simulated table stepped in real time, and its devices on real
/// links (ptys, a CAN bus).
///
/// ```no_run
/// # async fn demo() -> Result<(), ratebench_devices::DeviceError> {
/// use ratebench_devices::{CanBusChoice, VirtualBench, VirtualBenchConfig};
/// let config = VirtualBenchConfig::load("devices/virtual-bench.toml".as_ref())?;
/// let bench = VirtualBench::start(config, CanBusChoice::FromConfig).await?;
/// println!("{}", bench.describe());
/// // … open bench.imu_path() as a serial port, bench.can() as a CAN link …
/// bench.shutdown().await;
/// # Ok(()) }
/// ```
///
/// Must be started inside a tokio runtime (the CAN nodes and the slcan adapter are tasks on it;
/// the physics and the IMU have their own threads). Dropping it without
/// [`VirtualBench::shutdown`] stops everything too, without waiting.
#[derive(Debug)]
pub struct VirtualBench {
    imu_path: Option<PathBuf>,
    imu_peer_baud: Option<Arc<Mutex<Option<String>>>>,
    imu_rate_hz: Option<f64>,
    can: Option<CanEndpoint>,
    nodes: Vec<NodeInfo>,
    faults: BenchFaults,
    state: watch::Receiver<TrueState>,
    truth: TruthHistory,
    stop: Arc<AtomicBool>,
    shutdown_tx: watch::Sender<bool>,
    threads: Vec<std::thread::JoinHandle<()>>,
    tasks: Vec<tokio::task::JoinHandle<()>>,
    link_dir: PathBuf,
    temp_dir: Option<tempfile::TempDir>,
    sample_rate_hz: f64,
}

impl VirtualBench {
    /// Starts the bench: checks the profile, draws the run from its seed, starts the physics
    /// in real time, creates the IMU's pty (and the slcan adapter's) with stable links in the
    /// link folder, and starts the CANopen nodes on the bus `can` chooses.
    pub async fn start(
        config: VirtualBenchConfig,
        can: CanBusChoice,
    ) -> Result<VirtualBench, DeviceError> {
        config.validate()?;
        let sim = Simulator::new(&config.bench, &config.sim, config.seed)?;
        // Each device samples the bench's sensors at its own instants, from a bank of its own.
        let banks = Banks {
            imu: sim.sensors(stream::IMU),
            encoder: sim.sensors(stream::ENCODER),
            accelerometer: sim.sensors(stream::ACCELEROMETER),
        };
        let (link_dir, temp_dir) = link_folder(&config)?;
        let (state_tx, state_rx) = watch::channel(TrueState::default());
        let (shutdown_tx, shutdown_rx) = watch::channel(false);
        let stop = Arc::new(AtomicBool::new(false));
        let mut bench = VirtualBench {
            imu_path: None,
            imu_peer_baud: None,
            imu_rate_hz: config.imu.as_ref().map(|i| i.rate_hz),
            can: None,
            nodes: Vec::new(),
            faults: BenchFaults::default(),
            state: state_rx.clone(),
            truth: TruthHistory::default(),
            stop: stop.clone(),
            shutdown_tx,
            threads: Vec::new(),
            tasks: Vec::new(),
            link_dir: link_dir.clone(),
            temp_dir,
            sample_rate_hz: config.bench.sample_rate_hz,
        };

        let drive_config = config.can.as_ref().and_then(|c| c.drive.clone());
        let core = drive_config
            .as_ref()
            .map(|d| Arc::new(Mutex::new(DriveCore::new(d.clone()))));
        let cpt = config
            .bench
            .channels
            .encoder
            .as_ref()
            .and_then(|e| e.counts_per_turn);
        bench.threads.push(crate::runner::spawn(
            sim,
            cpt,
            core.clone(),
            state_tx,
            bench.truth.clone(),
            stop.clone(),
        )?);

        if let Some(imu) = &config.imu {
            let sampler = crate::imu::Sampler::new(
                bench.truth.clone(),
                banks.imu.clone(),
                imu.accel_at_radius,
            );
            bench.start_imu(&config, imu, sampler, &stop)?;
        }

        if let Some(can_cfg) = &config.can {
            let attach = bench.attach_can(can, can_cfg, config.seed, &shutdown_rx)?;
            let wiring = Wiring {
                attach,
                seed: config.seed,
                state_rx: &state_rx,
                shutdown_rx: &shutdown_rx,
                truth: bench.truth.clone(),
                banks,
            };
            bench
                .start_nodes(can_cfg, drive_config.as_ref(), core, &wiring)
                .await?;
        }

        for event in &config.events {
            if let Some(h) = bench.faults.get(&event.device) {
                bench.tasks.push(tokio::spawn(run_event(
                    event.clone(),
                    h.clone(),
                    shutdown_rx.clone(),
                )));
            }
        }
        tracing::info!("virtual bench started:\n{}", bench.describe());
        Ok(bench)
    }

    /// Starts the IMU's thread on its pty, with the noise of the bench's gyro and tangential
    /// accelerometer.
    fn start_imu(
        &mut self,
        config: &VirtualBenchConfig,
        imu: &ImuConfig,
        sampler: crate::imu::Sampler,
        stop: &Arc<AtomicBool>,
    ) -> Result<(), DeviceError> {
        let faults = FaultHandle::new(
            "imu",
            imu.faults,
            Caps {
                garbage: true,
                device_fault: false,
            },
        );
        let gyro_to_rad_s = config
            .bench
            .channels
            .gyro
            .as_ref()
            .map(|g| g.unit().to_rad_per_s())
            .unwrap_or(1.0);
        let sigma = |m: Option<&ratebench_core::config::SensorModel>| match m.and_then(|m| m.sigma)
        {
            Some(ratebench_core::config::Sigma::Fixed(s)) => s,
            _ => 0.0,
        };
        let noise = crate::imu::Noise {
            gyro_rad_s: sigma(config.bench.channels.gyro.as_ref()) * gyro_to_rad_s,
            accel_g: sigma(config.bench.channels.tangential.as_ref()),
            sample_rate_hz: config.bench.sample_rate_hz,
        };
        let t = crate::imu::spawn(
            imu.clone(),
            gyro_to_rad_s,
            noise,
            StableLink::new(self.link_dir.join("kvh")),
            faults.clone(),
            sampler,
            stop.clone(),
            config.seed,
        )?;
        self.threads.push(t.thread);
        self.imu_path = Some(t.link);
        self.imu_peer_baud = Some(t.peer_baud);
        self.faults.imu = Some(faults);
        Ok(())
    }

    /// Chooses the CAN bus the nodes attach to (and the endpoint clients use), starting the
    /// slcan adapter on its pty when the bus is behind one.
    fn attach_can(
        &mut self,
        can: CanBusChoice,
        can_cfg: &CanConfig,
        seed: u64,
        shutdown_rx: &watch::Receiver<bool>,
    ) -> Result<Attach, DeviceError> {
        Ok(match (can, &can_cfg.bus) {
            (CanBusChoice::Memory(bus), _) => {
                self.can = Some(CanEndpoint::Memory(bus.clone()));
                Attach::Memory(bus)
            }
            (CanBusChoice::Socketcan(i), _) => {
                self.can = Some(CanEndpoint::Socketcan {
                    interface: i.clone(),
                });
                Attach::Socketcan(i)
            }
            (CanBusChoice::FromConfig, CanBusConfig::Socketcan { interface: i }) => {
                let i = i.clone();
                self.can = Some(CanEndpoint::Socketcan {
                    interface: i.clone(),
                });
                Attach::Socketcan(i)
            }
            (CanBusChoice::FromConfig, CanBusConfig::Memory) => {
                let bus = MemoryBus::new("virtual-bench", MEMORY_BUS_CAPACITY);
                self.can = Some(CanEndpoint::Memory(bus.clone()));
                Attach::Memory(bus)
            }
            (CanBusChoice::SlcanPty, _) | (CanBusChoice::FromConfig, CanBusConfig::SlcanPty) => {
                let bus = MemoryBus::new("virtual-slcan", MEMORY_BUS_CAPACITY);
                let faults = FaultHandle::new(
                    "slcan",
                    can_cfg.slcan_faults,
                    Caps {
                        garbage: true,
                        device_fault: false,
                    },
                );
                let t = crate::slcan::spawn(
                    StableLink::new(self.link_dir.join("slcan")),
                    faults.clone(),
                    bus.clone(),
                    shutdown_rx.clone(),
                    seed,
                )?;
                self.tasks.push(t.task);
                self.can = Some(CanEndpoint::Slcan {
                    path: t.link,
                    bus: bus.clone(),
                });
                self.faults.slcan = Some(faults);
                Attach::Memory(bus)
            }
        })
    }

    /// Starts the encoder, accelerometer and drive nodes the profile has, each on its own end
    /// of the bus.
    async fn start_nodes(
        &mut self,
        can_cfg: &CanConfig,
        drive_config: Option<&DriveNodeConfig>,
        core: Option<Arc<Mutex<DriveCore>>>,
        w: &Wiring<'_>,
    ) -> Result<(), DeviceError> {
        if let Some(e) = &can_cfg.encoder {
            let sampler = crate::node::NodeSampler::new(w.truth.clone(), w.banks.encoder.clone());
            let role = EncoderRole::new(e, sampler)
                .map_err(|err| DeviceError::protocol("encoder", err))?;
            let link = w.attach.open().await?;
            self.faults.encoder = Some(self.add_node(
                w,
                ("encoder", e.encoder.node, e.heartbeat_ms),
                e.identity.resolve(0x0406, e.encoder.node, "encoder"),
                e.faults,
                (Role::Encoder(role), stream::ENCODER),
                link,
            ));
        }
        if let Some(a) = &can_cfg.accelerometer {
            let link = w.attach.open().await?;
            self.faults.accelerometer = Some(self.add_node(
                w,
                ("accelerometer", a.layout.node(), a.heartbeat_ms),
                a.identity.resolve(0x0404, a.layout.node(), "accelerometer"),
                a.faults,
                (
                    Role::Accel(AccelRole::new(
                        a,
                        crate::node::NodeSampler::new(
                            w.truth.clone(),
                            w.banks.accelerometer.clone(),
                        ),
                    )),
                    stream::ACCELEROMETER,
                ),
                link,
            ));
        }
        if let (Some(d), Some(core)) = (drive_config, core) {
            let role = DriveRole::new(core);
            role.pdo_set(d.node)?;
            let link = w.attach.open().await?;
            self.faults.drive = Some(self.add_node(
                w,
                ("drive", d.node, d.heartbeat_ms),
                d.identity.resolve(0x0402, d.node, "drive"),
                d.faults,
                (Role::Drive(Box::new(role)), stream::DRIVE),
                link,
            ));
        }
        Ok(())
    }

    /// One CANopen node (with its role and its random stream): its task on its own end of the
    /// bus, its row in `nodes`; returns its fault handle.
    fn add_node(
        &mut self,
        w: &Wiring<'_>,
        (device, id, heartbeat_ms): (&'static str, NodeId, u16),
        identity: Identity,
        settings: FaultSettings,
        (role, stream): (Role, u64),
        (tx, rx): (CanTx, CanRx),
    ) -> FaultHandle {
        let node_caps = Caps {
            garbage: false,
            device_fault: true,
        };
        let faults = FaultHandle::new(device, settings, node_caps);
        let node = Node::new(
            device,
            id,
            heartbeat_ms,
            identity,
            role,
            faults.clone(),
            w.seed,
            stream,
            tx,
            w.state_rx.clone(),
        );
        self.tasks.push(tokio::spawn(crate::node::run(
            node,
            rx,
            w.shutdown_rx.clone(),
        )));
        self.nodes.push(NodeInfo { device, node: id });
        faults
    }

    /// The IMU's stable serial path (a link to its current pty), if the bench has an IMU.
    pub fn imu_path(&self) -> Option<&Path> {
        self.imu_path.as_deref()
    }

    /// The baud rate last seen on the IMU's pty: `38400` (a pty's default) until a client sets
    /// one, then its number (`921600`) or `custom` (a rate set through `termios2`, as
    /// serialport does); any rate is accepted.
    pub fn imu_peer_baud(&self) -> Option<String> {
        self.imu_peer_baud
            .as_ref()
            .and_then(|b| b.lock().unwrap_or_else(|e| e.into_inner()).clone())
    }

    /// How to reach the CAN bus, if the bench has CANopen nodes.
    pub fn can(&self) -> Option<&CanEndpoint> {
        self.can.as_ref()
    }

    /// The CANopen nodes.
    pub fn nodes(&self) -> &[NodeInfo] {
        &self.nodes
    }

    /// The fault handles.
    pub fn faults(&self) -> &BenchFaults {
        &self.faults
    }

    /// The latest true state.
    pub fn true_state(&self) -> TrueState {
        *self.state.borrow()
    }

    /// The true angle and rate over the last seconds, by host instant (every physics step).
    pub fn truth(&self) -> TruthHistory {
        self.truth.clone()
    }

    /// A receiver of every new true state (one per physics step; a slow reader sees the latest).
    pub fn subscribe(&self) -> watch::Receiver<TrueState> {
        self.state.clone()
    }

    /// Waits until `pred` holds for a new true state, or `timeout` passes (`None`).
    pub async fn wait_until(
        &self,
        timeout: Duration,
        mut pred: impl FnMut(&TrueState) -> bool,
    ) -> Option<TrueState> {
        let mut rx = self.subscribe();
        tokio::time::timeout(timeout, async {
            loop {
                let s = *rx.borrow_and_update();
                if pred(&s) {
                    return Some(s);
                }
                if rx.changed().await.is_err() {
                    return None;
                }
            }
        })
        .await
        .ok()
        .flatten()
    }

    /// The folder of the stable links.
    pub fn link_dir(&self) -> &Path {
        &self.link_dir
    }

    /// What to connect to, one line per link, for a person.
    pub fn describe(&self) -> String {
        let mut s = format!(
            "physics: {} Hz in real time; links in {}\n",
            self.sample_rate_hz,
            self.link_dir.display()
        );
        if let (Some(p), Some(r)) = (&self.imu_path, self.imu_rate_hz) {
            s += &format!(
                "KVH 1775 IMU: serial {} ({} Hz; any baud rate)\n",
                p.display(),
                r
            );
        }
        match &self.can {
            None => {}
            Some(CanEndpoint::Memory(_)) => s += "CAN: in-memory bus (in this process)\n",
            Some(CanEndpoint::Socketcan { interface }) => {
                s += &format!("CAN: SocketCAN interface {interface}\n")
            }
            Some(CanEndpoint::Slcan { path, .. }) => {
                s += &format!(
                    "CAN: slcan adapter on serial {} (any bit rate)\n",
                    path.display()
                )
            }
        }
        for n in &self.nodes {
            s += &format!("  CANopen node {} ({})\n", n.node, n.device);
        }
        s
    }

    fn stop_all(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        let _ = self.shutdown_tx.send(true);
    }

    /// Stops every device and the physics, waits for them, and removes the stable links.
    pub async fn shutdown(mut self) {
        self.stop_all();
        for t in std::mem::take(&mut self.tasks) {
            let abort = t.abort_handle();
            if tokio::time::timeout(Duration::from_secs(2), t)
                .await
                .is_err()
            {
                abort.abort();
            }
        }
        let threads = std::mem::take(&mut self.threads);
        let _ = tokio::task::spawn_blocking(move || {
            for t in threads {
                let _ = t.join();
            }
        })
        .await;
        for name in ["kvh", "slcan"] {
            let _ = std::fs::remove_file(self.link_dir.join(name));
        }
        drop(self.temp_dir.take());
    }
}

/// The folder of the stable links: the profile's `link_dir` (created if absent), or a new
/// temporary folder, removed with the returned guard.
fn link_folder(
    config: &VirtualBenchConfig,
) -> Result<(PathBuf, Option<tempfile::TempDir>), DeviceError> {
    Ok(match &config.link_dir {
        Some(d) => {
            std::fs::create_dir_all(d).map_err(|e| {
                DeviceError::io(format!("creating the link folder {}", d.display()), e)
            })?;
            (d.clone(), None)
        }
        None => {
            let t = tempfile::Builder::new()
                .prefix("ratebench-vbench-")
                .tempdir()
                .map_err(|e| DeviceError::io("creating a temporary link folder", e))?;
            (t.path().to_path_buf(), Some(t))
        }
    })
}

/// The bus the CANopen nodes attach to.
enum Attach {
    Memory(MemoryBus),
    Socketcan(String),
}

impl Attach {
    /// A node's own end of the bus.
    async fn open(&self) -> Result<(CanTx, CanRx), LinkError> {
        match self {
            Attach::Memory(b) => Ok(b.open()),
            Attach::Socketcan(i) => {
                open_can(&CanLinkConfig::Socketcan {
                    interface: i.clone(),
                })
                .await
            }
        }
    }
}

/// What every CANopen node of a bench is started with.
struct Wiring<'a> {
    attach: Attach,
    seed: u64,
    state_rx: &'a watch::Receiver<TrueState>,
    shutdown_rx: &'a watch::Receiver<bool>,
    /// The truth the nodes sample at their SYNC instants.
    truth: TruthHistory,
    banks: Banks,
}

/// The devices' sensor banks: the bench's sensors, each device with its own noise.
struct Banks {
    imu: SensorBank,
    encoder: SensorBank,
    accelerometer: SensorBank,
}

impl Drop for VirtualBench {
    fn drop(&mut self) {
        self.stop_all();
        for t in &self.tasks {
            t.abort();
        }
    }
}

async fn run_event(e: FaultEvent, h: FaultHandle, mut shutdown: watch::Receiver<bool>) {
    tokio::select! {
        _ = shutdown.changed() => return,
        _ = tokio::time::sleep(Duration::from_secs_f64(e.at_s)) => {}
    }
    let d = Duration::from_secs_f64(e.duration_s.unwrap_or(0.0));
    let r = match e.fault {
        EventFault::Stall => {
            h.stall(d);
            Ok(())
        }
        EventFault::Vanish => {
            h.vanish(d);
            Ok(())
        }
        EventFault::Drop => {
            h.drop_next(e.count.unwrap_or(0));
            Ok(())
        }
        EventFault::Corrupt => {
            h.corrupt_next(e.count.unwrap_or(0));
            Ok(())
        }
        EventFault::Garbage => h.insert_garbage(e.bytes.unwrap_or(1)),
        EventFault::Fault => h.raise_fault(e.code.unwrap_or(0x1000)),
        EventFault::ClearFault => h.clear_fault(),
    };
    match r {
        Ok(()) => tracing::info!(
            device = h.device(),
            "scheduled fault {:?} at {} s",
            e.fault,
            e.at_s
        ),
        Err(err) => tracing::warn!("scheduled fault: {err}"),
    }
}
