//! CiA 402 drive profile: controlword 0x6040, statusword 0x6041 and the power state machine, on
//! both sides: [`Drive`] is the drive's state machine (for the virtual drive), [`Master`] finds
//! the controlword that moves a drive from any state towards a goal (operation enabled, quick
//! stop, disabled). Also the modes of operation, the default PDO mappings of the objects the
//! bench uses, and per-mille torque conversions.

use crate::pdo::{MappedValue, PdoMapping, sign_extend};
use crate::sdo::{Access, ObjectDictionary, Value};
use crate::{Error, Result};

/// Controlword (UNSIGNED16).
pub const CONTROLWORD: u16 = 0x6040;
/// Statusword (UNSIGNED16).
pub const STATUSWORD: u16 = 0x6041;
/// Quick stop option code (INTEGER16).
pub const QUICK_STOP_OPTION: u16 = 0x605A;
/// Modes of operation (INTEGER8).
pub const MODES_OF_OPERATION: u16 = 0x6060;
/// Modes of operation display (INTEGER8).
pub const MODES_OF_OPERATION_DISPLAY: u16 = 0x6061;
/// Position actual value (INTEGER32).
pub const POSITION_ACTUAL: u16 = 0x6064;
/// Velocity actual value (INTEGER32).
pub const VELOCITY_ACTUAL: u16 = 0x606C;
/// Target torque, per mille of rated torque (INTEGER16).
pub const TARGET_TORQUE: u16 = 0x6071;
/// Rated torque in mN·m (UNSIGNED32).
pub const RATED_TORQUE: u16 = 0x6076;
/// Torque actual value, per mille of rated torque (INTEGER16).
pub const TORQUE_ACTUAL: u16 = 0x6077;
/// Target velocity (INTEGER32).
pub const TARGET_VELOCITY: u16 = 0x60FF;

/// Default RPDO1: controlword, target torque, modes of operation.
pub const DEFAULT_RPDO1: [u32; 3] = [0x6040_0010, 0x6071_0010, 0x6060_0008];
/// Default RPDO2: controlword, target velocity.
pub const DEFAULT_RPDO2: [u32; 2] = [0x6040_0010, 0x60FF_0020];
/// Default TPDO1: statusword, torque actual, modes of operation display.
pub const DEFAULT_TPDO1: [u32; 3] = [0x6041_0010, 0x6077_0010, 0x6061_0008];
/// Default TPDO2: position actual, velocity actual.
pub const DEFAULT_TPDO2: [u32; 2] = [0x6064_0020, 0x606C_0020];

/// Controlword values of the device-control commands.
pub mod controlword {
    /// Shutdown: to ready to switch on.
    pub const SHUTDOWN: u16 = 0x06;
    /// Switch on (also disable operation): to switched on.
    pub const SWITCH_ON: u16 = 0x07;
    /// Enable operation (switch on + enable operation): to operation enabled.
    pub const ENABLE_OPERATION: u16 = 0x0F;
    /// Disable voltage: to switch on disabled.
    pub const DISABLE_VOLTAGE: u16 = 0x00;
    /// Quick stop.
    pub const QUICK_STOP: u16 = 0x02;
    /// Fault reset (acts on the rising edge of bit 7).
    pub const FAULT_RESET: u16 = 0x80;
}

/// A device-control command decoded from bits 0–3 and 7 of a controlword.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Command {
    /// Shutdown (x110).
    Shutdown,
    /// Switch on / disable operation (0111).
    SwitchOn,
    /// Enable operation (1111).
    EnableOperation,
    /// Disable voltage (xx0x).
    DisableVoltage,
    /// Quick stop (x01x).
    QuickStop,
    /// Fault reset (rising edge of bit 7).
    FaultReset,
}

