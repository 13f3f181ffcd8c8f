//! python-can's slcan interface, an independent implementation of the host side, talks over
//! a real pty pair to this crate's adapter side ([`AdapterDecoder`] + [`Adapter`] +
//! [`Message::encode`]).
//!
//! Needs `python3` with python-can and pyserial (`pip install python-can pyserial`). Without
//! them the test prints "SKIPPED" and passes, unless `RATEBENCH_REQUIRE_TOOLS=1`.

mod common;

use std::io::{Read, Write};
use std::process::{Command as Process, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use common::*;
use embedded_can::Frame;
use ratebench_slcan::{Adapter, AdapterDecoder, Bitrate, Command, Message};
use serialport::{SerialPort, TTYPort};
use socketcan::CanFrame;

fn python_can_available() -> bool {
    let ok = Process::new("python3")
        .args(["-c", "import can, serial"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .map(|s| s.success())
        .unwrap_or(false);
    if !ok {
        if std::env::var("RATEBENCH_REQUIRE_TOOLS").as_deref() == Ok("1") {
            panic!(
                "python-can not installed (RATEBENCH_REQUIRE_TOOLS=1): pip install python-can pyserial"
            );
        }
        eprintln!("SKIPPED: python-can not installed (pip install python-can pyserial)");
    }
    ok
}

/// The host: opens the adapter at 500 kbit/s, reads version and serial number, sends four
/// frames, receives four, prints one JSON object per line.
const HOST: &str = r#"
import json, sys
import can
bus = can.Bus(interface="slcan", channel=sys.argv[1], bitrate=500000, sleep_after_open=0)
hw, sw = bus.get_version(timeout=5)
print(json.dumps({"hw": hw, "sw": sw}), flush=True)
print(json.dumps({"serial": bus.get_serial_number(timeout=5)}), flush=True)
bus.send(can.Message(arbitration_id=0x123, data=[1, 2, 3], is_extended_id=False))
bus.send(can.Message(arbitration_id=0x1ABCDEF0, data=[], is_extended_id=True))
bus.send(can.Message(arbitration_id=0x7FF, is_remote_frame=True, dlc=4, is_extended_id=False))
bus.send(can.Message(arbitration_id=0x42, data=bytes(range(0xF8, 0x100)), is_extended_id=True))
for _ in range(4):
    m = bus.recv(timeout=5)
    if m is None:
        print(json.dumps({"timeout": True}), flush=True)
        break
    print(json.dumps({"id": m.arbitration_id, "ext": m.is_extended_id,
                      "remote": m.is_remote_frame, "dlc": m.dlc,
                      "data": bytes(m.data or b"").hex()}), flush=True)
bus.shutdown()
"#;

/// What python-can should send as frames.
fn host_frames() -> Vec<CanFrame> {
    vec![
        data_frame(std_id(0x123), &[1, 2, 3]),
        data_frame(ext_id(0x1ABC_DEF0), &[]),
        remote_frame(std_id(0x7FF), 4),
        data_frame(
            ext_id(0x42),
            &[0xF8, 0xF9, 0xFA, 0xFB, 0xFC, 0xFD, 0xFE, 0xFF],
        ),
    ]
}

/// What the adapter puts on the line for python-can to receive.
fn bus_frames() -> Vec<CanFrame> {
    vec![
        data_frame(std_id(0x001), &[0xDE, 0xAD]),
        data_frame(ext_id(0x1FFF_FFFF), &[0; 8]),
        remote_frame(ext_id(0x100), 2),
        data_frame(std_id(0x7FF), &[]),
    ]
}

/// Runs the adapter side on the pty master until the host closes after its frames, or 20 s.
fn serve(mut master: TTYPort, done: mpsc::Sender<Vec<Command<CanFrame>>>) {
    let mut adapter = Adapter::new("1013", "RB42");
    let mut dec = AdapterDecoder::<CanFrame>::new();
    let mut seen = Vec::new();
    let mut transmitted = 0;
    let mut buf = [0u8; 256];
    let deadline = Instant::now() + Duration::from_secs(20);
    let _ = master.set_timeout(Duration::from_millis(50));
    'outer: while Instant::now() < deadline {
        let n = match master.read(&mut buf) {
            Ok(n) => n,
            Err(e) if e.kind() == std::io::ErrorKind::TimedOut => continue,
            Err(_) => break,
        };
        let mut out = Vec::new();
        for item in dec.decode_iter(&buf[..n]) {
            let Ok(cmd) = item else {
                Message::<CanFrame>::Nack.encode(&mut out).expect("BEL");
                continue;
            };
            seen.push(cmd.clone());
            let closing_after_frames = cmd == Command::Close && transmitted == 4;
            let r = adapter.handle(cmd);
            r.reply.encode(&mut out).expect("reply encodes");
            if r.transmit.is_some() {
                transmitted += 1;
                if transmitted == 4 {
                    for (i, f) in bus_frames().into_iter().enumerate() {
                        let m = adapter.received(f, i as u64).expect("channel is open");
                        m.encode(&mut out).expect("frame encodes");
                    }
                }
            }
            if closing_after_frames {
                let _ = master.write_all(&out);
                break 'outer;
            }
        }
        if master.write_all(&out).is_err() {
            break;
        }
    }
    let _ = done.send(seen);
}

#[test]
fn python_can_slcan_host_talks_to_our_adapter_over_a_pty() {
    if !python_can_available() {
        return;
    }
    let (master, mut slave) = TTYPort::pair().expect("pty pair");
    slave.set_exclusive(false).expect("non-exclusive slave");
    let path = slave.name().expect("slave has a path");
    let (tx, rx) = mpsc::channel();
    let server = std::thread::spawn(move || serve(master, tx));

    let out = Process::new("python3")
        .args(["-c", HOST, &path])
        .output()
        .expect("run python3");
    let seen = rx
        .recv_timeout(Duration::from_secs(25))
        .expect("adapter finished");
    server.join().expect("adapter thread");
    drop(slave);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "python failed: {}\n{stdout}",
        String::from_utf8_lossy(&out.stderr)
    );

    // The commands python-can sent, as our adapter side decoded them.
    let first_open = seen
        .iter()
        .position(|c| *c == Command::Open)
        .expect("an Open");
    assert!(
        seen[..first_open].contains(&Command::SetBitrate(Bitrate::K500)),
        "{seen:?}"
    );
    assert!(seen.contains(&Command::ReadVersion) && seen.contains(&Command::ReadSerial));
    let sent: Vec<CanFrame> = seen
        .iter()
        .filter_map(|c| match c {
            Command::Transmit(f) => Some(*f),
            _ => None,
        })
        .collect();
    assert_eq!(sent, host_frames());
    assert_eq!(seen.last(), Some(&Command::Close));

    // What python-can made of our replies and frames.
    let lines: Vec<&str> = stdout.lines().collect();
    assert_eq!(lines.len(), 6, "{stdout}");
    assert_eq!(lines[0], r#"{"hw": 10, "sw": 13}"#);
    assert_eq!(lines[1], r#"{"serial": "RB42"}"#);
    for (line, f) in lines[2..].iter().zip(bus_frames()) {
        let data: String = f.data().iter().map(|b| format!("{b:02x}")).collect();
        let raw = match f.id() {
            embedded_can::Id::Standard(id) => u32::from(id.as_raw()),
            embedded_can::Id::Extended(id) => id.as_raw(),
        };
        let want = format!(
            r#"{{"id": {raw}, "ext": {}, "remote": {}, "dlc": {}, "data": "{data}"}}"#,
            f.is_extended(),
            f.is_remote_frame(),
            f.dlc()
        );
        assert_eq!(*line, want);
    }
}
