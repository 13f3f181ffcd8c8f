//! python `canopen` (an independent CANopen master) against the virtual nodes over python-can's
//! slcan interface on the bench's pty: identity, segmented upload of 0x1008, `pdo.read()`, a
//! remap with `pdo.save()` and the remapped TPDOs on the bus, every abort path of the mapping
//! procedure, each EDS against its node, and `BaseNode402` through operation enabled, torque,
//! quick stop, a scheduled fault and its reset. The checks are in
//! `devices/tests/python/canopen_master.py`.
//!
//! Needs `python3` with canopen and python-can (`pip install canopen python-can pyserial`).
//! Without them the tests print `SKIPPED:` and pass, unless `RATEBENCH_REQUIRE_TOOLS=1`.

mod common;

use std::path::Path;
use std::process::Stdio;
use std::time::Duration;

use ratebench_devices::{CanBusChoice, CanEndpoint, VirtualBench};

fn python_canopen(test: &str) -> bool {
    let ok = std::process::Command::new("python3")
        .args(["-c", "import canopen, can, serial"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success());
    if !ok {
        let why = "python3 with canopen and python-can not installed \
                   (pip install canopen python-can pyserial)";
        if std::env::var("RATEBENCH_REQUIRE_TOOLS").is_ok_and(|v| v == "1") {
            panic!("{test}: {why}, and RATEBENCH_REQUIRE_TOOLS=1 makes that a failure");
        }
        println!("SKIPPED: {test}: {why}");
    }
    ok
}

/// The nodes of devices/virtual-bench.toml (what the EDS files describe) behind the slcan pty.
fn nodes_profile(extra: &str) -> ratebench_devices::VirtualBenchConfig {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR"));
    let text = std::fs::read_to_string(dir.join("virtual-bench.toml")).unwrap();
    // No IMU (not needed here), the rest as shipped.
    let start = text.find("[imu]").unwrap();
    let end = text.find("[can]").unwrap();
    let text = format!("{}{}{extra}", &text[..start], &text[end..]);
    ratebench_devices::VirtualBenchConfig::from_toml(&text, "virtual-bench.toml (test)", dir)
        .unwrap_or_else(|e| panic!("{e}"))
}

async fn run_python(mode: &str, bench: &VirtualBench, timeout: Duration) -> String {
    let Some(CanEndpoint::Slcan { path, .. }) = bench.can() else {
        panic!("expected an slcan endpoint, got {:?}", bench.can());
    };
    let dir = Path::new(env!("CARGO_MANIFEST_DIR"));
    let child = tokio::process::Command::new("python3")
        .arg(dir.join("tests/python/canopen_master.py"))
        .arg(mode)
        .arg(path)
        .arg(dir.join("eds"))
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .kill_on_drop(true)
        .spawn()
        .expect("python3 starts");
    let out = tokio::time::timeout(timeout, child.wait_with_output())
        .await
        .unwrap_or_else(|_| panic!("python canopen ({mode}) did not finish in {timeout:?}"))
        .expect("python3 output");
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    println!("{stdout}");
    assert!(
        out.status.success() && stdout.lines().any(|l| l == "done"),
        "python canopen ({mode}) failed: {}\n{stdout}\n{stderr}",
        out.status
    );
    stdout
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn python_canopen_reads_remaps_and_checks_every_node_against_its_eds() {
    if !python_canopen("python_canopen_reads_remaps_and_checks_every_node_against_its_eds") {
        return;
    }
    let bench = VirtualBench::start(nodes_profile(""), CanBusChoice::FromConfig)
        .await
        .unwrap();
    let out = run_python("nodes", &bench, Duration::from_secs(240)).await;
    for line in [
        "ok: 0x1008 reads 'ratebench virtual encoder'",
        "ok: encoder: pdo.read()",
        "ok: block upload refused: abort 0x05040001, expected 0x05040001",
    ] {
        assert!(out.contains(line), "missing {line:?}");
    }
    assert!(!out.contains("FAILED"));
    bench.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn python_canopen_base_node_402_enables_follows_quick_stops_and_resets_a_fault() {
    if !python_canopen(
        "python_canopen_base_node_402_enables_follows_quick_stops_and_resets_a_fault",
    ) {
        return;
    }
    // A quick stop that stays in quick stop active (option 6), and a fault 12 s after start
    // (python waits for it), gone at 14 s.
    let profile = nodes_profile(
        r#"
[[events]]
at_s = 12.0
device = "drive"
fault = "fault"
code = 0x2310

[[events]]
at_s = 14.0
device = "drive"
fault = "clear-fault"
"#,
    );
    let mut profile = profile;
    if let Some(can) = profile.can.as_mut() {
        can.encoder = None;
        can.accelerometer = None;
        if let Some(d) = can.drive.as_mut() {
            d.quick_stop_option = ratebench_canopen::cia402::QuickStopOption::StopAndStay;
        }
    }
    let bench = VirtualBench::start(profile, CanBusChoice::FromConfig)
        .await
        .unwrap();
    let out = run_python("drive", &bench, Duration::from_secs(120)).await;
    let ready = out.lines().position(|l| l == "ready-for-fault");
    let fault = out.lines().position(|l| l.starts_with("ok: EMCY 0x2310"));
    assert!(
        ready.is_some() && ready < fault,
        "the fault came before python was ready for it (the steps before it took over 12 s)"
    );
    assert_eq!(
        bench
            .faults()
            .drive
            .as_ref()
            .unwrap()
            .counts()
            .faults_raised,
        1
    );
    bench.shutdown().await;
}
