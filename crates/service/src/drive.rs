//! The drive writer's logic (pure): CiA 402 bring-up and the cyclic frames.
//!
//! - NMT start (all nodes) at the first cycle, and again (at most every 0.5 s) while a node's
//!   heartbeat says it is not operational (it booted again, e.g. after it vanished);
//! - each SYNC period: SYNC, then RPDO1 (controlword, target torque, mode) and, in CSV mode,
//!   RPDO2 (controlword, target velocity), with the controlword from
//!   [`ratebench_canopen::cia402::Master`] heading for the goal (operation enabled, quick stop
//!   or disabled) from the statusword the drive last reported in its TPDO;
//! - a quick stop is sent at once, outside the SYNC schedule (RPDO then SYNC), so it reaches the
//!   drive within the control cycle that commanded it.

use ratebench_canopen::NodeId;
use ratebench_canopen::cia402::{self, DriveFeedback, DriveState, Goal, Master, Mode};
use ratebench_canopen::nmt::{NmtCommand, NmtMessage, NmtState, NmtTarget};
use ratebench_canopen::pdo::{PdoId, PdoMapping};
use ratebench_canopen::sync::Sync;
use socketcan::CanFrame;

use crate::config::DriveMode;
use crate::error::ServiceError;

/// The label of a CiA 402 state in `ratebench_drive_state{state}` and `/status`.
pub fn state_label(state: Option<DriveState>) -> &'static str {
    match state {
        None => "unknown",
        Some(DriveState::NotReadyToSwitchOn) => "not_ready_to_switch_on",
        Some(DriveState::SwitchOnDisabled) => "switch_on_disabled",
        Some(DriveState::ReadyToSwitchOn) => "ready_to_switch_on",
        Some(DriveState::SwitchedOn) => "switched_on",
        Some(DriveState::OperationEnabled) => "operation_enabled",
        Some(DriveState::QuickStopActive) => "quick_stop_active",
        Some(DriveState::FaultReactionActive) => "fault_reaction_active",
        Some(DriveState::Fault) => "fault",
    }
}

/// What the drive is asked to do this cycle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DriveTarget {
    /// Where the state machine should go.
    pub goal: Goal,
    /// Torque, N·m (CST).
    pub torque_nm: f64,
    /// Velocity, rad/s (CSV).
    pub velocity_rad_s: f64,
}

/// The drive writer.
#[derive(Debug, Clone)]
pub struct DriveWriter {
    node: NodeId,
    mode: DriveMode,
    rpdo1: PdoMapping,
    rpdo2: PdoMapping,
    rated_torque_mnm: u32,
    velocity_units_per_rad_s: f64,
    master: Master,
    sync_period_us: u64,
    next_sync_us: Option<u64>,
    last_nmt_us: Option<u64>,
    sync_counter: u8,
    /// Whether the writer sends NMT start itself (false when the boot-up starts each node
    /// once it is configured).
    nmt_start: bool,
}

impl DriveWriter {
    /// A writer for the drive `node`, with SYNC every `sync_period_us`.
    pub fn new(
        node: NodeId,
        mode: DriveMode,
        rpdo1: PdoMapping,
        rpdo2: PdoMapping,
        rated_torque_mnm: u32,
        velocity_units_per_rad_s: f64,
        sync_period_us: u64,
    ) -> Self {
        DriveWriter {
            node,
            mode,
            rpdo1,
            rpdo2,
            rated_torque_mnm,
            velocity_units_per_rad_s,
            master: Master::new(Goal::Disabled),
            sync_period_us: sync_period_us.max(1),
            next_sync_us: None,
            last_nmt_us: None,
            sync_counter: 0,
            nmt_start: true,
        }
    }

    /// The writer without its NMT start: the boot-up (`[[service.can.node]]`) starts each
    /// node once it is configured, and a start sent before would run a node unconfigured.
    pub fn without_nmt_start(mut self) -> Self {
        self.nmt_start = false;
        self
    }

