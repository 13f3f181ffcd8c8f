//! The virtual CiA 402 drive: its power state machine and torque output ([`DriveCore`], shared
//! with the physics thread, which applies the torque to the plant every step), and its CANopen
//! side ([`DriveRole`]: RPDOs in, TPDOs on SYNC, the objects it serves over SDO).
//!
//! Torque: only in "operation enabled" does the drive apply anything: in CST (mode 10) the
//! target torque (‰ of the rated torque), in CSV (mode 9) the output of its own PI velocity loop
//! on the motor's rate. In "quick stop active" it brakes with `quick_stop_torque_nm` against the
//! rate until |ω| ≤ `quick_stop_rate_rad_s`, then the quick stop is done (no torque; "switch on
//! disabled" unless the option is to stay). On a fault it cuts the torque at once ("fault
//! reaction active", then "fault"). In every other state, and while the drive has no power (it
//! vanished), the torque is 0.

use std::f64::consts::TAU;
use std::sync::{Arc, Mutex, MutexGuard};

use ratebench_canopen::cia402::{
    self, Drive, DriveCommand, DriveFeedback, DriveState, QuickStopOption,
};
use ratebench_canopen::pdo::{PdoId, PdoMapping};
use ratebench_canopen::sdo::{Access, ObjectDictionary, Value};
use ratebench_link::CanFrame;

use crate::DeviceError;
use crate::config::DriveNodeConfig;
use crate::runner::TrueState;

/// The drive's state machine and torque law.
#[derive(Debug)]
pub(crate) struct DriveCore {
    config: DriveNodeConfig,
    rated_torque_mnm: u32,
    sm: Drive,
    command: DriveCommand,
    mode: i8,
    powered: bool,
    integral: f64,
    /// RPDOs or SDO writes asking for a mode the drive does not have.
    pub(crate) refused_modes: u64,
}

impl DriveCore {
    pub(crate) fn new(config: DriveNodeConfig) -> Self {
        let rated_torque_mnm = (config.rated_torque_nm * 1000.0).round() as u32;
        let mut core = DriveCore {
            sm: Drive::new(config.quick_stop_option),
            mode: config.mode.code(),
            rated_torque_mnm,
            config,
            command: DriveCommand::default(),
            powered: false,
            integral: 0.0,
            refused_modes: 0,
        };
        core.reset();
        core
    }

    /// Power-on state: initialised (switch on disabled), no command, the power-on mode.
    pub(crate) fn reset(&mut self) {
        self.sm = Drive::new(self.config.quick_stop_option);
        self.sm.initialised();
        self.command = DriveCommand::default();
        self.mode = self.config.mode.code();
        self.integral = 0.0;
    }

    /// The state, `None` without power.
    pub(crate) fn state(&self) -> Option<DriveState> {
        self.powered.then(|| self.sm.state())
    }

    fn set_mode(&mut self, mode: i8) {
        if mode == cia402::Mode::CyclicSyncTorque.code()
            || mode == cia402::Mode::CyclicSyncVelocity.code()
        {
            self.mode = mode;
        } else {
            self.refused_modes += 1;
        }
    }

    fn apply_controlword(&mut self, cw: u16) {
        self.command.controlword = cw;
        self.sm.apply_controlword(cw);
    }

