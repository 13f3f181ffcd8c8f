//! `ratebench run --virtual`: the virtual bench of `ratebench-devices` started in this process,
//! and the service's settings and links pointed at it (its IMU's pty, its CAN bus — by default
//! behind a virtual slcan adapter on a pty, so the service takes the same code path as with a
//! real USB-CAN adapter).
//!
//! The service settings are [`DEFAULT_SERVICE`] unless the caller passes its own `[service]`
//! table (from `--config`); either way the links, node-IDs, PDO mappings and drive units are
//! taken from the bench, so they always match it. The result is one configuration text — the
//! bench's `bench.toml` with that `[service]` and the service's window — which is what a
//! recording stores, so a virtual run replays like any other.
//!
//! The control defaults are sized for the bench's table (`J` = 0.5 kg·m²,
//! `devices/bench.toml`): the estimator works on 10 ms windows back to back (100 Hz), so the
//! fused rate lags the truth by about 10 ms (half a window plus half an update period); a
//! crossover of 15 rad/s keeps that lag to ~9° of phase, hence `kp = J·15 ≈ 7.5 N·m/(rad/s)`.
//! The inertia is the acceleration feedforward and the bench's friction the friction
//! feedforward: the sliding (Coulomb) friction, 0.04 N·m, while the table moves, the breakaway
//! torque, 0.06 N·m, while it is at rest (`|ω̂|` below 2e-5 rad/s, 1/9 of 0.01 °/s and ~20
//! times the fused noise with the gyro). At 0.01 °/s the loop's error is a few 1e-4 rad/s,
//! which `kp` turns into ~1 mN·m, so the 0.02 N·m between the two frictions must come from
//! the feedforward, not from the loop. The integral gain is 60 N·m/rad: lower gains leave the
//! table stuck at 0.01 °/s for seconds, higher ones put it into a stick-slip cycle.

use std::path::{Path, PathBuf};

use ratebench_core::BenchConfig;
use ratebench_devices::{CanBusChoice, CanEndpoint, VirtualBench, VirtualBenchConfig};
use toml::{Table, Value};

use ratebench_service::ServiceError;
use ratebench_service::config::Settings;
use ratebench_service::links::{CanMemory, Links};

pub mod embedded;
pub use embedded::start_embedded;

/// The estimation window the virtual bench runs with, s.
pub const WINDOW_S: f64 = 0.01;

/// The `[service]` used with the virtual bench when none is given (links are added from the
/// bench): `devices/virtual-service.toml`, whose comments say why each value.
pub const DEFAULT_SERVICE: &str = include_str!("../../../devices/virtual-service.toml");

/// A started virtual bench and the service's view of it.
pub struct VirtualRun {
    /// The bench (shut it down after the service returned).
    pub bench: VirtualBench,
    /// The service settings.
    pub settings: Settings,
    /// The links to the bench.
    pub links: Links,
    /// The effective configuration text (bench + service), for a recording.
    pub config_text: String,
    /// The bench configuration it derives from (relative paths resolve against its folder).
    pub config_path: PathBuf,
}

fn bad(key: &str, value: impl ToString, allowed: &str) -> ServiceError {
    ServiceError::Config(ratebench_core::ConfigError::Invalid {
        file: "(virtual bench)".into(),
        key: key.into(),
        value: value.to_string(),
        allowed: allowed.into(),
    })
}

fn bench_err<E>(what: &'static str) -> impl FnOnce(E) -> ServiceError
where
    E: std::error::Error + Send + Sync + 'static,
{
    move |e| ServiceError::Bench {
        what,
        source: Box::new(e),
    }
}

fn read_table(path: &Path) -> Result<Table, ServiceError> {
    let text = ratebench_core::config::read_file(path)?;
    Ok(ratebench_core::config::parse_toml(
        &text,
        &path.display().to_string(),
    )?)
}

fn sub<'a>(t: &'a Table, key: &str) -> Option<&'a Table> {
    t.get(key).and_then(Value::as_table)
}

