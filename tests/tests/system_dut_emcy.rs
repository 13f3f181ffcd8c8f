//! A device under test's EMCY on the bench's CAN bus, on the virtual bench (the CANopen nodes
//! behind the slcan pty, as `run --virtual` runs them), with the table turning at 10 °/s:
//!
//! - the DUT's node (0x30), declared through the service's CAN tap as a sequence run declares
//!   it (`CanTap::subscribe_node`), sends an EMCY: the table goes on (no `emcy` quick stop, the
//!   drive enabled, the rate kept), the EMCY is counted in `ratebench_dut_emcy_total{class}`,
//!   shown in `/status` (`dut_emcy`) and passed to the run's receiver with its stamp;
//! - python `canopen`'s `EmcyConsumer`, an independent decoder, reads the frame the DUT sent
//!   as the service did (code, error register, vendor bytes);
//! - then a node that is neither the bench's nor the DUT's (0x31) sends one: a quick stop
//!   (`emcy`), counted in `ratebench_unknown_node_emcy_total`, shown in `unknown_node_emcy`.
//!
//! Without python3 and `canopen` the decoding check prints `SKIPPED:` and the rest runs; with
//! `RATEBENCH_REQUIRE_TOOLS=1` their absence fails the test.

use std::process::Command;
use std::time::Duration;

use embedded_can::Frame as _;
use ratebench_canopen::NodeId;
use ratebench_canopen::emcy::Emcy;
use ratebench_devices::CanEndpoint;
use ratebench_link::CanFrame;
use ratebench_service::dut_tap::CanTap;
use ratebench_system_tests::{System, SystemOptions, exclusive, python_with};

const DUT: u8 = 0x30;
const STRANGER: u8 = 0x31;

/// Decodes one EMCY (COB-ID, data hex) with python canopen's consumer; prints its fields.
const SCRIPT: &str = r#"
import json, sys
from canopen.emcy import EmcyConsumer
cob_id, data = int(sys.argv[1]), bytes.fromhex(sys.argv[2])
c = EmcyConsumer()
c.on_emcy(cob_id, bytearray(data), 0.0)
e = c.log[-1]
print(json.dumps({"code": e.code, "register": e.register, "data": bytes(e.data).hex()}))
"#;

fn emcy(node: u8, code: u16, register: u8, vendor: [u8; 5]) -> CanFrame {
    Emcy {
        node: NodeId::new(node).unwrap(),
        error_code: code,
        error_register: register,
        vendor,
    }
    .encode()
    .unwrap()
}

