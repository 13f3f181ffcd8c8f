//! Running `ratebench sequence run --virtual` from a test: the service file (the bench file
//! with the test timeouts and a 500 ms master heartbeat), the command line, and reading the
//! JSON it writes. Shared by `system_sequence.rs` (ASCII DUT) and `system_sequence_can.rs`
//! (CANopen DUT).

use std::path::{Path, PathBuf};
use std::process::Output;

use crate::{TEST_TIMEOUTS, ratebench_binary, service_section};

/// Runs the sequence `dir/seq.toml` with the virtual DUT `dir/dut.toml` on the virtual bench
/// of `profile` (the bench files written into `dir` by
/// [`write_bench_files`](crate::write_bench_files)), output in `dir/out`, within 240 s.
///
/// `--config` with `--virtual`: a bench file whose `[service]` (the test timeouts) is used.
/// The master's heartbeat every 500 ms (the drive's consumer time is 3 periods): a starved
/// process on a loaded machine has been seen to miss 300 ms, which the drive answers with an
/// EMCY and the service with a quick stop. `--reset-start-quick-stops`: the service's start
/// on a loaded machine can latch an uncertainty quick stop at rest (the estimator's first
/// windows); the sequence itself is never resumed after one.
pub async fn run_virtual_sequence(dir: &Path, profile: &Path) -> (Output, PathBuf) {
    let exe = tokio::task::spawn_blocking(ratebench_binary)
        .await
        .expect("join")
        .expect("the ratebench binary");
    let bench = std::fs::read_to_string(dir.join("bench.toml")).expect("bench.toml");
    let service = service_section(&format!(
        "{TEST_TIMEOUTS}\n[can]\nmaster = {{ node_id = 127, period_ms = 500 }}\n"
    ))
    .expect("the service section");
    std::fs::write(dir.join("service.toml"), format!("{bench}\n{service}")).expect("service.toml");
    let out = dir.join("out");
    let mut cmd = tokio::process::Command::new(exe);
    cmd.args(["sequence", "run", "--virtual", "--virtual-config"])
        .arg(profile)
        .arg("--virtual-dut")
        .arg(dir.join("dut.toml"))
        .arg("--config")
        .arg(dir.join("service.toml"))
        .arg("--sequence")
        .arg(dir.join("seq.toml"))
        .arg("--output")
        .arg(&out)
        .arg("--reset-start-quick-stops")
        .env("RUST_LOG", "warn");
    let output = tokio::time::timeout(std::time::Duration::from_secs(240), cmd.output())
        .await
        .expect("sequence run within 240 s")
        .expect("running ratebench");
    (output, out)
}

/// The JSON file at `p` (panics naming the file).
pub fn json(p: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

/// The number `v[k]` (panics naming the key).
pub fn f(v: &serde_json::Value, k: &str) -> f64 {
    v[k].as_f64().unwrap_or_else(|| panic!("{k} in {v}"))
}
