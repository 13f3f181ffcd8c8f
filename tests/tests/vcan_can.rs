//! SocketCAN on a real vcan interface, through `socketcan::tokio::CanSocket`, and interoperation
//! with can-utils (`cansend`, `candump`), the reference tools.
//!
//! These tests need a vcan interface, so they are `#[ignore]`d by default. Enable them with the
//! interface's name in `RATEBENCH_VCAN_IF`:
//!
//! ```text
//! sudo modprobe vcan && sudo ip link add dev vcan0 type vcan && sudo ip link set up vcan0
//! RATEBENCH_VCAN_IF=vcan0 cargo test -p ratebench-system-tests --test vcan_can -- --ignored
//! ```
//!
//! `tests/vcan/run.sh` runs them inside a throw-away VM with its own kernel, for machines (and CI)
//! whose kernel has no CAN support.
//!
//! Every raw CAN socket sees every frame on the bus, so each test uses its own block of
//! identifiers and every socket it reads from (ours, or candump's output) keeps only that block:
//! the tests do not see each other's frames even when they run in parallel, and other traffic on
//! the interface is ignored. Within its block, a test checks the received frames exactly: the
//! same frames, in order, nothing more.
//!
//! With `--ignored` but without `RATEBENCH_VCAN_IF`, or without can-utils on the `PATH`, a test
//! prints `SKIPPED: ...` and returns, unless `RATEBENCH_REQUIRE_TOOLS=1` is set, which makes that
//! a failure (CI and the VM runner set it).

use std::path::PathBuf;
use std::time::Duration;

use socketcan::dump::Reader;
use socketcan::id::{CAN_EFF_FLAG, CAN_EFF_MASK, CAN_SFF_MASK};
use socketcan::tokio::CanSocket;
use socketcan::{
    CanAnyFrame, CanFilter, CanFrame, EmbeddedFrame, ExtendedId, Id, SocketOptions, StandardId,
};
use tokio::io::{AsyncBufReadExt, AsyncReadExt, BufReader};
use tokio::process::Command;
use tokio::time::timeout;

/// How long a test waits for a frame it expects before it fails.
const FRAME_TIMEOUT: Duration = Duration::from_secs(5);

/// How long a test listens after the last expected frame to make sure no extra frame follows.
const QUIET_WINDOW: Duration = Duration::from_millis(200);

/// The name of the vcan interface from `RATEBENCH_VCAN_IF`, or `None` (after printing why) when
/// the test should be skipped.
fn vcan_interface(test: &str) -> Option<String> {
    match std::env::var("RATEBENCH_VCAN_IF") {
        Ok(name) if !name.trim().is_empty() => Some(name.trim().to_owned()),
        _ => {
            skip_or_fail(
                test,
                "RATEBENCH_VCAN_IF is not set (name a vcan interface, e.g. vcan0)",
            );
            None
        }
    }
}

/// Whether a missing prerequisite is a failure (`RATEBENCH_REQUIRE_TOOLS=1`) rather than a skip.
fn tools_required() -> bool {
    std::env::var("RATEBENCH_REQUIRE_TOOLS").is_ok_and(|v| v == "1")
}

/// Prints a skip notice, or panics when `RATEBENCH_REQUIRE_TOOLS=1`.
fn skip_or_fail(test: &str, why: &str) {
    if tools_required() {
        panic!("{test}: {why}, and RATEBENCH_REQUIRE_TOOLS=1 makes that a failure");
    }
    println!("SKIPPED: {test}: {why}");
}

/// Finds an executable on the `PATH`; `None` (after printing why) when it is missing.
fn find_tool(test: &str, name: &str) -> Option<PathBuf> {
    let found = std::env::var_os("PATH").and_then(|path| {
        std::env::split_paths(&path)
            .map(|dir| dir.join(name))
            .find(|candidate| candidate.is_file())
    });
    if found.is_none() {
        skip_or_fail(
            test,
            &format!("{name} not installed (apt-get install -y --no-install-recommends can-utils)"),
        );
    }
    found
}

fn std_id(raw: u16) -> Id {
    Id::Standard(StandardId::new(raw).expect("test identifiers are valid 11-bit ids"))
}

