//! The virtual bench profile (`devices/virtual-bench.toml`): which devices the bench has, how
//! each is set up, on which links, and which faults it injects. Every key with its unit:
//!
//! ```toml
//! bench = "bench.toml"          # the bench config (channels' error models, [simulation]),
//!                               # relative to this file
//! seed = 7                      # seed of the simulation and of the random faults
//! link_dir = "/tmp/rb"          # optional: folder of the stable pty links (default: a new
//!                               # temporary folder, removed at shutdown)
//!
//! [imu]                         # a KVH 1775 on a pty (absent: no IMU)
//! format = "a"                  # "a" (36 B) or "b" (40 B, with a µs time stamp)
//! rate_hz = 1000.0              # frames per second, 1..=5000
//! gyro_output = "rate"          # "rate" (angle unit/s) or "delta-angle" (per frame period)
//! gyro_angle_unit = "rad"       # "rad" or "deg"
//! accel_at_radius = false       # true: accel X/Y carry the bench's tangential/centripetal
//!                               # accelerometers (g); false: the IMU is on the axis (0, 0, 1 g)
//! temperature = 25              # reported temperature, whole °C
//! faults = { drop_probability = 0.0 }   # random faults (see FaultSettings)
//!
//! [can]                         # the CANopen nodes (absent: none)
//! bus = "slcan-pty"             # "slcan-pty" (an slcan adapter on a pty), "socketcan", "memory"
//! interface = "vcan0"           # SocketCAN interface (bus = "socketcan" only)
//! slcan_faults = { garbage_probability = 0.0 }  # faults of the slcan pty's byte stream
//!
//! [can.encoder]                 # CiA 406 encoder (ratebench-canopen's EncoderConfig keys, plus
//! node = 5                      # heartbeat_ms and faults)
//! units_per_revolution = 131072 # position units per turn (0x6001)
//! transmission = 1              # TPDO1 after every n-th SYNC (1..=240), or 254/255 for the timer
//! cyclic_timer_ms = 0           # ms, the timer period (0x6200) for transmission 254/255
//! heartbeat_ms = 100            # ms, producer heartbeat time (0x1017), 0 = none
//! identity = { serial = 7 }     # 0x1018 / 0x1008-0x100A, every node (see IdentityConfig)
//!
//! [can.accelerometer]           # accelerometer node (ratebench-canopen's AccelConfig keys, plus
//! node = 6                      # transmission, cyclic_timer_ms, heartbeat_ms and faults)
//! tangential = { byte_offset = 0, type = "f32", scale = 1.0 }
//! centripetal = { byte_offset = 4, type = "f32", scale = 1.0 }
//!
//! [can.drive]                   # CiA 402 drive (see DriveNodeConfig for every key)
//! node = 1
//!
//! [[events]]                    # faults at given times of the run
//! at_s = 10.0                   # s after start (at most 1e9)
//! device = "imu"                # imu, slcan, encoder, accelerometer or drive
//! fault = "stall"               # stall, vanish (duration_s), drop, corrupt (count),
//! duration_s = 1.0              # garbage (bytes), fault (code), clear-fault
//! ```

use std::path::{Path, PathBuf};

use ratebench_canopen::NodeId;
use ratebench_canopen::accel::{AccelConfig, FieldLayout};
use ratebench_canopen::cia402::{self, QuickStopOption};
use ratebench_canopen::cia406::EncoderConfig;
use ratebench_canopen::pdo::TransmissionType;
use ratebench_core::config::Checker;
use ratebench_core::{BenchConfig, ConfigError};
use ratebench_sim::SimConfig;
use serde::Deserialize;

use crate::faults::FaultSettings;

mod validate;

/// The longest time the virtual bench's clocks are asked to reach, s (about 31 years): an
/// event's `at_s` and `duration_s` and the bench's true sample period. Beyond it a time would
/// overflow a [`std::time::Duration`] or an `Instant` and panic a device's task.
pub const MAX_RUN_S: f64 = 1e9;