impl Command {
    /// The command in `cw`, given the previous controlword (for the fault-reset edge).
    pub fn decode(cw: u16, previous: u16) -> Self {
        if cw & 0x80 != 0 && previous & 0x80 == 0 {
            Self::FaultReset
        } else if cw & 0x02 == 0 {
            Self::DisableVoltage
        } else if cw & 0x04 == 0 {
            Self::QuickStop
        } else if cw & 0x01 == 0 {
            Self::Shutdown
        } else if cw & 0x08 == 0 {
            Self::SwitchOn
        } else {
            Self::EnableOperation
        }
    }
}

/// The states of the CiA 402 power state machine.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum DriveState {
    /// Not ready to switch on (initialising).
    NotReadyToSwitchOn,
    /// Switch on disabled.
    SwitchOnDisabled,
    /// Ready to switch on.
    ReadyToSwitchOn,
    /// Switched on.
    SwitchedOn,
    /// Operation enabled.
    OperationEnabled,
    /// Quick stop active.
    QuickStopActive,
    /// Fault reaction active.
    FaultReactionActive,
    /// Fault.
    Fault,
}

/// Every state, for tests and tables.
pub const ALL_STATES: [DriveState; 8] = [
    DriveState::NotReadyToSwitchOn,
    DriveState::SwitchOnDisabled,
    DriveState::ReadyToSwitchOn,
    DriveState::SwitchedOn,
    DriveState::OperationEnabled,
    DriveState::QuickStopActive,
    DriveState::FaultReactionActive,
    DriveState::Fault,
];

impl DriveState {
    /// Decodes a statusword with the CiA 402 masks (0x4F / 0x6F).
    pub fn from_statusword(sw: u16) -> Result<Self> {
        Ok(match (sw & 0x4F, sw & 0x6F) {
            (0x00, _) => Self::NotReadyToSwitchOn,
            (0x40, _) => Self::SwitchOnDisabled,
            (_, 0x21) => Self::ReadyToSwitchOn,
            (_, 0x23) => Self::SwitchedOn,
            (_, 0x27) => Self::OperationEnabled,
            (_, 0x07) => Self::QuickStopActive,
            (0x0F, _) => Self::FaultReactionActive,
            (0x08, _) => Self::Fault,
            _ => return Err(Error::Statusword(sw)),
        })
    }

    /// The state bits (0–3, 5, 6) of the statusword.
    pub fn statusword_bits(self) -> u16 {
        match self {
            Self::NotReadyToSwitchOn => 0x00,
            Self::SwitchOnDisabled => 0x40,
            Self::ReadyToSwitchOn => 0x21,
            Self::SwitchedOn => 0x23,
            Self::OperationEnabled => 0x27,
            Self::QuickStopActive => 0x07,
            Self::FaultReactionActive => 0x0F,
            Self::Fault => 0x08,
        }
    }
}

/// Statusword bit 4: voltage enabled.
pub const SW_VOLTAGE_ENABLED: u16 = 1 << 4;
/// Statusword bit 7: warning.
pub const SW_WARNING: u16 = 1 << 7;
/// Statusword bit 9: remote (controlled over the bus).
pub const SW_REMOTE: u16 = 1 << 9;
/// Statusword bit 10: target reached.
pub const SW_TARGET_REACHED: u16 = 1 << 10;
/// Statusword bit 11: internal limit active.
pub const SW_INTERNAL_LIMIT: u16 = 1 << 11;

/// What the drive does after a quick stop (a summary of option code 0x605A).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum QuickStopOption {
    /// Codes 1–4: stop, then go to switch on disabled (the default).
    #[default]
    StopThenDisable,
    /// Codes 5–8: stop and stay in quick stop active (enable operation resumes).
    StopAndStay,
}

/// The drive side of the state machine: apply controlwords, raise faults, produce the
/// statusword. The caller (the virtual drive) reports when a stop or fault reaction finished.
#[derive(Debug, Clone)]
pub struct Drive {
    state: DriveState,
    previous_cw: u16,
    quick_stop: QuickStopOption,
    fault_present: bool,
    /// Statusword bits 7–15 the application sets (warning, remote, target reached, ...).
    pub extra_status: u16,
}

