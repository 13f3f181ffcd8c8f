//! The `[service]` section of the bench configuration.
//!
//! Every key, its unit and its default (the README repeats this table):
//!
//! ```toml
//! [service]
//! listen = "127.0.0.1:9187"     # address of /metrics and the HTTP API (host:port)
//! token = "s3cret"              # bearer token; required when `listen` is not a loopback address
//! allowed_origins = []          # Origins allowed to change state (default: none)
//! allowed_hosts = []            # Host names answered besides the listen address and localhost
//! max_profile_segments = 65536  # segments a POST /profile may carry, >= 1
//! max_profile_bytes = 2097152   # bytes a POST /profile body may have, >= 1024
//! http_read_timeout_ms = 10000  # a request's header, and its body, must arrive within this, ms, 1..=600000
//! heartbeat_timeout_s = 0.5     # s, > 0: drive heartbeat silent this long => quick stop
//! profile = "profile.toml"      # rate profile run at start (relative to the config); default: hold
//! record_queue = 65536          # entries the recorder may hold before it drops (and counts)
//!
//! [service.scpi]               # SCPI over TCP, off when absent: keys in [`ScpiConfig`]
//!
//! [service.estimator]
//! method = "ml"                 # ml, ml-paper, mean, switching, ivw or kalman
//! rate_hz = 100.0               # estimates per second, Hz, 1..=1000
//! window_lag_s = 0.05           # windows end this long before they are cut, s, 0..=1 (see docs/config.md)
//!
//! [service.channel_timeout_s]   # s, > 0, per channel: no sample this long => stale (default 0.05)
//! gyro = 0.05
//! tangential = 0.05
//! centripetal = 0.05
//! encoder = 0.05
//!
//! [service.control]
//! rate_hz = 1000.0              # control loop rate, Hz, 1000..=10000
//! timing = "thread"             # "thread" (dedicated thread, any rate) or "tokio" (<= 1000 Hz)
//! realtime_priority = 0         # 0: ordinary scheduling; 1..=99: SCHED_FIFO (thread timing)
//! kp_nm_per_rad_s = 0.5         # proportional gain, N·m per rad/s, >= 0
//! ki_nm_per_rad = 5.0           # integral gain, N·m per rad (of accumulated rate error), >= 0
//! fresh_kp_nm_per_rad_s = 0.0   # proportional gain on the fresh (per-sample) rate, >= 0; 0: kp and ki on either rate
//! fresh_ki_nm_per_rad = 0.0     # integral gain on the fresh rate, N·m per rad, >= 0
//! inertia_kg_m2 = 0.05          # acceleration feedforward τ = J·a_ref, kg·m², >= 0
//! viscous_ff_nm_s = 0.0         # viscous friction feedforward τ = b·ω_ref, N·m·s, >= 0
//! coulomb_ff_nm = 0.0           # Coulomb friction feedforward τ = c·sign(ω_ref), N·m, >= 0
//! breakaway_ff_nm = 0.0         # friction feedforward at rest (|ω̂| < breakaway_below_rad_s), N·m, >= 0
//! breakaway_below_rad_s = 0.0   # |fused rate| below which the table counts as at rest, rad/s, >= 0
//! max_rate_rad_s = 10.0         # limit on the commanded rate, rad/s, > 0
//! max_accel_rad_s2 = 5.0        # limit on the commanded acceleration, rad/s², > 0
//! max_angle_rad = 6283.19       # limit on a move-to's |angle|, rad (1000 turns), > 0
//! approach_s = 0.0              # the reference's last approach to a new rate: exponential, time constant s, >= 0
//! max_torque_nm = 2.0           # limit on the commanded torque, N·m, > 0
//! trip_rate_rad_s = 12.0        # fused |rate| above this => quick stop, rad/s, > max_rate_rad_s
//! max_uncertainty_rad_s = 0.01  # a window above this is passed over; none within it for estimate_timeout_s => quick stop, rad/s, > 0
//! estimate_timeout_s = 0.05     # newest fused estimate older than this => quick stop, s, > 0
//! stopped_rate_rad_s = 0.002    # |rate| below this counts as stopped at shutdown, rad/s, > 0
//! stop_timeout_s = 10.0         # longest controlled stop before the drive is disabled anyway, s
//! csv_ki_per_s = 1.0            # CSV mode: integral correction of the velocity target, 1/s, >= 0
//! angle_gain_per_s = 2.0        # move-to: rate correction per rad of angle error, 1/s, >= 0
//!
//! [service.drive]
//! node = 1                      # CANopen node-ID of the CiA 402 drive, 1..=127
//! mode = "cst"                  # "cst" (cyclic synchronous torque) or "csv" (velocity)
//! rated_torque_nm = 2.0         # rated torque 0x6076, N·m (target torque is in ‰ of it), > 0
//! velocity_units_per_rad_s = 1000.0 # drive velocity units (0x60FF/0x606C) per rad/s, > 0
//! rpdo1 = [0x60400010, 0x60710010, 0x60600008]   # RPDO1 mapping (CiA 301 entries)
//! rpdo2 = [0x60400010, 0x60FF0020]               # RPDO2 mapping (sent in CSV mode)
//! tpdo1 = [0x60410010, 0x60770010, 0x60610008]   # TPDO1 mapping
//! tpdo2 = [0x60640020, 0x606C0020]               # TPDO2 mapping
//!
//! [[service.serial]]            # one table per KVH IMU on a serial port
//! name = "kvh"                  # link label in metrics and logs
//! path = "/dev/ttyUSB0"         # serial device or pty
//! baud = 921600                 # baud rate, bit/s
//! format = "any"                # "a" (36 B), "b" (40 B, device time stamp) or "any"
//! gyro_output = "rate"          # "rate" or "delta-angle" (per sample period), as the IMU is set
//! gyro_angle_unit = "rad"       # "rad" or "deg": the angle unit of the gyro fields
//! sample_rate_hz = 1000.0       # the IMU's data rate, Hz (for delta-angle), > 0
//! channels = { gyro = "gyro_z", tangential = "accel_x", centripetal = "accel_y" }
//! verify = true                 # check BIT, data rate and format at each open (configuration mode)
//! latency_s = 0.0               # sampling instant to stamp (transport, filter delay), subtracted, s, 0..=0.1
//!
//! [service.can]                 # the CAN bus of the encoder, accelerometer and drive nodes
//! name = "can0"                 # link label in metrics and logs
//! link = { transport = "socketcan", interface = "can0" }
//! # or: link = { transport = "slcan", path = "/dev/ttyACM0", bitrate = 500000, baud = 115200 }
//! sync_rate_hz = 1000.0         # SYNC (and RPDO) rate, Hz, 1..=control rate
//! stamp = "sync"                # CAN samples stamped by their SYNC ("sync") or on receipt
//! sync_counter = 0              # SYNC counter overflow value (0x1019): 0 = none, 2..=240
//! # tpdo_sync = [ { cob_id = 0x185, every = 2, start = 1 } ]  # TPDOs the counter tells; every = 1: on every SYNC
//! latency_s = 0.0               # sampling instant to stamp, subtracted from the samples' stamps, s, 0..=0.1
//! encoder = { node = 5, units_per_revolution = 131072 }          # CiA 406 encoder (optional)
//! accelerometer = { node = 32, tangential = { byte_offset = 0, type = "f32", scale = 1.0 },
//!                   centripetal = { byte_offset = 4, type = "f32", scale = 1.0 } } # (optional)
//! ```
//!
//! Values are checked at start; a bad one is refused with its key, the value and what is
//! allowed ([`ConfigError::Invalid`]).

