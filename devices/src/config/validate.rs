//! The profile's checks: one function per section ([imu], [can], the bench's period,
//! [[events]]), each against the bench config and the protocols.

use ratebench_canopen::cia402::{DriveCommand, DriveFeedback};
use ratebench_canopen::pdo::{PdoMapping, TransmissionType};
use ratebench_core::ConfigError;
use ratebench_core::config::Checker;

use super::VirtualBenchConfig;
use super::{CanBusConfig, CanConfig, DriveNodeConfig, EventFault, ImuConfig, MAX_RUN_S};
use crate::faults::FaultSettings;

/// An `Invalid` error of `file`.
fn invalid(file: &str, key: &str, value: String, allowed: &str) -> ConfigError {
    ConfigError::Invalid {
        file: file.to_string(),
        key: key.to_string(),
        value,
        allowed: allowed.to_string(),
    }
}

impl VirtualBenchConfig {
    /// Checks every value against the bench config and the protocols (also run by
    /// [`crate::VirtualBench::start`], so a profile built in code is checked too).
    pub fn validate(&self) -> Result<(), ConfigError> {
        let mut devices = vec![];
        if let Some(imu) = &self.imu {
            self.check_imu(imu)?;
            devices.push("imu");
        }
        if let Some(can) = &self.can {
            self.check_can(can, &mut devices)?;
        }
        self.check_bench_period()?;
        self.check_events(&devices)
    }

    /// The `[imu]` section.
    fn check_imu(&self, imu: &ImuConfig) -> Result<(), ConfigError> {
        let file = self.file.as_str();
        let c = Checker::new(file, "imu");
        c.check(
            imu.rate_hz.is_finite() && (1.0..=5000.0).contains(&imu.rate_hz),
            "rate_hz",
            imu.rate_hz,
            "a frame rate in 1..=5000 Hz",
        )?;
        imu.faults.validate(file, "imu.faults")?;
        if self.bench.channels.gyro.is_none() {
            return Err(invalid(
                file,
                "imu",
                "(present)".into(),
                "an IMU only with a [channels.gyro] in the bench config",
            ));
        }
        if imu.accel_at_radius
            && (self.bench.channels.tangential.is_none()
                || self.bench.channels.centripetal.is_none())
        {
            return Err(invalid(
                file,
                "imu.accel_at_radius",
                "true".into(),
                "false unless the bench config has [channels.tangential] and [channels.centripetal]",
            ));
        }
        Ok(())
    }

    /// The `[can]` section and its nodes; adds the devices it has to `devices`.
    fn check_can(&self, can: &CanConfig, devices: &mut Vec<&str>) -> Result<(), ConfigError> {
        let file = self.file.as_str();
        if can.bus == CanBusConfig::SlcanPty {
            devices.push("slcan");
            can.slcan_faults.validate(file, "can.slcan_faults")?;
        } else if can.slcan_faults != FaultSettings::default() {
            return Err(invalid(
                file,
                "can.slcan_faults",
                "(set)".into(),
                "slcan faults only with bus = \"slcan-pty\"",
            ));
        }
        let mut nodes: Vec<(u8, &str)> = vec![];
        if let Some(e) = &can.encoder {
            devices.push("encoder");
            e.encoder
                .validate()
                .map_err(|err| invalid(file, "can.encoder", err.to_string(), "a valid encoder"))?;
            check_node_faults(file, "can.encoder.faults", &e.faults)?;
            e.identity.validate(file, "can.encoder.identity")?;
            check_transmission(
                file,
                "can.encoder",
                e.encoder.transmission,
                e.encoder.cyclic_timer_ms,
            )?;
            if self.bench.channels.encoder.is_none() {
                return Err(invalid(
                    file,
                    "can.encoder",
                    "(present)".into(),
                    "an encoder node only with a [channels.encoder] in the bench config",
                ));
            }
            nodes.push((e.encoder.node.get(), "can.encoder.node"));
        }
        if let Some(a) = &can.accelerometer {
            devices.push("accelerometer");
            check_node_faults(file, "can.accelerometer.faults", &a.faults)?;
            a.identity.validate(file, "can.accelerometer.identity")?;
            check_transmission(file, "can.accelerometer", a.transmission, a.cyclic_timer_ms)?;
            if self.bench.channels.tangential.is_none() || self.bench.channels.centripetal.is_none()
            {
                return Err(invalid(
                    file,
                    "can.accelerometer",
                    "(present)".into(),
                    "an accelerometer node only with [channels.tangential] and [channels.centripetal] in the bench config",
                ));
            }
            nodes.push((a.layout.node().get(), "can.accelerometer.node"));
        }
        if let Some(d) = &can.drive {
            devices.push("drive");
            validate_drive(file, d)?;
            nodes.push((d.node.get(), "can.drive.node"));
        }
        for i in 0..nodes.len() {
            for j in 0..i {
                if nodes[i].0 == nodes[j].0 {
                    return Err(invalid(
                        file,
                        nodes[i].1,
                        nodes[i].0.to_string(),
                        &format!("a node-ID different from {}", nodes[j].1),
                    ));
                }
            }
        }
        Ok(())
    }

