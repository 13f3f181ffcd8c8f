//! `start_virtual` wired to the service: the real virtual bench of `ratebench-devices` in
//! real time, the real `ml` estimator.

mod common;

use std::time::Duration;

use ratebench_core::profile::Profile;

use common::{Service, start_bench};

/// The real virtual bench of `ratebench-devices` (its KVH IMU on a pty, its CANopen nodes on a
/// memory bus), the real `ml` estimator, in real time: the table comes up to the commanded
/// rate and stops on shutdown. The whole-system tests with tolerances live in the workspace's
/// `tests/`; this one guards the wiring of `start_virtual`.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_virtual_bench_runs_closed_loop() {
    // Timeouts relaxed for a loaded CI machine: this test is about the wiring, the timeouts
    // have their own tests on the paused clock.
    let mut service: toml::Table = ratebench_virtual::DEFAULT_SERVICE.parse().unwrap();
    let relaxed: toml::Table = toml::from_str(
        "heartbeat_timeout_s = 1.0\n[channel_timeout_s]\ngyro = 0.25\ntangential = 0.25\ncentripetal = 0.25\nencoder = 0.25",
    )
    .unwrap();
    service.extend(relaxed);
    service["control"]
        .as_table_mut()
        .unwrap()
        .insert("estimate_timeout_s".into(), 0.25.into());
    let v = start_bench("vbench", Some(service)).await;
    let mut s = v.settings;
    s.profile = Profile::constant(0.2);
    let svc = Service::spawn(s, v.links).await;
    let reached = v
        .bench
        .wait_until(Duration::from_secs(10), |t| {
            (t.omega_rad_s - 0.2).abs() < 0.01
        })
        .await;
    let truth = v.bench.true_state();
    let report = svc.stop().await.unwrap();
    let stopped = v.bench.true_state();
    v.bench.shutdown().await;
    assert_eq!(report.quick_stops, 0, "{truth:?}");
    assert!(reached.is_some(), "never reached 0.2 rad/s: {truth:?}");
    assert!(report.drive_disabled);
    assert!(stopped.omega_rad_s.abs() < 0.01, "{stopped:?}");
}