fn ext_id(raw: u32) -> Id {
    Id::Extended(ExtendedId::new(raw).expect("test identifiers are valid 29-bit ids"))
}

fn data_frame(id: Id, data: &[u8]) -> CanFrame {
    CanFrame::new(id, data).expect("test frames have at most 8 data bytes")
}

fn remote_frame(id: Id, dlc: usize) -> CanFrame {
    CanFrame::new_remote(id, dlc).expect("test remote frames have a DLC of at most 8")
}

/// The frame in candump's spelling (`123#DEADBEEF`, `1ABCDE01#R`), for failure messages.
fn spell(frame: &CanFrame) -> String {
    format!("{frame:X}")
}

/// A kernel filter that passes exactly this identifier, standard and extended kept apart, data
/// and remote frames alike.
fn filter_for(id: Id) -> CanFilter {
    match id {
        Id::Standard(id) => CanFilter::new(u32::from(id.as_raw()), CAN_SFF_MASK | CAN_EFF_FLAG),
        Id::Extended(id) => CanFilter::new(id.as_raw() | CAN_EFF_FLAG, CAN_EFF_MASK | CAN_EFF_FLAG),
    }
}

/// Opens a socket on `ifname` that receives only frames with one of `ids`.
fn open_filtered(ifname: &str, ids: &[Id]) -> CanSocket {
    let socket = CanSocket::open(ifname)
        .unwrap_or_else(|e| panic!("cannot open a CAN socket on {ifname:?}: {e}"));
    let filters: Vec<CanFilter> = ids.iter().map(|&id| filter_for(id)).collect();
    socket
        .set_filters(&filters)
        .unwrap_or_else(|e| panic!("cannot set CAN filters on {ifname:?}: {e}"));
    socket
}

/// Distinct identifiers of `frames`, in first-seen order.
fn ids_of(frames: &[CanFrame]) -> Vec<Id> {
    let mut ids: Vec<Id> = Vec::new();
    for frame in frames {
        if !ids.contains(&frame.id()) {
            ids.push(frame.id());
        }
    }
    ids
}

/// Reads `expected.len()` frames from `socket` and checks that they are `expected`, in order, and
/// that no further frame arrives within [`QUIET_WINDOW`].
async fn expect_frames(socket: &CanSocket, expected: &[CanFrame], source: &str) {
    for (i, want) in expected.iter().enumerate() {
        let got = timeout(FRAME_TIMEOUT, socket.read_frame())
            .await
            .unwrap_or_else(|_| {
                panic!(
                    "frame {i} ({}) from {source} did not arrive within {FRAME_TIMEOUT:?}",
                    spell(want)
                )
            })
            .unwrap_or_else(|e| panic!("reading frame {i} from {source} failed: {e}"));
        assert_eq!(
            (
                got.id(),
                got.is_extended(),
                got.is_remote_frame(),
                got.dlc(),
                got.data()
            ),
            (
                want.id(),
                want.is_extended(),
                want.is_remote_frame(),
                want.dlc(),
                want.data()
            ),
            "frame {i} from {source}: got {}, expected {}",
            spell(&got),
            spell(want)
        );
        assert_eq!(
            got, *want,
            "frame {i} from {source}: got {got:?}, expected {want:?}"
        );
    }
    if let Ok(extra) = timeout(QUIET_WINDOW, socket.read_frame()).await {
        panic!(
            "{source}: an extra frame after the {} expected ones: {:?}",
            expected.len(),
            extra.map(|f| spell(&f))
        );
    }
}