    /// The bench's true sample period, with which the physics thread paces itself.
    fn check_bench_period(&self) -> Result<(), ConfigError> {
        let true_period_s = 1.0 / self.bench.sample_rate_hz / self.bench.oscillator_scale;
        Checker::new(&self.bench.file, "bench").check(
            true_period_s <= MAX_RUN_S,
            "sample_rate_hz",
            format!(
                "{} (oscillator_scale = {})",
                self.bench.sample_rate_hz, self.bench.oscillator_scale
            ),
            &format!(
                "a rate whose true period (1/(sample_rate_hz·oscillator_scale)) is at most \
                 {MAX_RUN_S:e} s, for the virtual bench's real-time clock"
            ),
        )
    }

    /// The `[[events]]`, each on one of the profile's `devices`.
    fn check_events(&self, devices: &[&str]) -> Result<(), ConfigError> {
        let file = self.file.as_str();
        let within_run = |c: &Checker<'_>, key: &str, v: f64| {
            c.check(
                v <= MAX_RUN_S,
                key,
                v,
                &format!("at most {MAX_RUN_S:e} s (a time the bench's clock can reach)"),
            )
        };
        for (i, e) in self.events.iter().enumerate() {
            let c = Checker::new(file, &format!("events[{i}]"));
            c.non_negative("at_s", e.at_s)?;
            within_run(&c, "at_s", e.at_s)?;
            c.check(
                devices.contains(&e.device.as_str()),
                "device",
                &e.device,
                &format!("one of the profile's devices: {}", devices.join(", ")),
            )?;
            let is_can = matches!(e.device.as_str(), "encoder" | "accelerometer" | "drive");
            let need = |ok: bool, key: &str, what: &str| c.check(ok, key, "(absent)", what);
            match e.fault {
                EventFault::Stall | EventFault::Vanish => {
                    need(e.duration_s.is_some(), "duration_s", "a duration in s")?;
                    c.positive("duration_s", e.duration_s.unwrap_or(0.0))?;
                    within_run(&c, "duration_s", e.duration_s.unwrap_or(0.0))?;
                }
                EventFault::Drop | EventFault::Corrupt => {
                    need(e.count.is_some(), "count", "a number of frames")?;
                }
                EventFault::Garbage => {
                    c.check(!is_can, "fault", "garbage", "garbage only on imu or slcan")?;
                    let b = e.bytes.unwrap_or(0);
                    c.check((1..=64).contains(&b), "bytes", b, "1..=64 bytes")?;
                }
                EventFault::Fault | EventFault::ClearFault => {
                    c.check(is_can, "device", &e.device, "a CAN node for a device fault")?;
                    if e.fault == EventFault::Fault {
                        need(e.code.is_some(), "code", "an EMCY error code")?;
                    }
                }
            }
        }
        Ok(())
    }
}

fn check_node_faults(file: &str, key: &str, f: &FaultSettings) -> Result<(), ConfigError> {
    f.validate(file, key)?;
    Checker::new(file, key).check(
        f.garbage_probability == 0.0,
        "garbage_probability",
        f.garbage_probability,
        "0: a CAN node sends frames, not bytes",
    )
}