use std::net::SocketAddr;
use std::path::{Path, PathBuf};

mod api;
mod boot;
mod can;

pub use api::ScpiConfig;
pub use can::EncoderTimeU;

use ratebench_canopen::NodeId;
use ratebench_canopen::accel::AccelConfig;
use ratebench_canopen::boot::{BootOptions, NodeSetup};
use ratebench_canopen::cia406::EncoderConfig;
use ratebench_canopen::master::MasterHeartbeatSetup;
use ratebench_canopen::pdo::PdoMapping;
use ratebench_core::config::{Checker, ConfigError, parse_section};
use ratebench_core::{BenchConfig, Channel};
use ratebench_estimator::Method;
use serde::Deserialize;

/// The default listen address of `/metrics` and the HTTP API.
pub const DEFAULT_LISTEN: &str = "127.0.0.1:9187";

/// The `[service]` section.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ServiceConfig {
    /// Listen address (`host:port`) of `/metrics` and the HTTP API.
    pub listen: String,
    /// Bearer token of the HTTP API; required off loopback.
    pub token: Option<String>,
    /// Origins (`scheme://host[:port]`) whose pages may change state through the API; a
    /// state-changing request with another `Origin` header gets 403. Empty by default.
    pub allowed_origins: Vec<String>,
    /// Host names (with or without a port) the API answers besides the listen address and
    /// `localhost`; another `Host` header gets 403 (DNS rebinding).
    pub allowed_hosts: Vec<String>,
    /// The most segments a profile posted to the API may have.
    pub max_profile_segments: usize,
    /// The largest body of `POST /profile`, bytes.
    pub max_profile_bytes: usize,
    /// How long a request's header may take to arrive, and then its body, ms: a slower or
    /// half-open connection is closed (and counted, `reason="timeout"`).
    pub http_read_timeout_ms: u64,
    /// Drive heartbeat timeout, s.
    pub heartbeat_timeout_s: f64,
    /// Profile file run at start, relative to the config's folder (default: hold).
    pub profile: Option<PathBuf>,
    /// Entries the recorder queue holds before it drops (and counts) new ones.
    pub record_queue: usize,
    /// The estimator.
    pub estimator: EstimationConfig,
    /// Per-channel timeouts.
    pub channel_timeout_s: ChannelTimeouts,
    /// The control loop.
    pub control: ControlConfig,
    /// The drive.
    pub drive: DriveConfig,
    /// KVH IMUs on serial ports.
    pub serial: Vec<SerialConfig>,
    /// The CAN bus, if any.
    pub can: Option<CanConfig>,
    /// The SCPI server (`[service.scpi]`), off when absent.
    pub scpi: Option<ScpiConfig>,
}