impl Drive {
    /// A drive that is initialising (not ready to switch on), remote bit set.
    pub fn new(quick_stop: QuickStopOption) -> Self {
        Self {
            state: DriveState::NotReadyToSwitchOn,
            previous_cw: 0,
            quick_stop,
            fault_present: false,
            extra_status: SW_REMOTE,
        }
    }

    /// The state.
    pub fn state(&self) -> DriveState {
        self.state
    }

    /// Initialisation done (transition 1): not ready → switch on disabled.
    pub fn initialised(&mut self) {
        if self.state == DriveState::NotReadyToSwitchOn {
            self.state = DriveState::SwitchOnDisabled;
        }
    }

    /// Applies a controlword; returns the new state. Commands that have no transition from the
    /// current state leave it unchanged. A rising edge of bit 7 resets a fault in the fault
    /// state; in any other state bits 0–3 command as if bit 7 were low. Enable operation from ready to switch on does
    /// transitions 3 and 4 at once.
    pub fn apply_controlword(&mut self, cw: u16) -> DriveState {
        use Command as C;
        use DriveState as S;
        let mut cmd = Command::decode(cw, self.previous_cw);
        if cmd == C::FaultReset && self.state != S::Fault {
            // outside fault the edge means nothing; the other bits still command
            cmd = Command::decode(cw & !0x80, 0);
        }
        self.previous_cw = cw;
        self.state = match (self.state, cmd) {
            (S::Fault, C::FaultReset) if !self.fault_present => S::SwitchOnDisabled,
            (S::NotReadyToSwitchOn | S::FaultReactionActive | S::Fault, _) => self.state,
            (_, C::FaultReset) => self.state,
            (S::SwitchOnDisabled, C::Shutdown) => S::ReadyToSwitchOn,
            (S::SwitchOnDisabled, _) => S::SwitchOnDisabled,
            (S::ReadyToSwitchOn, C::SwitchOn) => S::SwitchedOn,
            (S::ReadyToSwitchOn, C::EnableOperation) => S::OperationEnabled,
            (S::ReadyToSwitchOn, C::DisableVoltage | C::QuickStop) => S::SwitchOnDisabled,
            (S::ReadyToSwitchOn, C::Shutdown) => S::ReadyToSwitchOn,
            (S::SwitchedOn, C::EnableOperation) => S::OperationEnabled,
            (S::SwitchedOn, C::Shutdown) => S::ReadyToSwitchOn,
            (S::SwitchedOn, C::DisableVoltage | C::QuickStop) => S::SwitchOnDisabled,
            (S::SwitchedOn, C::SwitchOn) => S::SwitchedOn,
            (S::OperationEnabled, C::SwitchOn) => S::SwitchedOn,
            (S::OperationEnabled, C::Shutdown) => S::ReadyToSwitchOn,
            (S::OperationEnabled, C::DisableVoltage) => S::SwitchOnDisabled,
            (S::OperationEnabled, C::QuickStop) => S::QuickStopActive,
            (S::OperationEnabled, C::EnableOperation) => S::OperationEnabled,
            (S::QuickStopActive, C::DisableVoltage) => S::SwitchOnDisabled,
            (S::QuickStopActive, C::EnableOperation)
                if self.quick_stop == QuickStopOption::StopAndStay =>
            {
                S::OperationEnabled
            }
            (S::QuickStopActive, _) => S::QuickStopActive,
        };
        self.state
    }

    /// A fault occurred (transition 13): to fault reaction active from any state. The fault
    /// stays present until [`clear_fault`](Self::clear_fault); a fault reset is refused while
    /// it is.
    pub fn raise_fault(&mut self) {
        self.fault_present = true;
        if self.state != DriveState::Fault {
            self.state = DriveState::FaultReactionActive;
        }
    }

    /// The fault condition is gone (a fault reset can now succeed).
    pub fn clear_fault(&mut self) {
        self.fault_present = false;
    }