/// The `[service.can]` table for the bench's nodes on `endpoint`: the encoder and the
/// accelerometer as the bench's `raw_can` has them, the master heartbeat and boot-up settings
/// of `given` (the caller's `[service.can]`), the nodes' setups generated when it has a master
/// and no nodes, and the link; the in-memory bus, if the nodes are on one.
fn can_table(
    raw_can: Option<&Table>,
    given_can: Option<&Table>,
    nodes: &ratebench_devices::config::CanConfig,
    drive: &ratebench_devices::config::DriveNodeConfig,
    endpoint: &CanEndpoint,
) -> Result<(Table, Option<ratebench_link::MemoryBus>), ServiceError> {
    let mut memory = None;
    let mut c = Table::new();
    c.insert("name".into(), "can0".into());
    c.insert("sync_rate_hz".into(), 250.0.into());
    if let Some(e) = raw_can.and_then(|t| sub(t, "encoder")) {
        let keys = [
            "node",
            "position_type",
            "units_per_revolution",
            "total_range",
            "speed",
            "transmission",
            "cyclic_timer_ms",
        ];
        c.insert("encoder".into(), pick(e, &keys).into());
    }
    if let Some(a) = raw_can.and_then(|t| sub(t, "accelerometer")) {
        let keys = ["node", "tpdo", "tangential", "centripetal"];
        c.insert("accelerometer".into(), pick(a, &keys).into());
    }
    // The nodes' TPDOs sent on every SYNC: the service then takes one read after the next
    // SYNC went out as its own SYNC's answer (ratebench_service::samples::SyncClock).
    let mut on_every_sync = Vec::new();
    if let Some(e) = &nodes.encoder
        && e.encoder.transmission.code() == 1
    {
        on_every_sync.push(0x180 + u16::from(e.encoder.node.get()));
    }
    if let Some(a) = &nodes.accelerometer
        && a.transmission.code() == 1
    {
        on_every_sync.push(a.layout.cob_id());
    }
    let tpdo_sync: Vec<Value> = on_every_sync
        .into_iter()
        .map(|cob| {
            let mut t = Table::new();
            t.insert("cob_id".into(), i64::from(cob).into());
            t.insert("every".into(), 1.into());
            t.insert("start".into(), 1.into());
            Value::Table(t)
        })
        .collect();
    if !tpdo_sync.is_empty() {
        c.insert("tpdo_sync".into(), Value::Array(tpdo_sync));
    }
    if let Some(given) = given_can {
        let keys = [
            "master",
            "node",
            "boot_timeout_s",
            "sdo_timeout_ms",
            "latency_s",
            "round_trip_margin_s",
            "encoder_round_trip_margin_s",
            "encoder_time_u",
        ];
        c.extend(pick(given, &keys));
    }
    if let Some(master) = c.get("master").and_then(Value::as_table)
        && !c.contains_key("node")
    {
        let period = master
            .get("period_ms")
            .and_then(Value::as_integer)
            .unwrap_or(100);
        c.insert("node".into(), boot_nodes(nodes, drive, period));
    }
    match endpoint {
        CanEndpoint::Memory(bus) => memory = Some(bus.clone()),
        other => {
            let link = match other.link_config() {
                Some(ratebench_link::CanLinkConfig::Socketcan { interface }) => {
                    let mut l = Table::new();
                    l.insert("transport".into(), "socketcan".into());
                    l.insert("interface".into(), interface.into());
                    l
                }
                Some(ratebench_link::CanLinkConfig::Slcan {
                    path,
                    bitrate,
                    baud,
                }) => {
                    let mut l = Table::new();
                    l.insert("transport".into(), "slcan".into());
                    l.insert("path".into(), path.into());
                    l.insert("bitrate".into(), i64::from(bitrate).into());
                    l.insert("baud".into(), i64::from(baud).into());
                    l
                }
                _ => return Err(bad("can.bus", "?", "a CAN endpoint with a link")),
            };
            c.insert("link".into(), link.into());
        }
    }
    Ok((c, memory))
}