impl Default for ServiceConfig {
    fn default() -> Self {
        ServiceConfig {
            listen: DEFAULT_LISTEN.to_string(),
            token: None,
            allowed_origins: Vec::new(),
            allowed_hosts: Vec::new(),
            max_profile_segments: 65_536,
            max_profile_bytes: 2 << 20,
            http_read_timeout_ms: 10_000,
            heartbeat_timeout_s: 0.5,
            profile: None,
            record_queue: 65_536,
            estimator: EstimationConfig::default(),
            channel_timeout_s: ChannelTimeouts::default(),
            control: ControlConfig::default(),
            drive: DriveConfig::default(),
            serial: Vec::new(),
            can: None,
            scpi: None,
        }
    }
}

/// `[service.estimator]`: which method the service runs, and how often (the method's own
/// settings are the bench's `[estimator]` section, `ratebench_estimator::EstimatorSettings`).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EstimationConfig {
    /// The method.
    pub method: Method,
    /// Estimates per second, Hz.
    pub rate_hz: f64,
    /// How long before the time it is cut at a window ends, s: a sample stamped at its
    /// source's time (KVH format B, a CAN SYNC) reaches the service after that time, and one
    /// that arrives after its window was cut is dropped (see `docs/config.md`, "Time stamps").
    pub window_lag_s: f64,
}

impl Default for EstimationConfig {
    fn default() -> Self {
        EstimationConfig {
            method: Method::Ml,
            rate_hz: 100.0,
            window_lag_s: DEFAULT_WINDOW_LAG_S,
        }
    }
}

/// The default `[service.estimator] window_lag_s`, s: 0.05 s, above the 99.9th percentile of
/// how late source-stamped samples reached the service on the virtual bench on a loaded 2-core
/// host. It delays the certified window estimate only: the controller acts on the gyro's fresh
/// rate, or without one on a control window cut at now (see `docs/config.md`, "Time stamps").
pub const DEFAULT_WINDOW_LAG_S: f64 = 0.05;

/// The largest `latency_s` of a link, s.
pub const MAX_LATENCY_S: f64 = 0.1;

/// `[service.channel_timeout_s]`: per channel, s.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ChannelTimeouts {
    /// Gyro, s.
    pub gyro: f64,
    /// Tangential accelerometer, s.
    pub tangential: f64,
    /// Centripetal accelerometer, s.
    pub centripetal: f64,
    /// Encoder, s.
    pub encoder: f64,
}

impl Default for ChannelTimeouts {
    fn default() -> Self {
        ChannelTimeouts {
            gyro: 0.05,
            tangential: 0.05,
            centripetal: 0.05,
            encoder: 0.05,
        }
    }
}

impl ChannelTimeouts {
    /// The timeout of `channel`, s.
    pub fn get(&self, channel: Channel) -> f64 {
        match channel {
            Channel::Gyro => self.gyro,
            Channel::Tangential => self.tangential,
            Channel::Centripetal => self.centripetal,
            Channel::Encoder => self.encoder,
        }
    }
}

/// How the control loop keeps its period.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Timing {
    /// A dedicated OS thread sleeping to absolute deadlines (any rate up to 10 kHz).
    Thread,
    /// A tokio task on `tokio::time::interval` with `MissedTickBehavior::Skip`; tokio's timer has
    /// a 1 ms resolution, so this allows at most 1000 Hz. Tests use it on the paused clock.
    Tokio,
}