/// The sum of a metric's series with these labels.
async fn metric(sys: &System, name: &str, labels: &[(&str, &str)]) -> f64 {
    sys.scrape().await.expect("GET /metrics").sum(name, labels)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_dut_emcy_is_recorded_and_the_table_goes_on_an_unknown_nodes_stops_it() {
    const TEST: &str = "a_dut_emcy_is_recorded_and_the_table_goes_on_an_unknown_nodes_stops_it";
    let _x = exclusive().await;
    let tap = CanTap::new();
    let mut run = tap.subscribe_node(DUT, [0x1B0]);
    let mut options = SystemOptions::new(16);
    options.can_tap = Some(tap);
    let sys = System::start_running(options).await;
    sys.post_profile(r#"{"unit":"deg","segment":[{"kind":"constant","rate":10.0}]}"#)
        .await
        .expect("POST /profile");
    let bus = match sys.bench.can() {
        Some(CanEndpoint::Slcan { bus, .. } | CanEndpoint::Memory(bus)) => bus.clone(),
        other => panic!("the virtual bench's bus is in this process: {other:?}"),
    };
    let (tx, _rx) = bus.open();
    let at_rate = |s: &serde_json::Value| {
        s["rate_rad_s"]
            .as_f64()
            .is_some_and(|w| (w.to_degrees() - 10.0).abs() < 0.5)
    };
    let s = sys
        .wait_status(Duration::from_secs(10), at_rate)
        .await
        .expect("GET /status");
    assert!(
        s.is_some(),
        "10 °/s not reached: {}",
        sys.status().await.unwrap()
    );

    // The DUT's EMCY, mid-run.
    let sent = emcy(DUT, 0x5000, 0x81, [0x11, 0x22, 0x33, 0x44, 0x55]);
    tx.send(sent).await.unwrap();
    let seen = sys
        .wait_status(Duration::from_secs(5), |s| s["dut_emcy"]["count"] == 1)
        .await
        .expect("GET /status")
        .expect("the DUT's EMCY in /status");
    let last = &seen["dut_emcy"]["last"];
    assert_eq!(last["node"], DUT, "{seen}");
    assert_eq!(last["code"], "0x5000", "{seen}");
    assert_eq!(last["class"], "device_hardware", "{seen}");
    assert_eq!(last["register"], "0x81", "{seen}");
    assert_eq!(last["vendor"], "1122334455", "{seen}");
    assert!(last["t_s"].as_f64().unwrap() > 0.0, "{seen}");
    // A second later: still turning, no EMCY quick stop.
    tokio::time::sleep(Duration::from_secs(1)).await;
    let s = sys.status().await.unwrap();
    let emcy_stops = metric(&sys, "ratebench_quick_stops_total", &[("reason", "emcy")]).await;
    assert_eq!(emcy_stops, 0.0, "the DUT's EMCY stopped the table: {s}");
    if s["quick_stop"].is_null() {
        assert_eq!(s["drive_state"], "operation_enabled", "{s}");
        assert!(at_rate(&s), "no longer at 10 °/s: {s}");
    } else {
        // The loaded host's own quick stop (no_estimate, ...), not the DUT's.
        println!(
            "note: a quick stop of the host's own latched meanwhile: {}",
            s["quick_stop"]
        );
    }
    assert_eq!(
        metric(
            &sys,
            "ratebench_dut_emcy_total",
            &[("class", "device_hardware")]
        )
        .await,
        1.0
    );
    assert_eq!(
        metric(&sys, "ratebench_unknown_node_emcy_total", &[]).await,
        0.0
    );
    // The run's receiver got it, stamped as `/status` shows it.
    let f = loop {
        let f = tokio::time::timeout(Duration::from_secs(5), run.recv())
            .await
            .expect("the DUT's EMCY on the tap")
            .expect("the tap is open");
        if ratebench_canopen::standard_data_id(&f.frame) == Some(0x080 + u16::from(DUT)) {
            break f;
        }
    };
    assert_eq!(f.frame.data(), sent.data());
    assert!((f.t_us as f64 * 1e-6 - last["t_s"].as_f64().unwrap()).abs() < 1e-5);

    // An independent decoder reads the same fields from the frame.
    if let Some(py) = python_with(TEST, "canopen.emcy", "pip install canopen") {
        let hex: String = sent.data().iter().map(|b| format!("{b:02x}")).collect();
        let out = Command::new(&py)
            .args(["-c", SCRIPT, &(0x080 + u32::from(DUT)).to_string(), &hex])
            .output()
            .expect("running python3");
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let py: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        println!("python canopen EmcyConsumer: {py}");
        assert_eq!(
            format!("{:#06x}", py["code"].as_u64().unwrap()),
            last["code"]
        );
        assert_eq!(
            format!("{:#04x}", py["register"].as_u64().unwrap()),
            last["register"]
        );
        assert_eq!(py["data"], last["vendor"]);
    }

    // A node nobody configured: a quick stop, as a bench node's.
    tx.send(emcy(STRANGER, 0x1000, 0x01, [0; 5])).await.unwrap();
    let stopped = sys
        .wait_status(Duration::from_secs(5), |s| {
            s["unknown_node_emcy"]["count"] == 1 && !s["quick_stop"].is_null()
        })
        .await
        .expect("GET /status")
        .expect("the unknown node's EMCY in /status, and a quick stop");
    assert_eq!(stopped["unknown_node_emcy"]["last"]["node"], STRANGER);
    assert_eq!(stopped["dut_emcy"]["count"], 1, "{stopped}");
    assert_eq!(
        metric(&sys, "ratebench_unknown_node_emcy_total", &[]).await,
        1.0
    );
    if emcy_stops == 0.0 && s["quick_stop"].is_null() {
        assert_eq!(stopped["quick_stop"], "emcy", "{stopped}");
        assert_eq!(
            metric(&sys, "ratebench_quick_stops_total", &[("reason", "emcy")]).await,
            1.0
        );
    }
    let stopped = sys.stop(Duration::from_secs(20)).await.expect("stop");
    assert!(stopped.report.quick_stops >= 1);
}