/// KVH message format.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum KvhFormat {
    /// Format A, 36 bytes.
    #[default]
    A,
    /// Format B, 40 bytes, with a µs time stamp.
    B,
}

/// What the gyro fields carry.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum GyroOutput {
    /// Angular rate, angle unit per second.
    #[default]
    Rate,
    /// Angle turned during one frame period.
    DeltaAngle,
}

/// The angle unit of the gyro fields.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum AngleUnit {
    /// Radians.
    #[default]
    Rad,
    /// Degrees.
    Deg,
}

impl AngleUnit {
    /// Units per radian.
    pub fn per_rad(self) -> f64 {
        match self {
            AngleUnit::Rad => 1.0,
            AngleUnit::Deg => 180.0 / std::f64::consts::PI,
        }
    }
}

/// The `[imu]` table: a KVH 1775 on a pty.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ImuConfig {
    /// Message format.
    pub format: KvhFormat,
    /// Frames per second, 1..=5000.
    pub rate_hz: f64,
    /// Rate or delta angle.
    pub gyro_output: GyroOutput,
    /// rad or deg.
    pub gyro_angle_unit: AngleUnit,
    /// Accel X/Y = the bench's tangential/centripetal accelerometers.
    pub accel_at_radius: bool,
    /// Reported temperature, whole °C.
    pub temperature: i16,
    /// Random faults.
    pub faults: FaultSettings,
}

impl Default for ImuConfig {
    fn default() -> Self {
        ImuConfig {
            format: KvhFormat::A,
            rate_hz: 1000.0,
            gyro_output: GyroOutput::Rate,
            gyro_angle_unit: AngleUnit::Rad,
            accel_at_radius: false,
            temperature: 25,
            faults: FaultSettings::default(),
        }
    }
}

/// How the CANopen nodes reach their bus.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum CanBusConfig {
    /// An slcan adapter on a pty (its adapter side run by the bench), bridged to an internal
    /// memory bus that the nodes are on.
    SlcanPty,
    /// A SocketCAN interface (`vcan0`, `can0`).
    Socketcan {
        /// Interface name.
        interface: String,
    },
    /// An in-memory bus (the caller passes it to [`crate::VirtualBench::start`]).
    Memory,
}

/// The CiA 406 encoder node.
#[derive(Debug, Clone, PartialEq)]
pub struct EncoderNodeConfig {
    /// The profile (node, position type, units per revolution, TPDO1 rule).
    pub encoder: EncoderConfig,
    /// Producer heartbeat time, ms (0: none).
    pub heartbeat_ms: u16,
    /// Identity objects.
    pub identity: IdentityConfig,
    /// Random faults.
    pub faults: FaultSettings,
}

/// The accelerometer node.
#[derive(Debug, Clone, PartialEq)]
pub struct AccelNodeConfig {
    /// Node, TPDO and the two fields' layout.
    pub layout: AccelConfig,
    /// The tangential and centripetal fields as in the table (a reading beyond what a field's
    /// raw type carries is sent at its limit, as an ADC saturates).
    pub fields: [FieldLayout; 2],
    /// When its TPDO is sent: after every n-th SYNC, or on the cyclic timer (254/255).
    pub transmission: TransmissionType,
    /// Timer period for event-driven transmission, ms.
    pub cyclic_timer_ms: u16,
    /// Producer heartbeat time, ms (0: none).
    pub heartbeat_ms: u16,
    /// Identity objects.
    pub identity: IdentityConfig,
    /// Random faults.
    pub faults: FaultSettings,
}

/// The drive's mode of operation at power-on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DriveMode {
    /// Cyclic synchronous torque (10).
    #[default]
    Cst,
    /// Cyclic synchronous velocity (9).
    Csv,
}

impl DriveMode {
    /// The CiA 402 mode code.
    pub fn code(self) -> i8 {
        match self {
            DriveMode::Cst => cia402::Mode::CyclicSyncTorque.code(),
            DriveMode::Csv => cia402::Mode::CyclicSyncVelocity.code(),
        }
    }
}