/// `[service.control]`.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ControlConfig {
    /// Loop rate, Hz.
    pub rate_hz: f64,
    /// How the loop keeps its period.
    pub timing: Timing,
    /// The control thread's real-time priority: 0 for ordinary scheduling, 1 to 99 for
    /// `SCHED_FIFO` at that priority (needs `CAP_SYS_NICE` or an `RLIMIT_RTPRIO` that allows
    /// it; refused at start otherwise). Only with `timing = "thread"`.
    pub realtime_priority: u8,
    /// Proportional gain, N·m per rad/s.
    pub kp_nm_per_rad_s: f64,
    /// Integral gain, N·m per rad.
    pub ki_nm_per_rad: f64,
    /// Proportional gain while the controller acts on the fresh rate (a per-sample rate, about
    /// a sample period old), N·m per rad/s; 0: `kp_nm_per_rad_s` and `ki_nm_per_rad` on either
    /// feedback.
    pub fresh_kp_nm_per_rad_s: f64,
    /// Integral gain while the controller acts on the fresh rate, N·m per rad (with
    /// `fresh_kp_nm_per_rad_s > 0` only).
    pub fresh_ki_nm_per_rad: f64,
    /// Acceleration feedforward (inertia), kg·m².
    pub inertia_kg_m2: f64,
    /// Viscous friction feedforward, N·m·s.
    pub viscous_ff_nm_s: f64,
    /// Coulomb friction feedforward, N·m.
    pub coulomb_ff_nm: f64,
    /// Friction feedforward at rest (the breakaway torque), N·m, in place of `coulomb_ff_nm`
    /// (when larger) while `|ω̂| < breakaway_below_rad_s` and the reference is not 0.
    pub breakaway_ff_nm: f64,
    /// The fused |rate| below which the table counts as at rest, rad/s (0: never).
    pub breakaway_below_rad_s: f64,
    /// Rate limit, rad/s.
    pub max_rate_rad_s: f64,
    /// Acceleration limit, rad/s².
    pub max_accel_rad_s2: f64,
    /// Position limit: the largest |angle| of a move-to, rad.
    pub max_angle_rad: f64,
    /// Time constant of the reference's final approach to a new rate, s (0: a plain ramp at
    /// the acceleration limit to the end): the reference moves by at most `|left|·dt/approach_s`
    /// a step, so a ramp ends without a corner the loop cannot follow.
    pub approach_s: f64,
    /// Torque limit, N·m.
    pub max_torque_nm: f64,
    /// Trip rate, rad/s.
    pub trip_rate_rad_s: f64,
    /// Uncertainty bound, rad/s.
    pub max_uncertainty_rad_s: f64,
    /// Oldest usable fused estimate, s.
    pub estimate_timeout_s: f64,
    /// Rate below which the table counts as stopped, rad/s.
    pub stopped_rate_rad_s: f64,
    /// Longest controlled stop, s.
    pub stop_timeout_s: f64,
    /// CSV mode: gain of the integral correction added to the velocity target, 1/s.
    pub csv_ki_per_s: f64,
    /// Move-to: rate correction per rad of angle error, 1/s.
    pub angle_gain_per_s: f64,
}

impl Default for ControlConfig {
    fn default() -> Self {
        ControlConfig {
            rate_hz: 1000.0,
            timing: Timing::Thread,
            realtime_priority: 0,
            kp_nm_per_rad_s: 0.5,
            ki_nm_per_rad: 5.0,
            fresh_kp_nm_per_rad_s: 0.0,
            fresh_ki_nm_per_rad: 0.0,
            inertia_kg_m2: 0.05,
            viscous_ff_nm_s: 0.0,
            coulomb_ff_nm: 0.0,
            breakaway_ff_nm: 0.0,
            breakaway_below_rad_s: 0.0,
            max_rate_rad_s: 10.0,
            max_accel_rad_s2: 5.0,
            max_angle_rad: 2000.0 * std::f64::consts::PI,
            approach_s: 0.0,
            max_torque_nm: 2.0,
            trip_rate_rad_s: 12.0,
            max_uncertainty_rad_s: 0.01,
            estimate_timeout_s: 0.05,
            stopped_rate_rad_s: 0.002,
            stop_timeout_s: 10.0,
            csv_ki_per_s: 1.0,
            angle_gain_per_s: 2.0,
        }
    }
}

impl ControlConfig {
    /// The loop period, s.
    pub fn period_s(&self) -> f64 {
        1.0 / self.rate_hz
    }
}

/// CiA 402 mode the drive runs in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DriveMode {
    /// Cyclic synchronous torque (10): the controller closes the rate loop.
    Cst,
    /// Cyclic synchronous velocity (9): the drive closes its own velocity loop on the target.
    Csv,
}

/// `[service.drive]`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DriveConfig {
    /// Node-ID, 1..=127.
    pub node: u8,
    /// Mode of operation.
    pub mode: DriveMode,
    /// Rated torque, N·m.
    pub rated_torque_nm: f64,
    /// Drive velocity units per rad/s.
    pub velocity_units_per_rad_s: f64,
    /// RPDO1 mapping.
    pub rpdo1: Vec<u32>,
    /// RPDO2 mapping.
    pub rpdo2: Vec<u32>,
    /// TPDO1 mapping.
    pub tpdo1: Vec<u32>,
    /// TPDO2 mapping.
    pub tpdo2: Vec<u32>,
}

