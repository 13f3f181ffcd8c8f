//! The access keys of the service's two servers: the HTTP API's (`listen`, `token`, the
//! limits at the top of `[service]`) and the SCPI server's (`[service.scpi]`).

use std::net::SocketAddr;

use ratebench_core::config::{Checker, ConfigError};
use serde::Deserialize;

use super::ServiceConfig;

/// `[service.scpi]`: the SCPI server (IEEE 488.2 / SCPI over TCP, `docs/scpi.md`), off when
/// the section is absent.
///
/// ```toml
/// [service.scpi]
/// listen = "127.0.0.1:5025"   # host:port (5025 by convention); off loopback `service.token` is required
/// max_clients = 8             # connections served at once, 1..=1024; more are closed at once (counted)
/// max_line_bytes = 4096       # longest program message, bytes, 64..=1048576; longer: -363, discarded
/// idle_timeout_s = 600.0      # no complete message this long: the connection is closed, s, > 0
/// model = "ratebench"         # *IDN? model field
/// serial = "0"                # *IDN? serial number field
/// sequence_root = "/srv/ratebench/sequences"  # optional, an absolute path: see below
/// ```
///
/// `sequence_root`: where `SEQuence:RUN "<sequence>","<output>"` finds its files. When set,
/// both paths are taken relative to it, from every client, and a path that is absolute, has
/// a `..` component or leads out of it (through a symbolic link) is refused (-257). When
/// absent, the paths are taken as given (absolute, or relative to the service's working
/// directory), but only from a loopback client: off loopback `SEQuence:RUN` is refused
/// (-257), since it reads and writes files on the service's host.
///
/// When `service.token` is set, a session must send `SYSTem:AUTHenticate "<token>"` before
/// any command that changes state (the same token as the HTTP API's bearer token).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ScpiConfig {
    /// Listen address, `host:port`.
    pub listen: String,
    /// Connections served at once.
    pub max_clients: usize,
    /// The longest program message (line), bytes.
    pub max_line_bytes: usize,
    /// A connection without a complete message this long is closed, s.
    pub idle_timeout_s: f64,
    /// `*IDN?`'s model field.
    pub model: String,
    /// `*IDN?`'s serial number field.
    pub serial: String,
    /// The folder `SEQuence:RUN`'s paths are taken under (absolute); `None`: any path, from
    /// loopback clients only.
    pub sequence_root: Option<std::path::PathBuf>,
}

impl Default for ScpiConfig {
    fn default() -> Self {
        ScpiConfig {
            listen: "127.0.0.1:5025".into(),
            max_clients: 8,
            max_line_bytes: 4096,
            idle_timeout_s: 600.0,
            model: "ratebench".into(),
            serial: "0".into(),
            sequence_root: None,
        }
    }
}

impl ScpiConfig {
    /// The listen address, parsed (checked at start, so `None` only for an unchecked config).
    pub fn listen_addr(&self) -> Option<SocketAddr> {
        self.listen.parse().ok()
    }
}

/// `[service.scpi]`: a listen address, a token off loopback, the limits, printable `*IDN?`
/// fields.
fn check_scpi(f: &str, scpi: &ScpiConfig, has_token: bool) -> Result<(), ConfigError> {
    let c = Checker::new(f, "service.scpi");
    let listen = scpi.listen_addr();
    c.check(
        listen.is_some(),
        "listen",
        format!("{:?}", scpi.listen),
        "an IP address and port, e.g. \"127.0.0.1:5025\"",
    )?;
    c.check(
        listen.is_some_and(|l| l.ip().is_loopback()) || has_token,
        "listen",
        &scpi.listen,
        "a loopback address, or set `service.token` (SCPI sessions then authenticate with it)",
    )?;
    c.check(
        (1..=1024).contains(&scpi.max_clients),
        "max_clients",
        scpi.max_clients,
        "1..=1024",
    )?;
    c.check(
        (64..=1 << 20).contains(&scpi.max_line_bytes),
        "max_line_bytes",
        scpi.max_line_bytes,
        "64..=1048576 bytes",
    )?;
    c.positive("idle_timeout_s", scpi.idle_timeout_s)?;
    if let Some(root) = &scpi.sequence_root {
        c.check(
            root.is_absolute(),
            "sequence_root",
            root.display(),
            "an absolute path to a folder",
        )?;
    }
    for (key, v) in [("model", &scpi.model), ("serial", &scpi.serial)] {
        c.check(
            !v.is_empty()
                && v.len() <= 64
                && v.chars().all(|ch| ch.is_ascii_graphic() || ch == ' ')
                && !v.contains([',', ';']),
            key,
            format!("{v:?}"),
            "1 to 64 printable ASCII characters, no comma or semicolon",
        )?;
    }
    Ok(())
}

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
    if let Some(scpi) = &service.scpi {
        check_scpi(f, scpi, service.token.is_some())?;
    }
    Ok(listen)
}

#[cfg(test)]
mod tests {
    use std::path::Path;

    use ratebench_core::BenchConfig;
    use ratebench_core::config::ConfigError;

    use crate::config::Settings;
    use crate::config::tests::BENCH;

    fn settings(service: &str) -> Result<Settings, ConfigError> {
        let text = format!("{BENCH}\n[service]\n{service}");
        let bench = BenchConfig::from_toml(&text, "bench.toml", Path::new("/cfg"))?;
        Settings::from_bench(bench)
    }

    #[test]
    fn scpi_is_off_unless_configured_and_its_defaults_are_valid() {
        assert_eq!(settings("").unwrap().service.scpi, None);
        let s = settings("[service.scpi]\n").unwrap();
        let scpi = s.service.scpi.unwrap();
        assert_eq!(scpi.listen_addr(), Some("127.0.0.1:5025".parse().unwrap()));
        assert_eq!((scpi.max_clients, scpi.max_line_bytes), (8, 4096));
    }

    #[test]
    fn bad_scpi_values_name_their_key() {
        let cases = [
            (
                "listen = \"localhost:5025\"",
                "service.scpi.listen",
                "IP address",
            ),
            (
                "listen = \"0.0.0.0:5025\"",
                "service.scpi.listen",
                "service.token",
            ),
            ("max_clients = 0", "service.scpi.max_clients", "1..=1024"),
            (
                "max_line_bytes = 10",
                "service.scpi.max_line_bytes",
                "64..=",
            ),
            ("idle_timeout_s = 0.0", "service.scpi.idle_timeout_s", "> 0"),
            ("model = \"a,b\"", "service.scpi.model", "no comma"),
            ("serial = \"\"", "service.scpi.serial", "1 to 64"),
            (
                "sequence_root = \"runs\"",
                "service.scpi.sequence_root",
                "absolute",
            ),
        ];
        for (line, want_key, want_allowed) in cases {
            match settings(&format!("[service.scpi]\n{line}\n")) {
                Err(ConfigError::Invalid { key, allowed, .. }) => {
                    assert_eq!(key, want_key, "{line}");
                    assert!(allowed.contains(want_allowed), "{line}: {allowed}");
                }
                other => panic!("{line}: expected an invalid value, got {other:?}"),
            }
        }
        // An unknown key is refused by name.
        let e = settings("[service.scpi]\nport = 5025\n").unwrap_err();
        assert!(e.to_string().contains("port"), "{e}");
    }

    #[test]
    fn off_loopback_scpi_needs_the_token() {
        let s = settings("token = \"0123456789ab\"\n[service.scpi]\nlisten = \"0.0.0.0:5025\"\n");
        assert!(s.is_ok(), "{s:?}");
    }
}
