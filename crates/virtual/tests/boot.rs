//! The boot-up through the service, against the virtual bench's nodes (memory bus, real
//! time): a node whose identity does not match, or whose configuration a node refuses with an
//! SDO abort, stays out, `/status` names why, and the drive is never enabled.

mod common;

use std::time::Duration;

use ratebench_core::profile::Profile;

use common::{Service, start_bench};

/// Runs the service against the virtual bench with the drive's setup `drive_node` (TOML of a
/// `[[service.can.node]]`) for 3 s at a commanded 0.2 rad/s; the statuses seen, the report,
/// the bench's largest |rate| and |motor torque| seen.
async fn run_with_drive_setup(
    drive_node: &str,
) -> (Vec<String>, ratebench_service::RunReport, f64, f64) {
    let mut service: toml::Table = ratebench_virtual::DEFAULT_SERVICE.parse().unwrap();
    let can: toml::Table = toml::from_str(&format!(
        "master = {{ node_id = 127, period_ms = 100 }}\nboot_timeout_s = 5.0\n[[node]]\n{drive_node}"
    ))
    .unwrap();
    service.insert("can".into(), can.into());
    let v = start_bench("vboot", Some(service)).await;
    let mut s = v.settings;
    s.profile = Profile::constant(0.2);
    let svc = Service::spawn(s, v.links).await;
    let mut statuses = Vec::new();
    let (mut rate, mut torque) = (0.0f64, 0.0f64);
    for _ in 0..30 {
        tokio::time::sleep(Duration::from_millis(100)).await;
        let t = v.bench.true_state();
        rate = rate.max(t.omega_rad_s.abs());
        torque = torque.max(t.motor_torque_nm.abs());
        statuses.push(svc.status().await);
    }
    let report = svc.stop().await.unwrap();
    v.bench.shutdown().await;
    (statuses, report, rate, torque)
}

fn assert_never_enabled(statuses: &[String], rate: f64, torque: f64) {
    for st in statuses {
        assert!(st.contains("\"armed\":false"), "armed: {st}");
        assert!(!st.contains("operation_enabled"), "enabled: {st}");
        assert!(st.contains("\"ready\":false"), "boot ready: {st}");
    }
    assert!(torque == 0.0, "the motor had torque {torque} N·m");
    assert!(rate < 1e-3, "the table moved: {rate} rad/s");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_identity_mismatch_keeps_the_drive_out_and_disabled() {
    let (statuses, report, rate, torque) = run_with_drive_setup(
        "node_id = 1\nidentity = { vendor_id = 0x00524243, product_code = 0x0999 }",
    )
    .await;
    let last = statuses.last().unwrap();
    assert!(
        last.contains(
            "node 1: identity mismatch: 0x1018 sub 2 (product code) is 0x00000402, expected 0x00000999"
        ),
        "{last}"
    );
    assert!(last.contains("\"state\":\"failed\""), "{last}");
    assert_never_enabled(&statuses, rate, torque);
    assert_eq!(report.quick_stops, 0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_sdo_abort_during_configuration_keeps_the_drive_disabled_and_says_why() {
    // 0x1000 (device type) cannot be mapped to an RPDO: the drive aborts the mapping write.
    let (statuses, _report, rate, torque) = run_with_drive_setup(
        "node_id = 1\nrpdo = [ { number = 1, transmission_type = 255, mapping = [0x10000020] } ]",
    )
    .await;
    let last = statuses.last().unwrap();
    assert!(
        last.contains("node 1: 0x1600 sub 1: SDO abort 0x0604"),
        "{last}"
    );
    assert!(last.contains("\"state\":\"failed\""), "{last}");
    assert_never_enabled(&statuses, rate, torque);
}