impl Default for DriveConfig {
    fn default() -> Self {
        use ratebench_canopen::cia402 as d;
        DriveConfig {
            node: 1,
            mode: DriveMode::Cst,
            rated_torque_nm: 2.0,
            velocity_units_per_rad_s: 1000.0,
            rpdo1: d::DEFAULT_RPDO1.to_vec(),
            rpdo2: d::DEFAULT_RPDO2.to_vec(),
            tpdo1: d::DEFAULT_TPDO1.to_vec(),
            tpdo2: d::DEFAULT_TPDO2.to_vec(),
        }
    }
}

/// What a KVH's gyro fields carry.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum GyroOutput {
    /// Angular rate (angle unit per s).
    Rate,
    /// Angle increment over one sample period.
    DeltaAngle,
}

/// Angle unit of a KVH's gyro fields.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum AngleUnit {
    /// Radians.
    Rad,
    /// Degrees.
    Deg,
}

/// Which KVH frame formats a link accepts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum KvhFormat {
    /// Format A only (36 bytes).
    A,
    /// Format B only (40 bytes, with the device's µs time stamp).
    B,
    /// Either.
    Any,
}

/// `[[service.serial]]`: a KVH IMU on a serial port.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SerialConfig {
    /// Link label.
    #[serde(default = "default_serial_name")]
    pub name: String,
    /// Device path.
    pub path: String,
    /// Baud rate, bit/s.
    #[serde(default = "default_baud")]
    pub baud: u32,
    /// Accepted formats.
    #[serde(default = "default_format")]
    pub format: KvhFormat,
    /// What the gyro fields carry.
    #[serde(default = "default_gyro_output")]
    pub gyro_output: GyroOutput,
    /// Angle unit of the gyro fields.
    #[serde(default = "default_angle_unit")]
    pub gyro_angle_unit: AngleUnit,
    /// The IMU's data rate, Hz.
    #[serde(default = "default_kvh_rate")]
    pub sample_rate_hz: f64,
    /// Field-to-channel map.
    #[serde(default)]
    pub channels: ratebench_kvh::ChannelMap,
    /// Check the IMU at each open: BIT, data rate and format (`verify = false` skips it).
    #[serde(default = "default_verify")]
    pub verify: bool,
    /// The link's constant delay from the IMU's sampling instant to its samples' stamps
    /// (the IMU's filter group delay, the transport's least delay), s: subtracted from them.
    #[serde(default)]
    pub latency_s: f64,
}

fn default_verify() -> bool {
    true
}

fn default_serial_name() -> String {
    "kvh".to_string()
}
fn default_baud() -> u32 {
    921_600
}
fn default_format() -> KvhFormat {
    KvhFormat::Any
}
fn default_gyro_output() -> GyroOutput {
    GyroOutput::Rate
}
fn default_angle_unit() -> AngleUnit {
    AngleUnit::Rad
}
fn default_kvh_rate() -> f64 {
    1000.0
}

/// `[service.can]`: the CAN bus.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CanConfig {
    /// Link label.
    #[serde(default = "default_can_name")]
    pub name: String,
    /// How to reach the bus (absent: the bus is given in code, e.g. the in-process virtual bench).
    #[serde(default)]
    pub link: Option<ratebench_link::CanLinkConfig>,
    /// SYNC (and RPDO) rate, Hz.
    #[serde(default = "default_sync_rate")]
    pub sync_rate_hz: f64,
    /// How the CAN samples are stamped: `"sync"` (the time of the SYNC the TPDO answers, see
    /// `docs/config.md`, "CAN time stamps") or `"receipt"` (the frame's receipt time).
    #[serde(default)]
    pub stamp: crate::samples::CanStamp,
    /// The SYNC counter's overflow value (CiA 301 object 0x1019): 0, SYNC without a counter;
    /// 2..=240, the SYNC carries a counter 1..=this (the nodes' 0x1019 must say the same).
    #[serde(default)]
    pub sync_counter: u8,
    /// `[[service.can.tpdo_sync]]`: TPDOs whose SYNC the counter tells (their COB-ID,
    /// transmission type `every` and SYNC start value `start`; needs `sync_counter`), or that
    /// are sent on every SYNC (`every = 1`, with or without the counter).
    #[serde(default)]
    pub tpdo_sync: Vec<crate::samples::TpdoSync>,
    /// The constant delay from the nodes' sampling instant to their samples' stamps (the
    /// SYNC's hand-over to the bus, or the receipt), s: subtracted from them.
    #[serde(default)]
    pub latency_s: f64,
    /// A TPDO whose round trip from the SYNC it answers to its receipt exceeds its COB-ID's
    /// floor (a low quantile of its latest round trips) by more than this, s, is rejected (its latch instant is not known): 0 turns the
    /// check off (`docs/config.md`, "CAN time stamps").
    #[serde(default = "can::default_round_trip_margin")]
    pub round_trip_margin_s: f64,
    /// The encoder's TPDO's own round-trip margin, s (absent: `round_trip_margin_s`): its
    /// reading is the one whose error grows with its latch's delay times the rate, so it may
    /// be held to a tighter margin than the other TPDOs, whose samples the estimator misses
    /// more than it suffers from their latch's delay (`docs/config.md`, "Round trips").
    #[serde(default)]
    pub encoder_round_trip_margin_s: Option<f64>,
    /// The encoder's samples' own time uncertainty: from their TPDO's round trip
    /// (`"round_trip"`), or none (`"off"`, the default; `docs/config.md`).
    #[serde(default)]
    pub encoder_time_u: EncoderTimeU,
    /// The CiA 406 encoder node.
    #[serde(default)]
    pub encoder: Option<EncoderConfig>,
    /// The accelerometer node.
    #[serde(default)]
    pub accelerometer: Option<AccelConfig>,
    /// The master's own heartbeat (`{ node_id, period_ms }`), which the nodes' consumer
    /// heartbeat (0x1016) watches; required when `node` is set.
    #[serde(default)]
    pub master: Option<MasterHeartbeatSetup>,
    /// `[[service.can.node]]`: the boot-up of each node by SDO before the drive may be
    /// enabled (identity check, configuration, read back, NMT start; the keys of
    /// `ratebench_canopen::boot::NodeSetup`). Empty: no boot-up, the nodes are started as
    /// they are.
    #[serde(default)]
    pub node: Vec<NodeSetup>,
    /// How long the boot-up waits for a node's boot-up message or heartbeat, s.
    #[serde(default = "default_boot_timeout")]
    pub boot_timeout_s: f64,
    /// How long the boot-up waits for each SDO reply, ms (1..=10000).
    #[serde(default = "default_sdo_timeout")]
    pub sdo_timeout_ms: u32,
}