/// Two tokio sockets on one vcan: standard and extended, data and remote frames, 0 to 8 bytes,
/// arrive at the other socket exactly as sent, in order.
#[tokio::test]
#[ignore = "needs a vcan interface: set RATEBENCH_VCAN_IF, run with --ignored"]
async fn vcan_socket_to_socket_standard_and_extended_frames() {
    let test = "vcan_socket_to_socket_standard_and_extended_frames";
    let Some(ifname) = vcan_interface(test) else {
        return;
    };
    // The extended 0x101 has the same number as the standard one: the two must stay apart.
    let frames = [
        data_frame(std_id(0x101), &[0xDE, 0xAD, 0xBE, 0xEF]),
        data_frame(std_id(0x102), &[]),
        data_frame(
            std_id(0x103),
            &[0x00, 0x11, 0x22, 0x33, 0x44, 0x55, 0x66, 0x77],
        ),
        data_frame(ext_id(0x0000_0101), &[0x01]),
        data_frame(
            ext_id(0x1ABC_DE01),
            &[0xFF, 0xFE, 0xFD, 0xFC, 0xFB, 0xFA, 0xF9, 0xF8],
        ),
        remote_frame(std_id(0x104), 4),
        remote_frame(ext_id(0x1ABC_DE02), 0),
        data_frame(std_id(0x101), &[0x00]),
    ];
    let rx = open_filtered(&ifname, &ids_of(&frames));
    let tx = CanSocket::open(&ifname)
        .unwrap_or_else(|e| panic!("cannot open a CAN socket on {ifname:?}: {e}"));
    for frame in frames {
        timeout(FRAME_TIMEOUT, tx.write_frame(frame))
            .await
            .unwrap_or_else(|_| panic!("writing {} timed out", spell(&frame)))
            .unwrap_or_else(|e| panic!("writing {} on {ifname:?} failed: {e}", spell(&frame)));
    }
    expect_frames(&rx, &frames, "the other tokio socket").await;
}

/// Frames injected with can-utils' `cansend` reach our tokio socket, decoded as cansend's syntax
/// says (3 hex digits: standard id; 8: extended; `R`: remote).
#[tokio::test]
#[ignore = "needs a vcan interface: set RATEBENCH_VCAN_IF, run with --ignored"]
async fn vcan_cansend_frames_reach_tokio_socket() {
    let test = "vcan_cansend_frames_reach_tokio_socket";
    let Some(ifname) = vcan_interface(test) else {
        return;
    };
    let Some(cansend) = find_tool(test, "cansend") else {
        return;
    };
    let cases = [
        (
            "123#DEADBEEF",
            data_frame(std_id(0x123), &[0xDE, 0xAD, 0xBE, 0xEF]),
        ),
        ("124#", data_frame(std_id(0x124), &[])),
        (
            "00ABC123#0102030405060708",
            data_frame(ext_id(0x00AB_C123), &[1, 2, 3, 4, 5, 6, 7, 8]),
        ),
        ("125#R", remote_frame(std_id(0x125), 0)),
        ("1ABC0125#R3", remote_frame(ext_id(0x1ABC_0125), 3)),
    ];
    let expected: Vec<CanFrame> = cases.iter().map(|(_, frame)| *frame).collect();
    let rx = open_filtered(&ifname, &ids_of(&expected));
    for (arg, _) in &cases {
        let out = timeout(
            FRAME_TIMEOUT,
            Command::new(&cansend).arg(&ifname).arg(arg).output(),
        )
        .await
        .unwrap_or_else(|_| panic!("cansend {ifname} {arg} did not finish in {FRAME_TIMEOUT:?}"))
        .unwrap_or_else(|e| panic!("cannot run {}: {e}", cansend.display()));
        assert!(
            out.status.success(),
            "cansend {ifname} {arg} failed ({}): {}",
            out.status,
            String::from_utf8_lossy(&out.stderr)
        );
    }
    expect_frames(&rx, &expected, "cansend").await;
}