    /// The fault reaction finished (transition 14): to fault.
    pub fn fault_reaction_done(&mut self) {
        if self.state == DriveState::FaultReactionActive {
            self.state = DriveState::Fault;
        }
    }

    /// The quick stop ramp finished: to switch on disabled (transition 12) unless the option is
    /// to stay in quick stop active.
    pub fn quick_stop_done(&mut self) {
        if self.state == DriveState::QuickStopActive
            && self.quick_stop == QuickStopOption::StopThenDisable
        {
            self.state = DriveState::SwitchOnDisabled;
        }
    }

    /// Whether the drive may apply the commanded torque or velocity: only in operation enabled.
    pub fn torque_allowed(&self) -> bool {
        self.state == DriveState::OperationEnabled
    }

    /// Whether the drive must brake on its quick stop ramp (quick stop active).
    pub fn braking(&self) -> bool {
        self.state == DriveState::QuickStopActive
    }

    /// The statusword: state bits, voltage enabled (bit 4) when the power stage is on, quick
    /// stop (bit 5, active low), and the application's `extra_status` bits 7–15.
    pub fn statusword(&self) -> u16 {
        let voltage = matches!(
            self.state,
            DriveState::ReadyToSwitchOn
                | DriveState::SwitchedOn
                | DriveState::OperationEnabled
                | DriveState::QuickStopActive
        );
        let mut sw = self.state.statusword_bits() | (self.extra_status & 0xFF80);
        if voltage {
            sw |= SW_VOLTAGE_ENABLED;
        }
        sw
    }
}

/// Where the master wants the drive.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Goal {
    /// Operation enabled (torque or velocity applied).
    OperationEnabled,
    /// Stopped: quick stop active, or switch on disabled once the drive left it, or fault (the
    /// power stage is off; the master does not reset a fault for this goal).
    QuickStop,
    /// Switch on disabled (power stage off).
    Disabled,
}

/// The master side: from the drive's statusword, the next controlword towards a goal. Keeps the
/// last controlword it gave, so a fault reset is always a rising edge of bit 7 (it sends bit 7
/// low first when needed). Send the result every cycle, e.g. in the RPDO.
#[derive(Debug, Clone)]
pub struct Master {
    goal: Goal,
    last: u16,
}

impl Master {
    /// A master heading for `goal`.
    pub fn new(goal: Goal) -> Self {
        Self { goal, last: 0 }
    }

    /// Changes the goal.
    pub fn set_goal(&mut self, goal: Goal) {
        self.goal = goal;
    }

    /// The goal.
    pub fn goal(&self) -> Goal {
        self.goal
    }

    /// Whether a drive in `state` has reached the goal.
    pub fn reached(&self, state: DriveState) -> bool {
        match self.goal {
            Goal::OperationEnabled => state == DriveState::OperationEnabled,
            Goal::QuickStop => matches!(
                state,
                DriveState::QuickStopActive | DriveState::SwitchOnDisabled | DriveState::Fault
            ),
            Goal::Disabled => state == DriveState::SwitchOnDisabled,
        }
    }

    /// The next controlword for a drive reporting `statusword`; `Err` if the statusword is no
    /// state.
    pub fn next(&mut self, statusword: u16) -> Result<u16> {
        Ok(self.next_for_state(DriveState::from_statusword(statusword)?))
    }