    /// The mode code sent in 0x6060.
    pub fn mode_code(&self) -> i8 {
        match self.mode {
            DriveMode::Cst => Mode::CyclicSyncTorque.code(),
            DriveMode::Csv => Mode::CyclicSyncVelocity.code(),
        }
    }

    /// The frames of one control cycle at `now_us`: NMT start when needed, and SYNC + RPDOs
    /// when the SYNC period is due or `urgent` (a new quick stop). Returns whether RPDOs went
    /// out.
    pub fn cycle(
        &mut self,
        now_us: u64,
        feedback: Option<&DriveFeedback>,
        nmt: Option<NmtState>,
        target: DriveTarget,
        urgent: bool,
        out: &mut Vec<CanFrame>,
    ) -> Result<bool, ServiceError> {
        let nmt_due = self.nmt_start
            && (self.last_nmt_us.is_none()
                || (nmt != Some(NmtState::Operational)
                    && self
                        .last_nmt_us
                        .is_some_and(|l| now_us.saturating_sub(l) >= 500_000)));
        if nmt_due {
            let msg = NmtMessage {
                command: NmtCommand::Start,
                target: NmtTarget::All,
            };
            out.push(msg.encode()?);
            self.last_nmt_us = Some(now_us);
        }
        let due = self.next_sync_us.is_none_or(|t| now_us >= t);
        if !(due || urgent) {
            return Ok(false);
        }
        if due {
            let next = self.next_sync_us.unwrap_or(now_us) + self.sync_period_us;
            // After a stall, do not send a burst: the next SYNC is one period from now.
            self.next_sync_us = Some(if next <= now_us {
                now_us + self.sync_period_us
            } else {
                next
            });
        }
        self.master.set_goal(target.goal);
        let state = feedback.and_then(|f| DriveState::from_statusword(f.statusword).ok());
        let quick = target.goal == Goal::QuickStop;
        let controlword = match state {
            // A quick stop is commanded as such (0x02) whatever the drive reports: a faulted
            // drive ignores it, any other one stops.
            _ if quick => {
                if let Some(s) = state {
                    self.master.next_for_state(s);
                }
                cia402::controlword::QUICK_STOP
            }
            Some(s) => self.master.next_for_state(s),
            // Nothing heard from the drive yet: ask for nothing (disable voltage).
            None => cia402::controlword::DISABLE_VOLTAGE,
        };
        let enabled = state == Some(DriveState::OperationEnabled) && !quick;
        let torque = if enabled && self.mode == DriveMode::Cst {
            cia402::torque_to_permille(target.torque_nm, self.rated_torque_mnm)?
        } else {
            0
        };
        let velocity = if enabled && self.mode == DriveMode::Csv {
            let v = (target.velocity_rad_s * self.velocity_units_per_rad_s).round();
            v.clamp(f64::from(i32::MIN), f64::from(i32::MAX)) as i32
        } else {
            0
        };
        let cmd = cia402::DriveCommand {
            controlword,
            target_torque: torque,
            target_velocity: velocity,
            mode: self.mode_code(),
        };
        let mut pdos = Vec::with_capacity(2);
        let id1 = PdoId::rpdo(1, self.node)?.cob_id();
        pdos.push(
            self.rpdo1
                .pack_frame::<CanFrame>(id1, &cmd.raw_values(&self.rpdo1)?)?,
        );
        if self.mode == DriveMode::Csv {
            let id2 = PdoId::rpdo(2, self.node)?.cob_id();
            pdos.push(
                self.rpdo2
                    .pack_frame::<CanFrame>(id2, &cmd.raw_values(&self.rpdo2)?)?,
            );
        }
        self.sync_counter = self.sync_counter.wrapping_add(1);
        let sync: CanFrame = Sync { counter: None }.encode()?;
        if urgent && !due {
            out.extend(pdos);
            out.push(sync);
        } else {
            out.push(sync);
            out.extend(pdos);
        }
        Ok(true)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use embedded_can::Frame as _;
    use ratebench_canopen::cia402::{Drive, QuickStopOption};
    use ratebench_canopen::standard_data_id as id;

    fn writer(mode: DriveMode) -> DriveWriter {
        let d = crate::config::DriveConfig::default();
        DriveWriter::new(
            NodeId::new(1).unwrap(),
            mode,
            PdoMapping::from_raw(&d.rpdo1).unwrap(),
            PdoMapping::from_raw(&d.rpdo2).unwrap(),
            2000,
            1000.0,
            1000,
        )
    }

    fn rpdo1(frames: &[CanFrame]) -> cia402::DriveCommand {
        let f = frames
            .iter()
            .find(|f| ratebench_canopen::standard_data_id(*f) == Some(0x201))
            .expect("an RPDO1");
        let m = PdoMapping::from_raw(&cia402::DEFAULT_RPDO1).unwrap();
        let mut cmd = cia402::DriveCommand::default();
        cmd.apply(&m, &m.unpack(f).unwrap());
        cmd
    }

    #[test]
    fn brings_a_drive_to_operation_enabled_and_sends_the_torque() {
        let mut w = writer(DriveMode::Cst);
        let mut drive = Drive::new(QuickStopOption::default());
        drive.initialised();
        let target = DriveTarget {
            goal: Goal::OperationEnabled,
            torque_nm: 0.5,
            velocity_rad_s: 0.0,
        };
        let mut t = 0;
        let mut out = Vec::new();
        for _ in 0..10 {
            out.clear();
            let fb = DriveFeedback {
                statusword: drive.statusword(),
                ..Default::default()
            };
            w.cycle(
                t,
                Some(&fb),
                Some(NmtState::Operational),
                target,
                false,
                &mut out,
            )
            .unwrap();
            if t == 0 {
                assert_eq!(id(&out[0]).unwrap(), 0x000, "NMT start first");
                assert_eq!(out[0].data(), &[0x01, 0x00]);
            }
            let cmd = rpdo1(&out);
            assert_eq!(cmd.mode, 10);
            drive.apply_controlword(cmd.controlword);
            if drive.state() == DriveState::OperationEnabled && fb.statusword & 0x6F == 0x27 {
                assert_eq!(cmd.target_torque, 250, "0.5 N·m of 2 N·m is 250 ‰");
            } else {
                assert_eq!(cmd.target_torque, 0, "no torque before operation enabled");
            }
            t += 1000;
        }
        assert_eq!(drive.state(), DriveState::OperationEnabled);
    }

    #[test]
    fn quick_stop_goes_out_at_once_with_no_torque() {
        let mut w = writer(DriveMode::Csv);
        let mut out = Vec::new();
        let fb = DriveFeedback {
            statusword: DriveState::OperationEnabled.statusword_bits(),
            ..Default::default()
        };
        let run = DriveTarget {
            goal: Goal::OperationEnabled,
            torque_nm: 0.0,
            velocity_rad_s: 1.5,
        };
        w.cycle(
            0,
            Some(&fb),
            Some(NmtState::Operational),
            run,
            false,
            &mut out,
        )
        .unwrap();
        assert_eq!(out.len(), 4, "NMT, SYNC, RPDO1, RPDO2: {out:?}");
        out.clear();
        // 100 µs later: not due, nothing.
        w.cycle(
            100,
            Some(&fb),
            Some(NmtState::Operational),
            run,
            false,
            &mut out,
        )
        .unwrap();
        assert!(out.is_empty());
        let stop = DriveTarget {
            goal: Goal::QuickStop,
            ..run
        };
        w.cycle(
            200,
            Some(&fb),
            Some(NmtState::Operational),
            stop,
            true,
            &mut out,
        )
        .unwrap();
        let cmd = rpdo1(&out);
        assert_eq!(cmd.controlword, cia402::controlword::QUICK_STOP);
        assert_eq!(out.last().and_then(id), Some(0x080), "SYNC after");
        let v = out
            .iter()
            .find(|f| id(*f) == Some(0x301))
            .expect("RPDO2 in CSV");
        assert_eq!(&v.data()[2..6], &[0, 0, 0, 0], "no velocity on quick stop");
    }
}
