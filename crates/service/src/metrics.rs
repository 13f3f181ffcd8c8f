//! The service's Prometheus metrics, registered in a registry the caller passes in.
//!
//! Names follow the Prometheus naming guide (base units, `_total` counters, `_ratio` for 0–1); a
//! Grafana dashboard is written against them, so they are fixed. `channel` is one of `gyro`,
//! `tangential`, `centripetal`, `encoder`; `link` is a link's configured name.

use prometheus::{
    Counter, Gauge, GaugeVec, Histogram, HistogramOpts, HistogramVec, IntCounter, IntCounterVec,
    Opts, Registry,
};
use ratebench_core::Channel;

use crate::safety::{ChannelState, QuickStopReason};

/// Every metric of the service.
#[derive(Clone)]
pub struct Metrics {
    /// `ratebench_rate_radians_per_second`: the fused rate.
    pub rate: Gauge,
    /// `ratebench_rate_uncertainty_radians_per_second`: its standard uncertainty.
    pub rate_uncertainty: Gauge,
    /// `ratebench_rate_setpoint_radians_per_second`: the limited reference rate.
    pub rate_setpoint: Gauge,
    /// `ratebench_fresh_rate_radians_per_second`: the per-sample gyro rate the controller acts
    /// on (not certified; see `runtime::fresh`).
    pub fresh_rate: Gauge,
    /// `ratebench_fresh_rate_uncertainty_radians_per_second`: its standard uncertainty.
    pub fresh_rate_uncertainty: Gauge,
    /// `ratebench_fresh_rate_rejected_samples_total`: gyro samples the fresh rate's filter
    /// refused (innovation beyond its gate).
    pub fresh_rate_rejected: IntCounter,
    /// `ratebench_rate_error_radians_per_second`: reference minus fused rate.
    pub rate_error: Gauge,
    /// `ratebench_channel_rate_radians_per_second{channel}`.
    pub channel_rate: GaugeVec,
    /// `ratebench_channel_uncertainty_radians_per_second{channel}`.
    pub channel_uncertainty: GaugeVec,
    /// `ratebench_channel_weight_ratio{channel}`.
    pub channel_weight: GaugeVec,
    /// `ratebench_channel_state{channel,state}`: 1 for the current state, else 0.
    pub channel_state: GaugeVec,
    /// `ratebench_channel_rejections_total{channel,reason}`.
    pub channel_rejections: IntCounterVec,
    /// `ratebench_channel_rejected_samples_total{channel,reason}`: samples the estimator refused,
    /// and the TPDOs' samples the service refused for a slow round trip.
    pub channel_rejected_samples: IntCounterVec,
    /// `ratebench_channel_rejected_windows_total{channel,reason}`: channel-windows the estimator
    /// left out.
    pub channel_rejected_windows: IntCounterVec,
    /// `ratebench_link_frames_total{link}`.
    pub link_frames: IntCounterVec,
    /// `ratebench_link_crc_errors_total{link}`.
    pub link_crc_errors: IntCounterVec,
    /// `ratebench_link_bytes_skipped_total{link}`.
    pub link_bytes_skipped: IntCounterVec,
    /// `ratebench_link_sequence_gaps_total{link}`.
    pub link_sequence_gaps: IntCounterVec,
    /// `ratebench_link_reconnects_total{link}`.
    pub link_reconnects: IntCounterVec,
    /// `ratebench_link_late_frames_total{link}`: frames whose samples were stamped before the
    /// end of a window already cut, dropped.
    pub link_late_frames: IntCounterVec,
    /// `ratebench_link_clock_rejected_frames_total{link}`: serial frames whose device time
    /// disagreed with the IMU's clock (before the last frame's, or ahead of their receipt),
    /// dropped.
    pub link_clock_rejected_frames: IntCounterVec,
    /// `ratebench_link_clock_restarts_total{link}`: times the mapping of a serial link's
    /// device clock to host time started again (a device reset, a step of its clock).
    pub link_clock_restarts: IntCounterVec,
    /// `ratebench_link_slow_round_trip_frames_total{link}`: TPDOs whose round trip from their
    /// SYNC exceeded the least seen by more than `[service.can] round_trip_margin_s`, their
    /// samples rejected.
    pub link_slow_round_trip_frames: IntCounterVec,
    /// `ratebench_link_stamp_delay_seconds{link}`: from a kept frame's stamp to its arrival.
    pub link_stamp_delay: HistogramVec,
    /// `ratebench_encoder_time_law{param}`: the encoder's learned latch-time law
    /// (`[service.can] encoder_time_u = "learned"`), see [`Metrics::set_time_law`].
    pub encoder_time_law: GaugeVec,
    /// `ratebench_encoder_time_law_blocks{outcome}`: what became of the learner's blocks.
    pub encoder_time_law_blocks: GaugeVec,
    /// `ratebench_encoder_time_law_bin{excess_us, stat}`: the learned law per bin of excess.
    pub encoder_time_law_bin: GaugeVec,
    /// `ratebench_can_error_frames_total{link}`.
    pub can_error_frames: IntCounterVec,
    /// `ratebench_dut_emcy_total{class}`: EMCYs from the device under test (no quick stop),
    /// by the class of their error code ([`EMCY_CLASSES`]).
    pub dut_emcy: IntCounterVec,
    /// `ratebench_unknown_node_emcy_total`: EMCYs from a node that is neither one of the
    /// bench's nor the DUT's (each is a quick stop, as a bench node's).
    pub unknown_node_emcy: IntCounter,
    /// `ratebench_can_rejected_frames_total{link}`: input that did not decode.
    pub can_rejected_frames: IntCounterVec,
    /// `ratebench_can_frames_lost_total{link}`: frames the receiver fell behind on.
    pub can_frames_lost: IntCounterVec,
    /// `ratebench_drive_state{state}`: 1 for the current CiA 402 state, else 0.
    pub drive_state: GaugeVec,
    /// `ratebench_drive_heartbeat_age_seconds`.
    pub drive_heartbeat_age: Gauge,
    /// `ratebench_motor_torque_commanded_newton_meters`.
    pub torque_commanded: Gauge,
    /// `ratebench_motor_torque_actual_newton_meters`.
    pub torque_actual: Gauge,
    /// `ratebench_control_loop_period_seconds`.
    pub loop_period: Histogram,
    /// `ratebench_control_compute_seconds`.
    pub control_compute: Histogram,
    /// `ratebench_estimator_compute_seconds`.
    pub estimator_compute: Histogram,
    /// `ratebench_frame_to_command_latency_seconds`.
    pub frame_to_command: Histogram,
    /// `ratebench_control_deadline_misses_total`.
    pub deadline_misses: IntCounter,
    /// `ratebench_quick_stops_total{reason}`.
    pub quick_stops: IntCounterVec,
    /// `ratebench_estimate_windows_passed_over_total`.
    pub estimate_windows_passed_over: IntCounter,
    /// `ratebench_estimate_given_up_seconds_total`.
    pub estimate_given_up: Counter,
    /// `ratebench_control_cycles_by_source_total{source}` (sources: [`RATE_SOURCES`]).
    pub control_cycles_by_source: IntCounterVec,
    /// `ratebench_control_windows_refused_total{reason}` (`uncertain`, `disagrees`).
    pub control_windows_refused: IntCounterVec,
    /// `ratebench_http_requests_rejected_total{reason}`.
    pub http_rejected: IntCounterVec,
    /// `ratebench_record_dropped_total`.
    pub record_dropped: IntCounter,
}

