//! The master's boot-up against an independent implementation: python `canopen` LocalNodes
//! built from `tests/data/test_drive.eds`, on python-can's `slcan` interface over a pty. The
//! Rust side of the pty is an slcan adapter (`ratebench-slcan`) that joins the test's master
//! (BootSet, SdoClient, MasterHeartbeat, driven from this thread) to the python nodes, so the
//! bus is the same byte stream a USB-slcan adapter carries.
//!
//! The python side (`tests/data/python_nodes.py`) then checks in its own object dictionaries
//! that 0x1600/0x1A00, 0x1016, 0x1017 and the rest hold the configured values, that a node
//! with the wrong identity and a node that aborted were left alone and never started, and
//! that the master's heartbeat came at its period.
//!
//! Needs python3 with `canopen` and `python-can` (`pip install canopen python-can pyserial`):
//! without them the tests print `SKIPPED:` and pass, unless `RATEBENCH_REQUIRE_TOOLS=1`.

use ratebench_canopen::NodeId;
use ratebench_canopen::boot::{BootError, BootOptions, BootSet, NodeSetup, NodeState};
use ratebench_canopen::client::{SdoClient, SdoError, Transferred};
use ratebench_canopen::master::{MasterHeartbeat, MasterHeartbeatSetup};
use ratebench_canopen::sdo::AbortCode;
use socketcan::CanFrame;
use std::io::{BufRead, BufReader, Write};
use std::path::Path;
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::mpsc::{Receiver, channel};
use std::time::{Duration, Instant};

mod pty_bus;
use pty_bus::{PtyBus, data, python};

fn node(n: u8) -> NodeId {
    NodeId::new(n).unwrap()
}

/// A python process with its nodes on the pty, and the master's heartbeat.
struct Session {
    bus: PtyBus,
    child: Child,
    stdin: Option<ChildStdin>,
    lines: Receiver<String>,
    output: Vec<String>,
    start: Instant,
    heartbeat: MasterHeartbeat,
}

const MASTER: u8 = 0x7F;

fn master() -> MasterHeartbeatSetup {
    MasterHeartbeatSetup {
        node_id: node(MASTER),
        period_ms: 100,
    }
}

