//! The control task: each period it gathers a [`Snapshot`] of the store and the live state,
//! lets [`decide`] decide, then emits the decision: the drive's frames, the metrics and the
//! status. It runs on a dedicated thread or on tokio's timer ([`super::timing`]).

use std::sync::Arc;
use std::sync::mpsc as std_mpsc;
use std::time::Duration;

use ratebench_canopen::NodeId;
use ratebench_canopen::cia402::{DriveState, torque_from_permille};
use ratebench_canopen::heartbeat::HeartbeatEvent;
use ratebench_core::Channel;
use socketcan::CanFrame;
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;

use super::decide::{Decision, Snapshot, State, bus_nmt, decide};
use super::drive_error::ErrorTrack;
use super::shared::{Answer, Envelope, ProfileSummary, Published, Shared, lock, segment_kind};
use crate::config::Settings;
use crate::controller::Controller;
use crate::drive::{DriveTarget, DriveWriter, state_label};
use crate::error::ServiceError;
use crate::safety::{QuickStopReason, Supervisor};
use crate::samples::seconds;
use crate::stats::LoopStats;

/// What a run did, returned when it ends.
#[derive(Debug, Clone, PartialEq)]
pub struct RunReport {
    /// Control cycles run.
    pub cycles: u64,
    /// Quick stops commanded.
    pub quick_stops: u64,
    /// Each quick stop: s since the start, and why.
    pub quick_stop_reasons: Vec<(f64, QuickStopReason)>,
    /// Whether the drive was disabled at the end (or there is no drive).
    pub drive_disabled: bool,
    /// Recorder entries dropped.
    pub record_dropped: u64,
    /// The control loop's timing.
    pub loop_stats: LoopStats,
}

/// The control loop: one [`ControlCore::cycle`] per period.
pub(super) struct ControlCore {
    shared: Arc<Shared>,
    state: State,
    writer: DriveWriter,
    requests: std_mpsc::Receiver<Envelope>,
    /// Where to send the answers to this cycle's requests, in order.
    replies: Vec<Option<tokio::sync::oneshot::Sender<Answer>>>,
    /// Where to send the answer of the fault reset under way.
    waiting_resets: Vec<tokio::sync::oneshot::Sender<Answer>>,
    /// The drive's error, from its EMCYs and its 0x603F.
    drive_error: ErrorTrack,
    out: mpsc::Sender<CanFrame>,
    /// Cancelled when shutdown is requested: the loop then stops the table and ends.
    stop: CancellationToken,
    drive_node: NodeId,
    rated_torque_mnm: u32,
    configured: [bool; 4],
    last_start: Option<std::time::Instant>,
    last_seq: u64,
    cycles: u64,
    quick_stops: u64,
    frames: Vec<CanFrame>,
    out_full_logged: bool,
    /// Whether the drive is lost and that was logged (one line per loss).
    lost_logged: bool,
    /// The heartbeat timeout, µs (`heartbeat_timeout_s`): the drive is lost when its heartbeat
    /// timed out and no TPDO came for half of it.
    drive_lost_after_us: u64,
    stats: LoopStats,
    /// The newest receipt of an estimate not yet followed by a command, µs.
    pending_frame_us: Option<u64>,
    /// The fresh rate's filter, fed with every gyro sample (`None`: no usable gyro).
    fresh: Option<super::fresh::FreshFilter>,
    /// The fresh rate's newest sample already counted in `pending_frame_us`, µs.
    last_fresh_us: Option<u64>,
    /// The fresh filter's refused samples already counted in the metric.
    fresh_refused: u64,
    /// The acceleration limit, rad/s² (the fresh rate's agreement with the window estimate).
    max_accel_rad_s2: f64,
    reasons: Vec<(f64, QuickStopReason)>,
    /// The window in force and the windows passed over since.
    in_force: InForce,
    /// The control window acted on last, counted in `pending_frame_us` (its seq).
    last_control_seq: u64,
    /// The control window in force.
    control_in_force: super::control_window::ControlInForce,
    /// `ratebench_control_cycles_by_source_total`, one per [`crate::metrics::RATE_SOURCES`].
    source_cycles: [prometheus::IntCounter; 4],
}

