//! The virtual bench's configuration: its profile files compiled in, the `[service]` table the
//! tests run with, and TOML merging.

use std::path::{Path, PathBuf};

use crate::error::{HarnessError, io};

/// The virtual bench's files, compiled in: (file name, contents). `virtual-bench.toml` names
/// `bench.toml`, which names `encoder_sys.csv`, all relative to their folder.
pub const BENCH_FILES: [(&str, &str); 3] = [
    (
        "virtual-bench.toml",
        include_str!("../../devices/virtual-bench.toml"),
    ),
    ("bench.toml", include_str!("../../devices/bench.toml")),
    (
        "encoder_sys.csv",
        include_str!("../../devices/encoder_sys.csv"),
    ),
];

/// Writes [`BENCH_FILES`] into `dir` with the profile's `seed` replaced, and returns the path
/// of `virtual-bench.toml`.
pub fn write_bench_files(dir: &Path, seed: u64) -> Result<PathBuf, HarnessError> {
    for (name, text) in BENCH_FILES {
        let text = if name == "virtual-bench.toml" {
            let mut t: toml::Table = text
                .parse()
                .map_err(|e| HarnessError::Config(format!("{name}: {e}")))?;
            let seed = i64::try_from(seed)
                .map_err(|_| HarnessError::Config(format!("seed {seed} is not a TOML integer")))?;
            t.insert("seed".into(), seed.into());
            toml::to_string(&t).map_err(|e| HarnessError::Config(format!("{name}: {e}")))?
        } else {
            text.to_string()
        };
        let p = dir.join(name);
        std::fs::write(&p, text).map_err(io(format!("writing {}", p.display())))?;
    }
    Ok(dir.join("virtual-bench.toml"))
}

/// Merges `over` into `base`, tables key by key, other values replaced.
pub fn merge(base: &mut toml::Table, over: &toml::Table) {
    for (k, v) in over {
        match (base.get_mut(k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge(b, o),
            _ => {
                base.insert(k.clone(), v.clone());
            }
        }
    }
}

/// The timeouts the tests run with, on top of
/// [`ratebench_virtual::DEFAULT_SERVICE`].
///
/// The defaults (50 ms channel and estimate timeouts, 0.5 s heartbeat) are right for a release
/// build on a quiet host. Here the whole bench and the service run in one debug-build process,
/// and with both cores busy elsewhere (two CPU hogs beside the test) that process was seen to
/// go 0.25 s, once 0.5 s, without taking a sample from any link (the drive's heartbeat silent
/// 1.5 s): with 0.25 s and then 0.5 s timeouts that stopped the table in 1 of 4 and 1 of 3
/// runs, in the middle of a tracking test. 1 s (and 2 s for the heartbeat) is still under every
/// fault the tests inject (≥ 2.5 s), so each is still seen as one, and the timing checks
/// measure from the timeout actually configured.
pub const TEST_TIMEOUTS: &str = r#"
heartbeat_timeout_s = 2.0
[channel_timeout_s]
gyro = 1.0
tangential = 1.0
centripetal = 1.0
encoder = 1.0
[control]
estimate_timeout_s = 1.0
"#;

/// The `[service]` table the harness runs with ([`ratebench_virtual::DEFAULT_SERVICE`]
/// with `overrides` merged in), as TOML text under a `[service]` header, for a `--config` file.
pub fn service_section(overrides: &str) -> Result<String, HarnessError> {
    let mut service: toml::Table = ratebench_virtual::DEFAULT_SERVICE
        .parse()
        .map_err(|e| HarnessError::Config(format!("DEFAULT_SERVICE: {e}")))?;
    let over: toml::Table = overrides
        .parse()
        .map_err(|e| HarnessError::Config(format!("service overrides: {e}")))?;
    merge(&mut service, &over);
    let mut top = toml::Table::new();
    top.insert("service".into(), service.into());
    toml::to_string(&top).map_err(|e| HarnessError::Config(e.to_string()))
}