/// The label values of `ratebench_control_cycles_by_source_total{source}`, and `/status`'s
/// `rate_source`: what the controller acted on.
pub const RATE_SOURCES: [&str; 4] = ["fresh", "control_window", "certified", "none"];

/// The label values of `ratebench_drive_state{state}`.
pub const DRIVE_STATES: [&str; 10] = [
    "not_ready_to_switch_on",
    "switch_on_disabled",
    "ready_to_switch_on",
    "switched_on",
    "operation_enabled",
    "quick_stop_active",
    "fault_reaction_active",
    "fault",
    "unknown",
    "lost",
];

/// Histogram buckets from 10 µs to about 0.33 s, doubling.
pub fn time_buckets() -> Vec<f64> {
    (0..16).map(|i| 10e-6 * f64::from(1u32 << i)).collect()
}

/// A metric's name and help text.
#[derive(Clone, Copy)]
struct Def {
    name: &'static str,
    help: &'static str,
}

/// `ratebench_rate_radians_per_second`.
const RATE: Def = Def {
    name: "ratebench_rate_radians_per_second",
    help: "Fused table rate.",
};
/// `ratebench_rate_uncertainty_radians_per_second`.
const RATE_UNCERTAINTY: Def = Def {
    name: "ratebench_rate_uncertainty_radians_per_second",
    help: "Standard uncertainty of the fused rate.",
};
/// `ratebench_fresh_rate_radians_per_second`.
const FRESH_RATE: Def = Def {
    name: "ratebench_fresh_rate_radians_per_second",
    help: "Fresh table rate the controller acts on: the gyro's per-sample filter (not the certified rate).",
};
/// `ratebench_fresh_rate_uncertainty_radians_per_second`.
const FRESH_RATE_UNCERTAINTY: Def = Def {
    name: "ratebench_fresh_rate_uncertainty_radians_per_second",
    help: "Standard uncertainty of the fresh rate.",
};
/// `ratebench_fresh_rate_rejected_samples_total`.
const FRESH_RATE_REJECTED: Def = Def {
    name: "ratebench_fresh_rate_rejected_samples_total",
    help: "Gyro samples the fresh rate's filter refused (innovation beyond its gate).",
};
/// `ratebench_rate_setpoint_radians_per_second`.
const RATE_SETPOINT: Def = Def {
    name: "ratebench_rate_setpoint_radians_per_second",
    help: "Reference rate of the controller (profile setpoint under the rate and acceleration limits).",
};
/// `ratebench_rate_error_radians_per_second`.
const RATE_ERROR: Def = Def {
    name: "ratebench_rate_error_radians_per_second",
    help: "Reference rate minus fused rate.",
};
/// `ratebench_channel_rate_radians_per_second`.
const CHANNEL_RATE: Def = Def {
    name: "ratebench_channel_rate_radians_per_second",
    help: "Rate estimate of one channel over the latest window.",
};
/// `ratebench_channel_uncertainty_radians_per_second`.
const CHANNEL_UNCERTAINTY: Def = Def {
    name: "ratebench_channel_uncertainty_radians_per_second",
    help: "Standard uncertainty of one channel's estimate.",
};
/// `ratebench_channel_weight_ratio`.
const CHANNEL_WEIGHT: Def = Def {
    name: "ratebench_channel_weight_ratio",
    help: "Weight of one channel in the fused rate (0 to 1).",
};
/// `ratebench_channel_state`.
const CHANNEL_STATE: Def = Def {
    name: "ratebench_channel_state",
    help: "1 for the channel's current state (ok, stale, rejected, missing), else 0.",
};
/// `ratebench_channel_rejections_total`.
const CHANNEL_REJECTIONS: Def = Def {
    name: "ratebench_channel_rejections_total",
    help: "Times a channel went out of the fusion (stale: its timeout passed; estimator: rejected), each episode of consecutive windows once.",
};
/// `ratebench_channel_rejected_samples_total`.
const CHANNEL_REJECTED_SAMPLES: Def = Def {
    name: "ratebench_channel_rejected_samples_total",
    help: "Samples refused, by channel and reason, once per window that holds them: by the estimator, out_of_range (not finite or beyond the channel's range), stuck (a run of identical values, after its first), spike (an isolated outlier); by the service, slow_round_trip (a CAN TPDO whose SYNC round trip exceeded its floor by more than the margin: its latch instant is not known).",
};
/// `ratebench_channel_rejected_windows_total`.
const CHANNEL_REJECTED_WINDOWS: Def = Def {
    name: "ratebench_channel_rejected_windows_total",
    help: "Windows in which the estimator left a channel out, by channel and reason: edge_suspect (its first or last sample looked like a spike), inconsistent (the consistency gate).",
};
/// The `reason` label values of `ratebench_channel_rejected_samples_total`.
pub const SAMPLE_REJECTION_REASONS: [&str; 3] = ["out_of_range", "stuck", "spike"];
/// The `reason` label of `ratebench_channel_rejected_samples_total` for the samples of CAN
/// frames whose SYNC round trip exceeded the least by `round_trip_margin_s` (refused by the
/// service's stamping, not by the estimator).
pub const SLOW_ROUND_TRIP: &str = "slow_round_trip";
/// The `reason` label values of `ratebench_channel_rejected_windows_total`.
pub const WINDOW_REJECTION_REASONS: [&str; 2] = ["edge_suspect", "inconsistent"];
/// `ratebench_link_frames_total`.
const LINK_FRAMES: Def = Def {
    name: "ratebench_link_frames_total",
    help: "Good frames received on a link.",
};
/// `ratebench_link_crc_errors_total`.
const LINK_CRC_ERRORS: Def = Def {
    name: "ratebench_link_crc_errors_total",
    help: "Frames that failed their CRC on a link.",
};
/// `ratebench_link_bytes_skipped_total`.
const LINK_BYTES_SKIPPED: Def = Def {
    name: "ratebench_link_bytes_skipped_total",
    help: "Bytes skipped while resynchronising on a link.",
};
/// `ratebench_link_sequence_gaps_total`.
const LINK_SEQUENCE_GAPS: Def = Def {
    name: "ratebench_link_sequence_gaps_total",
    help: "Frames lost according to the sequence numbers on a link.",
};
/// `ratebench_link_reconnects_total`.
const LINK_RECONNECTS: Def = Def {
    name: "ratebench_link_reconnects_total",
    help: "Times a link was reopened after it vanished.",
};
/// `ratebench_link_late_frames_total`.
const LINK_LATE_FRAMES: Def = Def {
    name: "ratebench_link_late_frames_total",
    help: "Frames whose samples were stamped (at their source's time, less the link's latency_s) before the end of an estimation window already cut: dropped. service.estimator.window_lag_s gives them time to arrive.",
};
/// `ratebench_link_clock_rejected_frames_total`.
const LINK_CLOCK_REJECTED_FRAMES: Def = Def {
    name: "ratebench_link_clock_rejected_frames_total",
    help: "Serial frames whose device time disagreed with the IMU's clock as the service maps it to host time (before the previous frame's, or ahead of the frame's own receipt): dropped. Ten in a row are a step of the device clock and restart the mapping.",
};
/// `ratebench_link_clock_restarts_total`.
const LINK_CLOCK_RESTARTS: Def = Def {
    name: "ratebench_link_clock_restarts_total",
    help: "Times the mapping of a serial link's device clock to host time started again (a device reset, a reopened link whose clock jumped, a step of the device clock): until it is fitted again the stamps are the device time plus the least delay seen.",
};
/// `ratebench_link_slow_round_trip_frames_total`.
const LINK_SLOW_ROUND_TRIP_FRAMES: Def = Def {
    name: "ratebench_link_slow_round_trip_frames_total",
    help: "TPDOs whose round trip from the SYNC they answer to their receipt exceeded the least seen by more than service.can.round_trip_margin_s: the node latched them at an instant the service does not know, so their samples are rejected.",
};
/// `ratebench_encoder_time_law`.
const ENCODER_TIME_LAW: Def = Def {
    name: "ratebench_encoder_time_law",
    help: "The encoder's latch-time law learned from its angles (service.can.encoder_time_u = \"learned\"): param=\"a\", the stamp's shift per second of round-trip excess; \"a_sd\", its standard uncertainty; \"s_seconds\", the latch spread the excess does not explain; \"k\", the spread per second of excess.",
};
/// `ratebench_encoder_time_law_blocks`.
const ENCODER_TIME_LAW_BLOCKS: Def = Def {
    name: "ratebench_encoder_time_law_blocks",
    help: "Blocks of encoder samples the latch-time learner saw, by outcome: used, quiet (too little rate to carry time signal), misfit (dropped: far beyond the current law), broken (a gap); skipped_samples: samples left out for a stamp not after the one before.",
};
/// `ratebench_encoder_time_law_bin`.
const ENCODER_TIME_LAW_BIN: Def = Def {
    name: "ratebench_encoder_time_law_bin",
    help: "The encoder's learned latch-time law per bin of round-trip excess (excess_us=\"lo-hi\", µs): stat=\"scale\", the factor on the parametric variance s² + k²e² there; \"samples\", the samples (without angle noise) it rests on, with the forgetting (the parametric law counts as 32 more).",
};
/// `ratebench_link_stamp_delay_seconds`.
const LINK_STAMP_DELAY: Def = Def {
    name: "ratebench_link_stamp_delay_seconds",
    help: "From the stamp of a frame's samples (its source's time, less the link's latency_s) to the frame's arrival at the sample store, for the frames kept: what service.estimator.window_lag_s must cover.",
};
/// `ratebench_can_error_frames_total`.
const CAN_ERROR_FRAMES: Def = Def {
    name: "ratebench_can_error_frames_total",
    help: "CAN bus error frames and adapter error reports.",
};
/// `ratebench_can_rejected_frames_total`.
const CAN_REJECTED_FRAMES: Def = Def {
    name: "ratebench_can_rejected_frames_total",
    help: "CAN input that did not decode: a frame of a node in use that does not unpack (a TPDO of the wrong length, a bad heartbeat or EMCY), an slcan line that does not parse.",
};
/// `ratebench_dut_emcy_total`.
const DUT_EMCY: Def = Def {
    name: "ratebench_dut_emcy_total",
    help: "EMCYs from the device under test, by the class of their error code (CiA 301; error_reset is code 0x0000): recorded, no quick stop.",
};
/// `ratebench_unknown_node_emcy_total`.
const UNKNOWN_NODE_EMCY: Def = Def {
    name: "ratebench_unknown_node_emcy_total",
    help: "EMCYs from a node that is none of the bench's (drive, encoder, accelerometer) nor the DUT's: each is a quick stop, as a bench node's.",
};
/// The `class` label values of `ratebench_dut_emcy_total`, by the error code's high byte
/// (CiA 301, table 21): `(mask, value, label)`, the first that matches.
pub const EMCY_CLASSES: [(u16, u16, &str); 12] = [
    (0xFFFF, 0x0000, "error_reset"),
    (0xFF00, 0xFF00, "device_specific"),
    (0xF000, 0x1000, "generic"),
    (0xF000, 0x2000, "current"),
    (0xF000, 0x3000, "voltage"),
    (0xF000, 0x4000, "temperature"),
    (0xF000, 0x5000, "device_hardware"),
    (0xF000, 0x6000, "device_software"),
    (0xF000, 0x7000, "additional_modules"),
    (0xF000, 0x8000, "monitoring"),
    (0xF000, 0x9000, "external"),
    (0xF000, 0xF000, "additional_functions"),
];

