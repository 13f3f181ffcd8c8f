//! The checks of the HTTP API's keys at the top of `[service]`.

use std::net::SocketAddr;

use ratebench_core::ConfigError;
use ratebench_core::config::Checker;

use super::ServiceConfig;

/// The listen address, the token, and the keys at the top of `[service]`.
pub(super) fn check_api(f: &str, service: &ServiceConfig) -> Result<SocketAddr, ConfigError> {
    let c = Checker::new(f, "service");
    let listen: SocketAddr = service.listen.parse().map_err(|_| ConfigError::Invalid {
        file: f.to_string(),
        key: "service.listen".into(),
        value: format!("{:?}", service.listen),
        allowed: "an IP address and port, e.g. \"127.0.0.1:9187\"".into(),
    })?;
    if let Some(t) = &service.token {
        c.check(
            t.len() >= 8 && t.chars().all(|ch| ch.is_ascii_graphic()),
            "token",
            "(hidden)",
            "at least 8 printable ASCII characters without spaces",
        )?;
    }
    c.check(
        listen.ip().is_loopback() || service.token.is_some(),
        "token",
        "(absent)",
        "a token when `service.listen` is not a loopback address",
    )?;
    c.check(
        service.max_profile_segments >= 1,
        "max_profile_segments",
        service.max_profile_segments,
        "at least 1",
    )?;
    c.check(
        service.max_profile_bytes >= 1024,
        "max_profile_bytes",
        service.max_profile_bytes,
        "at least 1024 bytes",
    )?;
    c.check(
        (1..=600_000).contains(&service.http_read_timeout_ms),
        "http_read_timeout_ms",
        service.http_read_timeout_ms,
        "1..=600000 ms",
    )?;
    c.positive("heartbeat_timeout_s", service.heartbeat_timeout_s)?;
    c.check(
        service.record_queue >= 16,
        "record_queue",
        service.record_queue,
        "at least 16 entries",
    )?;
    Ok(listen)
}