/// The window the loop acts on, and the run of windows passed over since it.
#[derive(Debug, Default)]
struct InForce {
    /// The newest window acted on: the newest published whose uncertainty is within the
    /// bound (or that has no fused rate, which the supervisor sees as no estimate).
    acted: Option<Published>,
    /// The newest window passed over as too uncertain since `acted`, and how many were.
    passed_over: Option<(u64, u64)>,
}

impl ControlCore {
    /// The loop of `settings`, reading `shared`, taking `requests`, queuing frames on `out`
    /// (when `has_drive`), stopping once `stop` is cancelled.
    pub(super) fn new(
        settings: &Settings,
        shared: Arc<Shared>,
        requests: std_mpsc::Receiver<Envelope>,
        out: mpsc::Sender<CanFrame>,
        has_drive: bool,
        stop: CancellationToken,
    ) -> Result<Self, ServiceError> {
        let c = settings.service.control;
        let sync_hz = settings
            .service
            .can
            .as_ref()
            .map_or(c.rate_hz, |can| can.sync_rate_hz);
        let pdos = &settings.drive_pdos;
        let controller = Controller::new(
            c,
            settings.service.drive.mode,
            settings.profile.clone(),
            0.0,
            0.0,
        );
        let source_cycles = crate::metrics::RATE_SOURCES.map(|source| {
            shared
                .metrics
                .control_cycles_by_source
                .with_label_values(&[source])
        });
        let writer = DriveWriter::new(
            settings.drive_node,
            settings.service.drive.mode,
            pdos[0].clone(),
            pdos[1].clone(),
            settings.rated_torque_mnm,
            settings.service.drive.velocity_units_per_rad_s,
            (1e6 / sync_hz).round() as u64,
        );
        let boots = settings
            .service
            .can
            .as_ref()
            .is_some_and(|can| !can.node.is_empty());
        let writer = if boots {
            writer.without_nmt_start()
        } else {
            writer
        };
        Ok(ControlCore {
            state: State::new(
                controller,
                Supervisor::new(&c),
                has_drive,
                c.stop_timeout_s,
                settings.bench.encoder_systematic.clone(),
            ),
            writer,
            shared,
            requests,
            replies: Vec::new(),
            waiting_resets: Vec::new(),
            drive_error: ErrorTrack::default(),
            out,
            stop,
            drive_node: settings.drive_node,
            rated_torque_mnm: settings.rated_torque_mnm,
            configured: Channel::ALL.map(|ch| settings.bench.channels.has(ch)),
            last_start: None,
            last_seq: 0,
            cycles: 0,
            quick_stops: 0,
            frames: Vec::with_capacity(8),
            out_full_logged: false,
            lost_logged: false,
            drive_lost_after_us: (settings.service.heartbeat_timeout_s * 1e6).round() as u64,
            pending_frame_us: None,
            fresh: fresh_filter(settings),
            last_fresh_us: None,
            fresh_refused: 0,
            max_accel_rad_s2: c.max_accel_rad_s2,
            reasons: Vec::new(),
            in_force: InForce::default(),
            last_control_seq: 0,
            control_in_force: Default::default(),
            source_cycles,
            stats: LoopStats {
                period_s: c.period_s(),
                ..LoopStats::default()
            },
        })
    }

