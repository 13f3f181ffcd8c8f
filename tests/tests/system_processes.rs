//! The virtual bench and the service as separate processes (`ratebench virtual-bench
//! --service-config`, then `ratebench run --config`), as on a real bench: the service is
//! killed with SIGKILL at 10 °/s, and the drive, watching the master's heartbeat (100 ms,
//! consumer time 3 periods), takes its own quick stop and brings the table to rest.

use std::process::Command;
use std::time::{Duration, Instant};

use ratebench_system_tests::{
    field, free_port, ramp_profile, ratebench_binary, spawn_logged, wait_for, write_bench_files,
};

#[test]
fn kill_9_of_the_service_leaves_the_drive_to_stop_the_table() {
    let bin = ratebench_binary().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let profile = write_bench_files(dir.path(), 7).unwrap();
    let svc = dir.path().join("service.toml");
    let p10 = ramp_profile(dir.path(), "p10.toml", 10.0);
    let (_bench, log) = spawn_logged(
        Command::new(&bin)
            .arg("virtual-bench")
            .arg("--config")
            .arg(&profile)
            .arg("--service-config")
            .arg(&svc),
        dir.path(),
    );
    wait_for(&log, &["wrote"], Duration::from_secs(30));
    let port = free_port().unwrap();
    let (mut service, _service_log) = spawn_logged(
        Command::new(&bin)
            .arg("run")
            .arg("--config")
            .arg(&svc)
            .arg("--profile")
            .arg(&p10)
            .arg("--listen")
            .arg(format!("127.0.0.1:{port}")),
        dir.path(),
    );
    // Booted over SDO, enabled, at 10 °/s after the 0.5 s ramp.
    wait_for(
        &log,
        &["bench: drive state", "OperationEnabled"],
        Duration::from_secs(30),
    );
    std::thread::sleep(Duration::from_secs(4));
    service.0.kill().unwrap();
    let killed = Instant::now();
    let _ = service.0.wait();
    let (t_qs, qs) = wait_for(
        &log,
        &["bench: drive state", "QuickStopActive"],
        Duration::from_secs(3),
    );
    let rate = field(&qs, "rate_rad_s").unwrap_or_else(|| panic!("no rate in {qs}"));
    let (t_rest, _) = wait_for(&log, &["bench: table at rest"], Duration::from_secs(5));
    let to_qs = t_qs.duration_since(killed);
    let to_rest = t_rest.duration_since(killed);
    println!(
        "kill -9 at {rate:.4} rad/s: drive left operation enabled after {:.0} ms, table at rest after {:.0} ms",
        to_qs.as_secs_f64() * 1e3,
        to_rest.as_secs_f64() * 1e3
    );
    assert!(
        (rate - 10f64.to_radians()).abs() < 0.02,
        "not at 10 °/s when killed: {rate} rad/s"
    );
    // The drive's consumer time is 3 master periods (300 ms) from the last heartbeat, which
    // came at most a period before the kill; 50 ms for the log pipe.
    assert!(
        to_qs <= Duration::from_millis(350),
        "quick stop after {to_qs:?}"
    );
    // 0.17 rad/s under 1 N·m of braking on 0.5 kg·m²: about 0.09 s.
    assert!(
        to_rest <= to_qs + Duration::from_secs(1),
        "at rest after {to_rest:?}"
    );
}