fn check_transmission(
    file: &str,
    key: &str,
    t: TransmissionType,
    timer_ms: u16,
) -> Result<(), ConfigError> {
    let c = Checker::new(file, key);
    match t {
        TransmissionType::SyncCyclic(_) => Ok(()),
        TransmissionType::EventManufacturer | TransmissionType::EventProfile => c.check(
            timer_ms > 0,
            "cyclic_timer_ms",
            timer_ms,
            "a timer period > 0 ms for transmission 254/255",
        ),
        other => c.check(
            false,
            "transmission",
            other.code(),
            "1..=240 (every n-th SYNC) or 254/255 (cyclic timer)",
        ),
    }
}

fn validate_drive(file: &str, d: &DriveNodeConfig) -> Result<(), ConfigError> {
    let c = Checker::new(file, "can.drive");
    c.positive("rated_torque_nm", d.rated_torque_nm)?;
    c.check(
        (0.001..=4.0e6).contains(&d.rated_torque_nm),
        "rated_torque_nm",
        d.rated_torque_nm,
        "0.001..=4e6 N·m (0x6076 is in mN·m, UNSIGNED32)",
    )?;
    c.positive("velocity_units_per_rad_s", d.velocity_units_per_rad_s)?;
    c.check(
        d.position_units_per_revolution >= 1,
        "position_units_per_revolution",
        d.position_units_per_revolution,
        "at least 1",
    )?;
    c.non_negative("quick_stop_torque_nm", d.quick_stop_torque_nm)?;
    c.positive("quick_stop_rate_rad_s", d.quick_stop_rate_rad_s)?;
    c.non_negative("csv_kp_nm_s_per_rad", d.csv_kp_nm_s_per_rad)?;
    c.non_negative("csv_ki_nm_per_rad", d.csv_ki_nm_per_rad)?;
    c.check(
        (1..=240).contains(&d.transmission),
        "transmission",
        d.transmission,
        "1..=240 (TPDOs after every n-th SYNC)",
    )?;
    check_node_faults(file, "can.drive.faults", &d.faults)?;
    d.identity.validate(file, "can.drive.identity")?;
    c.check(
        d.rpdo_transmission <= 240 || d.rpdo_transmission >= 254,
        "rpdo_transmission",
        d.rpdo_transmission,
        "0..=240 (applied at the next SYNC) or 254/255 (applied on receipt)",
    )?;
    c.check(
        (0..=3).contains(&d.abort_connection_option),
        "abort_connection_option",
        d.abort_connection_option,
        "0 (no action), 1 (fault), 2 (disable voltage) or 3 (quick stop)",
    )?;
    c.check(
        d.consumer_heartbeat.len() <= crate::node::CONSUMER_ENTRIES as usize,
        "consumer_heartbeat",
        d.consumer_heartbeat.len(),
        "at most 4 entries",
    )?;
    for (i, e) in d.consumer_heartbeat.iter().enumerate() {
        let node = (e >> 16) & 0xFF;
        c.check(
            e >> 24 == 0 && (*e & 0xFFFF == 0 || (1..=127).contains(&node)),
            &format!("consumer_heartbeat[{i}]"),
            format!("{e:#010x}"),
            "node-ID (1..=127) << 16 | time in ms",
        )?;
    }
    let hex = |raw: &[u32]| {
        let v: Vec<String> = raw.iter().map(|r| format!("{r:#010x}")).collect();
        format!("[{}]", v.join(", "))
    };
    for (key, raw, rx) in [
        ("rpdo1", &d.rpdo1, true),
        ("rpdo2", &d.rpdo2, true),
        ("tpdo1", &d.tpdo1, false),
        ("tpdo2", &d.tpdo2, false),
    ] {
        let m = PdoMapping::from_raw(raw).map_err(|e| ConfigError::Invalid {
            file: file.to_string(),
            key: format!("can.drive.{key}"),
            value: hex(raw),
            allowed: format!("a valid PDO mapping ({e})"),
        })?;
        let held = if rx {
            DriveCommand::default().raw_values(&m).map(|_| ())
        } else {
            DriveFeedback::default().raw_values(&m).map(|_| ())
        };
        held.map_err(|e| ConfigError::Invalid {
            file: file.to_string(),
            key: format!("can.drive.{key}"),
            value: hex(raw),
            allowed: format!("objects the drive holds in this direction ({e})"),
        })?;
    }
    Ok(())
}
