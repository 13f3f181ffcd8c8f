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

use ratebench_canopen::NodeId;
use ratebench_canopen::cia402::{
    self, Drive, DriveCommand, DriveFeedback, DriveState, QuickStopOption,
};
use ratebench_canopen::pdo::{
    Mappable, MappedValue, PdoId, PdoKind, PdoMapping, PdoParams, PdoSet,
};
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
    /// A fault reset took the drive out of fault (the node sends EMCY 0x0000).
    fault_reset: bool,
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
            fault_reset: false,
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
        self.fault_reset = false;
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
        let before = self.sm.state();
        let after = self.sm.apply_controlword(cw);
        if before == DriveState::Fault && after != DriveState::Fault {
            self.fault_reset = true;
        }
    }

    /// Whether the mode is CST or CSV (the drive follows the target every cycle).
    fn cyclic_mode(&self) -> bool {
        self.mode == cia402::Mode::CyclicSyncTorque.code()
            || self.mode == cia402::Mode::CyclicSyncVelocity.code()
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

/// Statusword bit 12 in the cyclic synchronous modes: 1 = the drive follows the command value
/// (0 = target ignored).
pub(crate) const SW_FOLLOWING: u16 = 1 << 12;

/// Supported drive modes 0x6502: bit 8 CSV, bit 9 CST.
pub(crate) const SUPPORTED_MODES: u32 = (1 << 8) | (1 << 9);

/// The drive's CANopen side: RPDOs in (applied at once, or at the next SYNC for a synchronous
/// transmission type), TPDO values, the objects it serves over SDO.
pub(crate) struct DriveRole {
    core: Arc<Mutex<DriveCore>>,
    /// Synchronous RPDOs received since the last SYNC, applied at the next one (the last of each
    /// RPDO wins).
    pending: [Option<(PdoMapping, Vec<MappedValue>)>; 4],
    /// RPDOs that did not decode (too short).
    pub(crate) bad_rpdos: u64,
}

impl DriveRole {
    pub(crate) fn new(core: Arc<Mutex<DriveCore>>) -> Self {
        DriveRole {
            core,
            pending: Default::default(),
            bad_rpdos: 0,
        }
    }

    fn core(&self) -> MutexGuard<'_, DriveCore> {
        self.core.lock().unwrap_or_else(|e| e.into_inner())
    }

    pub(crate) fn config(&self) -> DriveNodeConfig {
        self.core().config.clone()
    }

    /// The PDOs at power-on: RPDO1/2 and TPDO1/2 as configured, 3 and 4 not valid.
    pub(crate) fn pdo_set(&self, node: NodeId) -> Result<PdoSet, DeviceError> {
        let c = self.config();
        let mappable = [
            (cia402::CONTROLWORD, 16, false, true),
            (cia402::TARGET_TORQUE, 16, false, true),
            (cia402::MODES_OF_OPERATION, 8, false, true),
            (cia402::TARGET_VELOCITY, 32, false, true),
            (cia402::STATUSWORD, 16, true, false),
            (cia402::TORQUE_ACTUAL, 16, true, false),
            (cia402::MODES_OF_OPERATION_DISPLAY, 8, true, false),
            (cia402::POSITION_ACTUAL, 32, true, false),
            (cia402::VELOCITY_ACTUAL, 32, true, false),
        ]
        .map(|(index, bits, tpdo, rpdo)| Mappable {
            index,
            subindex: 0,
            bits,
            tpdo,
            rpdo,
        })
        .to_vec();
        let mut set = PdoSet::new(node, mappable);
        let err = |e| DeviceError::protocol("drive", e);
        for (k, m) in [(1u8, &c.rpdo1), (2, &c.rpdo2)] {
            let id = PdoId::rpdo(k, node).map_err(err)?.cob_id();
            let mut p = PdoParams::valid(id, c.rpdo_transmission, m);
            p.event_timer_ms = c.rpdo_timeout_ms;
            set.set(PdoKind::Rpdo, k, p).map_err(err)?;
        }
        for (k, m) in [(1u8, &c.tpdo1), (2, &c.tpdo2)] {
            let id = PdoId::tpdo(k, node).map_err(err)?.cob_id();
            set.set(PdoKind::Tpdo, k, PdoParams::valid(id, c.transmission, m))
                .map_err(err)?;
        }
        Ok(set)
    }

    pub(crate) fn reset(&mut self) {
        self.core().reset();
        self.pending = Default::default();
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

    /// The action of 0x6007 on a lost connection: 1 fault (the caller raises it), 2 disable
    /// voltage, 3 quick stop; 0 nothing.
    pub(crate) fn abort_connection(&mut self, option: i16) {
        let mut c = self.core();
        match option {
            1 => c.sm.raise_fault(),
            2 => {
                c.sm.apply_controlword(cia402::controlword::DISABLE_VOLTAGE);
            }
            3 => {
                c.sm.apply_controlword(cia402::controlword::QUICK_STOP);
            }
            _ => {}
        }
    }

    /// Whether a fault reset took the drive out of fault since the last call.
    pub(crate) fn take_fault_reset(&mut self) -> bool {
        std::mem::take(&mut self.core().fault_reset)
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
        let mut statusword = c.sm.statusword();
        if c.sm.state() == DriveState::OperationEnabled && c.cyclic_mode() {
            statusword |= SW_FOLLOWING;
        }
        DriveFeedback {
            statusword,
            // The 32-bit position counter wraps.
            position: units.rem_euclid(1 << 32) as u32 as i32,
            velocity,
            torque,
            mode_display: c.mode,
        }
    }

    /// The raw values of a TPDO's mapping.
    pub(crate) fn tpdo_values(
        &self,
        mapping: &PdoMapping,
        state: &TrueState,
    ) -> ratebench_canopen::Result<Vec<u64>> {
        self.feedback(state).raw_values(mapping)
    }

    /// A SYNC: the synchronous RPDOs received since the last one take effect.
    pub(crate) fn on_sync(&mut self) {
        for p in std::mem::take(&mut self.pending).into_iter().flatten() {
            self.apply(&p.0, &p.1);
        }
    }

    /// An RPDO frame on `id`: `Some(number)` if it is one of the valid RPDOs (decoded or not).
    pub(crate) fn on_frame(&mut self, pdos: &PdoSet, id: u16, frame: &CanFrame) -> Option<u8> {
        let (k, p) = pdos
            .rpdos()
            .iter()
            .enumerate()
            .find(|(_, p)| p.is_valid() && p.can_id() == id)?;
        let Ok(m) = p.pdo_mapping() else {
            return Some(k as u8 + 1);
        };
        let values = match m.unpack(frame) {
            Ok(v) => v,
            Err(e) => {
                self.bad_rpdos += 1;
                tracing::debug!(device = "drive", "RPDO refused: {e}");
                return Some(k as u8 + 1);
            }
        };
        if p.is_synchronous() {
            self.pending[k] = Some((m, values));
        } else {
            self.apply(&m, &values);
        }
        Some(k as u8 + 1)
    }

    fn apply(&mut self, m: &PdoMapping, values: &[MappedValue]) {
        let mut c = self.core();
        let mut cmd = c.command;
        cmd.apply(m, values);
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
            .insert(ERROR_CODE, 0, Value::U16(0), Access::ReadOnly)
            .insert(
                ABORT_CONNECTION_OPTION,
                0,
                Value::I16(c.config.abort_connection_option),
                Access::ReadWrite,
            )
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
            .insert(cia402::TARGET_VELOCITY, 0, Value::I32(0), Access::ReadWrite)
            .insert(
                SUPPORTED_DRIVE_MODES,
                0,
                Value::U32(SUPPORTED_MODES),
                Access::Const,
            );
        let _ = od.set_allowed(
            cia402::MODES_OF_OPERATION,
            0,
            &[
                cia402::Mode::CyclicSyncVelocity.code().into(),
                cia402::Mode::CyclicSyncTorque.code().into(),
            ],
        );
        let _ = od.set_allowed(ABORT_CONNECTION_OPTION, 0, &[0, 1, 2, 3]);
        od
    }

    /// Live values before an SDO request is served; `error_code` is 0x603F.
    pub(crate) fn refresh(&self, od: &mut ObjectDictionary, state: &TrueState, error_code: u16) {
        let fb = self.feedback(state);
        let c = self.core();
        let _ = od.set(cia402::STATUSWORD, 0, Value::U16(fb.statusword));
        let _ = od.set(ERROR_CODE, 0, Value::U16(error_code));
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

/// Error code 0x603F (UNSIGNED16): the code of the last fault, 0 when none.
pub(crate) const ERROR_CODE: u16 = 0x603F;
/// Abort connection option code 0x6007 (INTEGER16).
pub(crate) const ABORT_CONNECTION_OPTION: u16 = 0x6007;
/// Supported drive modes 0x6502 (UNSIGNED32).
pub(crate) const SUPPORTED_DRIVE_MODES: u16 = 0x6502;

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