    /// The next controlword for a drive in `state`.
    pub fn next_for_state(&mut self, state: DriveState) -> u16 {
        use DriveState as S;
        use controlword as cw;
        let out = match (self.goal, state) {
            // automatic transitions under way: wait with bit 7 low
            (_, S::NotReadyToSwitchOn | S::FaultReactionActive) => cw::DISABLE_VOLTAGE,
            (Goal::OperationEnabled | Goal::Disabled, S::Fault) => {
                if self.last & cw::FAULT_RESET != 0 {
                    cw::DISABLE_VOLTAGE
                } else {
                    cw::FAULT_RESET
                }
            }
            (Goal::QuickStop, S::Fault) => cw::DISABLE_VOLTAGE,
            (Goal::OperationEnabled, S::SwitchOnDisabled) => cw::SHUTDOWN,
            (Goal::OperationEnabled, S::ReadyToSwitchOn) => cw::SWITCH_ON,
            (Goal::OperationEnabled, S::SwitchedOn | S::OperationEnabled) => cw::ENABLE_OPERATION,
            // leave quick stop through switch on disabled: works with every option code
            (Goal::OperationEnabled, S::QuickStopActive) => cw::DISABLE_VOLTAGE,
            (Goal::QuickStop, S::OperationEnabled | S::QuickStopActive) => cw::QUICK_STOP,
            (Goal::QuickStop, S::ReadyToSwitchOn | S::SwitchedOn | S::SwitchOnDisabled) => {
                cw::QUICK_STOP
            }
            (Goal::Disabled, _) => cw::DISABLE_VOLTAGE,
        };
        self.last = out;
        out
    }
}

/// An object dictionary with the drive objects the bench uses, for a virtual drive's SDO
/// server: controlword, target torque and velocity, modes of operation (only `modes`
/// accepted), quick stop option (the code of `quick_stop`: 2 or 6) read-write; statusword,
/// mode display, actual values and the rated torque (mN·m) read-only.
pub fn object_dictionary(
    rated_torque_mnm: u32,
    modes: &[Mode],
    quick_stop: QuickStopOption,
) -> ObjectDictionary {
    let mut od = ObjectDictionary::new();
    let qs = match quick_stop {
        QuickStopOption::StopThenDisable => 2,
        QuickStopOption::StopAndStay => 6,
    };
    od.insert(CONTROLWORD, 0, Value::U16(0), Access::ReadWrite)
        .insert(STATUSWORD, 0, Value::U16(0), Access::ReadOnly)
        .insert(QUICK_STOP_OPTION, 0, Value::I16(qs), Access::ReadWrite)
        .insert(MODES_OF_OPERATION, 0, Value::I8(0), Access::ReadWrite)
        .insert(
            MODES_OF_OPERATION_DISPLAY,
            0,
            Value::I8(0),
            Access::ReadOnly,
        )
        .insert(POSITION_ACTUAL, 0, Value::I32(0), Access::ReadOnly)
        .insert(VELOCITY_ACTUAL, 0, Value::I32(0), Access::ReadOnly)
        .insert(TARGET_TORQUE, 0, Value::I16(0), Access::ReadWrite)
        .insert(
            RATED_TORQUE,
            0,
            Value::U32(rated_torque_mnm),
            Access::ReadOnly,
        )
        .insert(TORQUE_ACTUAL, 0, Value::I16(0), Access::ReadOnly)
        .insert(TARGET_VELOCITY, 0, Value::I32(0), Access::ReadWrite);
    let mut allowed: Vec<i64> = modes.iter().map(|m| i64::from(m.code())).collect();
    // 0 = no mode selected, the power-on value
    allowed.push(0);
    // the objects were just inserted, so these cannot fail
    let _ = od.set_allowed(MODES_OF_OPERATION, 0, &allowed);
    let _ = od.set_allowed(QUICK_STOP_OPTION, 0, &[2, 6]);
    od
}

/// A torque in N·m from per mille of the rated torque (0x6076, mN·m).
pub fn torque_from_permille(permille: i16, rated_torque_mnm: u32) -> f64 {
    f64::from(permille) / 1000.0 * f64::from(rated_torque_mnm) / 1000.0
}

/// Per mille of the rated torque for a torque in N·m, rounded; `Err` if it is outside i16 or
/// the rated torque is 0.
pub fn torque_to_permille(torque_nm: f64, rated_torque_mnm: u32) -> Result<i16> {
    if rated_torque_mnm == 0 {
        return Err(Error::Config {
            key: "rated_torque".into(),
            value: "0".into(),
            allowed: "at least 1 mN·m".into(),
        });
    }
    let p = (torque_nm * 1e6 / f64::from(rated_torque_mnm)).round();
    if (f64::from(i16::MIN)..=f64::from(i16::MAX)).contains(&p) {
        Ok(p as i16)
    } else {
        Err(Error::Config {
            key: "target_torque".into(),
            value: format!("{torque_nm} N·m ({p} ‰)"),
            allowed: "within the INTEGER16 range of per mille of the rated torque".into(),
        })
    }
}

