//! The CANopen nodes on a SocketCAN interface. Needs a vcan interface, named in
//! `RATEBENCH_VCAN_IF` (like the workspace's vcan tests):
//!
//! ```text
//! sudo modprobe vcan && sudo ip link add dev vcan0 type vcan && sudo ip link set up vcan0
//! RATEBENCH_VCAN_IF=vcan0 cargo test -p ratebench-devices --test vcan -- --ignored
//! ```
//!
//! Run with `--ignored` but without the variable, it prints why it skipped, unless
//! `RATEBENCH_REQUIRE_TOOLS=1`, where that is a failure.

mod common;

use std::time::Duration;

use common::{Master, count};
use ratebench_devices::{CanBusChoice, VirtualBench};
use ratebench_link::{CanLinkConfig, open_can};

fn interface() -> Option<String> {
    match std::env::var("RATEBENCH_VCAN_IF") {
        Ok(i) if !i.is_empty() => Some(i),
        _ => {
            assert!(
                std::env::var("RATEBENCH_REQUIRE_TOOLS").as_deref() != Ok("1"),
                "RATEBENCH_VCAN_IF is not set and RATEBENCH_REQUIRE_TOOLS=1"
            );
            eprintln!("SKIPPED: RATEBENCH_VCAN_IF is not set (name a vcan interface, e.g. vcan0)");
            None
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[ignore = "needs a vcan interface: set RATEBENCH_VCAN_IF, run with --ignored"]
async fn nodes_on_socketcan_answer_nmt_and_sync() {
    let Some(interface) = interface() else {
        return;
    };
    let profile = common::profile(
        "[can]\nbus = \"memory\"\n[can.encoder]\nnode = 5\nheartbeat_ms = 0\n[can.drive]\nnode = 1\nheartbeat_ms = 0\n",
    );
    let bench = VirtualBench::start(profile, CanBusChoice::Socketcan(interface.clone()))
        .await
        .unwrap();
    let (tx, rx) = open_can(&CanLinkConfig::Socketcan { interface })
        .await
        .unwrap();
    let mut m = Master::new(tx, rx);
    m.nmt_start_all().await;
    m.collect(Duration::from_millis(100)).await;
    let enc = bench.faults().encoder.clone().unwrap();
    enc.drop_next(2);
    let frames = m.sync_burst().await;
    assert_eq!(count(&frames, 0x185), 18);
    assert_eq!(count(&frames, 0x181), 20);
    assert_eq!(count(&frames, 0x281), 20);
    bench.shutdown().await;
}