    /// One cycle started at `start` (`missed`: more than a period late); `Some(report)` when
    /// the service is done.
    pub(super) fn cycle(&mut self, start: std::time::Instant, missed: bool) -> Option<RunReport> {
        self.time(start, missed);
        let snapshot = self.gather();
        let decision = decide(&snapshot, &mut self.state);
        for (reply, answer) in self.replies.drain(..).zip(&decision.answers) {
            match (reply, answer) {
                // The handler may have given up waiting: nobody to tell.
                (Some(reply), Some(answer)) => drop(reply.send(answer.clone())),
                // Answered when the fault reset ends.
                (Some(reply), None) => self.waiting_resets.push(reply),
                (None, _) => {}
            }
        }
        if let Some(answer) = &decision.reset_done {
            for reply in self.waiting_resets.drain(..) {
                let _ = reply.send(answer.clone());
            }
        }
        for reason in &decision.new_quick_stops {
            self.count_quick_stop(*reason);
        }
        let commanded = self.send(&snapshot, &decision);
        self.publish(&snapshot, &decision, commanded);
        let compute = start.elapsed().as_secs_f64();
        self.shared.metrics.control_compute.observe(compute);
        self.stats.compute.observe(compute);
        decision.done.map(|drive_disabled| RunReport {
            cycles: self.cycles,
            quick_stops: self.quick_stops,
            quick_stop_reasons: std::mem::take(&mut self.reasons),
            drive_disabled,
            record_dropped: 0,
            loop_stats: std::mem::take(&mut self.stats),
        })
    }

    /// The loop's timing: the period since the last cycle, and the deadline misses.
    fn time(&mut self, start: std::time::Instant, missed: bool) {
        let m = &self.shared.metrics;
        if let Some(last) = self.last_start {
            let p = start.saturating_duration_since(last).as_secs_f64();
            m.loop_period.observe(p);
            self.stats.period.observe(p);
        }
        self.last_start = Some(start);
        if missed {
            m.deadline_misses.inc();
            self.stats.deadline_misses += 1;
        }
        self.cycles += 1;
    }
}

impl InForce {
    /// The window the cycle acts on, given the newest published: that one, unless its fused
    /// uncertainty is above the bound of `supervisor`; then the last one acted on stays in
    /// force (its age grows, so the supervisor stops the table once it is older than
    /// `estimate_timeout_s`). Each window passed over is counted in `passed_over_total`; the
    /// first of a run is logged, the run's length when it ends.
    fn update(
        &mut self,
        supervisor: &Supervisor,
        newest: Option<Published>,
        passed_over_total: &prometheus::IntCounter,
    ) -> Option<Published> {
        let p = newest?;
        match p.fused {
            Some(f) if !supervisor.certain(&f) => match &mut self.passed_over {
                Some((seq, n)) if *seq != p.seq => {
                    (*seq, *n) = (p.seq, *n + 1);
                    passed_over_total.inc();
                }
                Some(_) => {}
                None => {
                    passed_over_total.inc();
                    tracing::warn!(
                        u_rad_s = f.u,
                        "fused uncertainty above max_uncertainty_rad_s: window passed over, \
                             the last one within it stays in force"
                    );
                    self.passed_over = Some((p.seq, 1));
                }
            },
            _ => {
                if let Some((_, n)) = self.passed_over.take() {
                    tracing::info!(windows = n, "fused uncertainty within the bound again");
                }
                self.acted = Some(p);
            }
        }
        self.acted
    }
}