/// The `class` label of an EMCY error code: its [`EMCY_CLASSES`] entry, else `reserved`
/// (0x0001..=0x0FFF and 0xA000..=0xEFFF, which CiA 301 leaves unassigned).
pub fn emcy_class(code: u16) -> &'static str {
    EMCY_CLASSES
        .iter()
        .find(|(mask, value, _)| code & mask == *value)
        .map_or("reserved", |(_, _, l)| l)
}

/// `ratebench_can_frames_lost_total`.
const CAN_FRAMES_LOST: Def = Def {
    name: "ratebench_can_frames_lost_total",
    help: "CAN frames lost because the receiver fell behind.",
};
/// `ratebench_drive_state`.
const DRIVE_STATE: Def = Def {
    name: "ratebench_drive_state",
    help: "1 for the drive's current CiA 402 state, else 0.",
};
/// `ratebench_drive_heartbeat_age_seconds`.
const DRIVE_HEARTBEAT_AGE: Def = Def {
    name: "ratebench_drive_heartbeat_age_seconds",
    help: "Time since the drive's last heartbeat.",
};
/// `ratebench_motor_torque_commanded_newton_meters`.
const TORQUE_COMMANDED: Def = Def {
    name: "ratebench_motor_torque_commanded_newton_meters",
    help: "Torque commanded to the drive.",
};
/// `ratebench_motor_torque_actual_newton_meters`.
const TORQUE_ACTUAL: Def = Def {
    name: "ratebench_motor_torque_actual_newton_meters",
    help: "Torque the drive reports (0x6077).",
};
/// `ratebench_control_loop_period_seconds`.
const LOOP_PERIOD: Def = Def {
    name: "ratebench_control_loop_period_seconds",
    help: "Time between the starts of two control cycles.",
};
/// `ratebench_control_compute_seconds`.
const CONTROL_COMPUTE: Def = Def {
    name: "ratebench_control_compute_seconds",
    help: "Compute time of one control cycle.",
};
/// `ratebench_estimator_compute_seconds`.
const ESTIMATOR_COMPUTE: Def = Def {
    name: "ratebench_estimator_compute_seconds",
    help: "Compute time of one estimator window.",
};
/// `ratebench_frame_to_command_latency_seconds`.
const FRAME_TO_COMMAND: Def = Def {
    name: "ratebench_frame_to_command_latency_seconds",
    help: "From the receipt of the newest frame an estimate used to the command that follows it.",
};
/// `ratebench_control_deadline_misses_total`.
const DEADLINE_MISSES: Def = Def {
    name: "ratebench_control_deadline_misses_total",
    help: "Control cycles that started more than one period late.",
};
/// `ratebench_quick_stops_total`.
const QUICK_STOPS: Def = Def {
    name: "ratebench_quick_stops_total",
    help: "Quick stops commanded, by reason.",
};
/// `ratebench_estimate_windows_passed_over_total`.
const ESTIMATE_WINDOWS_PASSED_OVER: Def = Def {
    name: "ratebench_estimate_windows_passed_over_total",
    help: "Estimate windows the control loop passed over because their fused uncertainty was \
           above control.max_uncertainty_rad_s (the last window within it stayed in force).",
};
/// `ratebench_estimate_given_up_seconds_total`.
const ESTIMATE_GIVEN_UP: Def = Def {
    name: "ratebench_estimate_given_up_seconds_total",
    help: "Time the estimator never estimated: after a stall longer than its catch-up bound, \
           the span before the bound was given up (the next window starts at the bound).",
};
/// `ratebench_control_cycles_by_source_total`.
const CONTROL_CYCLES_BY_SOURCE: Def = Def {
    name: "ratebench_control_cycles_by_source_total",
    help: "Control cycles by the rate the controller acted on: fresh (the gyro's per-sample \
           filter), control_window (cut at now, without a fresh rate), certified (the window \
           estimate), none (no rate: the loop holds no torque).",
};
/// `ratebench_control_windows_refused_total`.
const CONTROL_WINDOWS_REFUSED: Def = Def {
    name: "ratebench_control_windows_refused_total",
    help: "Control windows not acted on, by reason: uncertain (fused u above \
           control.max_uncertainty_rad_s) or disagrees (with the certified window in force).",
};
/// `ratebench_http_requests_rejected_total`.
const HTTP_REJECTED: Def = Def {
    name: "ratebench_http_requests_rejected_total",
    help: "HTTP requests refused, by reason.",
};
/// `ratebench_record_dropped_total`.
const RECORD_DROPPED: Def = Def {
    name: "ratebench_record_dropped_total",
    help: "Recorder entries dropped because the writer could not keep up.",
};

