//! python-can (an independent implementation) reads the candump logs we write
//! (`can.CanutilsLogReader`) and writes logs we read (`can.CanutilsLogWriter`).
//!
//! Needs `python3` with python-can (`pip install python-can`). Without it the tests print
//! "SKIPPED" and pass, unless `RATEBENCH_REQUIRE_TOOLS=1`.

use std::process::{Command, Stdio};

use embedded_can::{ExtendedId, Frame, Id, StandardId};
use ratebench_candump::{Direction, Entry, ErrorFrame, Reader, Record, Writer};
use serde_json::Value;
use socketcan::CanFrame;

fn python_can_available() -> bool {
    let ok = Command::new("python3")
        .args(["-c", "import can"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .map(|s| s.success())
        .unwrap_or(false);
    if !ok {
        if std::env::var("RATEBENCH_REQUIRE_TOOLS").as_deref() == Ok("1") {
            panic!("python-can not installed (RATEBENCH_REQUIRE_TOOLS=1): pip install python-can");
        }
        eprintln!("SKIPPED: python-can not installed (pip install python-can)");
    }
    ok
}

/// Put before every script: imports, and `dump(m)`, which prints a message as one JSON line.
const PRELUDE: &str = r#"
import json, sys
import can
def dump(m):
    print(json.dumps({"t_us": round(m.timestamp * 1e6), "channel": m.channel,
                      "id": m.arbitration_id, "ext": m.is_extended_id,
                      "remote": m.is_remote_frame, "error": m.is_error_frame,
                      "dlc": m.dlc, "data": bytes(m.data or b"").hex(), "rx": m.is_rx}))
"#;

/// Runs [`PRELUDE`] and `script` with `arg` as `sys.argv[1]`; one JSON value per line printed.
fn python(script: &str, arg: &str) -> Vec<Value> {
    let script = format!("{PRELUDE}{script}");
    let out = Command::new("python3")
        .args(["-c", &script, arg])
        .output()
        .expect("run python3");
    assert!(
        out.status.success(),
        "python failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).expect("python printed JSON"))
        .collect()
}

fn raw_id(id: Id) -> u64 {
    match id {
        Id::Standard(id) => u64::from(id.as_raw()),
        Id::Extended(id) => u64::from(id.as_raw()),
    }
}

fn std_id(raw: u16) -> Id {
    Id::Standard(StandardId::new(raw).expect("11-bit"))
}

fn ext_id(raw: u32) -> Id {
    Id::Extended(ExtendedId::new(raw).expect("29-bit"))
}

const READ: &str = r#"
for m in can.CanutilsLogReader(sys.argv[1]):
    dump(m)
"#;

#[test]
fn python_can_reads_the_logs_we_write() {
    if !python_can_available() {
        return;
    }
    let frame = |id, d: &[u8]| Record::Frame(<CanFrame as Frame>::new(id, d).expect("frame"));
    let rtr = |id, n| Record::Frame(<CanFrame as Frame>::new_remote(id, n).expect("remote"));
    let entries: Vec<Entry<CanFrame>> = vec![
        (
            1_436_509_052_249_713,
            "can0",
            frame(std_id(0x123), &[0xDE, 0xAD, 0xBE, 0xEF]),
            None,
        ),
        (
            1_436_509_052_249_800,
            "can0",
            frame(ext_id(0x1ABC_DEF0), &[]),
            Some(Direction::Rx),
        ),
        (
            1_436_509_052_300_000,
            "can1",
            rtr(std_id(0x7FF), 4),
            Some(Direction::Tx),
        ),
        (1_436_509_052_300_001, "can1", rtr(ext_id(0x42), 0), None),
        (
            1_436_509_052_400_000,
            "vcan0",
            frame(std_id(0), &[0xFF; 8]),
            None,
        ),
        (
            1_436_509_052_500_000,
            "can0",
            Record::Error(ErrorFrame {
                class: 0x80, // bus error: the class python-can recognises
                data: [0, 0, 0x08, 0, 0, 0, 0, 0],
            }),
            None,
        ),
    ]
    .into_iter()
    .map(|(timestamp_us, iface, record, direction)| Entry {
        timestamp_us,
        interface: iface.to_owned(),
        record,
        direction,
    })
    .collect();
    let dir = tempfile::tempdir().expect("temp dir");
    let path = dir.path().join("ours.log");
    let mut w = Writer::new(std::fs::File::create(&path).expect("create log"));
    for e in &entries {
        w.write(e).expect("write");
    }
    w.flush().expect("flush");
    drop(w);

    let got = python(READ, path.to_str().expect("utf-8 path"));
    assert_eq!(got.len(), entries.len());
    for (g, e) in got.iter().zip(&entries) {
        let t = g["t_us"].as_u64().expect("t_us");
        // A float of ~1.4e9 s carries the microseconds to within a few tenths.
        assert!(t.abs_diff(e.timestamp_us) <= 1, "{g} vs {e:?}");
        match &e.record {
            Record::Frame(f) => {
                assert_eq!(g["channel"], e.interface.as_str(), "{g}");
                assert_eq!(g["id"], raw_id(f.id()), "{g}");
                assert_eq!(g["ext"], f.is_extended(), "{g}");
                assert_eq!(g["remote"], f.is_remote_frame(), "{g}");
                assert_eq!(g["error"], false, "{g}");
                assert_eq!(g["dlc"], f.dlc(), "{g}");
                let data: String = f.data().iter().map(|b| format!("{b:02x}")).collect();
                assert_eq!(g["data"], data.as_str(), "{g}");
                assert_eq!(g["rx"], e.direction != Some(Direction::Tx), "{g}");
            }
            Record::Error(_) => assert_eq!(g["error"], true, "{g}"),
        }
    }
}

const WRITE: &str = r#"
msgs = [
    can.Message(timestamp=1000.123456, arbitration_id=0x123, data=[1, 2, 3], is_extended_id=False, channel="can0"),
    can.Message(timestamp=1000.5, arbitration_id=0x1FFFFFFF, data=bytes(range(8)), is_extended_id=True, channel="can1", is_rx=False),
    can.Message(timestamp=1001.0, arbitration_id=0x10, is_remote_frame=True, dlc=0, is_extended_id=False, channel="can0"),
    can.Message(timestamp=1001.25, arbitration_id=0x0, data=[], is_extended_id=False, channel="can0"),
    can.Message(timestamp=1002.0, is_error_frame=True, channel="can0"),
]
with can.CanutilsLogWriter(sys.argv[1]) as w:
    for m in msgs:
        w.on_message_received(m)
for m in msgs:
    dump(m)
"#;

#[test]
fn we_read_the_logs_python_can_writes() {
    if !python_can_available() {
        return;
    }
    let dir = tempfile::tempdir().expect("temp dir");
    let path = dir.path().join("theirs.log");
    let want = python(WRITE, path.to_str().expect("utf-8 path"));
    let file = std::io::BufReader::new(std::fs::File::open(&path).expect("python wrote a log"));
    let got: Vec<Entry<CanFrame>> = Reader::new(file)
        .collect::<Result<_, _>>()
        .expect("every line python-can wrote is valid");
    assert_eq!(got.len(), want.len());
    for (e, w) in got.iter().zip(&want) {
        assert_eq!(e.timestamp_us, w["t_us"].as_u64().expect("t_us"), "{w}");
        assert_eq!(e.interface, w["channel"].as_str().expect("channel"), "{w}");
        match &e.record {
            Record::Frame(f) => {
                assert_eq!(w["error"], false, "{w}");
                assert_eq!(raw_id(f.id()), w["id"].as_u64().expect("id"), "{w}");
                assert_eq!(f.is_extended(), w["ext"], "{w}");
                assert_eq!(f.is_remote_frame(), w["remote"], "{w}");
                assert_eq!(f.dlc() as u64, w["dlc"].as_u64().expect("dlc"), "{w}");
                let data: String = f.data().iter().map(|b| format!("{b:02x}")).collect();
                assert_eq!(data, w["data"].as_str().expect("data"), "{w}");
                let dir = if w["rx"] == true {
                    Direction::Rx
                } else {
                    Direction::Tx
                };
                assert_eq!(e.direction, Some(dir), "{w}");
            }
            Record::Error(err) => {
                assert_eq!(w["error"], true, "{w}");
                assert_eq!(
                    err.class, 0x80,
                    "python-can logs error frames as bus errors"
                );
            }
        }
    }
}