/// A node's identity (0x1018, 0x1008, 0x1009, 0x100A), the `identity` table of a node; every
/// key is optional, the defaults are distinct per node:
///
/// ```toml
/// identity = { vendor_id = 0x00524243, product_code = 0x0402, revision = 0x00010000,
///              serial = 0x52420001, device_name = "ratebench virtual drive",
///              hardware_version = "virtual", software_version = "0.1.0" }
/// ```
///
/// The default vendor-ID 0x00524243 ("RBC") is not one CiA assigned: a virtual node is nobody's
/// product. Product codes default to the profile (0x0406, 0x0404, 0x0402), the serial number to
/// 0x52420000 + node-ID.
#[derive(Debug, Clone, PartialEq, Eq, Default, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IdentityConfig {
    /// Vendor-ID, 0x1018:01 (not 0).
    pub vendor_id: Option<u32>,
    /// Product code, 0x1018:02.
    pub product_code: Option<u32>,
    /// Revision number, 0x1018:03 (major in the high 16 bits).
    pub revision: Option<u32>,
    /// Serial number, 0x1018:04.
    pub serial: Option<u32>,
    /// Manufacturer device name, 0x1008.
    pub device_name: Option<String>,
    /// Manufacturer hardware version, 0x1009.
    pub hardware_version: Option<String>,
    /// Manufacturer software version, 0x100A.
    pub software_version: Option<String>,
}

/// The default vendor-ID of the virtual nodes (see [`IdentityConfig`]).
pub const DEFAULT_VENDOR_ID: u32 = 0x0052_4243;

/// A node's identity with every default filled in.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Identity {
    /// 0x1018:01.
    pub vendor_id: u32,
    /// 0x1018:02.
    pub product_code: u32,
    /// 0x1018:03.
    pub revision: u32,
    /// 0x1018:04.
    pub serial: u32,
    /// 0x1008.
    pub device_name: String,
    /// 0x1009.
    pub hardware_version: String,
    /// 0x100A.
    pub software_version: String,
}

impl IdentityConfig {
    /// The identity of a node of `profile` (0x0406, 0x0404, 0x0402) and `node`, named `name`.
    pub fn resolve(&self, profile: u32, node: NodeId, name: &str) -> Identity {
        Identity {
            vendor_id: self.vendor_id.unwrap_or(DEFAULT_VENDOR_ID),
            product_code: self.product_code.unwrap_or(profile),
            revision: self.revision.unwrap_or(0x0001_0000),
            serial: self.serial.unwrap_or(0x5242_0000 + u32::from(node.get())),
            device_name: self
                .device_name
                .clone()
                .unwrap_or_else(|| format!("ratebench virtual {name}")),
            hardware_version: self
                .hardware_version
                .clone()
                .unwrap_or_else(|| "virtual".to_string()),
            software_version: self
                .software_version
                .clone()
                .unwrap_or_else(|| env!("CARGO_PKG_VERSION").to_string()),
        }
    }

    fn validate(&self, file: &str, key: &str) -> Result<(), ConfigError> {
        let c = Checker::new(file, key);
        c.check(
            self.vendor_id != Some(0),
            "vendor_id",
            0,
            "a vendor-ID other than 0 (0 is no vendor)",
        )?;
        for (k, v) in [
            ("device_name", &self.device_name),
            ("hardware_version", &self.hardware_version),
            ("software_version", &self.software_version),
        ] {
            if let Some(v) = v {
                c.check(
                    !v.is_empty() && v.len() <= 64 && v.is_ascii(),
                    k,
                    v,
                    "1..=64 ASCII characters (a VISIBLE_STRING)",
                )?;
            }
        }
        Ok(())
    }
}

