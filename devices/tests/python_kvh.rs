//! pyserial (an independent serial client) on the virtual KVH 1775's pty: normal mode's binary
//! output, `?BIT` in normal mode, configuration mode (the output stops), `?BIT`, `?DR`, `?TEMP`,
//! `?BAUD`/`=BAUD`, an unknown command and a bad parameter (`INVALID,…`), a new data rate, and
//! normal mode again at that rate. The checks are in `devices/tests/python/kvh_config.py`.
//!
//! Needs `python3` with pyserial (`pip install pyserial`). Without it the test prints
//! `SKIPPED:` and passes, unless `RATEBENCH_REQUIRE_TOOLS=1`.

mod common;

use std::path::Path;
use std::process::Stdio;
use std::time::Duration;

use ratebench_devices::{CanBusChoice, VirtualBench};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn pyserial_configures_the_kvh_and_the_output_resumes_at_the_new_rate() {
    let test = "pyserial_configures_the_kvh_and_the_output_resumes_at_the_new_rate";
    let ok = std::process::Command::new("python3")
        .args(["-c", "import serial"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success());
    if !ok {
        let why = "python3 with pyserial not installed (pip install pyserial)";
        if std::env::var("RATEBENCH_REQUIRE_TOOLS").is_ok_and(|v| v == "1") {
            panic!("{test}: {why}, and RATEBENCH_REQUIRE_TOOLS=1 makes that a failure");
        }
        println!("SKIPPED: {test}: {why}");
        return;
    }
    let bench = VirtualBench::start(
        common::profile("[imu]\nformat = \"a\"\nrate_hz = 1000.0\n"),
        CanBusChoice::FromConfig,
    )
    .await
    .unwrap();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/kvh_config.py");
    let child = tokio::process::Command::new("python3")
        .arg(script)
        .arg(bench.imu_path().unwrap())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .kill_on_drop(true)
        .spawn()
        .expect("python3 starts");
    let out = tokio::time::timeout(Duration::from_secs(60), child.wait_with_output())
        .await
        .expect("pyserial session within 60 s")
        .expect("python3 output");
    let stdout = String::from_utf8_lossy(&out.stdout);
    println!("{stdout}");
    assert!(
        out.status.success() && stdout.lines().any(|l| l == "done"),
        "pyserial session failed: {}\n{stdout}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    bench.shutdown().await;
}