impl ControlCore {
    /// What the cycle sees: the store's freshness and encoder, the estimate in force, the
    /// drive's feedback and heartbeat, the EMCYs (logged here) and the requests since the last
    /// cycle.
    fn gather(&mut self) -> Snapshot {
        let now_us = self.shared.now_us();
        let (any_fresh, encoder) = {
            let store = lock(&self.shared.store);
            let any_fresh = Channel::ALL
                .into_iter()
                .any(|c| self.configured[c.index()] && store.fresh(c, now_us));
            let encoder = store
                .fresh(Channel::Encoder, now_us)
                .then(|| store.latest(Channel::Encoder))
                .flatten();
            if let Some(f) = self.fresh.as_mut() {
                for g in store.after(Channel::Gyro, f.last_t_us()) {
                    f.push(g.t_us, g.value);
                }
            }
            (any_fresh, encoder)
        };
        let mut s = Snapshot {
            now_us,
            any_fresh,
            encoder,
            estimate_age_s: f64::INFINITY,
            shutting_down: self.stop.is_cancelled(),
            ..Snapshot::default()
        };
        let control_latest;
        let (emcy, error_code) = {
            let mut live = lock(&self.shared.live);
            let passed_over_total = &self.shared.metrics.estimate_windows_passed_over;
            let newest = live.estimate;
            if let Some(p) = self
                .in_force
                .update(&self.state.supervisor, newest, passed_over_total)
            {
                s.fused = p.fused;
                s.estimate_age_s = seconds(now_us.saturating_sub(p.cut_us));
                s.newest_frame_us = p.newest_frame_us;
                s.seq = p.seq;
                s.window = Some((seconds(p.t_start_us), seconds(p.t_end_us)));
            }
            s.uncertain_newer = self.in_force.passed_over.is_some();
            let certified = self
                .in_force
                .acted
                .and_then(|p| p.fused.map(|f| (f.omega, f.u, p.t_start_us)));
            s.fresh = super::fresh::in_force(
                self.fresh.as_ref().and_then(|f| f.latest()),
                now_us,
                certified,
                self.max_accel_rad_s2,
            );
            // Without a fresh rate, the control window (not delayed by the window lag).
            live.control_window.wanted = s.fresh.is_none();
            control_latest = live.control_window.latest.filter(|_| s.fresh.is_none());
            let now_d = Duration::from_micros(now_us);
            for ev in live.heartbeat.poll(now_d) {
                if let HeartbeatEvent::Timeout { node, silent_for } = ev {
                    tracing::error!(%node, silent_s = silent_for.as_secs_f64(), "drive heartbeat lost");
                }
            }
            let st = live.heartbeat.status(self.drive_node).copied();
            s.heartbeat_lost = self.state.has_drive && st.is_none_or(|s| s.timed_out);
            s.heartbeat_age_s = st
                .and_then(|s| s.last_seen)
                .map(|l| now_d.saturating_sub(l).as_secs_f64());
            s.feedback = live.feedback;
            // Lost: heard from once, then its heartbeat timed out and no TPDO came for half
            // the heartbeat timeout either (TPDOs come every SYNC, heartbeats more rarely: a
            // heartbeat alone lost, with the TPDOs still coming, is `heartbeat_lost`).
            let tpdo_silent = live
                .feedback_us
                .is_none_or(|l| now_us.saturating_sub(l) > self.drive_lost_after_us / 2);
            let heard = live.feedback_us.is_some() || st.is_some_and(|s| s.last_seen.is_some());
            s.drive_lost =
                self.state.has_drive && heard && st.is_none_or(|s| s.timed_out) && tpdo_silent;
            s.nmt = bus_nmt(&live.nmt, self.drive_node);
            s.drive_nmt = live.nmt.get(&self.drive_node.get()).copied();
            s.boot_pending = !live.status.boot.ready;
            (std::mem::take(&mut live.emcy), live.error_code.take())
        };
        if s.fresh.is_none() {
            s.control = self.control_window(control_latest);
        }
        // A lost drive's last state is stale: never acted on, never shown.
        s.drive_state = s
            .feedback
            .filter(|_| !s.drive_lost)
            .and_then(|f| DriveState::from_statusword(f.statusword).ok());
        if s.drive_lost && !self.lost_logged {
            tracing::error!(
                node = %self.drive_node,
                timeout_s = self.drive_lost_after_us as f64 * 1e-6,
                "DRIVE LOST: no TPDO and no heartbeat from the drive; its state is unknown"
            );
        }
        self.lost_logged = s.drive_lost;
        s.emcy = emcy.iter().any(|e| e.error_code != 0);
        self.take_emcy(&emcy, s.drive_state, error_code);
        s.drive_error = self.drive_error.current();
        self.replies.clear();
        while let Ok(env) = self.requests.try_recv() {
            s.requests.push(env.request);
            self.replies.push(env.reply);
        }
        s
    }