/// The `[can.drive]` table: a CiA 402 drive. Keys, units and defaults:
///
/// ```toml
/// node = 1                          # node-ID, 1..=127
/// mode = "cst"                      # mode at power-on: "cst" (10) or "csv" (9); 0x6060 and the
///                                   # mode byte of RPDO1 change it
/// rated_torque_nm = 2.0             # rated torque 0x6076, N·m (targets are ‰ of it), > 0
/// velocity_units_per_rad_s = 1000.0 # units of 0x60FF / 0x606C per rad/s, > 0
/// position_units_per_revolution = 131072  # units of 0x6064 per turn, >= 1
/// quick_stop_option = "stop_then_disable" # or "stop_and_stay" (0x605A codes 2 / 6)
/// quick_stop_torque_nm = 1.0        # braking torque of the quick stop ramp, N·m, >= 0 (0: the
///                                   # torque is cut at once and the table coasts)
/// quick_stop_rate_rad_s = 0.005     # |ω| below which the quick stop is done, rad/s, > 0
/// csv_kp_nm_s_per_rad = 5.0         # CSV velocity loop: N·m per rad/s of error, >= 0
/// csv_ki_nm_per_rad = 20.0          # CSV velocity loop: N·m per rad of integrated error, >= 0
///                                   # (with J = 0.5 kg·m²: 10 rad/s, damping 0.8)
/// transmission = 1                  # TPDO1 and TPDO2 after every n-th SYNC, 1..=240
/// rpdo_transmission = 255           # RPDO1/2 transmission type (0x1400/1:02): 254/255 applied
///                                   # on receipt, 0..=240 at the next SYNC (see below)
/// rpdo_timeout_ms = 0               # RPDO deadline (0x1400/1:05), ms: no RPDO for that long
///                                   # while operational takes the 0x6007 action (0: off)
/// abort_connection_option = 1       # 0x6007 on a lost master (heartbeat or RPDO deadline):
///                                   # 0 none, 1 fault, 2 disable voltage, 3 quick stop
/// consumer_heartbeat = []           # 0x1016 entries: node-ID << 16 | time ms (e.g. 0x007F012C:
///                                   # node 127 within 300 ms); at most 4
/// heartbeat_ms = 100                # producer heartbeat time, ms (0: none)
/// identity = { serial = 7 }         # 0x1018 / 0x1008-0x100A (see IdentityConfig)
/// rpdo1 = [0x60400010, 0x60710010, 0x60600008]   # RPDO1 mapping
/// rpdo2 = [0x60400010, 0x60FF0020]               # RPDO2 mapping
/// tpdo1 = [0x60410010, 0x60770010, 0x60610008]   # TPDO1 mapping
/// tpdo2 = [0x60640020, 0x606C0020]               # TPDO2 mapping
/// faults = { drop_probability = 0.0 }            # random faults
/// ```
///
/// The RPDOs default to type 255 (applied when received), as many servo drives ship: the
/// service sends SYNC, then the RPDOs, so with a synchronous type its command takes effect one
/// SYNC later, and an RPDO that a loaded machine delays past the next SYNC takes effect two
/// later. Measured: `cargo test -p ratebench-system-tests --test system_faults gyro_link`
/// failed 3 runs of 6 with type 1 (twice the mean error after the gyro's return, 1.2e-3 and
/// 1.9e-3 rad/s against 1e-3; once earlier, not traced) and passed 5 of 5 with 255. A master that wants synchronous RPDOs
/// writes 0x1400:02 (or sets `rpdo_transmission`).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DriveNodeConfig {
    /// Node-ID.
    pub node: NodeId,
    /// Mode at power-on.
    pub mode: DriveMode,
    /// Rated torque, N·m.
    pub rated_torque_nm: f64,
    /// Velocity units per rad/s.
    pub velocity_units_per_rad_s: f64,
    /// Position units per turn.
    pub position_units_per_revolution: u32,
    /// What follows a quick stop.
    pub quick_stop_option: QuickStopOption,
    /// Braking torque during quick stop, N·m.
    pub quick_stop_torque_nm: f64,
    /// Rate below which a quick stop is done, rad/s.
    pub quick_stop_rate_rad_s: f64,
    /// CSV loop proportional gain, N·m per rad/s.
    pub csv_kp_nm_s_per_rad: f64,
    /// CSV loop integral gain, N·m per rad.
    pub csv_ki_nm_per_rad: f64,
    /// TPDOs after every n-th SYNC.
    pub transmission: u8,
    /// RPDO1/2 transmission type.
    pub rpdo_transmission: u8,
    /// RPDO deadline, ms (0: off).
    pub rpdo_timeout_ms: u16,
    /// 0x6007: 0 no action, 1 fault, 2 disable voltage, 3 quick stop.
    pub abort_connection_option: i16,
    /// 0x1016 entries at power-on (node-ID << 16 | ms).
    pub consumer_heartbeat: Vec<u32>,
    /// Identity objects.
    pub identity: IdentityConfig,
    /// Producer heartbeat time, ms.
    pub heartbeat_ms: u16,
    /// RPDO1 mapping.
    pub rpdo1: Vec<u32>,
    /// RPDO2 mapping.
    pub rpdo2: Vec<u32>,
    /// TPDO1 mapping.
    pub tpdo1: Vec<u32>,
    /// TPDO2 mapping.
    pub tpdo2: Vec<u32>,
    /// Random faults.
    pub faults: FaultSettings,
}

