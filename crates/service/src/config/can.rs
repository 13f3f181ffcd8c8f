//! `[service.can]`'s checks (and a link's `latency_s`, which serial links share).

use ratebench_core::config::{Checker, ConfigError};
use ratebench_core::{BenchConfig, Channel};

use serde::Deserialize;

use super::{CanConfig, MAX_LATENCY_S, ServiceConfig, boot, is_label};

/// `[service.can] encoder_time_u`: where the encoder's samples' own time uncertainty comes
/// from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EncoderTimeU {
    /// None of their own: the channel's `time_jitter_s` alone.
    #[default]
    Off,
    /// Each TPDO's round trip's excess over the floor, through the fixed round-trip model
    /// (`ratebench_service::samples::SyncClock::round_trip_time`).
    RoundTrip,
    /// Each TPDO's round trip's excess over the floor, through the law learned from the
    /// encoder's own angles (`ratebench_service::samples::latch`).
    Learned,
}

impl EncoderTimeU {
    /// The name in `[service.can] encoder_time_u` and in a recording's `meta.toml`.
    pub fn name(self) -> &'static str {
        match self {
            EncoderTimeU::Off => "off",
            EncoderTimeU::RoundTrip => "round_trip",
            EncoderTimeU::Learned => "learned",
        }
    }
}

/// `[service.can] round_trip_margin_s`'s default, s.
pub const DEFAULT_ROUND_TRIP_MARGIN_S: f64 = 2e-3;
/// The largest `[service.can] round_trip_margin_s`, s.
pub const MAX_ROUND_TRIP_MARGIN_S: f64 = 1.0;
/// The smallest non-zero `[service.can] round_trip_margin_s`, s.
pub const MIN_ROUND_TRIP_MARGIN_S: f64 = 1e-4;

pub(super) fn default_round_trip_margin() -> f64 {
    DEFAULT_ROUND_TRIP_MARGIN_S
}

impl CanConfig {
    /// `round_trip_margin_s` in µs, `None` when it is 0 (the check off).
    pub fn round_trip_margin_us(&self) -> Option<u64> {
        (self.round_trip_margin_s > 0.0).then(|| (self.round_trip_margin_s * 1e6).round() as u64)
    }

    /// The COB-ID whose samples carry a time uncertainty from their round trip: the encoder's
    /// TPDO1 with `encoder_time_u = "round_trip"` or `"learned"`.
    pub fn time_u_cob_id(&self) -> Option<u16> {
        match (&self.encoder, self.encoder_time_u) {
            (Some(e), EncoderTimeU::RoundTrip | EncoderTimeU::Learned) => {
                Some(0x180 + u16::from(e.node.get()))
            }
            _ => None,
        }
    }

    /// The per-COB-ID round-trip margins, µs: the encoder's TPDO1 with
    /// `encoder_round_trip_margin_s`, when both are set.
    pub fn tpdo_round_trip_margins_us(&self) -> Vec<(u16, u64)> {
        match (&self.encoder, self.encoder_round_trip_margin_s) {
            (Some(e), Some(m)) => vec![(0x180 + u16::from(e.node.get()), (m * 1e6).round() as u64)],
            _ => Vec::new(),
        }
    }
}

/// A link's `latency_s`: 0 to [`MAX_LATENCY_S`].
pub(super) fn check_latency(c: &Checker, latency_s: f64) -> Result<(), ConfigError> {
    c.check(
        latency_s.is_finite() && (0.0..=MAX_LATENCY_S).contains(&latency_s),
        "latency_s",
        latency_s,
        &format!("0 to {MAX_LATENCY_S} s"),
    )
}

