//! The service's KVH start check through the virtual bench's IMU on its pty: a service set
//! for another data rate than the IMU's keeps the link out and `/status` names the setting.

mod common;

use std::time::Duration;

use common::{Service, start_bench};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_data_rate_mismatch_keeps_the_imu_link_out_and_status_names_it() {
    let v = start_bench("vkvh", None).await;
    let mut s = v.settings;
    let mut links = v.links;
    let imu_rate = s.service.serial[0].sample_rate_hz;
    let wrong = if imu_rate == 500.0 { 1000.0 } else { 500.0 };
    s.service.serial[0].sample_rate_hz = wrong;
    links.serial[0].config.sample_rate_hz = wrong;
    let svc = Service::spawn(s, links).await;
    let mut seen = None;
    for _ in 0..50 {
        tokio::time::sleep(Duration::from_millis(100)).await;
        let st = svc.status().await;
        if st.contains("sample_rate_hz") {
            seen = Some(st);
            break;
        }
    }
    let _ = svc.stop().await;
    v.bench.shutdown().await;
    let st = seen.expect("/status never named the data-rate mismatch");
    assert!(st.contains("link_errors"), "{st}");
    assert!(st.contains(&format!("sample_rate_hz = {wrong} Hz")), "{st}");
    assert!(st.contains(&format!("{imu_rate} Hz (?DR)")), "{st}");
    // No gyro sample got in.
    assert!(!st.contains("\"gyro\":{\"state\":\"ok\""), "{st}");
}