fn gauge(r: &Registry, Def { name, help }: Def) -> Result<Gauge, prometheus::Error> {
    let g = Gauge::new(name, help)?;
    r.register(Box::new(g.clone()))?;
    Ok(g)
}

fn gauge_vec(
    r: &Registry,
    Def { name, help }: Def,
    labels: &[&str],
) -> Result<GaugeVec, prometheus::Error> {
    let g = GaugeVec::new(Opts::new(name, help), labels)?;
    r.register(Box::new(g.clone()))?;
    Ok(g)
}

fn counter_vec(
    r: &Registry,
    Def { name, help }: Def,
    labels: &[&str],
) -> Result<IntCounterVec, prometheus::Error> {
    let c = IntCounterVec::new(Opts::new(name, help), labels)?;
    r.register(Box::new(c.clone()))?;
    Ok(c)
}

fn counter(r: &Registry, Def { name, help }: Def) -> Result<IntCounter, prometheus::Error> {
    let c = IntCounter::new(name, help)?;
    r.register(Box::new(c.clone()))?;
    Ok(c)
}

fn float_counter(r: &Registry, Def { name, help }: Def) -> Result<Counter, prometheus::Error> {
    let c = Counter::new(name, help)?;
    r.register(Box::new(c.clone()))?;
    Ok(c)
}