/// The boot-up of the virtual bench's nodes (`[[service.can.node]]`), as a real bench's
/// would be: every node's identity (vendor-ID, product code, serial number) is checked; the
/// drive gets its PDOs (RPDOs applied on receipt, 255: the service sends SYNC, then the RPDO),
/// its heartbeat, a consumer heartbeat of 3 master periods of `period_ms` and the quick stop
/// as its abort connection option; the encoder and the accelerometer their heartbeat.
fn boot_nodes(
    nodes: &ratebench_devices::config::CanConfig,
    drive: &ratebench_devices::config::DriveNodeConfig,
    period_ms: i64,
) -> Value {
    use ratebench_devices::config::{DriveMode, IdentityConfig};
    let identity = |id: &IdentityConfig, profile: u32, node, name| {
        let r = id.resolve(profile, node, name);
        let mut t = Table::new();
        t.insert("vendor_id".into(), i64::from(r.vendor_id).into());
        t.insert("product_code".into(), i64::from(r.product_code).into());
        t.insert("serial_number".into(), i64::from(r.serial).into());
        Value::Table(t)
    };
    let pdo = |number: i64, transmission: i64, mapping: &[u32]| {
        let mut t = Table::new();
        t.insert("number".into(), number.into());
        t.insert("transmission_type".into(), transmission.into());
        let m = mapping
            .iter()
            .map(|e| Value::Integer(i64::from(*e)))
            .collect();
        t.insert("mapping".into(), Value::Array(m));
        Value::Table(t)
    };
    let mut list = Vec::new();
    let mut d = Table::new();
    d.insert("node_id".into(), i64::from(drive.node.get()).into());
    d.insert(
        "identity".into(),
        identity(&drive.identity, 0x0402, drive.node, "drive"),
    );
    d.insert(
        "heartbeat_producer_ms".into(),
        i64::from(drive.heartbeat_ms).into(),
    );
    d.insert("heartbeat_consumer_ms".into(), (3 * period_ms).into());
    d.insert("abort_connection".into(), "quick_stop".into());
    let mode = match drive.mode {
        DriveMode::Cst => 10,
        DriveMode::Csv => 9,
    };
    d.insert("mode".into(), mode.into());
    d.insert(
        "rpdo".into(),
        Value::Array(vec![pdo(1, 255, &drive.rpdo1), pdo(2, 255, &drive.rpdo2)]),
    );
    let tt = i64::from(drive.transmission);
    d.insert(
        "tpdo".into(),
        Value::Array(vec![pdo(1, tt, &drive.tpdo1), pdo(2, tt, &drive.tpdo2)]),
    );
    list.push(Value::Table(d));
    if let Some(e) = &nodes.encoder {
        let node = e.encoder.node;
        let mut t = Table::new();
        t.insert("node_id".into(), i64::from(node.get()).into());
        t.insert(
            "identity".into(),
            identity(&e.identity, 0x0406, node, "encoder"),
        );
        t.insert(
            "heartbeat_producer_ms".into(),
            i64::from(e.heartbeat_ms).into(),
        );
        list.push(Value::Table(t));
    }
    if let Some(a) = &nodes.accelerometer {
        let node = a.layout.node();
        let mut t = Table::new();
        t.insert("node_id".into(), i64::from(node.get()).into());
        t.insert(
            "identity".into(),
            identity(&a.identity, 0x0404, node, "accelerometer"),
        );
        t.insert(
            "heartbeat_producer_ms".into(),
            i64::from(a.heartbeat_ms).into(),
        );
        list.push(Value::Table(t));
    }
    Value::Array(list)
}

/// Copies `keys` of `from` that are present.
fn pick(from: &Table, keys: &[&str]) -> Table {
    keys.iter()
        .filter_map(|k| from.get(*k).map(|v| (k.to_string(), v.clone())))
        .collect()
}