    /// The control window in force from the newest, `latest` (see
    /// `super::control_window::ControlInForce`).
    fn control_window(
        &mut self,
        latest: Option<Published>,
    ) -> Option<super::control_window::ControlRate> {
        let rate = self.control_in_force.update(
            latest,
            self.in_force.acted,
            &self.state.supervisor,
            self.max_accel_rad_s2,
        );
        if let Some(why) = self.control_in_force.take_new_refusal() {
            self.shared
                .metrics
                .control_windows_refused
                .with_label_values(&[why.label()])
                .inc();
        }
        rate
    }

    /// Logs the EMCYs (an error at error level; the error reset, code 0x0000, at info) and
    /// keeps the drive's error, with its 0x603F (`error_code`, when read), which is asked for
    /// when the fault bit changes.
    fn take_emcy(
        &mut self,
        emcy: &[ratebench_canopen::emcy::Emcy],
        state: Option<DriveState>,
        error_code: Option<u16>,
    ) {
        for e in emcy {
            let code = format!("{:#06x}", e.error_code);
            let drive = e.node == self.drive_node;
            if e.error_code == 0 {
                tracing::info!(node = %e.node, code, "EMCY: error reset (no error)");
                if drive {
                    self.drive_error.on_emcy(e);
                }
                continue;
            }
            tracing::error!(
                node = %e.node,
                code,
                what = e.description(),
                register = e.error_register,
                vendor = ?e.vendor,
                "EMCY"
            );
            if drive {
                self.drive_error.on_emcy(e);
            }
        }
        self.drive_error.on_state(state);
        if let Some(code) = error_code {
            tracing::info!(
                code = format!("{code:#06x}"),
                "drive error code 0x603F read"
            );
            self.drive_error.on_error_code(code);
        }
        if self.drive_error.take_read_wanted() {
            self.shared
                .read_error_code
                .store(true, std::sync::atomic::Ordering::Relaxed);
        }
    }

    /// Queues the drive's frames for `d` (and records them); `true` when a command went out
    /// (always, without a drive).
    fn send(&mut self, s: &Snapshot, d: &Decision) -> bool {
        if !self.state.has_drive {
            return true;
        }
        self.frames.clear();
        let target = DriveTarget {
            goal: d.goal,
            torque_nm: d.torque_nm,
            velocity_rad_s: d.velocity_rad_s,
        };
        let mut commanded = false;
        match self.writer.cycle(
            s.now_us,
            s.feedback.as_ref(),
            s.nmt,
            target,
            d.urgent,
            &mut self.frames,
        ) {
            Ok(sent) => commanded = sent,
            Err(e) => tracing::error!("drive command not encodable: {e}"),
        }
        for f in &self.frames {
            // A SYNC is recorded by the CAN writer, with the time it goes out (the samples
            // that answer it take that time).
            let sync = ratebench_canopen::standard_data_id(f)
                == Some(ratebench_canopen::sync::SYNC_COB_ID);
            if let Some(r) = &self.shared.recorder
                && !sync
            {
                r.can(s.now_us, f, true);
            }
            if self.out.try_send(*f).is_err() && !self.out_full_logged {
                self.out_full_logged = true;
                tracing::warn!("CAN send queue full or closed: frames dropped");
            }
        }
        commanded
    }

