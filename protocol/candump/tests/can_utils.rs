//! can-utils' own candump-line parser (`log2long`, built on `parse_canframe()` in can-utils'
//! lib.c) reads the logs we write: a second independent implementation beside python-can.
//!
//! Needs can-utils (`apt-get install can-utils`). Without it the test prints "SKIPPED" and
//! passes, unless `RATEBENCH_REQUIRE_TOOLS=1`.

use std::io::Write;
use std::process::{Command, Stdio};

use embedded_can::{ExtendedId, Frame, Id, StandardId};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use ratebench_candump::{Direction, Entry, ErrorFrame, Record, Writer};
use socketcan::CanFrame;

fn random_entry(rng: &mut ChaCha8Rng, i: u64) -> Entry<CanFrame> {
    let id: Id = if rng.random_bool(0.5) {
        Id::Standard(StandardId::new(rng.random_range(0..=0x7FF)).expect("11-bit"))
    } else {
        Id::Extended(ExtendedId::new(rng.random_range(0..=0x1FFF_FFFF)).expect("29-bit"))
    };
    let record = match rng.random_range(0..4) {
        0 => Record::Frame(
            <CanFrame as Frame>::new_remote(id, rng.random_range(0..=8)).expect("remote"),
        ),
        1 => Record::Error(ErrorFrame {
            class: rng.random_range(1..=0x3FF),
            data: rng.random(),
        }),
        _ => {
            let d: Vec<u8> = (0..rng.random_range(0..=8)).map(|_| rng.random()).collect();
            Record::Frame(<CanFrame as Frame>::new(id, &d).expect("data"))
        }
    };
    Entry {
        timestamp_us: 1_700_000_000_000_000 + i * 1_234,
        interface: format!("can{}", i % 3),
        record,
        direction: match i % 3 {
            0 => None,
            1 => Some(Direction::Rx),
            _ => Some(Direction::Tx),
        },
    }
}

#[test]
fn can_utils_log2long_reads_the_logs_we_write() {
    let found = Command::new("log2long")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok();
    if !found {
        if std::env::var("RATEBENCH_REQUIRE_TOOLS").as_deref() == Ok("1") {
            panic!(
                "can-utils not installed (RATEBENCH_REQUIRE_TOOLS=1): apt-get install can-utils"
            );
        }
        eprintln!("SKIPPED: can-utils not installed (apt-get install can-utils)");
        return;
    }
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let entries: Vec<_> = (0..300).map(|i| random_entry(&mut rng, i)).collect();
    let mut w = Writer::new(Vec::new());
    for e in &entries {
        w.write(e).expect("write");
    }
    let log = w.into_inner();

    let mut child = Command::new("log2long")
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .spawn()
        .expect("run log2long");
    child
        .stdin
        .take()
        .expect("stdin")
        .write_all(&log)
        .expect("feed log2long");
    let out = child.wait_with_output().expect("log2long output");
    assert!(out.status.success(), "log2long rejected our log");
    let text = String::from_utf8_lossy(&out.stdout);
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), entries.len(), "one line out per line in");

    for (line, e) in lines.iter().zip(&entries) {
        let tok: Vec<&str> = line.split_whitespace().collect();
        let secs = format!(
            "({}.{:06})",
            e.timestamp_us / 1_000_000,
            e.timestamp_us % 1_000_000
        );
        assert_eq!(tok[0], secs, "{line}");
        assert_eq!(tok[1], e.interface, "{line}");
        match &e.record {
            Record::Frame(f) => {
                let id = match f.id() {
                    Id::Standard(id) => format!("{:03X}", id.as_raw()),
                    Id::Extended(id) => format!("{:08X}", id.as_raw()),
                };
                assert_eq!(tok[2], id, "{line}");
                assert_eq!(tok[3], format!("[{}]", f.dlc()), "{line}");
                if f.is_remote_frame() {
                    assert!(line.contains("remote request"), "{line}");
                } else {
                    let bytes: Vec<String> = f.data().iter().map(|b| format!("{b:02X}")).collect();
                    assert_eq!(tok[4..4 + bytes.len()], bytes[..], "{line}");
                }
            }
            Record::Error(err) => {
                assert_eq!(tok[2], format!("{:08X}", 0x2000_0000 | err.class), "{line}");
                assert_eq!(tok[3], "[8]", "{line}");
                let bytes: Vec<String> = err.data.iter().map(|b| format!("{b:02X}")).collect();
                assert_eq!(tok[4..12], bytes[..], "{line}");
                assert!(line.contains("ERRORFRAME"), "{line}");
            }
        }
    }
}