fn default_boot_timeout() -> f64 {
    10.0
}
fn default_sdo_timeout() -> u32 {
    500
}

impl CanConfig {
    /// The boot-up timing of this configuration.
    pub fn boot_options(&self) -> BootOptions {
        BootOptions {
            boot_timeout: std::time::Duration::from_secs_f64(self.boot_timeout_s.clamp(0.0, 1e6)),
            sdo_timeout: std::time::Duration::from_millis(u64::from(self.sdo_timeout_ms)),
            ..BootOptions::default()
        }
    }
}

fn default_can_name() -> String {
    "can0".to_string()
}
fn default_sync_rate() -> f64 {
    1000.0
}

/// The service's configuration, checked, with the bench's.
#[derive(Debug, Clone)]
pub struct Settings {
    /// The whole bench configuration (channels, window, ...).
    pub bench: BenchConfig,
    /// The `[service]` section.
    pub service: ServiceConfig,
    /// The listen address, parsed.
    pub listen: SocketAddr,
    /// The drive's node-ID.
    pub drive_node: NodeId,
    /// Parsed PDO mappings of the drive: RPDO1, RPDO2, TPDO1, TPDO2.
    pub drive_pdos: [PdoMapping; 4],
    /// Rated torque, mN·m (object 0x6076).
    pub rated_torque_mnm: u32,
    /// The profile to run at start.
    pub profile: ratebench_core::profile::Profile,
}

impl Settings {
    /// Parses and checks the `[service]` section of `bench`; every bad value is refused with
    /// its key, the value and what is allowed.
    pub fn from_bench(bench: BenchConfig) -> Result<Settings, ConfigError> {
        let file = bench.file.clone();
        check_method_name(&file, bench.service.as_ref())?;
        let service: ServiceConfig = parse_section(&file, "service", bench.service.as_ref())?;
        Self::new(bench, service)
    }

    /// Checks `service` against `bench`.
    pub fn new(bench: BenchConfig, service: ServiceConfig) -> Result<Settings, ConfigError> {
        let f = bench.file.as_str();
        let listen = api::check_api(f, &service)?;
        check_estimation(f, &service)?;
        validate_control(&Checker::new(f, "service.control"), &service.control)?;
        let (drive_node, rated_torque_mnm, drive_pdos) = check_drive(f, &service)?;
        for (i, s) in service.serial.iter().enumerate() {
            check_serial(f, i, s, &bench)?;
        }
        if let Some(can) = &service.can {
            can::check_can(f, can, &service, &bench)?;
        }
        let base = Path::new(f)
            .parent()
            .map(Path::to_path_buf)
            .unwrap_or_default();
        let profile = match &service.profile {
            Some(p) => {
                let path = base.join(p);
                let profile = ratebench_core::profile::Profile::load(&path)?;
                // Refused as `POST /profile` refuses it: the loop would clamp it silently.
                crate::controller::check_limits(&service.control, &profile).map_err(|why| {
                    ConfigError::Invalid {
                        file: f.to_string(),
                        key: "service.profile".into(),
                        value: path.display().to_string(),
                        allowed: format!("a profile within the control limits ({why})"),
                    }
                })?;
                profile
            }
            None => ratebench_core::profile::Profile::hold(),
        };
        Ok(Settings {
            bench,
            listen,
            drive_node,
            drive_pdos,
            rated_torque_mnm,
            profile,
            service,
        })
    }
}