    /// The cycle's metrics and status.
    fn publish(&mut self, s: &Snapshot, d: &Decision, commanded: bool) {
        let m = &self.shared.metrics;
        // Frame-to-command: from the newest receipt in an estimate to the first command that
        // goes out after the estimate (the RPDO after the next SYNC).
        // With the fresh rate in force, the newest gyro sample it took is that receipt.
        if s.seq != self.last_seq {
            self.last_seq = s.seq;
            if s.newest_frame_us.is_some() && s.fresh.is_none() && s.control.is_none() {
                self.pending_frame_us = s.newest_frame_us;
            }
        }
        // With the control window in force, its newest receipt.
        if let Some(c) = s.control
            && c.seq != self.last_control_seq
        {
            self.last_control_seq = c.seq;
            if c.newest_frame_us.is_some() {
                self.pending_frame_us = c.newest_frame_us;
            }
        }
        if let Some(f) = s.fresh
            && self.last_fresh_us != Some(f.t_us)
        {
            self.last_fresh_us = Some(f.t_us);
            self.pending_frame_us = Some(f.t_us);
        }
        m.fresh_rate.set(s.fresh.map_or(f64::NAN, |f| f.omega));
        self.source_cycles[d.rate_source].inc();
        if let Some(f) = &self.fresh
            && f.refused() > self.fresh_refused
        {
            if self.fresh_refused == 0 {
                tracing::warn!("fresh rate: a gyro sample beyond the filter's gate was refused");
            }
            m.fresh_rate_rejected
                .inc_by(f.refused() - self.fresh_refused);
            self.fresh_refused = f.refused();
        }
        m.fresh_rate_uncertainty
            .set(s.fresh.map_or(f64::NAN, |f| f.u));
        if commanded && let Some(n) = self.pending_frame_us.take() {
            let l = seconds(self.shared.now_us().saturating_sub(n));
            m.frame_to_command.observe(l);
            self.stats.frame_to_command.observe(l);
        }
        m.rate_setpoint.set(d.command.reference_rate);
        m.rate_error.set(d.command.error.unwrap_or(0.0));
        m.torque_commanded.set(d.torque_nm);
        if let Some(f) = s.feedback {
            m.torque_actual
                .set(torque_from_permille(f.torque, self.rated_torque_mnm));
        }
        let label = if s.drive_lost {
            "lost"
        } else {
            state_label(s.drive_state)
        };
        m.set_drive_state(label);
        m.drive_heartbeat_age
            .set(s.heartbeat_age_s.unwrap_or(f64::INFINITY).min(1e9));
        let st = &self.state;
        let runner = st.controller.runner();
        let segment = runner.segment();
        let kind = segment
            .and_then(|i| runner.profile().segments.get(i))
            .map(segment_kind);
        let time_left = runner.segment_time_left(seconds(s.now_us));
        // Under the lock: a few assignments and the copy of a few hundred bytes (the status
        // holds a summary of the profile, not the profile).
        let copy = {
            let mut live = lock(&self.shared.live);
            let status = &mut live.status;
            if let Some(doc) = &d.profile {
                status.profile = ProfileSummary::of(doc);
            }
            status.profile.segment = segment;
            status.profile.kind = kind;
            status.profile.segment_time_left_s = time_left;
            status.reference_rad_s = d.command.reference_rate;
            status.angle_rad = Some(st.controller.angle());
            status.estimate_age_s = s.estimate_age_s.is_finite().then_some(s.estimate_age_s);
            status.fresh_rate_rad_s = s.fresh.map(|f| f.omega);
            status.fresh_uncertainty_rad_s = s.fresh.map(|f| f.u);
            status.control_rate_rad_s = s.control.map(|c| c.omega);
            status.rate_source = crate::metrics::RATE_SOURCES[d.rate_source];
            status.drive_state = label;
            status.torque_commanded_nm = d.torque_nm;
            status.quick_stop = st.supervisor.latched();
            status.drive_error = s.drive_error.map(|e| e.view());
            status.fault_reset = st.fault_reset_since.is_some();
            status.armed = st.armed;
            status.stopping = st.shutdown_since.is_some();
            status.clone()
        };
        self.shared.publish_status(copy);
        if let Some(doc) = &d.profile {
            self.shared.publish_profile(doc.clone());
        }
    }

    fn count_quick_stop(&mut self, reason: QuickStopReason) {
        self.quick_stops += 1;
        self.reasons.push((seconds(self.shared.now_us()), reason));
        self.shared
            .metrics
            .quick_stops
            .with_label_values(&[reason.label()])
            .inc();
    }
}

/// The fresh rate's filter for `settings`, logged: without one the controller acts on the
/// window estimate.
fn fresh_filter(settings: &Settings) -> Option<super::fresh::FreshFilter> {
    let f = super::fresh::FreshFilter::new(&settings.bench, &settings.service.control);
    if f.is_none() {
        tracing::info!(
            "no fresh rate (no gyro with a fixed sigma): the controller acts on the window estimate"
        );
    }
    f
}
