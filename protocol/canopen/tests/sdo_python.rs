//! The object-dictionary server against an independent SDO client: python `canopen`'s
//! RemoteNode, over python-can's `slcan` interface on a pty whose Rust end is an slcan adapter
//! joined to an [`ObjectDictionary`] serving node 5. The python side
//! (`tests/data/python_sdo_client.py`) does expedited and segmented uploads and downloads,
//! tries block transfers (refused with 0x05040001), and checks the abort codes.
//!
//! Needs python3 with `canopen` and `python-can`; without them the test prints `SKIPPED:`
//! and passes, unless `RATEBENCH_REQUIRE_TOOLS=1`.

use ratebench_canopen::NodeId;
use ratebench_canopen::sdo::Value;
use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

mod common;
mod pty_bus;
use pty_bus::{PtyBus, data, python};

#[test]
fn python_canopen_sdo_client_against_the_server() {
    const TEST: &str = "python_canopen_sdo_client_against_the_server";
    let Some(py) = python(TEST) else { return };
    let me = NodeId::new(5).unwrap();
    let mut od = common::string_objects("ratebench virtual drive, long name", "x", 0);
    let mut bus = PtyBus::open();
    let mut child = Command::new(py)
        .arg(data("python_sdo_client.py"))
        .arg(&bus.slave)
        .arg("5")
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap();
    let stdout = child.stdout.take().unwrap();
    let reader = std::thread::spawn(move || {
        BufReader::new(stdout)
            .lines()
            .map_while(Result::ok)
            .collect::<Vec<_>>()
    });
    let end = Instant::now() + Duration::from_secs(60);
    let mut served = 0u32;
    let status = loop {
        if let Ok(Some(st)) = child.try_wait() {
            break st;
        }
        assert!(Instant::now() < end, "python did not finish");
        for f in bus.recv() {
            if let Some(action) = od.serve(me, &f) {
                bus.send(action.unwrap().reply);
                served += 1;
            }
        }
        std::thread::sleep(Duration::from_micros(200));
    };
    let out = reader.join().unwrap();
    for l in &out {
        println!("python: {l}");
    }
    assert!(
        status.success() && out.iter().any(|l| l == "RESULT ok"),
        "python's checks failed: {out:#?}"
    );
    // python's writes landed, its refused ones did not
    assert_eq!(
        od.get(0x2000, 0),
        Some(Value::VisibleString(
            "written by python canopen, segmented".into()
        ))
    );
    assert_eq!(od.get(0x2003, 0), Some(Value::U32(7)));
    assert!(!od.transfer_in_progress());
    assert!(served > 20, "{served} requests served");
    println!("{served} SDO requests served");
}
