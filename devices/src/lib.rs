//! Virtual devices of a rate-table bench: the simulated table ([`ratebench_sim`]) behind the same
//! links and frames a real bench uses.
//!
//! - **The runner**: the simulator stepped in real time on a dedicated thread (absolute
//!   deadlines at the bench's sample rate, each step computed at the start of its period with
//!   the drive's torque of that instant held over it, so the truth at the present is always
//!   between two steps), the drive's torque applied to it in closed loop, the latest
//!   [`TrueState`] shared with the devices.
//! - **A KVH 1775 IMU** on a pty ([`config::ImuConfig`]): format A or B, 1–5000 Hz, paced by its
//!   own clock on its own thread, sequence numbers and status bits; gyro Z from the simulated
//!   gyro in rad/s or °/s, as a rate or a delta angle; accel X/Y the tangential and centripetal
//!   accelerometers when the IMU is mounted at radius. Any baud rate the client sets is accepted.
//! - **CANopen nodes** on a SocketCAN interface, behind a virtual slcan adapter on a pty, or on
//!   an in-memory bus: a CiA 406 encoder, an accelerometer node with a configured PDO layout and
//!   a CiA 402 drive that applies the commanded torque (CST) or closes a velocity loop (CSV),
//!   only in "operation enabled", and brakes on quick stop. Each node boots (boot-up message,
//!   pre-operational until NMT start), sends its heartbeat, sends its TPDOs after SYNC (or on a
//!   cyclic timer), serves its objects over expedited and segmented SDO (the CiA 301
//!   communication objects, identity, PDO parameters remappable by CiA 301's procedure, the
//!   profile's objects), watches the master's heartbeat (0x1016), and sends EMCY on a fault
//!   and EMCY 0000 when it is gone. The drive stops itself (0x6007) when the master's
//!   heartbeat or RPDOs stop. [`eds`] writes each node's EDS from its dictionary.
//! - **Fault injection** on every device ([`FaultHandle`], from the profile and at run time):
//!   drop frames, damage frames (bad KVH CRC; a CAN frame a byte short; an slcan line that does
//!   not parse), garbage bytes, stall, vanish and come back (a pty closed and re-created behind
//!   a stable link; a node silent, then booting again), a device fault with EMCY.
//! - **A virtual gyro under test** ([`VirtualDut`], [`dut`]) on its own pty, for rate tests
//!   (`ratebench sequence run --virtual`): a configured scale factor, asymmetry, quadratic and
//!   cubic terms, bias, white noise, bias instability and quantisation, on the true rate, as
//!   ASCII lines `t,rate`.
//!
//! # Use
//!
//! [`VirtualBench::start`] takes a [`VirtualBenchConfig`] (the profile, e.g.
//! `devices/virtual-bench.toml`, read with [`VirtualBenchConfig::load`]) and a
//! [`CanBusChoice`], and returns the handles: [`VirtualBench::imu_path`] (open it as a serial
//! port at any baud rate), [`VirtualBench::can`] (the [`CanEndpoint`]: a memory bus to open a
//! port on, or a link config for [`ratebench_link::open_can`]), [`VirtualBench::faults`], the
//! truth ([`VirtualBench::true_state`], [`VirtualBench::subscribe`]) and
//! [`VirtualBench::shutdown`]. `ratebench virtual-bench --config devices/virtual-bench.toml`
//! runs it in its own process.
//!
//! In process (`ratebench run --virtual`), the service and the bench share one tokio runtime
//! and one memory bus:
//!
//! ```no_run
//! # async fn demo() -> Result<(), Box<dyn std::error::Error>> {
//! use ratebench_devices::{CanBusChoice, VirtualBench, VirtualBenchConfig};
//! use ratebench_link::MemoryBus;
//!
//! let config = VirtualBenchConfig::load("devices/virtual-bench.toml".as_ref())?;
//! let bus = MemoryBus::new("bench", ratebench_devices::MEMORY_BUS_CAPACITY);
//! let bench = VirtualBench::start(config, CanBusChoice::Memory(bus.clone())).await?;
//! // The gyro: a serial port at the stable path (any baud rate), re-openable after a vanish.
//! let gyro = ratebench_link::open_serial(&bench.imu_path().unwrap().display().to_string(), 921_600)?;
//! // The CAN nodes: a port on the same bus (the service's port does not hear itself).
//! let (can_tx, can_rx) = bus.open();
//! // Tests compare with the truth and inject faults:
//! let omega = bench.true_state().omega_rad_s;
//! bench.faults().imu.as_ref().unwrap().vanish(std::time::Duration::from_secs(1));
//! # let _ = (gyro, can_tx, can_rx, omega);
//! bench.shutdown().await;
//! # Ok(()) }
//! ```
//!
//! With [`CanBusChoice::SlcanPty`] the nodes sit behind a virtual slcan adapter instead and
//! [`CanEndpoint::link_config`] gives the `CanLinkConfig` to open it with (the whole path a
//! CANable takes); with [`CanBusChoice::Socketcan`] they are on `vcan0` or a real interface.
//!
//! What the service must do to use the nodes is what a real bench needs: NMT start (the nodes
//! are pre-operational after boot), SYNC at its cycle rate (the TPDOs follow it), the drive
//! brought to "operation enabled" through its controlword (RPDO1 or 0x6040) before it applies
//! any torque.
//!
//! # Units on the wire
//!
//! - Encoder: position in `units_per_revolution` per turn (wrapping at the total range, 2³² by
//!   default), from the bench's encoder channel unwrapped over turns; speed 0x6030 (if mapped)
//!   in units per second, saturating at ±32767.
//! - Accelerometer: g, in the configured field layout (saturating at what a field carries).
//! - Drive: torque in ‰ of `rated_torque_nm`; velocity in `velocity_units_per_rad_s`; position
//!   in `position_units_per_revolution` (32-bit, wrapping). The drive's own rate and position
//!   are the true ones (a drive's motor encoder is far finer than the loop needs).
//!
//! # Crate features
//! None.

#![deny(missing_docs)]

mod bench;
pub mod config;
mod drive;
pub mod dut;
pub mod eds;
mod error;
mod faults;
mod imu;
mod node;
mod pty;
mod runner;
mod slcan;
pub mod truth;
mod watch;

pub use bench::{
    BenchFaults, CanBusChoice, CanEndpoint, MEMORY_BUS_CAPACITY, NodeInfo, VirtualBench,
};
pub use config::VirtualBenchConfig;
pub use dut::{DutColumns, DutConfig, DutFormat, DutUnit, VirtualDut};
pub use error::DeviceError;
pub use faults::{FaultHandle, FaultSettings, InjectedCounts, MAX_GARBAGE_BYTES};
pub use runner::{MAX_LAG, TrueState};
pub use slcan::SlcanTap;
pub use truth::{TruthAt, TruthHistory};

/// Random streams of the devices' faults: one seed (the profile's), one ChaCha8 stream per
/// device, apart from the simulator's own streams.
mod stream {
    pub const IMU: u64 = 100;
    pub const SLCAN: u64 = 101;
    pub const ENCODER: u64 = 102;
    pub const ACCELEROMETER: u64 = 103;
    pub const DRIVE: u64 = 104;
}
