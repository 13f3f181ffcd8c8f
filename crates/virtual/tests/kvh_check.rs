//! The service's KVH start check through the virtual bench's IMU on its pty: a service set
//! for another data rate than the IMU's keeps the link out and `/status` names the setting.

use std::time::Duration;

use ratebench_service::prometheus::Registry;
use ratebench_service::{RunOptions, run};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::sync::oneshot;

/// `GET /status` on `addr`: the body.
async fn status(addr: std::net::SocketAddr) -> String {
    let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
    s.write_all(b"GET /status HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n")
        .await
        .unwrap();
    let mut body = String::new();
    s.read_to_string(&mut body).await.unwrap();
    body
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_data_rate_mismatch_keeps_the_imu_link_out_and_status_names_it() {
    let path =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../devices/virtual-bench.toml");
    let bus = ratebench_link::MemoryBus::new("vkvh", ratebench_devices::MEMORY_BUS_CAPACITY);
    let v =
        ratebench_virtual::start_virtual(&path, None, ratebench_devices::CanBusChoice::Memory(bus))
            .await
            .unwrap();
    let mut s = v.settings;
    let mut links = v.links;
    let imu_rate = s.service.serial[0].sample_rate_hz;
    let wrong = if imu_rate == 500.0 { 1000.0 } else { 500.0 };
    s.service.serial[0].sample_rate_hz = wrong;
    links.serial[0].config.sample_rate_hz = wrong;
    let est = ratebench_estimator::build(s.service.estimator.method, &s.bench).unwrap();
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let (stop, rx) = oneshot::channel::<()>();
    let join = tokio::spawn(async move {
        run(
            s,
            links,
            est,
            Registry::new(),
            RunOptions {
                listener: Some(listener),
                record: None,
            },
            async move {
                let _ = rx.await;
            },
        )
        .await
    });
    let mut seen = None;
    for _ in 0..50 {
        tokio::time::sleep(Duration::from_millis(100)).await;
        let st = status(addr).await;
        if st.contains("sample_rate_hz") {
            seen = Some(st);
            break;
        }
    }
    let _ = stop.send(());
    let _ = join.await.unwrap();
    v.bench.shutdown().await;
    let st = seen.expect("/status never named the data-rate mismatch");
    assert!(st.contains("link_errors"), "{st}");
    assert!(st.contains(&format!("sample_rate_hz = {wrong} Hz")), "{st}");
    assert!(st.contains(&format!("{imu_rate} Hz (?DR)")), "{st}");
    // No gyro sample got in.
    assert!(!st.contains("\"gyro\":{\"state\":\"ok\""), "{st}");
}