fn histogram(r: &Registry, Def { name, help }: Def) -> Result<Histogram, prometheus::Error> {
    let h = Histogram::with_opts(HistogramOpts::new(name, help).buckets(time_buckets()))?;
    r.register(Box::new(h.clone()))?;
    Ok(h)
}

impl Metrics {
    /// Registers every metric in `registry`, with every channel, state and reason present from
    /// the start, and the per-link series of each link that has them: the frame and reconnect
    /// counters for every link, CRC errors, skipped bytes and sequence gaps for the serial
    /// links (`serial`), error, rejected and lost frames for the CAN links (`can`).
    pub fn new(
        registry: &Registry,
        serial: &[&str],
        can: &[&str],
    ) -> Result<Metrics, prometheus::Error> {
        let r = registry;
        let ch = &["channel"];
        let link = &["link"];
        let m = Metrics {
            rate: gauge(r, RATE)?,
            rate_uncertainty: gauge(r, RATE_UNCERTAINTY)?,
            rate_setpoint: gauge(r, RATE_SETPOINT)?,
            fresh_rate: gauge(r, FRESH_RATE)?,
            fresh_rate_uncertainty: gauge(r, FRESH_RATE_UNCERTAINTY)?,
            fresh_rate_rejected: counter(r, FRESH_RATE_REJECTED)?,
            rate_error: gauge(r, RATE_ERROR)?,
            channel_rate: gauge_vec(r, CHANNEL_RATE, ch)?,
            channel_uncertainty: gauge_vec(r, CHANNEL_UNCERTAINTY, ch)?,
            channel_weight: gauge_vec(r, CHANNEL_WEIGHT, ch)?,
            channel_state: gauge_vec(r, CHANNEL_STATE, &["channel", "state"])?,
            channel_rejections: counter_vec(r, CHANNEL_REJECTIONS, &["channel", "reason"])?,
            channel_rejected_samples: counter_vec(
                r,
                CHANNEL_REJECTED_SAMPLES,
                &["channel", "reason"],
            )?,
            channel_rejected_windows: counter_vec(
                r,
                CHANNEL_REJECTED_WINDOWS,
                &["channel", "reason"],
            )?,
            link_frames: counter_vec(r, LINK_FRAMES, link)?,
            link_crc_errors: counter_vec(r, LINK_CRC_ERRORS, link)?,
            link_bytes_skipped: counter_vec(r, LINK_BYTES_SKIPPED, link)?,
            link_sequence_gaps: counter_vec(r, LINK_SEQUENCE_GAPS, link)?,
            link_reconnects: counter_vec(r, LINK_RECONNECTS, link)?,
            link_late_frames: counter_vec(r, LINK_LATE_FRAMES, link)?,
            link_clock_rejected_frames: counter_vec(r, LINK_CLOCK_REJECTED_FRAMES, link)?,
            link_clock_restarts: counter_vec(r, LINK_CLOCK_RESTARTS, link)?,
            link_slow_round_trip_frames: counter_vec(r, LINK_SLOW_ROUND_TRIP_FRAMES, link)?,
            encoder_time_law: gauge_vec(r, ENCODER_TIME_LAW, &["param"])?,
            encoder_time_law_blocks: gauge_vec(r, ENCODER_TIME_LAW_BLOCKS, &["outcome"])?,
            encoder_time_law_bin: gauge_vec(r, ENCODER_TIME_LAW_BIN, &["excess_us", "stat"])?,
            link_stamp_delay: {
                let opts = HistogramOpts::new(LINK_STAMP_DELAY.name, LINK_STAMP_DELAY.help)
                    .buckets(time_buckets());
                let h = HistogramVec::new(opts, link)?;
                r.register(Box::new(h.clone()))?;
                h
            },
            can_error_frames: counter_vec(r, CAN_ERROR_FRAMES, link)?,
            can_rejected_frames: counter_vec(r, CAN_REJECTED_FRAMES, link)?,
            can_frames_lost: counter_vec(r, CAN_FRAMES_LOST, link)?,
            dut_emcy: counter_vec(r, DUT_EMCY, &["class"])?,
            unknown_node_emcy: counter(r, UNKNOWN_NODE_EMCY)?,
            drive_state: gauge_vec(r, DRIVE_STATE, &["state"])?,
            drive_heartbeat_age: gauge(r, DRIVE_HEARTBEAT_AGE)?,
            torque_commanded: gauge(r, TORQUE_COMMANDED)?,
            torque_actual: gauge(r, TORQUE_ACTUAL)?,
            loop_period: histogram(r, LOOP_PERIOD)?,
            control_compute: histogram(r, CONTROL_COMPUTE)?,
            estimator_compute: histogram(r, ESTIMATOR_COMPUTE)?,
            frame_to_command: histogram(r, FRAME_TO_COMMAND)?,
            deadline_misses: counter(r, DEADLINE_MISSES)?,
            quick_stops: counter_vec(r, QUICK_STOPS, &["reason"])?,
            estimate_windows_passed_over: counter(r, ESTIMATE_WINDOWS_PASSED_OVER)?,
            estimate_given_up: float_counter(r, ESTIMATE_GIVEN_UP)?,
            control_cycles_by_source: counter_vec(r, CONTROL_CYCLES_BY_SOURCE, &["source"])?,
            control_windows_refused: counter_vec(r, CONTROL_WINDOWS_REFUSED, &["reason"])?,
            http_rejected: counter_vec(r, HTTP_REJECTED, &["reason"])?,
            record_dropped: counter(r, RECORD_DROPPED)?,
        };
        m.preset(serial, can);
        Ok(m)
    }

