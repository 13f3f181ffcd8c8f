//! ratebench-canopen's boot-up master ([`BootSet`]) against the three virtual nodes on an
//! in-memory bus: it checks their identity, configures them over SDO (PDO communication and
//! mapping parameters by CiA 301's procedure, heartbeats, 0x6007, 0x1006, 0x6060), reads every
//! value back and starts them; then the PDOs it configured arrive, and the drive watches the
//! master's heartbeat as configured.

mod common;

use std::time::Duration;

use common::{MEMORY_NODES, id_of, start_on_memory};
use ratebench_canopen::boot::{BootOptions, BootSet, NodeSetup};
use ratebench_canopen::emcy::Emcy;
use ratebench_canopen::master::MasterHeartbeatSetup;

/// What a service would configure: identity checked, the drive's PDOs as the service uses
/// them, the encoder's TPDO1 with the speed too, heartbeats both ways.
const SETUPS: &str = r#"
[[node]]
node_id = 1
heartbeat_producer_ms = 20
heartbeat_consumer_ms = 250
abort_connection = "quick_stop"
sync_period_us = 10000
mode = 10
identity = { device_type = 0x00020192, vendor_id = 0x00524243, product_code = 0x0402 }
rpdo = [
  { number = 1, transmission_type = 1, event_timer_ms = 0, mapping = [0x60400010, 0x60710010, 0x60600008] },
  { number = 2, enabled = false, transmission_type = 1 },
]
tpdo = [
  { number = 1, transmission_type = 1, mapping = [0x60410010, 0x606C0020, 0x60770010] },
  { number = 2, enabled = false, transmission_type = 1 },
]

[[node]]
node_id = 5
heartbeat_producer_ms = 20
identity = { device_type = 0x00020196, vendor_id = 0x00524243, serial_number = 0x52420005 }
tpdo = [ { number = 1, transmission_type = 1, mapping = [0x60040020, 0x60300110] } ]

[[node]]
node_id = 6
configure = false
identity = { device_type = 0, vendor_id = 0x00524243, product_code = 0x0404 }
"#;

#[derive(serde::Deserialize)]
struct Setups {
    node: Vec<NodeSetup>,
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_boot_up_master_configures_and_starts_every_virtual_node() {
    let (bench, mut m) = start_on_memory("boot", common::profile(MEMORY_NODES)).await;
    let setups: Setups = toml::from_str(SETUPS).unwrap();
    let master = MasterHeartbeatSetup {
        node_id: ratebench_canopen::NodeId::new(127).unwrap(),
        period_ms: 100,
    };
    let t0 = m.now();
    let mut set = BootSet::new(&setups.node, &master, BootOptions::default(), t0).unwrap();
    let mut next_hb = t0;
    let mut last_hb = tokio::time::Instant::now();
    let deadline = tokio::time::Instant::now() + Duration::from_secs(20);
    while !set.finished() {
        assert!(
            tokio::time::Instant::now() < deadline,
            "boot-up did not finish"
        );
        let now = m.now();
        if now >= next_hb {
            m.send(0x77F, &[0x05]).await;
            last_hb = tokio::time::Instant::now();
            next_hb = now + Duration::from_millis(100);
        }
        let mut out = set.poll(now);
        if let Ok(Some((f, at))) = m.recv(Duration::from_millis(2)).await {
            out.extend(set.on_frame(&f, at));
        }
        for f in out {
            m.tx.send(f).await.unwrap();
        }
    }
    let errors: Vec<String> = set.errors().iter().map(|e| e.to_string()).collect();
    assert!(set.all_ready(), "boot-up failed: {errors:?}");
    for b in set.nodes() {
        let s = b.stats();
        println!(
            "node {}: {} SDO round trips, {:?} from its first sign, {} retries",
            b.node(),
            s.sdo_requests,
            s.elapsed,
            s.retries
        );
    }
    // The master's heartbeat goes on a little (the drive's consumer starts at the first one
    // after 0x1016 was written, CiA 301), then stops.
    for _ in 0..3 {
        m.send(0x77F, &[0x05]).await;
        last_hb = tokio::time::Instant::now();
        m.collect(Duration::from_millis(100)).await;
    }
    // Started: SYNC brings the PDOs configured.
    let frames = m.sync_burst().await;
    let enc: Vec<_> = frames.iter().filter(|f| id_of(f) == 0x185).collect();
    assert_eq!(enc.len(), 20);
    assert!(
        enc.iter().all(|f| embedded_can::Frame::data(*f).len() == 6),
        "position and speed"
    );
    let drive: Vec<_> = frames.iter().filter(|f| id_of(f) == 0x181).collect();
    assert_eq!(drive.len(), 20);
    assert!(
        drive
            .iter()
            .all(|f| embedded_can::Frame::data(*f).len() == 8)
    );
    assert_eq!(common::count(&frames, 0x281), 0, "TPDO2 disabled");
    assert_eq!(common::count(&frames, 0x186), 20, "accelerometer as it was");
    // The drive watches the master: its heartbeat stopped at the end of the boot-up, EMCY
    // 0x8130 within the 250 ms configured.
    let emcy: Vec<Emcy> = frames
        .iter()
        .filter(|f| id_of(f) == 0x081)
        .map(|f| Emcy::decode(f).unwrap())
        .collect();
    assert_eq!(
        emcy.iter().map(|e| e.error_code).collect::<Vec<_>>(),
        [0x8130],
        "the drive's EMCY"
    );
    println!(
        "EMCY 0x8130 heard within the burst; the master's last heartbeat was {:?} ago",
        last_hb.elapsed()
    );
    assert!(
        frames.iter().any(|f| id_of(f) == 0x701),
        "the drive's heartbeat (20 ms as configured)"
    );
    bench.shutdown().await;
}