impl Session {
    fn start(py: &Path, spec: &str) -> Self {
        let bus = PtyBus::open();
        let mut child = Command::new(py)
            .arg(data("python_nodes.py"))
            .arg(&bus.slave)
            .arg(data("test_drive.eds"))
            .arg(spec)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .unwrap();
        let stdin = child.stdin.take();
        let stdout = child.stdout.take().unwrap();
        let (tx, lines) = channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines() {
                let Ok(line) = line else { break };
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        Self {
            bus,
            child,
            stdin,
            lines,
            output: Vec::new(),
            start: Instant::now(),
            heartbeat: MasterHeartbeat::new(&master()).unwrap(),
        }
    }

    fn now(&self) -> Duration {
        self.start.elapsed()
    }

    /// One turn of the bus: frames from python to `handle`, the time to `handle(None)`, the
    /// master's heartbeat, and what `handle` returns to python. `true` once `handle(None)`
    /// says it is done.
    fn pump(
        &mut self,
        mut handle: impl FnMut(Option<&CanFrame>, Duration) -> (Vec<CanFrame>, bool),
    ) -> bool {
        let now = self.now();
        let mut out = Vec::new();
        for f in self.bus.recv() {
            out.extend(handle(Some(&f), now).0);
        }
        let (more, done) = handle(None, now);
        out.extend(more);
        if let Some(f) = self.heartbeat.poll::<CanFrame>(now) {
            out.push(f.unwrap());
        }
        for f in out {
            self.bus.send(f);
        }
        while let Ok(l) = self.lines.try_recv() {
            self.output.push(l);
        }
        if !done {
            std::thread::sleep(Duration::from_micros(200));
        }
        done
    }

    /// Runs the pump until it is done or the time limit.
    fn run_until(
        &mut self,
        limit: Duration,
        mut handle: impl FnMut(Option<&CanFrame>, Duration) -> (Vec<CanFrame>, bool),
    ) {
        let end = self.now() + limit;
        loop {
            assert!(
                self.now() < end,
                "no end within {limit:?}; python said {:?}",
                self.output
            );
            if let Ok(Some(st)) = self.child.try_wait() {
                panic!("python exited early ({st}): {:?}", self.output);
            }
            if self.pump(&mut handle) {
                return;
            }
        }
    }

    /// Runs a boot-up set to its end.
    fn boot(&mut self, set: &mut BootSet) {
        self.run_until(Duration::from_secs(60), |f, now| match f {
            Some(f) => (set.on_frame(f, now), false),
            None => (set.poll(now), set.finished()),
        });
    }

    /// One SDO transfer with `client`, started by `first`.
    fn transfer(
        &mut self,
        client: &mut SdoClient,
        first: CanFrame,
    ) -> Result<Transferred, SdoError> {
        self.bus.send(first);
        let mut result = None;
        self.run_until(Duration::from_secs(5), |f, now| {
            let step = match f {
                Some(f) => client.on_frame(f, now),
                None => client.poll(now),
            };
            if let Some(step) = step {
                if let Some(d) = step.done {
                    result = Some(d);
                }
                return (step.send.into_iter().collect(), false);
            }
            (vec![], f.is_none() && result.is_some())
        });
        result.unwrap()
    }

    /// Keeps the heartbeat going until `at` since the start, then tells python to check,
    /// and returns its report.
    fn finish(mut self, at: Duration) -> (bool, Vec<String>) {
        while self.now() < at {
            self.pump(|_, _| (vec![], false));
        }
        if let Some(mut s) = self.stdin.take() {
            let _ = s.write_all(b"done\n");
        }
        let end = Instant::now() + Duration::from_secs(20);
        let status = loop {
            if let Ok(Some(st)) = self.child.try_wait() {
                break st;
            }
            assert!(
                Instant::now() < end,
                "python did not finish: {:?}",
                self.output
            );
            self.pump(|_, _| (vec![], false));
        };
        // the reader thread ends with the pipe
        let deadline = Instant::now() + Duration::from_secs(2);
        while Instant::now() < deadline {
            match self.lines.recv_timeout(Duration::from_millis(100)) {
                Ok(l) => self.output.push(l),
                Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => break,
                Err(_) => {}
            }
        }
        for l in &self.output {
            println!("python: {l}");
        }
        (
            status.success() && self.output.iter().any(|l| l == "RESULT ok"),
            self.output,
        )
    }
}

/// The drive's setup: what the master writes, as a service config would embed it.
fn drive_setup(n: u8) -> NodeSetup {
    toml::from_str(&format!(
        r#"
        node_id = {n}
        heartbeat_producer_ms = 50
        heartbeat_consumer_ms = 250
        abort_connection = "quick_stop"
        sync_cob_id = 0x80
        sync_period_us = 10000
        mode = 10

        [identity]
        device_type = 0x00020192
        vendor_id = 0x0A1B
        product_code = 0x1234
        revision = 0x00010000
        serial_number = 42

        [[rpdo]]
        number = 1
        transmission_type = 1
        event_timer_ms = 300
        mapping = [0x60400010, 0x60710010]

        [[tpdo]]
        number = 1
        transmission_type = 1
        mapping = [0x60410010, 0x606C0020, 0x60770010]

        [[tpdo]]
        number = 2
        enabled = false
        transmission_type = 255
        event_timer_ms = 100
        mapping = [0x60610008]
        "#
    ))
    .unwrap()
}

/// What python must find in a configured node.
fn configured_expect(n: u8) -> String {
    let n = u32::from(n);
    format!(
        r#"{{"0x1600:0": 2, "0x1600:1": {}, "0x1600:2": {},
            "0x1a00:0": 3, "0x1a00:1": {}, "0x1a00:2": {}, "0x1a00:3": {},
            "0x1a01:0": 1, "0x1a01:1": {},
            "0x1400:1": {}, "0x1400:2": 1, "0x1400:5": 300,
            "0x1800:1": {}, "0x1800:2": 1, "0x1801:1": {}, "0x1801:2": 255, "0x1801:5": 100,
            "0x1016:1": {}, "0x1017:0": 50, "0x6007:0": 3, "0x6060:0": 10, "0x1005:0": 128}}"#,
        0x6040_0010u32,
        0x6071_0010u32,
        0x6041_0010u32,
        0x606C_0020u32,
        0x6077_0010u32,
        0x6061_0008u32,
        0x200 + n,
        0x180 + n,
        0x8000_0280 + n,
        (u32::from(MASTER) << 16) | 250,
    )
}

fn opts() -> BootOptions {
    BootOptions {
        boot_timeout: Duration::from_secs(30),
        sdo_timeout: Duration::from_millis(1000),
        sdo_retries: 0,
    }
}