impl Default for DriveNodeConfig {
    fn default() -> Self {
        DriveNodeConfig {
            // 1 is a valid node-ID.
            node: NodeId::new(1).unwrap_or_else(|_| unreachable!()),
            mode: DriveMode::Cst,
            rated_torque_nm: 2.0,
            velocity_units_per_rad_s: 1000.0,
            position_units_per_revolution: 1 << 17,
            quick_stop_option: QuickStopOption::StopThenDisable,
            quick_stop_torque_nm: 1.0,
            quick_stop_rate_rad_s: 0.005,
            csv_kp_nm_s_per_rad: 5.0,
            csv_ki_nm_per_rad: 20.0,
            transmission: 1,
            rpdo_transmission: 255,
            rpdo_timeout_ms: 0,
            abort_connection_option: 1,
            consumer_heartbeat: Vec::new(),
            identity: IdentityConfig::default(),
            heartbeat_ms: 100,
            rpdo1: cia402::DEFAULT_RPDO1.to_vec(),
            rpdo2: cia402::DEFAULT_RPDO2.to_vec(),
            tpdo1: cia402::DEFAULT_TPDO1.to_vec(),
            tpdo2: cia402::DEFAULT_TPDO2.to_vec(),
            faults: FaultSettings::default(),
        }
    }
}

/// The `[can]` table.
#[derive(Debug, Clone, PartialEq)]
pub struct CanConfig {
    /// The bus.
    pub bus: CanBusConfig,
    /// Faults of the slcan pty's byte stream (bus = slcan-pty).
    pub slcan_faults: FaultSettings,
    /// The encoder node.
    pub encoder: Option<EncoderNodeConfig>,
    /// The accelerometer node.
    pub accelerometer: Option<AccelNodeConfig>,
    /// The drive node.
    pub drive: Option<DriveNodeConfig>,
}

/// A fault of a scheduled event.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum EventFault {
    /// Stop sending for `duration_s`.
    Stall,
    /// Vanish for `duration_s` and come back.
    Vanish,
    /// Drop the next `count` frames.
    Drop,
    /// Damage the next `count` frames.
    Corrupt,
    /// A burst of `bytes` garbage bytes.
    Garbage,
    /// A device fault with EMCY `code`.
    Fault,
    /// End the device fault.
    ClearFault,
}

/// A fault at a given time of the run (`[[events]]`).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FaultEvent {
    /// Seconds after start, `0..=`[`MAX_RUN_S`].
    pub at_s: f64,
    /// The device: imu, slcan, encoder, accelerometer or drive.
    pub device: String,
    /// The fault.
    pub fault: EventFault,
    /// Duration, s (stall, vanish), `> 0` and at most [`MAX_RUN_S`].
    #[serde(default)]
    pub duration_s: Option<f64>,
    /// Frames (drop, corrupt).
    #[serde(default)]
    pub count: Option<u64>,
    /// Garbage bytes (garbage).
    #[serde(default)]
    pub bytes: Option<u16>,
    /// EMCY error code (fault).
    #[serde(default)]
    pub code: Option<u16>,
}