/// Frames our tokio socket sends are seen by can-utils' `candump -L`, whose log lines parse (with
/// socketcan's candump parser) back to the same frames on the same interface.
#[tokio::test]
#[ignore = "needs a vcan interface: set RATEBENCH_VCAN_IF, run with --ignored"]
async fn vcan_tokio_socket_frames_seen_by_candump() {
    let test = "vcan_tokio_socket_frames_seen_by_candump";
    let Some(ifname) = vcan_interface(test) else {
        return;
    };
    let Some(candump) = find_tool(test, "candump") else {
        return;
    };
    // candump flushes after each line; it is ready once it has printed our sync frame.
    let sync = data_frame(std_id(0x14F), &[0x5A]);
    let frames = [
        data_frame(std_id(0x141), &[0x12, 0x34]),
        data_frame(std_id(0x142), &[]),
        data_frame(
            ext_id(0x0014_1141),
            &[0xA0, 0xA1, 0xA2, 0xA3, 0xA4, 0xA5, 0xA6, 0xA7],
        ),
        remote_frame(std_id(0x143), 2),
        remote_frame(ext_id(0x1FFF_FF41), 0),
    ];
    let ours = ids_of(&frames);

    let mut child = Command::new(&candump)
        .arg("-L")
        .arg(&ifname)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .kill_on_drop(true)
        .spawn()
        .unwrap_or_else(|e| panic!("cannot start {}: {e}", candump.display()));
    let stdout = child.stdout.take().expect("stdout was piped");
    let mut stderr = child.stderr.take().expect("stderr was piped");
    let mut lines = BufReader::new(stdout).lines();
    let tx = CanSocket::open(&ifname)
        .unwrap_or_else(|e| panic!("cannot open a CAN socket on {ifname:?}: {e}"));

    // Parses one candump line; frames outside this test's identifiers come back as None.
    let parse = |line: &str| -> Option<CanAnyFrame> {
        let record = Reader::from_reader(format!("{line}\n").as_bytes())
            .next_record()
            .unwrap_or_else(|e| panic!("candump printed a line that does not parse: {line:?}: {e}"))
            .unwrap_or_else(|| panic!("candump printed an empty line: {line:?}"));
        assert_eq!(
            record.device, ifname,
            "candump line {line:?} names another interface"
        );
        let id = record.frame.id();
        (id == sync.id() || ours.contains(&id)).then_some(record.frame)
    };

    // Wait for candump to be bound: send the sync frame until it shows up (at most ~5 s).
    let mut ready = false;
    'sync: for _ in 0..50 {
        tx.write_frame(sync).await.expect("writing the sync frame");
        loop {
            match timeout(Duration::from_millis(100), lines.next_line()).await {
                Err(_) => continue 'sync,
                Ok(Ok(Some(line))) => {
                    if parse(&line).is_some_and(|f| f.id() == sync.id()) {
                        ready = true;
                        break 'sync;
                    }
                }
                Ok(Ok(None)) | Ok(Err(_)) => {
                    let mut err = String::new();
                    let _ = stderr.read_to_string(&mut err).await;
                    panic!("candump -L {ifname} ended before it printed anything: {err}");
                }
            }
        }
    }
    assert!(
        ready,
        "candump -L {ifname} printed no sync frame within ~5 s"
    );

    for frame in frames {
        tx.write_frame(frame)
            .await
            .unwrap_or_else(|e| panic!("writing {} on {ifname:?} failed: {e}", spell(&frame)));
    }
    let mut seen: Vec<CanAnyFrame> = Vec::new();
    while seen.len() < frames.len() {
        let line = timeout(FRAME_TIMEOUT, lines.next_line())
            .await
            .unwrap_or_else(|_| {
                panic!(
                    "candump printed {} of our {} frames within {FRAME_TIMEOUT:?}: {:X?}",
                    seen.len(),
                    frames.len(),
                    seen
                )
            })
            .expect("reading candump's output")
            .unwrap_or_else(|| panic!("candump ended after {} of our frames", seen.len()));
        match parse(&line) {
            // Late echoes of the sync frame are not ours to count.
            Some(frame) if frame.id() != sync.id() => seen.push(frame),
            _ => {}
        }
    }
    // Nothing more of ours may follow.
    let quiet_until = tokio::time::Instant::now() + QUIET_WINDOW;
    while let Ok(Ok(Some(line))) = tokio::time::timeout_at(quiet_until, lines.next_line()).await {
        assert!(
            parse(&line).is_none_or(|f| f.id() == sync.id()),
            "candump printed an extra frame of ours: {line:?}"
        );
    }
    child.kill().await.expect("stopping candump");

    let expected: Vec<CanAnyFrame> = frames.iter().map(|&f| CanAnyFrame::from(f)).collect();
    for (i, (got, want)) in seen.iter().zip(&expected).enumerate() {
        assert_eq!(
            got, want,
            "frame {i}: candump saw {got:X}, we sent {want:X}"
        );
    }
}
