//! The `ratebench` executable, for the tests that run the command itself rather than the
//! service in-process.

use std::path::PathBuf;

use crate::error::{HarnessError, io};

/// The `ratebench` executable, for the tests that run the command itself.
///
/// `RATEBENCH_BIN` names it, if set. Otherwise `cargo build -p ratebench --bin ratebench
/// --message-format=json` (with the `cargo` that runs the tests, `$CARGO`) builds it, or finds
/// it up to date in about a second, and its artifact message gives its path: whatever the
/// target folder and the profile, the test never runs a stale binary. Only when `$CARGO` is not
/// set (a test binary run by hand) does it fall back to `ratebench` beside the test executable's
/// folder (`target/<profile>/ratebench` next to `target/<profile>/deps/<test>`), if it is there.
pub fn ratebench_binary() -> Result<PathBuf, HarnessError> {
    if let Some(p) = std::env::var_os("RATEBENCH_BIN") {
        return Ok(PathBuf::from(p));
    }
    let Some(cargo) = std::env::var_os("CARGO") else {
        let beside = std::env::current_exe()
            .ok()
            .and_then(|e| Some(e.parent()?.parent()?.join("ratebench")))
            .filter(|p| p.is_file());
        return beside.ok_or_else(|| {
            HarnessError::Config(
                "no ratebench executable: set RATEBENCH_BIN, or run the tests with cargo".into(),
            )
        });
    };
    let out = std::process::Command::new(cargo)
        .args([
            "build",
            "-p",
            "ratebench",
            "--bin",
            "ratebench",
            "--message-format=json",
        ])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .map_err(io("running cargo build -p ratebench"))?;
    if !out.status.success() {
        return Err(HarnessError::Config(format!(
            "cargo build -p ratebench failed ({}): {}",
            out.status,
            String::from_utf8_lossy(&out.stderr)
        )));
    }
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|m| m["reason"] == "compiler-artifact" && m["target"]["name"] == "ratebench")
        .find_map(|m| m["executable"].as_str().map(PathBuf::from))
        .ok_or_else(|| {
            HarnessError::Config("cargo build -p ratebench reported no executable".into())
        })
}

/// A free TCP port on loopback (bound and released: another process could take it in between,
/// which on a test machine it does not).
pub fn free_port() -> Result<u16, HarnessError> {
    let l = std::net::TcpListener::bind("127.0.0.1:0").map_err(io("binding 127.0.0.1:0"))?;
    Ok(l.local_addr().map_err(io("the listener's address"))?.port())
}