    /// Creates every series the dashboard expects from the start: each channel, state and
    /// reason, and the per-link series of each link that has them.
    fn preset(&self, serial: &[&str], can: &[&str]) {
        let m = self;
        for source in RATE_SOURCES {
            m.control_cycles_by_source.with_label_values(&[source]);
        }
        for reason in ["uncertain", "disagrees"] {
            m.control_windows_refused.with_label_values(&[reason]);
        }
        for c in Channel::ALL {
            let n = c.name();
            // No estimate yet: NaN, not a false 0 rad/s (see [`Metrics::set_channel_estimate`]).
            m.channel_rate.with_label_values(&[n]).set(f64::NAN);
            m.channel_uncertainty.with_label_values(&[n]).set(f64::NAN);
            m.channel_weight.with_label_values(&[n]).set(0.0);
            m.set_channel_state(c, ChannelState::Missing);
            for reason in ["stale", "estimator", "too_few_samples"] {
                m.channel_rejections.with_label_values(&[n, reason]);
            }
            for reason in SAMPLE_REJECTION_REASONS
                .into_iter()
                .chain([SLOW_ROUND_TRIP])
            {
                m.channel_rejected_samples.with_label_values(&[n, reason]);
            }
            for reason in WINDOW_REJECTION_REASONS {
                m.channel_rejected_windows.with_label_values(&[n, reason]);
            }
        }
        let serial_series = [
            &m.link_frames,
            &m.link_reconnects,
            &m.link_late_frames,
            &m.link_clock_rejected_frames,
            &m.link_clock_restarts,
            &m.link_crc_errors,
            &m.link_bytes_skipped,
            &m.link_sequence_gaps,
        ];
        let can_series = [
            &m.link_frames,
            &m.link_reconnects,
            &m.link_late_frames,
            &m.can_error_frames,
            &m.can_rejected_frames,
            &m.can_frames_lost,
        ];
        for (links, series) in [(serial, &serial_series[..]), (can, &can_series[..])] {
            for l in links {
                for v in series {
                    v.with_label_values(&[*l]);
                }
                m.link_stamp_delay.with_label_values(&[*l]);
            }
        }
        for l in can {
            m.link_slow_round_trip_frames.with_label_values(&[*l]);
        }
        m.set_drive_state("unknown");
        for (_, _, class) in EMCY_CLASSES {
            m.dut_emcy.with_label_values(&[class]);
        }
        m.dut_emcy.with_label_values(&["reserved"]);
        for r in QuickStopReason::ALL {
            m.quick_stops.with_label_values(&[r.label()]);
        }
        for r in [
            "unauthorized",
            "bad_request",
            "conflict",
            "preflight",
            "host",
            "origin",
            "content_type",
            "limit",
            "too_large",
            "timeout",
        ] {
            m.http_rejected.with_label_values(&[r]);
        }
    }

    /// Sets `ratebench_encoder_time_law` and `ratebench_encoder_time_law_blocks` from the
    /// learner's law and counts.
    pub fn set_time_law(
        &self,
        (law, counts): (
            crate::samples::latch::TimeLaw,
            crate::samples::latch::LatchCounts,
        ),
    ) {
        let g = &self.encoder_time_law;
        g.with_label_values(&["a"]).set(law.a);
        g.with_label_values(&["a_sd"]).set(law.a_var.sqrt());
        g.with_label_values(&["s_seconds"]).set(law.s_us * 1e-6);
        g.with_label_values(&["k"]).set(law.k);
        let b = &self.encoder_time_law_blocks;
        b.with_label_values(&["used"]).set(counts.used as f64);
        b.with_label_values(&["quiet"]).set(counts.quiet as f64);
        b.with_label_values(&["misfit"]).set(counts.misfit as f64);
        b.with_label_values(&["broken"]).set(counts.broken as f64);
        b.with_label_values(&["skipped_samples"])
            .set(counts.skipped as f64);
        for (i, name) in crate::samples::latch::bin_names().iter().enumerate() {
            let g = &self.encoder_time_law_bin;
            g.with_label_values(&[name, "scale"]).set(law.scale[i]);
            g.with_label_values(&[name, "samples"])
                .set(law.bin_samples[i]);
        }
    }

    /// Sets `ratebench_channel_state` of `channel` to `state`.
    pub fn set_channel_state(&self, channel: Channel, state: ChannelState) {
        for s in ChannelState::ALL {
            self.channel_state
                .with_label_values(&[channel.name(), s.label()])
                .set(if s == state { 1.0 } else { 0.0 });
        }
    }

    /// Sets the rate, uncertainty and weight gauges of `channel` from its estimate in the
    /// fusion, `(omega, u, weight)`, or, for a channel left out of the window's fusion, the rate
    /// and uncertainty to NaN (a dashboard then draws a gap, not a false 0 rad/s line that
    /// looks like a measurement) and the weight to 0, its true weight.
    pub fn set_channel_estimate(&self, channel: Channel, used: Option<(f64, f64, f64)>) {
        let n = [channel.name()];
        let (omega, u, weight) = used.unwrap_or((f64::NAN, f64::NAN, 0.0));
        self.channel_rate.with_label_values(&n).set(omega);
        self.channel_uncertainty.with_label_values(&n).set(u);
        self.channel_weight.with_label_values(&n).set(weight);
    }