/// The whole virtual bench: the bench it simulates and its devices.
#[derive(Debug, Clone, PartialEq)]
pub struct VirtualBenchConfig {
    /// The file it came from (for error messages).
    pub file: String,
    /// The bench config (the sensors' truth).
    pub bench: BenchConfig,
    /// Its `[simulation]` section.
    pub sim: SimConfig,
    /// Seed of the simulation and the random faults.
    pub seed: u64,
    /// Folder of the stable pty links; `None`: a temporary folder.
    pub link_dir: Option<PathBuf>,
    /// The IMU, if any.
    pub imu: Option<ImuConfig>,
    /// The CANopen nodes, if any.
    pub can: Option<CanConfig>,
    /// Scheduled faults.
    pub events: Vec<FaultEvent>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawProfile {
    bench: PathBuf,
    #[serde(default)]
    seed: u64,
    #[serde(default)]
    link_dir: Option<PathBuf>,
    #[serde(default)]
    imu: Option<ImuConfig>,
    #[serde(default)]
    can: Option<RawCan>,
    #[serde(default)]
    events: Vec<FaultEvent>,
}

#[derive(Deserialize, Clone, Copy, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
enum RawBus {
    SlcanPty,
    Socketcan,
    Memory,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawCan {
    #[serde(default = "default_bus")]
    bus: RawBus,
    #[serde(default)]
    interface: Option<String>,
    #[serde(default)]
    slcan_faults: FaultSettings,
    #[serde(default)]
    encoder: Option<toml::Table>,
    #[serde(default)]
    accelerometer: Option<toml::Table>,
    #[serde(default)]
    drive: Option<DriveNodeConfig>,
}

fn default_bus() -> RawBus {
    RawBus::SlcanPty
}

/// The devices' own keys in a node table; the rest is the protocol crate's configuration.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct NodeExtras {
    #[serde(default = "default_heartbeat")]
    heartbeat_ms: u16,
    #[serde(default)]
    faults: FaultSettings,
    #[serde(default = "default_accel_tx")]
    transmission: TransmissionType,
    #[serde(default)]
    cyclic_timer_ms: u16,
    #[serde(default)]
    identity: IdentityConfig,
}

fn default_heartbeat() -> u16 {
    100
}

fn default_accel_tx() -> TransmissionType {
    TransmissionType::SyncCyclic(1)
}

fn parse_err(file: &str, section: &str, e: impl std::fmt::Display) -> ConfigError {
    ConfigError::Parse {
        file: file.to_string(),
        message: format!("in [{section}]: {}", e.to_string().trim_end()),
    }
}

/// Splits `keys` off a node table into the devices' extras, and parses the rest as `T`.
fn split_node<T: serde::de::DeserializeOwned>(
    file: &str,
    section: &str,
    mut table: toml::Table,
    keys: &[&str],
) -> Result<(T, NodeExtras), ConfigError> {
    let mut extras = toml::Table::new();
    for k in keys {
        if let Some(v) = table.remove(*k) {
            extras.insert((*k).to_string(), v);
        }
    }
    let node = T::deserialize(toml::Value::Table(table)).map_err(|e| {
        let e = e.to_string();
        parse_err(
            file,
            section,
            format!(
                "{} (the device's own keys are also allowed: {})",
                e.trim_end(),
                keys.join(", ")
            ),
        )
    })?;
    let extras = NodeExtras::deserialize(toml::Value::Table(extras))
        .map_err(|e| parse_err(file, section, e))?;
    Ok((node, extras))
}

impl VirtualBenchConfig {
    /// Reads and checks the profile at `path`; the bench config it names is read relative to
    /// the profile's folder.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = ratebench_core::config::read_file(path)?;
        let base = path.parent().unwrap_or(Path::new("."));
        Self::from_toml(&text, &path.display().to_string(), base)
    }