/// Starts the virtual bench of the profile at `path` and builds the service's configuration
/// and links for it; `service` replaces [`DEFAULT_SERVICE`] (its links are set from the bench).
pub async fn start_virtual(
    path: &Path,
    service: Option<Table>,
    can: CanBusChoice,
) -> Result<VirtualRun, ServiceError> {
    let config = VirtualBenchConfig::load(path).map_err(bench_err("virtual bench"))?;
    let bench_path = PathBuf::from(&config.bench.file);
    let vb = VirtualBench::start(config.clone(), can)
        .await
        .map_err(bench_err("virtual bench"))?;
    let (bench_table, memory) = compose(path, &config, &vb, service)?;
    let text = toml::to_string(&bench_table).map_err(bench_err("virtual bench config"))?;
    let base = bench_path
        .parent()
        .map(Path::to_path_buf)
        .unwrap_or_default();
    let bench = BenchConfig::from_toml(&text, &config_file_name(&bench_path), &base)?;
    let settings = Settings::from_bench(bench)?;
    let mut links = Links::from_settings(&settings);
    if let Some(bus) = memory {
        links.can = Some(Box::new(CanMemory(bus)));
    }
    links.truth = Some(truth_fn(vb.truth()));
    tracing::info!("virtual bench started:\n{}", vb.describe().trim_end());
    Ok(VirtualRun {
        bench: vb,
        settings,
        links,
        config_text: text,
        config_path: bench_path,
    })
}

/// The bench's truth as the service asks for it (`/status`'s `virtual_truth`, `truth.csv`).
fn truth_fn(history: ratebench_devices::TruthHistory) -> ratebench_service::truth::TruthFn {
    std::sync::Arc::new(move |t| {
        history.at(t).map(|s| ratebench_service::truth::TruthPoint {
            angle_rad: s.theta_rad,
            rate_rad_s: s.omega_rad_s,
        })
    })
}

/// A ready `ratebench run --config` file for the links the running bench `vb` (of the
/// profile at `path`) opened: its bench configuration with a `[service]` table (`service`, or
/// [`DEFAULT_SERVICE`]) naming its pty and its slcan pty or SocketCAN interface, with the
/// relative file names of the bench made absolute, so that the file works from any folder.
/// Refused for a bench on an in-memory CAN bus (another process cannot reach it).
pub fn service_config(
    path: &Path,
    vb: &VirtualBench,
    service: Option<Table>,
) -> Result<String, ServiceError> {
    let config = VirtualBenchConfig::load(path).map_err(bench_err("virtual bench"))?;
    let bench_path = PathBuf::from(&config.bench.file);
    let (mut table, memory) = compose(path, &config, vb, service)?;
    if memory.is_some() {
        return Err(bad(
            "can.bus",
            "memory",
            "slcan-pty or socketcan: another process cannot reach an in-memory bus",
        ));
    }
    let base = bench_path
        .parent()
        .map(Path::to_path_buf)
        .unwrap_or_default();
    let base = std::fs::canonicalize(&base).unwrap_or(base);
    absolutize(&mut table, &base);
    let text = toml::to_string(&table).map_err(bench_err("virtual bench config"))?;
    Ok(format!(
        "# Written by `ratebench virtual-bench --service-config` for the links of the running\n\
         # virtual bench of {}: run `ratebench run --config` on this file.\n{text}",
        path.display()
    ))
}

/// Makes every string of `t` that names an existing file relative to `base` absolute.
fn absolutize(t: &mut Table, base: &Path) {
    for (_, v) in t.iter_mut() {
        match v {
            Value::String(s) if Path::new(s.as_str()).is_relative() && base.join(&*s).is_file() => {
                let abs = base.join(&*s).display().to_string();
                *s = abs;
            }
            Value::Table(t) => absolutize(t, base),
            Value::Array(a) => {
                for e in a {
                    if let Value::Table(t) = e {
                        absolutize(t, base);
                    }
                }
            }
            _ => {}
        }
    }
}