/// Refuses a `service.estimator.method` string that names no method, with the key (a value of
/// another type is left to the parser, which names it).
fn check_method_name(file: &str, service: Option<&toml::Table>) -> Result<(), ConfigError> {
    let method = service
        .and_then(|s| s.get("estimator"))
        .and_then(|e| e.get("method"))
        .and_then(toml::Value::as_str);
    match method {
        Some(m) if m.parse::<Method>().is_err() => Err(ConfigError::Invalid {
            file: file.to_string(),
            key: "service.estimator.method".into(),
            value: format!("{m:?}"),
            allowed: format!("one of {}", Method::ALL.map(Method::name).join(", ")),
        }),
        _ => Ok(()),
    }
}

/// `[service.estimator]` and `[service.channel_timeout_s]`.
fn check_estimation(f: &str, service: &ServiceConfig) -> Result<(), ConfigError> {
    let r = service.estimator.rate_hz;
    Checker::new(f, "service.estimator").check(
        r.is_finite() && (1.0..=1000.0).contains(&r),
        "rate_hz",
        r,
        "1 to 1000 Hz (the estimator runs on tokio's 1 ms timer)",
    )?;
    let lag = service.estimator.window_lag_s;
    Checker::new(f, "service.estimator").check(
        lag.is_finite() && (0.0..=1.0).contains(&lag),
        "window_lag_s",
        lag,
        "0 to 1 s",
    )?;
    let t = Checker::new(f, "service.channel_timeout_s");
    for ch in Channel::ALL {
        t.positive(ch.name(), service.channel_timeout_s.get(ch))?;
    }
    Ok(())
}

/// `[service.drive]`: its node-ID, its rated torque in mN·m and its PDO mappings.
fn check_drive(
    f: &str,
    service: &ServiceConfig,
) -> Result<(NodeId, u32, [PdoMapping; 4]), ConfigError> {
    let d = Checker::new(f, "service.drive");
    let dr = &service.drive;
    let drive_node = NodeId::new(dr.node).map_err(|_| ConfigError::Invalid {
        file: f.to_string(),
        key: "service.drive.node".into(),
        value: dr.node.to_string(),
        allowed: "a node-ID 1..=127".into(),
    })?;
    d.positive("rated_torque_nm", dr.rated_torque_nm)?;
    let mnm = (dr.rated_torque_nm * 1000.0).round();
    d.check(
        (1.0..=f64::from(u32::MAX)).contains(&mnm),
        "rated_torque_nm",
        dr.rated_torque_nm,
        "0.001 N·m to 4.29e6 N·m",
    )?;
    d.positive("velocity_units_per_rad_s", dr.velocity_units_per_rad_s)?;
    d.check(
        service.control.max_torque_nm <= dr.rated_torque_nm * 32.767,
        "rated_torque_nm",
        dr.rated_torque_nm,
        "at least max_torque_nm / 32.767 (target torque is an i16 in per mille)",
    )?;
    let mapping = |key: &str, raw: &[u32]| {
        PdoMapping::from_raw(raw).map_err(|err| ConfigError::Invalid {
            file: f.to_string(),
            key: format!("service.drive.{key}"),
            value: format!("{raw:#010x?}"),
            allowed: format!("a valid PDO mapping of at most 64 bits ({err})"),
        })
    };
    let pdos = [
        mapping("rpdo1", &dr.rpdo1)?,
        mapping("rpdo2", &dr.rpdo2)?,
        mapping("tpdo1", &dr.tpdo1)?,
        mapping("tpdo2", &dr.tpdo2)?,
    ];
    Ok((drive_node, mnm as u32, pdos))
}

/// `[[service.serial]]` entry `i`: its port, its label, and channels that the bench configures.
fn check_serial(
    f: &str,
    i: usize,
    s: &SerialConfig,
    bench: &BenchConfig,
) -> Result<(), ConfigError> {
    let sc = Checker::new(f, &format!("service.serial[{i}]"));
    sc.check(!s.path.is_empty(), "path", "\"\"", "a device path")?;
    sc.check(s.baud >= 300, "baud", s.baud, "at least 300 bit/s")?;
    sc.positive("sample_rate_hz", s.sample_rate_hz)?;
    can::check_latency(&sc, s.latency_s)?;
    sc.check(
        is_label(&s.name),
        "name",
        format!("{:?}", s.name),
        "a label of letters, digits, '_' or '-'",
    )?;
    for (ch, mapped) in [
        (Channel::Gyro, true),
        (Channel::Tangential, s.channels.tangential.is_some()),
        (Channel::Centripetal, s.channels.centripetal.is_some()),
    ] {
        if mapped {
            sc.check(
                bench.channels.has(ch),
                &format!("channels.{}", ch.name()),
                "(mapped)",
                &format!("a channel that [channels.{}] configures", ch.name()),
            )?;
        }
    }
    Ok(())
}