/// `[service.can]`'s round-trip keys: the margins, and the encoder's time uncertainty (which
/// needs an encoder stamped by its SYNC).
fn check_round_trips(
    cc: &Checker,
    can: &CanConfig,
    bench: &BenchConfig,
) -> Result<(), ConfigError> {
    let m = can.round_trip_margin_s;
    cc.check(
        m == 0.0 || (MIN_ROUND_TRIP_MARGIN_S..=MAX_ROUND_TRIP_MARGIN_S).contains(&m),
        "round_trip_margin_s",
        m,
        &format!(
            "0 (no round-trip check) or {MIN_ROUND_TRIP_MARGIN_S} to {MAX_ROUND_TRIP_MARGIN_S} s"
        ),
    )?;
    if let Some(m) = can.encoder_round_trip_margin_s {
        cc.check(
            (MIN_ROUND_TRIP_MARGIN_S..=MAX_ROUND_TRIP_MARGIN_S).contains(&m),
            "encoder_round_trip_margin_s",
            m,
            &format!("{MIN_ROUND_TRIP_MARGIN_S} to {MAX_ROUND_TRIP_MARGIN_S} s (absent: round_trip_margin_s)"),
        )?;
    }
    if can.encoder_time_u != EncoderTimeU::Off {
        let name = format!("\"{}\"", can.encoder_time_u.name());
        cc.check(
            can.encoder.is_some() && can.stamp == crate::samples::CanStamp::Sync,
            "encoder_time_u",
            &name,
            "\"off\", or \"round_trip\" or \"learned\" with an encoder ([service.can] \
             encoder) stamped by its SYNC (stamp = \"sync\")",
        )?;
    }
    if can.encoder_time_u == EncoderTimeU::Learned {
        // The learner takes the angles' random error off their residuals: it must be known.
        let known = bench.channels.encoder.as_ref().is_some_and(|m| {
            ratebench_estimator::channels::EncoderChannel::from_model(m, None)
                .and_then(|c| c.random_sigma())
                .is_some()
        });
        cc.check(
            known,
            "encoder_time_u",
            "\"learned\"",
            "\"learned\" with an encoder channel whose random error is given ([channels.encoder] \
             sigma or mixture, not \"estimate\")",
        )?;
    }
    Ok(())
}

/// `[service.can]`: the SYNC rate, the label, nodes that the bench configures, and distinct
/// node-IDs.
pub(super) fn check_can(
    f: &str,
    can: &CanConfig,
    service: &ServiceConfig,
    bench: &BenchConfig,
) -> Result<(), ConfigError> {
    let cc = Checker::new(f, "service.can");
    let s = can.sync_rate_hz;
    cc.check(
        s.is_finite() && s >= 1.0 && s <= service.control.rate_hz,
        "sync_rate_hz",
        s,
        "1 Hz to the control rate",
    )?;
    check_latency(&cc, can.latency_s)?;
    check_round_trips(&cc, can, bench)?;
    let n = can.sync_counter;
    cc.check(
        n == 0 || (2..=240).contains(&n),
        "sync_counter",
        n,
        "0 (no SYNC counter) or 2..=240 (the counter's overflow value, 0x1019)",
    )?;
    for (i, t) in can.tpdo_sync.iter().enumerate() {
        let key = |k: &str| format!("tpdo_sync[{i}].{k}");
        cc.check(
            n >= 2 || t.every == 1,
            &key("cob_id"),
            format!("{:#05x}", t.cob_id),
            "a TPDO on every SYNC (every = 1), or one told by the SYNC counter: set \
             sync_counter (2..=240) first",
        )?;
        cc.check(
            (0x001..=0x7FF).contains(&t.cob_id) && t.cob_id != 0x080,
            &key("cob_id"),
            format!("{:#05x}", t.cob_id),
            "an 11-bit COB-ID other than SYNC's (0x080)",
        )?;
        cc.check(
            (1..=240).contains(&t.every) && (n == 0 || n.is_multiple_of(t.every.max(1))),
            &key("every"),
            t.every,
            &format!("a transmission type 1..=240 that divides sync_counter ({n})"),
        )?;
        cc.check(
            (1..=n.max(1)).contains(&t.start),
            &key("start"),
            t.start,
            &format!("a SYNC start value 1..=sync_counter ({n})"),
        )?;
    }
    cc.check(
        is_label(&can.name),
        "name",
        format!("{:?}", can.name),
        "a label of letters, digits, '_' or '-'",
    )?;
    if let Some(enc) = &can.encoder {
        enc.validate().map_err(|err| ConfigError::Invalid {
            file: f.to_string(),
            key: "service.can.encoder".into(),
            value: format!("node {}", enc.node),
            allowed: err.to_string(),
        })?;
        cc.check(
            bench.channels.has(Channel::Encoder),
            "encoder",
            "(set)",
            "an encoder that [channels.encoder] configures",
        )?;
    }
    if can.accelerometer.is_some() {
        cc.check(
            bench.channels.has(Channel::Tangential) || bench.channels.has(Channel::Centripetal),
            "accelerometer",
            "(set)",
            "an accelerometer whose channels [channels] configures",
        )?;
    }
    boot::check_boot(f, can, &cc)?;
    let mut nodes = vec![(service.drive.node, "drive.node")];
    if let Some(e) = &can.encoder {
        nodes.push((e.node.get(), "can.encoder.node"));
    }
    if let Some(a) = &can.accelerometer {
        nodes.push((a.node().get(), "can.accelerometer.node"));
    }
    let c = Checker::new(f, "service");
    for i in 0..nodes.len() {
        for j in 0..i {
            c.check(
                nodes[i].0 != nodes[j].0,
                nodes[i].1,
                nodes[i].0,
                &format!("a node-ID different from {}", nodes[j].1),
            )?;
        }
    }
    Ok(())
}
