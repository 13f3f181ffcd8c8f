//! The service's Prometheus metrics, registered in a registry the caller passes in.
//!
//! Names follow the Prometheus naming guide (base units, `_total` counters, `_ratio` for 0–1); a
//! Grafana dashboard is written against them, so they are fixed. `channel` is one of `gyro`,
//! `tangential`, `centripetal`, `encoder`; `link` is a link's configured name.

use prometheus::{
    Gauge, GaugeVec, Histogram, HistogramOpts, IntCounter, IntCounterVec, Opts, Registry,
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
    /// `ratebench_can_error_frames_total{link}`.
    pub can_error_frames: IntCounterVec,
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
    /// `ratebench_http_requests_rejected_total{reason}`.
    pub http_rejected: IntCounterVec,
    /// `ratebench_record_dropped_total`.
    pub record_dropped: IntCounter,
}

/// The label values of `ratebench_drive_state{state}`.
pub const DRIVE_STATES: [&str; 9] = [
    "not_ready_to_switch_on",
    "switch_on_disabled",
    "ready_to_switch_on",
    "switched_on",
    "operation_enabled",
    "quick_stop_active",
    "fault_reaction_active",
    "fault",
    "unknown",
];

/// Histogram buckets from 10 µs to about 0.33 s, doubling.
pub fn time_buckets() -> Vec<f64> {
    (0..16).map(|i| 10e-6 * f64::from(1u32 << i)).collect()
}

fn gauge(r: &Registry, name: &str, help: &str) -> Result<Gauge, prometheus::Error> {
    let g = Gauge::new(name, help)?;
    r.register(Box::new(g.clone()))?;
    Ok(g)
}

fn gauge_vec(
    r: &Registry,
    name: &str,
    help: &str,
    labels: &[&str],
) -> Result<GaugeVec, prometheus::Error> {
    let g = GaugeVec::new(Opts::new(name, help), labels)?;
    r.register(Box::new(g.clone()))?;
    Ok(g)
}

fn counter_vec(
    r: &Registry,
    name: &str,
    help: &str,
    labels: &[&str],
) -> Result<IntCounterVec, prometheus::Error> {
    let c = IntCounterVec::new(Opts::new(name, help), labels)?;
    r.register(Box::new(c.clone()))?;
    Ok(c)
}

fn counter(r: &Registry, name: &str, help: &str) -> Result<IntCounter, prometheus::Error> {
    let c = IntCounter::new(name, help)?;
    r.register(Box::new(c.clone()))?;
    Ok(c)
}