impl Settings {
    /// The unit the gyro reports in (its `[channels.gyro] unit`; the default without a gyro),
    /// which the KVH decoder converts from, live and in replay.
    pub fn gyro_unit(&self) -> ratebench_core::config::RateUnit {
        self.bench
            .channels
            .gyro
            .as_ref()
            .map(|g| g.unit())
            .unwrap_or_default()
    }

    /// The estimation window, µs (`bench.window_s`).
    pub fn window_us(&self) -> u64 {
        (self.bench.window_s * 1e6).round() as u64
    }

    /// `[service.estimator] window_lag_s`, µs.
    pub fn window_lag_us(&self) -> u64 {
        (self.service.estimator.window_lag_s * 1e6).round() as u64
    }

    /// Each channel's timeout, µs, in [`Channel::ALL`]'s order.
    pub fn timeouts_us(&self) -> [u64; 4] {
        Channel::ALL.map(|c| (self.service.channel_timeout_s.get(c) * 1e6).round() as u64)
    }

    /// The node-IDs of the configured CAN nodes: the drive, the encoder, the accelerometer.
    pub fn bus_nodes(&self) -> Vec<u8> {
        let mut n = vec![self.drive_node.get()];
        if let Some(c) = &self.service.can {
            n.extend(c.encoder.as_ref().map(|e| e.node.get()));
            n.extend(c.accelerometer.as_ref().map(|a| a.node().get()));
        }
        n
    }
}

fn is_label(s: &str) -> bool {
    !s.is_empty()
        && s.chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
}

fn validate_control(c: &Checker<'_>, k: &ControlConfig) -> Result<(), ConfigError> {
    c.check(
        k.rate_hz.is_finite() && (1000.0..=10_000.0).contains(&k.rate_hz),
        "rate_hz",
        k.rate_hz,
        "1000 to 10000 Hz",
    )?;
    if k.timing == Timing::Tokio {
        c.check(
            k.rate_hz <= 1000.0,
            "rate_hz",
            k.rate_hz,
            "at most 1000 Hz with timing = \"tokio\" (tokio's timer has 1 ms resolution)",
        )?;
    }
    c.check(
        k.realtime_priority <= 99,
        "realtime_priority",
        k.realtime_priority,
        "0 (ordinary scheduling) or a SCHED_FIFO priority 1 to 99",
    )?;
    c.check(
        k.realtime_priority == 0 || k.timing == Timing::Thread,
        "realtime_priority",
        k.realtime_priority,
        "0 with timing = \"tokio\" (the priority is the control thread's)",
    )?;
    c.non_negative("kp_nm_per_rad_s", k.kp_nm_per_rad_s)?;
    c.non_negative("ki_nm_per_rad", k.ki_nm_per_rad)?;
    c.non_negative("fresh_kp_nm_per_rad_s", k.fresh_kp_nm_per_rad_s)?;
    c.non_negative("fresh_ki_nm_per_rad", k.fresh_ki_nm_per_rad)?;
    c.non_negative("inertia_kg_m2", k.inertia_kg_m2)?;
    c.non_negative("viscous_ff_nm_s", k.viscous_ff_nm_s)?;
    c.non_negative("coulomb_ff_nm", k.coulomb_ff_nm)?;
    c.non_negative("breakaway_ff_nm", k.breakaway_ff_nm)?;
    c.non_negative("breakaway_below_rad_s", k.breakaway_below_rad_s)?;
    c.positive("max_rate_rad_s", k.max_rate_rad_s)?;
    c.positive("max_accel_rad_s2", k.max_accel_rad_s2)?;
    c.positive("max_angle_rad", k.max_angle_rad)?;
    c.non_negative("approach_s", k.approach_s)?;
    c.positive("max_torque_nm", k.max_torque_nm)?;
    c.positive("trip_rate_rad_s", k.trip_rate_rad_s)?;
    c.check(
        k.trip_rate_rad_s > k.max_rate_rad_s,
        "trip_rate_rad_s",
        k.trip_rate_rad_s,
        "more than max_rate_rad_s",
    )?;
    c.positive("max_uncertainty_rad_s", k.max_uncertainty_rad_s)?;
    c.positive("estimate_timeout_s", k.estimate_timeout_s)?;
    c.positive("stopped_rate_rad_s", k.stopped_rate_rad_s)?;
    c.positive("stop_timeout_s", k.stop_timeout_s)?;
    c.non_negative("csv_ki_per_s", k.csv_ki_per_s)?;
    c.non_negative("angle_gain_per_s", k.angle_gain_per_s)?;
    Ok(())
}

#[cfg(test)]
mod tests;