    /// The torque to apply over the next step of `dt` s, the motor turning at `omega` rad/s.
    pub(crate) fn output_torque(&mut self, omega: f64, dt: f64) -> f64 {
        if !self.powered {
            self.integral = 0.0;
            return 0.0;
        }
        let torque = match self.sm.state() {
            DriveState::OperationEnabled if self.mode == cia402::Mode::CyclicSyncTorque.code() => {
                cia402::torque_from_permille(self.command.target_torque, self.rated_torque_mnm)
            }
            DriveState::OperationEnabled
                if self.mode == cia402::Mode::CyclicSyncVelocity.code() =>
            {
                let target =
                    f64::from(self.command.target_velocity) / self.config.velocity_units_per_rad_s;
                let e = target - omega;
                self.integral += e * dt;
                self.config.csv_kp_nm_s_per_rad * e + self.config.csv_ki_nm_per_rad * self.integral
            }
            DriveState::QuickStopActive => {
                if omega.abs() <= self.config.quick_stop_rate_rad_s
                    || self.config.quick_stop_torque_nm == 0.0
                {
                    self.sm.quick_stop_done();
                    0.0
                } else {
                    -self.config.quick_stop_torque_nm * omega.signum()
                }
            }
            DriveState::FaultReactionActive => {
                self.sm.fault_reaction_done();
                0.0
            }
            _ => 0.0,
        };
        if !(self.sm.state() == DriveState::OperationEnabled
            && self.mode == cia402::Mode::CyclicSyncVelocity.code())
        {
            self.integral = 0.0;
        }
        torque
    }
}

/// The drive's CANopen side.
pub(crate) struct DriveRole {
    core: Arc<Mutex<DriveCore>>,
    rpdo: [(u16, PdoMapping); 2],
    tpdo: [(u16, PdoMapping); 2],
    syncs: u8,
    /// RPDOs that did not decode (too short).
    pub(crate) bad_rpdos: u64,
}

fn mapping(raw: &[u32], device: &str) -> Result<PdoMapping, DeviceError> {
    PdoMapping::from_raw(raw).map_err(|e| DeviceError::protocol(device, e))
}

impl DriveRole {
    pub(crate) fn new(
        config: &DriveNodeConfig,
        core: Arc<Mutex<DriveCore>>,
    ) -> Result<Self, DeviceError> {
        let n = config.node;
        let id = |kind: fn(u8, ratebench_canopen::NodeId) -> ratebench_canopen::Result<PdoId>,
                  k: u8| {
            kind(k, n)
                .map(|p| p.cob_id())
                .map_err(|e| DeviceError::protocol("drive", e))
        };
        Ok(DriveRole {
            rpdo: [
                (id(PdoId::rpdo, 1)?, mapping(&config.rpdo1, "drive")?),
                (id(PdoId::rpdo, 2)?, mapping(&config.rpdo2, "drive")?),
            ],
            tpdo: [
                (id(PdoId::tpdo, 1)?, mapping(&config.tpdo1, "drive")?),
                (id(PdoId::tpdo, 2)?, mapping(&config.tpdo2, "drive")?),
            ],
            core,
            syncs: 0,
            bad_rpdos: 0,
        })
    }