/// Modes of operation (0x6060 / 0x6061).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Deserialize)]
#[serde(try_from = "i8")]
pub enum Mode {
    /// 1: profile position.
    ProfilePosition,
    /// 2: velocity.
    Velocity,
    /// 3: profile velocity.
    ProfileVelocity,
    /// 4: profile torque.
    ProfileTorque,
    /// 6: homing.
    Homing,
    /// 7: interpolated position.
    InterpolatedPosition,
    /// 8: cyclic synchronous position.
    CyclicSyncPosition,
    /// 9: cyclic synchronous velocity.
    CyclicSyncVelocity,
    /// 10: cyclic synchronous torque.
    CyclicSyncTorque,
}

impl Mode {
    /// The code.
    pub fn code(self) -> i8 {
        match self {
            Self::ProfilePosition => 1,
            Self::Velocity => 2,
            Self::ProfileVelocity => 3,
            Self::ProfileTorque => 4,
            Self::Homing => 6,
            Self::InterpolatedPosition => 7,
            Self::CyclicSyncPosition => 8,
            Self::CyclicSyncVelocity => 9,
            Self::CyclicSyncTorque => 10,
        }
    }
}

impl TryFrom<i8> for Mode {
    type Error = Error;
    fn try_from(v: i8) -> Result<Self> {
        Ok(match v {
            1 => Self::ProfilePosition,
            2 => Self::Velocity,
            3 => Self::ProfileVelocity,
            4 => Self::ProfileTorque,
            6 => Self::Homing,
            7 => Self::InterpolatedPosition,
            8 => Self::CyclicSyncPosition,
            9 => Self::CyclicSyncVelocity,
            10 => Self::CyclicSyncTorque,
            other => return Err(Error::Mode(other)),
        })
    }
}

/// What the master commands through the RPDOs. Fields that no received RPDO maps keep their
/// value.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct DriveCommand {
    /// Controlword 0x6040.
    pub controlword: u16,
    /// Target torque 0x6071, per mille of rated torque.
    pub target_torque: i16,
    /// Target velocity 0x60FF.
    pub target_velocity: i32,
    /// Modes of operation 0x6060 (raw).
    pub mode: i8,
}

/// What the drive reports through the TPDOs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct DriveFeedback {
    /// Statusword 0x6041.
    pub statusword: u16,
    /// Position actual 0x6064.
    pub position: i32,
    /// Velocity actual 0x606C.
    pub velocity: i32,
    /// Torque actual 0x6077, per mille.
    pub torque: i16,
    /// Modes of operation display 0x6061 (raw).
    pub mode_display: i8,
}

fn bits_of(mapping: &PdoMapping, v: &MappedValue) -> u8 {
    mapping
        .entries()
        .iter()
        .find(|e| e.index == v.index && e.subindex == v.subindex)
        .map_or(64, |e| e.bits)
}

/// Hands each value to `set` as `(index, subindex)`, its raw bits and its value sign-extended
/// from its entry's bit length; returns how many `set` took (it returns `false` for an object
/// its type does not hold).
fn apply_mapped(
    mapping: &PdoMapping,
    values: &[MappedValue],
    mut set: impl FnMut((u16, u8), u64, i64) -> bool,
) -> usize {
    let mut used = 0;
    for v in values {
        if set(
            (v.index, v.subindex),
            v.raw,
            sign_extend(v.raw, bits_of(mapping, v)),
        ) {
            used += 1;
        }
    }
    used
}

/// A field's value for packing, with its signedness.
enum Raw {
    /// An UNSIGNEDn object (controlword, statusword).
    Unsigned(u64),
    /// An INTEGERn object.
    Signed(i64),
}

