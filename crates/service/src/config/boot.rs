//! `[service.can]`'s boot-up settings: the master heartbeat and the node setups.

use ratebench_canopen::boot::BootSet;
use ratebench_core::config::{Checker, ConfigError};

use super::CanConfig;

/// `[service.can]`'s boot-up: a master heartbeat when nodes are set up, every setup valid
/// against it (consumer times, PDO numbers, COB-IDs), each node-ID once.
pub(super) fn check_boot(f: &str, can: &CanConfig, cc: &Checker) -> Result<(), ConfigError> {
    cc.check(
        can.boot_timeout_s.is_finite() && can.boot_timeout_s > 0.0 && can.boot_timeout_s <= 600.0,
        "boot_timeout_s",
        can.boot_timeout_s,
        "more than 0 and at most 600 s",
    )?;
    cc.check(
        (1..=10_000).contains(&can.sdo_timeout_ms),
        "sdo_timeout_ms",
        can.sdo_timeout_ms,
        "1..=10000 ms",
    )?;
    let invalid = |key: String, err: ratebench_canopen::Error| match err {
        ratebench_canopen::Error::Config {
            key: k,
            value,
            allowed,
        } => ConfigError::Invalid {
            file: f.to_string(),
            key: format!("{key}: {k}"),
            value,
            allowed,
        },
        other => ConfigError::Invalid {
            file: f.to_string(),
            key,
            value: "(set)".into(),
            allowed: other.to_string(),
        },
    };
    if let Some(m) = &can.master {
        m.validate()
            .map_err(|e| invalid("service.can.master".into(), e))?;
    }
    if can.node.is_empty() {
        return Ok(());
    }
    let Some(master) = &can.master else {
        return Err(ConfigError::Invalid {
            file: f.to_string(),
            key: "service.can.master".into(),
            value: "(absent)".into(),
            allowed: "{ node_id, period_ms }: the master's heartbeat, which [[service.can.node]] \
                      consumer heartbeats watch"
                .into(),
        });
    };
    BootSet::new(
        &can.node,
        master,
        can.boot_options(),
        std::time::Duration::ZERO,
    )
    .map(|_| ())
    .map_err(|e| invalid("service.can.node".into(), e))
}
