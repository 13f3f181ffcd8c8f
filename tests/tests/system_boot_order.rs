//! The drive is never enabled before it reports operational: on the virtual bench's bus (the
//! service boots every node by SDO, as by default), the first controlword of the enable
//! sequence (anything but "disable voltage", 0x0000) comes only after the drive's heartbeat
//! said operational following the service's NMT start, not right after the NMT start was sent.
//! (The pure rule, with a node that takes 400 ms to get there, is tested in
//! `protocol/canopen/tests/master_boot.rs`.)

use std::time::Duration;

use embedded_can::Frame as _;
use ratebench_system_tests::{
    BusFrame, DRIVE_NODE, System, SystemOptions, controlword, exclusive, std_id,
};

/// Whether `f` is NMT start addressed to the drive (or to all nodes).
fn nmt_start_of_drive(f: &BusFrame) -> bool {
    std_id(&f.frame) == Some(0x000)
        && f.frame.data().len() == 2
        && f.frame.data()[0] == 0x01
        && (f.frame.data()[1] == 0 || u32::from(f.frame.data()[1]) == DRIVE_NODE)
}

/// Whether `f` is the drive's heartbeat saying operational.
fn drive_operational(f: &BusFrame) -> bool {
    std_id(&f.frame) == Some(0x700 + DRIVE_NODE as u16) && f.frame.data() == [0x05]
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_enable_sequence_waits_for_the_drives_operational_heartbeat() {
    let _g = exclusive().await;
    let sys = System::start_running(SystemOptions::new(31)).await;
    let status = sys.status().await.unwrap();
    let stopped = sys.stop(Duration::from_secs(10)).await.unwrap();
    let bus = stopped.bus;
    let first_enable = bus
        .iter()
        .position(|f| controlword(&f.frame).is_some_and(|cw| cw != 0))
        .expect("an enable controlword on the bus");
    let start = bus[..first_enable]
        .iter()
        .rposition(nmt_start_of_drive)
        .expect("NMT start before the enable sequence");
    let operational = bus[start..]
        .iter()
        .position(drive_operational)
        .map(|i| start + i)
        .expect("an operational heartbeat after NMT start");
    let ms = |i: usize| bus[i].at.duration_since(bus[start].at).as_secs_f64() * 1e3;
    println!(
        "NMT start at 0 ms; the drive's heartbeat said operational at {:.1} ms; first enable controlword {:#06x} at {:.1} ms",
        ms(operational),
        controlword(&bus[first_enable].frame).unwrap_or(0),
        ms(first_enable)
    );
    assert!(
        first_enable > operational,
        "the enable sequence ({:.1} ms) before the drive said operational ({:.1} ms)",
        ms(first_enable),
        ms(operational)
    );
    for n in status["boot"]["nodes"].as_array().into_iter().flatten() {
        println!(
            "boot-up of node {} over slcan: {} SDO round trips in {:.1} ms",
            n["node"],
            n["sdo_requests"],
            n["elapsed_ms"].as_f64().unwrap_or(f64::NAN)
        );
    }
    // /status shows the drive's reported state.
    let drive = status["boot"]["nodes"]
        .as_array()
        .and_then(|n| n.iter().find(|n| n["node"] == DRIVE_NODE))
        .cloned()
        .unwrap_or_default();
    assert_eq!(drive["state"], "configured", "{status}");
    assert_eq!(drive["nmt"], "operational", "{status}");
}