fn histogram(r: &Registry, name: &str, help: &str) -> Result<Histogram, prometheus::Error> {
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
            rate: gauge(r, "ratebench_rate_radians_per_second", "Fused table rate.")?,
            rate_uncertainty: gauge(
                r,
                "ratebench_rate_uncertainty_radians_per_second",
                "Standard uncertainty of the fused rate.",
            )?,
            rate_setpoint: gauge(
                r,
                "ratebench_rate_setpoint_radians_per_second",
                "Reference rate of the controller (profile setpoint under the rate and acceleration limits).",
            )?,
            rate_error: gauge(
                r,
                "ratebench_rate_error_radians_per_second",
                "Reference rate minus fused rate.",
            )?,
            channel_rate: gauge_vec(
                r,
                "ratebench_channel_rate_radians_per_second",
                "Rate estimate of one channel over the latest window.",
                ch,
            )?,
            channel_uncertainty: gauge_vec(
                r,
                "ratebench_channel_uncertainty_radians_per_second",
                "Standard uncertainty of one channel's estimate.",
                ch,
            )?,
            channel_weight: gauge_vec(
                r,
                "ratebench_channel_weight_ratio",
                "Weight of one channel in the fused rate (0 to 1).",
                ch,
            )?,
            channel_state: gauge_vec(
                r,
                "ratebench_channel_state",
                "1 for the channel's current state (ok, stale, rejected, missing), else 0.",
                &["channel", "state"],
            )?,
            channel_rejections: counter_vec(
                r,
                "ratebench_channel_rejections_total",
                "Times a channel went out of the fusion (stale: its timeout passed; estimator: rejected), each episode of consecutive windows once.",
                &["channel", "reason"],
            )?,
            link_frames: counter_vec(
                r,
                "ratebench_link_frames_total",
                "Good frames received on a link.",
                link,
            )?,
            link_crc_errors: counter_vec(
                r,
                "ratebench_link_crc_errors_total",
                "Frames that failed their CRC on a link.",
                link,
            )?,
            link_bytes_skipped: counter_vec(
                r,
                "ratebench_link_bytes_skipped_total",
                "Bytes skipped while resynchronising on a link.",
                link,
            )?,
            link_sequence_gaps: counter_vec(
                r,
                "ratebench_link_sequence_gaps_total",
                "Frames lost according to the sequence numbers on a link.",
                link,
            )?,
            link_reconnects: counter_vec(
                r,
                "ratebench_link_reconnects_total",
                "Times a link was reopened after it vanished.",
                link,
            )?,
            can_error_frames: counter_vec(
                r,
                "ratebench_can_error_frames_total",
                "CAN bus error frames and adapter error reports.",
                link,
            )?,
            can_rejected_frames: counter_vec(
                r,
                "ratebench_can_rejected_frames_total",
                "CAN input that did not decode: a frame of a node in use that does not unpack (a TPDO of the wrong length, a bad heartbeat or EMCY), an slcan line that does not parse.",
                link,
            )?,
            can_frames_lost: counter_vec(
                r,
                "ratebench_can_frames_lost_total",
                "CAN frames lost because the receiver fell behind.",
                link,
            )?,
            drive_state: gauge_vec(
                r,
                "ratebench_drive_state",
                "1 for the drive's current CiA 402 state, else 0.",
                &["state"],
            )?,
            drive_heartbeat_age: gauge(
                r,
                "ratebench_drive_heartbeat_age_seconds",
                "Time since the drive's last heartbeat.",
            )?,
            torque_commanded: gauge(
                r,
                "ratebench_motor_torque_commanded_newton_meters",
                "Torque commanded to the drive.",
            )?,
            torque_actual: gauge(
                r,
                "ratebench_motor_torque_actual_newton_meters",
                "Torque the drive reports (0x6077).",
            )?,
            loop_period: histogram(
                r,
                "ratebench_control_loop_period_seconds",
                "Time between the starts of two control cycles.",
            )?,
            control_compute: histogram(
                r,
                "ratebench_control_compute_seconds",
                "Compute time of one control cycle.",
            )?,
            estimator_compute: histogram(
                r,
                "ratebench_estimator_compute_seconds",
                "Compute time of one estimator window.",
            )?,
            frame_to_command: histogram(
                r,
                "ratebench_frame_to_command_latency_seconds",
                "From the receipt of the newest frame an estimate used to the command that follows it.",
            )?,
            deadline_misses: counter(
                r,
                "ratebench_control_deadline_misses_total",
                "Control cycles that started more than one period late.",
            )?,
            quick_stops: counter_vec(
                r,
                "ratebench_quick_stops_total",
                "Quick stops commanded, by reason.",
                &["reason"],
            )?,
            http_rejected: counter_vec(
                r,
                "ratebench_http_requests_rejected_total",
                "HTTP requests refused, by reason.",
                &["reason"],
            )?,
            record_dropped: counter(
                r,
                "ratebench_record_dropped_total",
                "Recorder entries dropped because the writer could not keep up.",
            )?,
        };
        for c in Channel::ALL {
            let n = c.name();
            m.channel_rate.with_label_values(&[n]).set(0.0);
            m.channel_uncertainty.with_label_values(&[n]).set(0.0);
            m.channel_weight.with_label_values(&[n]).set(0.0);
            m.set_channel_state(c, ChannelState::Missing);
            for reason in ["stale", "estimator", "too_few_samples"] {
                m.channel_rejections.with_label_values(&[n, reason]);
            }
        }
        let serial_series = [
            &m.link_frames,
            &m.link_reconnects,
            &m.link_crc_errors,
            &m.link_bytes_skipped,
            &m.link_sequence_gaps,
        ];
        let can_series = [
            &m.link_frames,
            &m.link_reconnects,
            &m.can_error_frames,
            &m.can_rejected_frames,
            &m.can_frames_lost,
        ];
        for (links, series) in [(serial, serial_series), (can, can_series)] {
            for l in links {
                for v in series {
                    v.with_label_values(&[*l]);
                }
            }
        }
        m.set_drive_state("unknown");
        for r in QuickStopReason::ALL {
            m.quick_stops.with_label_values(&[r.label()]);
        }
        for r in ["unauthorized", "bad_request"] {
            m.http_rejected.with_label_values(&[r]);
        }
        Ok(m)
    }

    /// Sets `ratebench_channel_state` of `channel` to `state`.
    pub fn set_channel_state(&self, channel: Channel, state: ChannelState) {
        for s in ChannelState::ALL {
            self.channel_state
                .with_label_values(&[channel.name(), s.label()])
                .set(if s == state { 1.0 } else { 0.0 });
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
        // Registering twice in one registry is refused, not silently merged.
        assert!(Metrics::new(&r, &[], &[]).is_err());
    }
}