    /// Adds the estimator's refusals since the last call, `new` (the counts of
    /// [`ratebench_estimator::Rejections::since`]), to the rejection counters.
    pub fn add_rejections(&self, new: &ratebench_estimator::Rejections) {
        for c in Channel::ALL {
            let i = c.index();
            let n = c.name();
            for (reason, v) in SAMPLE_REJECTION_REASONS.into_iter().zip([
                new.out_of_range[i],
                new.stuck[i],
                new.spikes[i],
            ]) {
                self.channel_rejected_samples
                    .with_label_values(&[n, reason])
                    .inc_by(v);
            }
            for (reason, v) in WINDOW_REJECTION_REASONS
                .into_iter()
                .zip([new.edge_suspect[i], new.inconsistent[i]])
            {
                self.channel_rejected_windows
                    .with_label_values(&[n, reason])
                    .inc_by(v);
            }
        }
    }

    /// Adds a window's samples refused for a slow SYNC round trip, per channel (indexed by
    /// [`Channel::index`]), to `ratebench_channel_rejected_samples_total{reason="slow_round_trip"}`.
    pub fn add_slow_round_trip(&self, counts: &[usize; 4]) {
        for c in Channel::ALL {
            let k = counts[c.index()];
            if k > 0 {
                self.channel_rejected_samples
                    .with_label_values(&[c.name(), SLOW_ROUND_TRIP])
                    .inc_by(k as u64);
            }
        }
    }

    /// Sets `ratebench_drive_state` to `state` (one of [`DRIVE_STATES`]).
    pub fn set_drive_state(&self, state: &str) {
        for s in DRIVE_STATES {
            self.drive_state
                .with_label_values(&[s])
                .set(if s == state { 1.0 } else { 0.0 });
        }
    }
}

/// Encodes `registry` in the Prometheus text format.
pub fn encode(registry: &Registry) -> String {
    use prometheus::Encoder;
    let mut buf = Vec::new();
    // The text encoder only fails on invalid metric families, which registration refuses.
    let _ = prometheus::TextEncoder::new().encode(&registry.gather(), &mut buf);
    String::from_utf8_lossy(&buf).into_owned()
}