/// The bench configuration of the profile at `path` with the `[service]` table for the links
/// `vb` opened; the in-memory bus, if the nodes are on one.
fn compose(
    path: &Path,
    config: &VirtualBenchConfig,
    vb: &VirtualBench,
    service: Option<Table>,
) -> Result<(Table, Option<ratebench_link::MemoryBus>), ServiceError> {
    let raw = read_table(path)?;
    let bench_path = PathBuf::from(&config.bench.file);
    let mut bench_table = read_table(&bench_path)?;
    let mut svc = match service {
        Some(t) => t,
        None => DEFAULT_SERVICE
            .parse()
            .map_err(bench_err("DEFAULT_SERVICE"))?,
    };
    let imu = config.imu.clone();
    let nodes = config.can.clone();

    // A `[serial]` table (not an array) gives the virtual IMU's link its `latency_s`; the
    // rest of the link comes from the bench.
    let serial_latency = svc
        .remove("serial")
        .and_then(|v| v.as_table().and_then(|t| t.get("latency_s")).cloned());
    // The master's heartbeat and the boot-up settings of the given `[service.can]` are kept;
    // its links and nodes come from the bench.
    let given_can = svc.remove("can").and_then(|v| v.as_table().cloned());
    if let (Some(imu), Some(p)) = (imu, vb.imu_path()) {
        let mut s = Table::new();
        s.insert("name".into(), "kvh".into());
        s.insert("path".into(), p.display().to_string().into());
        s.insert("baud".into(), 921_600.into());
        let format = match imu.format {
            ratebench_devices::config::KvhFormat::A => "a",
            ratebench_devices::config::KvhFormat::B => "b",
        };
        s.insert("format".into(), format.into());
        let output = match imu.gyro_output {
            ratebench_devices::config::GyroOutput::Rate => "rate",
            ratebench_devices::config::GyroOutput::DeltaAngle => "delta-angle",
        };
        s.insert("gyro_output".into(), output.into());
        let unit = match imu.gyro_angle_unit {
            ratebench_devices::config::AngleUnit::Rad => "rad",
            ratebench_devices::config::AngleUnit::Deg => "deg",
        };
        s.insert("gyro_angle_unit".into(), unit.into());
        s.insert("sample_rate_hz".into(), imu.rate_hz.into());
        if let Some(l) = serial_latency {
            s.insert("latency_s".into(), l);
        }
        let mut ch = Table::new();
        ch.insert("gyro".into(), "gyro_z".into());
        if imu.accel_at_radius {
            ch.insert("tangential".into(), "accel_x".into());
            ch.insert("centripetal".into(), "accel_y".into());
        }
        s.insert("channels".into(), ch.into());
        svc.insert("serial".into(), Value::Array(vec![s.into()]));
    }
    let mut memory = None;
    if let (Some(nodes), Some(endpoint)) = (nodes, vb.can()) {
        let drive = nodes
            .drive
            .as_ref()
            .ok_or_else(|| bad("can.drive", "(absent)", "a drive node on the virtual bench"))?;
        let mut d = sub(&svc, "drive").cloned().unwrap_or_default();
        d.insert("node".into(), i64::from(drive.node.get()).into());
        let mode = match drive.mode {
            ratebench_devices::config::DriveMode::Cst => "cst",
            ratebench_devices::config::DriveMode::Csv => "csv",
        };
        d.insert("mode".into(), mode.into());
        d.insert("rated_torque_nm".into(), drive.rated_torque_nm.into());
        d.insert(
            "velocity_units_per_rad_s".into(),
            drive.velocity_units_per_rad_s.into(),
        );
        for (k, v) in [
            ("rpdo1", &drive.rpdo1),
            ("rpdo2", &drive.rpdo2),
            ("tpdo1", &drive.tpdo1),
            ("tpdo2", &drive.tpdo2),
        ] {
            let a = v.iter().map(|e| Value::Integer(i64::from(*e))).collect();
            d.insert(k.into(), Value::Array(a));
        }
        svc.insert("drive".into(), d.into());
        let (c, mem) = can_table(
            sub(&raw, "can"),
            given_can.as_ref(),
            &nodes,
            drive,
            endpoint,
        )?;
        memory = mem;
        svc.insert("can".into(), c.into());
    }
    let bench_sec = bench_table
        .entry("bench")
        .or_insert_with(|| Value::Table(Table::new()));
    if let Some(b) = bench_sec.as_table_mut() {
        b.insert("window_s".into(), WINDOW_S.into());
    }
    bench_table.insert("service".into(), svc.into());
    Ok((bench_table, memory))
}

fn config_file_name(p: &Path) -> String {
    format!("{} (virtual bench)", p.display())
}
