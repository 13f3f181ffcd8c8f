//! The CANopen nodes behind the virtual slcan adapter on a real pty, reached with
//! ratebench-link's slcan host side (as the service reaches a CANable): PDOs per SYNC, the
//! adapter's injected faults as rejected lines and missing frames, and the adapter vanishing
//! and coming back at the same path.

mod common;

use std::time::Duration;

use common::{Master, count};
use ratebench_canopen::NodeId;
use ratebench_canopen::cia406::{Encoder, EncoderConfig};
use ratebench_devices::{CanBusChoice, CanEndpoint, VirtualBench};
use ratebench_link::open_can;

const ENCODER: &str = r#"
[can]
bus = "slcan-pty"

[can.encoder]
node = 5
units_per_revolution = 16777216
heartbeat_ms = 0
"#;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn nodes_over_slcan_on_a_pty_decode_and_the_adapters_faults_are_counted() {
    let bench = VirtualBench::start(common::profile(ENCODER), CanBusChoice::FromConfig)
        .await
        .unwrap();
    let Some(CanEndpoint::Slcan { path, .. }) = bench.can() else {
        panic!("expected an slcan endpoint, got {:?}", bench.can());
    };
    let link = bench.can().unwrap().link_config().unwrap();
    let (tx, rx) = open_can(&link).await.unwrap();
    let mut m = Master::new(tx, rx);
    m.nmt_start_all().await;
    m.collect(Duration::from_millis(100)).await;
    let frames = m.sync_burst().await;
    assert_eq!(
        count(&frames, 0x185),
        20,
        "one PDO per SYNC through the adapter"
    );
    let mut ec = EncoderConfig::new(NodeId::new(5).unwrap());
    ec.units_per_revolution = 1 << 24;
    let enc = Encoder::new(ec).unwrap();
    for f in frames.iter().filter(|f| common::id_of(f) == 0x185) {
        enc.decode(f).unwrap().unwrap();
    }
    assert_eq!(m.rejected, 0);

    let slcan = bench.faults().slcan.clone().unwrap();
    slcan.insert_garbage(10).unwrap();
    slcan.insert_garbage(30).unwrap();
    slcan.corrupt_next(1);
    slcan.drop_next(2);
    let frames = m.sync_burst().await;
    // 2 frame lines dropped, 1 damaged (rejected by the host), 2 garbage lines (rejected).
    assert_eq!(count(&frames, 0x185), 20 - 2 - 1);
    assert_eq!(m.rejected, 3);
    let c = slcan.counts();
    assert_eq!(
        (c.dropped, c.corrupted, c.garbage_bursts, c.overruns),
        (2, 1, 2, 0)
    );

    // The adapter vanishes: the host's link fails; the same path works again after.
    slcan.vanish(Duration::from_millis(400));
    let deadline = tokio::time::Instant::now() + Duration::from_secs(5);
    loop {
        assert!(
            tokio::time::Instant::now() < deadline,
            "the link never failed"
        );
        match m.recv(Duration::from_millis(100)).await {
            Err(_) => break,
            Ok(_) => {
                // SYNCs keep the link busy; the write fails too once the pty is gone.
                if m.tx.send(common::frame(0x080, &[])).await.is_err() {
                    break;
                }
            }
        }
    }
    let deadline = tokio::time::Instant::now() + Duration::from_secs(10);
    let (tx, rx) = loop {
        assert!(
            tokio::time::Instant::now() < deadline,
            "the adapter never came back"
        );
        if !slcan.is_vanished()
            && let Ok(l) = open_can(&link).await
        {
            break l;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    let mut m = Master::new(tx, rx);
    m.collect(Duration::from_millis(100)).await;
    // The nodes stayed operational: only the adapter went away.
    let frames = m
        .syncs(
            10,
            Duration::from_millis(10),
            Duration::from_millis(300),
            |_| vec![],
        )
        .await;
    assert_eq!(count(&frames, 0x185), 10);
    assert_eq!(slcan.counts().vanishes, 1);
    assert!(path.exists());
    bench.shutdown().await;
}