/// For the crate's tests: reading one series out of the exposition text.
#[cfg(test)]
pub(crate) mod test_support {
    /// The value of one series in `text` (the exposition format), e.g.
    /// `ratebench_channel_state{channel="gyro",state="stale"}`; panics, showing `text`, when it
    /// is not there.
    pub(crate) fn value(text: &str, series: &str) -> f64 {
        text.lines()
            .find_map(|l| l.strip_prefix(series)?.strip_prefix(' '))
            .unwrap_or_else(|| panic!("{series} not in\n{text}"))
            .trim()
            .parse()
            .unwrap()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_name_is_registered_once_with_its_labels() {
        let r = Registry::new();
        let m = Metrics::new(&r, &["kvh"], &["can0"]).unwrap();
        m.set_channel_state(Channel::Gyro, ChannelState::Stale);
        let text = encode(&r);
        for name in [
            "ratebench_rate_radians_per_second",
            "ratebench_rate_uncertainty_radians_per_second",
            "ratebench_rate_setpoint_radians_per_second",
            "ratebench_fresh_rate_radians_per_second",
            "ratebench_fresh_rate_uncertainty_radians_per_second",
            "ratebench_rate_error_radians_per_second",
            "ratebench_channel_rate_radians_per_second{channel=\"gyro\"}",
            "ratebench_channel_uncertainty_radians_per_second{channel=\"encoder\"}",
            "ratebench_channel_weight_ratio{channel=\"centripetal\"}",
            "ratebench_channel_state{channel=\"gyro\",state=\"stale\"} 1",
            "ratebench_channel_state{channel=\"gyro\",state=\"ok\"} 0",
            "ratebench_channel_rejections_total{channel=\"tangential\",reason=\"stale\"} 0",
            "ratebench_link_frames_total{link=\"kvh\"} 0",
            "ratebench_link_crc_errors_total{link=\"kvh\"}",
            "ratebench_link_bytes_skipped_total{link=\"kvh\"}",
            "ratebench_link_sequence_gaps_total{link=\"kvh\"}",
            "ratebench_link_clock_rejected_frames_total{link=\"kvh\"} 0",
            "ratebench_link_clock_restarts_total{link=\"kvh\"} 0",
            "ratebench_link_reconnects_total{link=\"can0\"}",
            "ratebench_can_error_frames_total{link=\"can0\"}",
            "ratebench_can_rejected_frames_total{link=\"can0\"} 0",
            "ratebench_can_frames_lost_total{link=\"can0\"} 0",
            "ratebench_link_frames_total{link=\"can0\"} 0",
            "ratebench_drive_state{state=\"unknown\"} 1",
            "ratebench_drive_heartbeat_age_seconds",
            "ratebench_motor_torque_commanded_newton_meters",
            "ratebench_motor_torque_actual_newton_meters",
            "ratebench_control_loop_period_seconds_bucket{le=\"0.00001\"}",
            "ratebench_control_compute_seconds_bucket",
            "ratebench_estimator_compute_seconds_bucket",
            "ratebench_frame_to_command_latency_seconds_bucket",
            "ratebench_control_deadline_misses_total 0",
            "ratebench_quick_stops_total{reason=\"no_estimate\"} 0",
            "ratebench_http_requests_rejected_total{reason=\"unauthorized\"} 0",
            "ratebench_record_dropped_total 0",
            "ratebench_dut_emcy_total{class=\"device_hardware\"} 0",
            "ratebench_dut_emcy_total{class=\"reserved\"} 0",
            "ratebench_unknown_node_emcy_total 0",
        ] {
            assert!(text.contains(name), "{name} missing from\n{text}");
        }
        // The learned time law, once set.
        m.set_time_law((
            crate::samples::latch::TimeLaw {
                a: 0.25,
                a_var: 0.0004,
                s_us: 62.5,
                k: 0.125,
                scale: [2.5, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.5],
                bin_samples: [10.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 3.0],
            },
            crate::samples::latch::LatchCounts {
                used: 7,
                misfit: 2,
                ..Default::default()
            },
        ));
        let text = encode(&r);
        for name in [
            "ratebench_encoder_time_law{param=\"a\"} 0.25",
            "ratebench_encoder_time_law{param=\"a_sd\"} 0.02",
            "ratebench_encoder_time_law{param=\"s_seconds\"} 0.0000625",
            "ratebench_encoder_time_law{param=\"k\"} 0.125",
            "ratebench_encoder_time_law_blocks{outcome=\"used\"} 7",
            "ratebench_encoder_time_law_blocks{outcome=\"misfit\"} 2",
            "ratebench_encoder_time_law_blocks{outcome=\"quiet\"} 0",
            "ratebench_encoder_time_law_bin{excess_us=\"0-16\",stat=\"scale\"} 2.5",
            "ratebench_encoder_time_law_bin{excess_us=\"0-16\",stat=\"samples\"} 10",
            "ratebench_encoder_time_law_bin{excess_us=\"1024-2048\",stat=\"scale\"} 1",
            "ratebench_encoder_time_law_bin{excess_us=\"2048-\",stat=\"scale\"} 0.5",
            "ratebench_encoder_time_law_bin{excess_us=\"2048-\",stat=\"samples\"} 3",
        ] {
            assert!(text.contains(name), "{name} missing from\n{text}");
        }
        // A serial link has no CAN series, a CAN link no CRC or sequence numbers.
        for name in [
            "ratebench_can_error_frames_total{link=\"kvh\"}",
            "ratebench_can_rejected_frames_total{link=\"kvh\"}",
            "ratebench_link_crc_errors_total{link=\"can0\"}",
            "ratebench_link_sequence_gaps_total{link=\"can0\"}",
        ] {
            assert!(!text.contains(name), "{name} in\n{text}");
        }
        // A channel without an estimate shows no rate (NaN), not 0 rad/s.
        assert!(
            text.contains("ratebench_channel_rate_radians_per_second{channel=\"gyro\"} NaN"),
            "{text}"
        );
        for c in Channel::ALL {
            for r in SAMPLE_REJECTION_REASONS {
                let s = format!(
                    "ratebench_channel_rejected_samples_total{{channel=\"{}\",reason=\"{r}\"}} 0",
                    c.name()
                );
                assert!(text.contains(&s), "{s} missing");
            }
            for r in WINDOW_REJECTION_REASONS {
                let s = format!(
                    "ratebench_channel_rejected_windows_total{{channel=\"{}\",reason=\"{r}\"}} 0",
                    c.name()
                );
                assert!(text.contains(&s), "{s} missing");
            }
        }
        // Registering twice in one registry is refused, not silently merged.
        assert!(Metrics::new(&r, &[], &[]).is_err());
    }

    /// The classes follow CiA 301's table of error codes, the specific byte before the
    /// generic nibble.
    #[test]
    fn emcy_codes_fall_in_their_cia301_class() {
        for (code, class) in [
            (0x0000, "error_reset"),
            (0x0001, "reserved"),
            (0x1000, "generic"),
            (0x2310, "current"),
            (0x3210, "voltage"),
            (0x4210, "temperature"),
            (0x5000, "device_hardware"),
            (0x6010, "device_software"),
            (0x7305, "additional_modules"),
            (0x8130, "monitoring"),
            (0x9000, "external"),
            (0xA000, "reserved"),
            (0xF001, "additional_functions"),
            (0xFF42, "device_specific"),
        ] {
            assert_eq!(emcy_class(code), class, "{code:#06x}");
        }
    }

    /// Parses the value of the series `name{labels}` out of `text`.
    use super::test_support::value;

    #[test]
    fn rejections_add_per_channel_and_reason_and_unused_channels_show_nan() {
        let r = Registry::new();
        let m = Metrics::new(&r, &[], &[]).unwrap();
        let mut a = ratebench_estimator::Rejections::default();
        a.out_of_range[Channel::Centripetal.index()] = 3;
        a.spikes[Channel::Gyro.index()] = 2;
        a.inconsistent[Channel::Encoder.index()] = 5;
        m.add_rejections(&a);
        let mut b = a;
        b.spikes[Channel::Gyro.index()] = 7;
        b.edge_suspect[Channel::Tangential.index()] = 1;
        m.add_rejections(&b.since(&a));
        m.add_slow_round_trip(&[0, 0, 0, 4]);
        m.add_slow_round_trip(&[0, 0, 0, 2]);
        let text = encode(&r);
        let s = |c: &str, reason: &str| {
            value(
                &text,
                &format!(
                    "ratebench_channel_rejected_samples_total{{channel=\"{c}\",reason=\"{reason}\"}}"
                ),
            )
        };
        let w = |c: &str, reason: &str| {
            value(
                &text,
                &format!(
                    "ratebench_channel_rejected_windows_total{{channel=\"{c}\",reason=\"{reason}\"}}"
                ),
            )
        };
        assert_eq!(s("centripetal", "out_of_range"), 3.0);
        assert_eq!(s("gyro", "spike"), 7.0);
        assert_eq!(s("gyro", "out_of_range"), 0.0);
        assert_eq!(s("centripetal", "spike"), 0.0);
        assert_eq!(s("encoder", "slow_round_trip"), 6.0);
        assert_eq!(s("tangential", "slow_round_trip"), 0.0, "preset at 0");
        assert_eq!(w("encoder", "inconsistent"), 5.0);
        assert_eq!(w("tangential", "edge_suspect"), 1.0);
        assert_eq!(w("gyro", "inconsistent"), 0.0);

        m.set_channel_estimate(Channel::Gyro, Some((0.1, 1e-6, 0.9)));
        m.set_channel_estimate(Channel::Encoder, None);
        let text = encode(&r);
        let g = |name: &str, c: &str| value(&text, &format!("{name}{{channel=\"{c}\"}}"));
        assert_eq!(g("ratebench_channel_rate_radians_per_second", "gyro"), 0.1);
        assert_eq!(g("ratebench_channel_weight_ratio", "gyro"), 0.9);
        assert!(g("ratebench_channel_rate_radians_per_second", "encoder").is_nan());
        assert!(
            g(
                "ratebench_channel_uncertainty_radians_per_second",
                "encoder"
            )
            .is_nan()
        );
        assert_eq!(g("ratebench_channel_weight_ratio", "encoder"), 0.0);
    }
}