/// The raw bits of each entry of `mapping`, in order, from `lookup` (`None`: an object the
/// type does not hold, an error); `Err` too for a value that does not fit its entry.
fn raw_values_of(
    mapping: &PdoMapping,
    lookup: impl Fn((u16, u8)) -> Option<Raw>,
) -> Result<Vec<u64>> {
    mapping
        .entries()
        .iter()
        .map(|e| match lookup((e.index, e.subindex)) {
            Some(Raw::Unsigned(u)) => check_unsigned(e, u),
            Some(Raw::Signed(v)) => crate::pdo::signed_raw(*e, v),
            None => Err(Error::NoObject {
                index: e.index,
                subindex: e.subindex,
            }),
        })
        .collect()
}

impl DriveCommand {
    /// Updates the fields mapped in `values` (unpacked with `mapping`); returns how many
    /// values were used (objects this type does not hold are skipped).
    pub fn apply(&mut self, mapping: &PdoMapping, values: &[MappedValue]) -> usize {
        apply_mapped(mapping, values, |object, raw, s| {
            match object {
                (CONTROLWORD, 0) => self.controlword = raw as u16,
                (TARGET_TORQUE, 0) => self.target_torque = s as i16,
                (TARGET_VELOCITY, 0) => self.target_velocity = s as i32,
                (MODES_OF_OPERATION, 0) => self.mode = s as i8,
                _ => return false,
            }
            true
        })
    }

    /// Raw values for `mapping`, in order; `Err` for an object this type does not hold.
    pub fn raw_values(&self, mapping: &PdoMapping) -> Result<Vec<u64>> {
        raw_values_of(mapping, |object| {
            Some(match object {
                (CONTROLWORD, 0) => Raw::Unsigned(self.controlword.into()),
                (TARGET_TORQUE, 0) => Raw::Signed(self.target_torque.into()),
                (TARGET_VELOCITY, 0) => Raw::Signed(self.target_velocity.into()),
                (MODES_OF_OPERATION, 0) => Raw::Signed(self.mode.into()),
                _ => return None,
            })
        })
    }
}

impl DriveFeedback {
    /// Updates the fields mapped in `values` (unpacked with `mapping`); returns how many
    /// values were used.
    pub fn apply(&mut self, mapping: &PdoMapping, values: &[MappedValue]) -> usize {
        apply_mapped(mapping, values, |object, raw, s| {
            match object {
                (STATUSWORD, 0) => self.statusword = raw as u16,
                (POSITION_ACTUAL, 0) => self.position = s as i32,
                (VELOCITY_ACTUAL, 0) => self.velocity = s as i32,
                (TORQUE_ACTUAL, 0) => self.torque = s as i16,
                (MODES_OF_OPERATION_DISPLAY, 0) => self.mode_display = s as i8,
                _ => return false,
            }
            true
        })
    }

    /// Raw values for `mapping`, in order; `Err` for an object this type does not hold.
    pub fn raw_values(&self, mapping: &PdoMapping) -> Result<Vec<u64>> {
        raw_values_of(mapping, |object| {
            Some(match object {
                (STATUSWORD, 0) => Raw::Unsigned(self.statusword.into()),
                (POSITION_ACTUAL, 0) => Raw::Signed(self.position.into()),
                (VELOCITY_ACTUAL, 0) => Raw::Signed(self.velocity.into()),
                (TORQUE_ACTUAL, 0) => Raw::Signed(self.torque.into()),
                (MODES_OF_OPERATION_DISPLAY, 0) => Raw::Signed(self.mode_display.into()),
                _ => return None,
            })
        })
    }
}

fn check_unsigned(e: &crate::pdo::MappingEntry, u: u64) -> Result<u64> {
    if u > e.max_raw() {
        return Err(Error::PdoValueOverflow {
            index: e.index,
            subindex: e.subindex,
            value: u.into(),
            bits: e.bits,
        });
    }
    Ok(u)
}