    /// Parses and checks profile text; `file` names it in errors, `base` resolves `bench`.
    pub fn from_toml(text: &str, file: &str, base: &Path) -> Result<Self, ConfigError> {
        let raw: RawProfile = ratebench_core::config::parse_toml(text, file)?;
        let bench = BenchConfig::load(&base.join(&raw.bench))?;
        let sim: SimConfig = ratebench_core::config::parse_section(
            &bench.file,
            "simulation",
            bench.simulation.as_ref(),
        )?;
        let can = match raw.can {
            None => None,
            Some(c) => Some(Self::parse_can(file, c)?),
        };
        let config = VirtualBenchConfig {
            file: file.to_string(),
            bench,
            sim,
            seed: raw.seed,
            link_dir: raw.link_dir.map(|d| base.join(d)),
            imu: raw.imu,
            can,
            events: raw.events,
        };
        config.validate()?;
        Ok(config)
    }

    fn parse_can(file: &str, c: RawCan) -> Result<CanConfig, ConfigError> {
        let bus = match (c.bus, c.interface) {
            (RawBus::Socketcan, Some(interface)) if !interface.is_empty() => {
                CanBusConfig::Socketcan { interface }
            }
            (RawBus::Socketcan, other) => {
                return Err(ConfigError::Invalid {
                    file: file.to_string(),
                    key: "can.interface".into(),
                    value: format!("{other:?}"),
                    allowed: "a SocketCAN interface name (e.g. \"vcan0\") with bus = \"socketcan\""
                        .into(),
                });
            }
            (_, Some(interface)) => {
                return Err(ConfigError::Invalid {
                    file: file.to_string(),
                    key: "can.interface".into(),
                    value: interface,
                    allowed: "no interface unless bus = \"socketcan\"".into(),
                });
            }
            (RawBus::SlcanPty, None) => CanBusConfig::SlcanPty,
            (RawBus::Memory, None) => CanBusConfig::Memory,
        };
        let encoder = match c.encoder {
            None => None,
            Some(t) => {
                let (encoder, x) = split_node::<EncoderConfig>(
                    file,
                    "can.encoder",
                    t,
                    &["heartbeat_ms", "faults", "identity"],
                )?;
                Some(EncoderNodeConfig {
                    encoder,
                    heartbeat_ms: x.heartbeat_ms,
                    identity: x.identity,
                    faults: x.faults,
                })
            }
        };
        let accelerometer = match c.accelerometer {
            None => None,
            Some(t) => {
                let field = |name: &str| -> Result<FieldLayout, ConfigError> {
                    let v = t.get(name).cloned().ok_or_else(|| ConfigError::Missing {
                        file: file.to_string(),
                        key: format!("can.accelerometer.{name}"),
                        why: "the field's layout (byte_offset, type, scale)".into(),
                    })?;
                    FieldLayout::deserialize(v)
                        .map_err(|e| parse_err(file, &format!("can.accelerometer.{name}"), e))
                };
                let fields = [field("tangential")?, field("centripetal")?];
                let (layout, x) = split_node::<AccelConfig>(
                    file,
                    "can.accelerometer",
                    t,
                    &[
                        "heartbeat_ms",
                        "faults",
                        "transmission",
                        "cyclic_timer_ms",
                        "identity",
                    ],
                )?;
                Some(AccelNodeConfig {
                    layout,
                    fields,
                    transmission: x.transmission,
                    cyclic_timer_ms: x.cyclic_timer_ms,
                    heartbeat_ms: x.heartbeat_ms,
                    identity: x.identity,
                    faults: x.faults,
                })
            }
        };
        Ok(CanConfig {
            bus,
            slcan_faults: c.slcan_faults,
            encoder,
            accelerometer,
            drive: c.drive,
        })
    }
}