#[test]
fn boot_up_of_python_canopen_nodes() {
    const TEST: &str = "boot_up_of_python_canopen_nodes";
    let Some(py) = python(TEST) else { return };
    // node 5: configured; node 6: the wrong product code; node 7: a TPDO3 it does not have
    let good = drive_setup(5);
    let mut wrong_identity = drive_setup(6);
    wrong_identity.identity.product_code = Some(0x4321);
    let mut aborts: NodeSetup = drive_setup(7);
    aborts
        .tpdo
        .push(toml::from_str("number = 3\ntransmission_type = 1\nmapping = [0x60640020]").unwrap());
    let untouched = r#"{"0x1017:0": 0, "0x1600:0": 0, "0x1016:1": 0, "0x1400:1": 2147484166}"#;
    let spec = format!(
        r#"{{"nodes": {{"5": {{"expect": {}, "state": "OPERATIONAL"}},
                      "6": {{"expect": {untouched}, "state": "PRE-OPERATIONAL"}},
                      "7": {{"state": "PRE-OPERATIONAL"}}}},
            "master_heartbeat": {{"cob_id": {}, "period_ms": 100}}}}"#,
        configured_expect(5),
        0x700 + u32::from(MASTER),
    )
    .replace("2147484166", &(0x8000_0206u32).to_string());
    let mut s = Session::start(&py, &spec);
    let mut set =
        BootSet::new(&[good, wrong_identity, aborts], &master(), opts(), s.now()).unwrap();
    s.boot(&mut set);
    // the drive-enable gate stays shut: two nodes are out
    assert!(!set.all_ready());
    let b5 = set.node(node(5)).unwrap();
    assert_eq!(*b5.state(), NodeState::Configured, "{:?}", b5.state());
    assert_eq!(b5.skipped(), &[(0x1006, 0)], "0x1006 is not in the EDS");
    match set.node(node(6)).unwrap().state() {
        NodeState::Failed(e @ BootError::Identity { .. }) => assert_eq!(
            e.to_string(),
            "node 6: identity mismatch: 0x1018 sub 2 (product code) is 0x00001234, expected 0x00004321"
        ),
        other => panic!("node 6: {other:?}"),
    }
    match set.node(node(7)).unwrap().state() {
        NodeState::Failed(e @ BootError::Sdo { error, .. }) => {
            assert_eq!(error.abort_code(), Some(AbortCode::ObjectDoesNotExist));
            assert_eq!(
                e.to_string(),
                "node 7: 0x1802 sub 1: SDO abort 0x06020000 (object does not exist in the object dictionary) [TPDO3 COB-ID, read to disable the PDO]"
            );
        }
        other => panic!("node 7: {other:?}"),
    }
    let st = b5.stats();
    println!(
        "boot-up of node 5 (with nodes 6 and 7 booting on the same pty): {} SDO round trips in {:.1} ms",
        st.sdo_requests,
        st.elapsed.unwrap().as_secs_f64() * 1e3
    );

    // the SDO client's segmented transfers against python's server
    let mut c = SdoClient::new(node(5), Duration::from_secs(1));
    let f = c.start_upload(0x1008, 0, s.now()).unwrap();
    assert_eq!(
        s.transfer(&mut c, f).unwrap(),
        Transferred::Uploaded(b"ratebench python test drive".to_vec())
    );
    let text = b"written by the ratebench SDO client, segmented";
    let f = c.start_download(0x2000, 0, text, s.now()).unwrap();
    assert_eq!(s.transfer(&mut c, f).unwrap(), Transferred::Downloaded);
    let f = c.start_upload(0x2000, 0, s.now()).unwrap();
    assert_eq!(
        s.transfer(&mut c, f).unwrap(),
        Transferred::Uploaded(text.to_vec())
    );
    let f = c.start_download(0x1018, 2, &[1, 2, 3, 4], s.now()).unwrap();
    assert_eq!(
        s.transfer(&mut c, f).unwrap_err().to_string(),
        "node 5: 0x1018 sub 2: SDO abort 0x06010002 (attempt to write a read only object)"
    );

    let at = s.now() + Duration::from_millis(700);
    let (ok, out) = s.finish(at);
    assert!(ok, "python's checks failed: {out:#?}");
    assert!(
        out.iter()
            .any(|l| l.starts_with("ok    node 5 0x1600 sub 1")),
        "the mapping was checked: {out:#?}"
    );
}

#[test]
fn boot_up_time_on_the_slcan_pty() {
    const TEST: &str = "boot_up_time_on_the_slcan_pty";
    let Some(py) = python(TEST) else { return };
    let spec = format!(
        r#"{{"nodes": {{"5": {{"expect": {}, "state": "OPERATIONAL"}}}}}}"#,
        configured_expect(5)
    );
    let mut s = Session::start(&py, &spec);
    let mut figures = Vec::new();
    // the first boot-up follows the boot-up message; the next ones find the node running
    // (its heartbeat, 50 ms after the first configuration) and send it to pre-operational
    for run in 0..5 {
        let mut set = BootSet::new(&[drive_setup(5)], &master(), opts(), s.now()).unwrap();
        s.boot(&mut set);
        let b = set.node(node(5)).unwrap();
        assert_eq!(
            *b.state(),
            NodeState::Configured,
            "run {run}: {:?}",
            b.state()
        );
        assert!(set.all_ready());
        let st = b.stats();
        let ms = st.elapsed.unwrap().as_secs_f64() * 1e3;
        println!(
            "boot-up {run} of node 5 on the slcan pty: {} SDO round trips, {ms:.1} ms, {:.2} ms per round trip",
            st.sdo_requests,
            ms / st.sdo_requests as f64
        );
        figures.push((st.sdo_requests, ms));
    }
    // the first boot-up finds every PDO disabled (the EDS defaults); the next ones find
    // RPDO1 and TPDO1 valid and disable each before changing it: 2 writes more
    assert!(
        figures[1..].iter().all(|f| f.0 == figures[1].0),
        "{figures:?}"
    );
    assert_eq!(figures[1].0, figures[0].0 + 2, "{figures:?}");
    let at = s.now() + Duration::from_millis(100);
    let (ok, out) = s.finish(at);
    assert!(ok, "python's checks failed: {out:#?}");
}