    fn core(&self) -> MutexGuard<'_, DriveCore> {
        self.core.lock().unwrap_or_else(|e| e.into_inner())
    }

    pub(crate) fn reset(&mut self) {
        self.core().reset();
        self.syncs = 0;
    }

    pub(crate) fn power(&mut self, on: bool) {
        let mut c = self.core();
        c.powered = on;
        if !on {
            c.reset();
        }
    }

    pub(crate) fn raise_fault(&mut self) {
        self.core().sm.raise_fault();
    }

    pub(crate) fn clear_fault(&mut self) {
        self.core().sm.clear_fault();
    }

    fn feedback(&self, state: &TrueState) -> DriveFeedback {
        let c = self.core();
        let cfg = &c.config;
        let torque = cia402::torque_to_permille(state.motor_torque_nm, c.rated_torque_mnm)
            .unwrap_or(if state.motor_torque_nm > 0.0 {
                i16::MAX
            } else {
                i16::MIN
            });
        let velocity = (state.omega_rad_s * cfg.velocity_units_per_rad_s)
            .round()
            .clamp(f64::from(i32::MIN), f64::from(i32::MAX)) as i32;
        let units =
            (state.theta_rad * f64::from(cfg.position_units_per_revolution) / TAU).round() as i64;
        DriveFeedback {
            statusword: c.sm.statusword(),
            // The 32-bit position counter wraps.
            position: units.rem_euclid(1 << 32) as u32 as i32,
            velocity,
            torque,
            mode_display: c.mode,
        }
    }

    /// TPDO1 and TPDO2 when a SYNC makes them due.
    pub(crate) fn on_sync(&mut self, state: &TrueState) -> Vec<CanFrame> {
        let n = self.core().config.transmission.max(1);
        self.syncs += 1;
        if self.syncs < n {
            return Vec::new();
        }
        self.syncs = 0;
        let fb = self.feedback(state);
        let mut out = Vec::with_capacity(2);
        for (id, m) in &self.tpdo {
            match fb
                .raw_values(m)
                .and_then(|v| m.pack_frame::<CanFrame>(*id, &v))
            {
                Ok(f) => out.push(f),
                Err(e) => tracing::warn!(device = "drive", "cannot build TPDO {id:#05x}: {e}"),
            }
        }
        out
    }

    /// An RPDO (other frames are ignored).
    pub(crate) fn on_frame(&mut self, id: u16, frame: &CanFrame) {
        let Some((_, m)) = self.rpdo.iter().find(|(cob, _)| *cob == id) else {
            return;
        };
        let values = match m.unpack(frame) {
            Ok(v) => v,
            Err(e) => {
                self.bad_rpdos += 1;
                tracing::debug!(device = "drive", "RPDO refused: {e}");
                return;
            }
        };
        let m = m.clone();
        let mut c = self.core();
        let mut cmd = c.command;
        cmd.apply(&m, &values);
        c.command.target_torque = cmd.target_torque;
        c.command.target_velocity = cmd.target_velocity;
        if m.position(cia402::MODES_OF_OPERATION, 0).is_some() {
            c.set_mode(cmd.mode);
        }
        if m.position(cia402::CONTROLWORD, 0).is_some() {
            c.apply_controlword(cmd.controlword);
        }
    }

    pub(crate) fn object_dictionary(&self) -> ObjectDictionary {
        let c = self.core();
        let qs = match c.config.quick_stop_option {
            QuickStopOption::StopThenDisable => 2,
            QuickStopOption::StopAndStay => 6,
        };
        let mut od = ObjectDictionary::new();
        od.insert(cia402::CONTROLWORD, 0, Value::U16(0), Access::ReadWrite)
            .insert(cia402::STATUSWORD, 0, Value::U16(0), Access::ReadOnly)
            .insert(
                cia402::QUICK_STOP_OPTION,
                0,
                Value::I16(qs),
                Access::ReadOnly,
            )
            .insert(
                cia402::MODES_OF_OPERATION,
                0,
                Value::I8(c.mode),
                Access::ReadWrite,
            )
            .insert(
                cia402::MODES_OF_OPERATION_DISPLAY,
                0,
                Value::I8(c.mode),
                Access::ReadOnly,
            )
            .insert(cia402::POSITION_ACTUAL, 0, Value::I32(0), Access::ReadOnly)
            .insert(cia402::VELOCITY_ACTUAL, 0, Value::I32(0), Access::ReadOnly)
            .insert(cia402::TARGET_TORQUE, 0, Value::I16(0), Access::ReadWrite)
            .insert(
                cia402::RATED_TORQUE,
                0,
                Value::U32(c.rated_torque_mnm),
                Access::Const,
            )
            .insert(cia402::TORQUE_ACTUAL, 0, Value::I16(0), Access::ReadOnly)
            .insert(cia402::TARGET_VELOCITY, 0, Value::I32(0), Access::ReadWrite);
        let _ = od.set_allowed(
            cia402::MODES_OF_OPERATION,
            0,
            &[
                cia402::Mode::CyclicSyncVelocity.code().into(),
                cia402::Mode::CyclicSyncTorque.code().into(),
            ],
        );
        od
    }

    /// Live values before an SDO request is served.
    pub(crate) fn refresh(&self, od: &mut ObjectDictionary, state: &TrueState) {
        let fb = self.feedback(state);
        let c = self.core();
        let _ = od.set(cia402::STATUSWORD, 0, Value::U16(fb.statusword));
        let _ = od.set(cia402::CONTROLWORD, 0, Value::U16(c.command.controlword));
        let _ = od.set(cia402::MODES_OF_OPERATION, 0, Value::I8(c.mode));
        let _ = od.set(
            cia402::MODES_OF_OPERATION_DISPLAY,
            0,
            Value::I8(fb.mode_display),
        );
        let _ = od.set(cia402::POSITION_ACTUAL, 0, Value::I32(fb.position));
        let _ = od.set(cia402::VELOCITY_ACTUAL, 0, Value::I32(fb.velocity));
        let _ = od.set(cia402::TORQUE_ACTUAL, 0, Value::I16(fb.torque));
        let _ = od.set(
            cia402::TARGET_TORQUE,
            0,
            Value::I16(c.command.target_torque),
        );
        let _ = od.set(
            cia402::TARGET_VELOCITY,
            0,
            Value::I32(c.command.target_velocity),
        );
    }

    /// An SDO download succeeded: act on it.
    pub(crate) fn written(&mut self, od: &ObjectDictionary, index: u16, sub: u8) {
        let mut c = self.core();
        match (index, od.get(index, sub)) {
            (cia402::CONTROLWORD, Some(Value::U16(cw))) => c.apply_controlword(cw),
            (cia402::MODES_OF_OPERATION, Some(Value::I8(m))) => c.set_mode(m),
            (cia402::TARGET_TORQUE, Some(Value::I16(t))) => c.command.target_torque = t,
            (cia402::TARGET_VELOCITY, Some(Value::I32(v))) => c.command.target_velocity = v,
            _ => {}
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use cia402::controlword as cw;

    fn core() -> DriveCore {
        let mut c = DriveCore::new(DriveNodeConfig::default());
        c.powered = true;
        c
    }

    #[test]
    fn no_torque_until_operation_enabled() {
        let mut c = core();
        c.command.target_torque = 500; // 1 N·m of 2
        for word in [cw::SHUTDOWN, cw::SWITCH_ON] {
            c.apply_controlword(word);
            assert_eq!(c.output_torque(0.0, 1e-3), 0.0, "{:?}", c.sm.state());
        }
        c.apply_controlword(cw::ENABLE_OPERATION);
        assert_eq!(c.state(), Some(DriveState::OperationEnabled));
        assert!((c.output_torque(0.0, 1e-3) - 1.0).abs() < 1e-12);
        c.powered = false;
        assert_eq!(c.output_torque(0.0, 1e-3), 0.0);
    }

    #[test]
    fn quick_stop_brakes_against_the_rate_then_stops() {
        let mut c = core();
        c.command.target_torque = 500;
        for word in [
            cw::SHUTDOWN,
            cw::SWITCH_ON,
            cw::ENABLE_OPERATION,
            cw::QUICK_STOP,
        ] {
            c.apply_controlword(word);
        }
        assert_eq!(c.state(), Some(DriveState::QuickStopActive));
        assert_eq!(c.output_torque(0.3, 1e-3), -1.0);
        assert_eq!(c.output_torque(-0.3, 1e-3), 1.0);
        assert_eq!(c.output_torque(0.001, 1e-3), 0.0);
        assert_eq!(c.state(), Some(DriveState::SwitchOnDisabled));
        assert_eq!(c.output_torque(0.3, 1e-3), 0.0);
    }

    #[test]
    fn a_fault_cuts_the_torque_and_csv_closes_a_velocity_loop() {
        let mut c = core();
        for word in [cw::SHUTDOWN, cw::SWITCH_ON, cw::ENABLE_OPERATION] {
            c.apply_controlword(word);
        }
        c.set_mode(9);
        c.command.target_velocity = 1000; // 1 rad/s
        let t = c.output_torque(0.0, 1e-3);
        assert!((t - (5.0 + 20.0 * 1e-3)).abs() < 1e-12, "{t}");
        c.set_mode(3);
        assert_eq!(c.refused_modes, 1);
        assert_eq!(c.mode, 9);
        c.sm.raise_fault();
        assert_eq!(c.output_torque(0.0, 1e-3), 0.0);
        assert_eq!(c.state(), Some(DriveState::Fault));
    }
}
