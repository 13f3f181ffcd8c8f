//! A third-party CANopen node booted by the service itself: a python `canopen` `LocalNode`
//! built from an EDS file (`protocol/canopen/tests/data/test_drive.eds`, node 9), beside the
//! virtual bench's own nodes, configured by `ratebench run --config` from a
//! `[[service.can.node]]` table.
//!
//! The bus: the virtual bench in its own process (`ratebench virtual-bench --slcan-tap`), whose
//! CAN bus has two slcan adapters on ptys: the service opens the first (`slcan`), python-can's
//! `slcan` interface the second (`slcan-tap`), as two USB adapters on one bus. No vcan needed.
//!
//! The service must boot node 9 (identity read and compared, PDOs, heartbeats, 0x1016, 0x6007,
//! 0x6060 written and read back, NMT start, its heartbeat operational); `/status.boot` says so,
//! and the python side (`protocol/canopen/tests/data/python_nodes.py`) then finds in the node's
//! own object dictionary exactly what the config asked for, and the master's heartbeat at its
//! period. With a different vendor-ID expected, node 9 stays out, untouched and
//! pre-operational, the error names the node, the object, the expected and the actual value,
//! and the drive is never enabled.
//!
//! Needs python3 with `canopen`, `python-can` and `pyserial`: without them the tests print
//! `SKIPPED:` and pass, unless `RATEBENCH_REQUIRE_TOOLS=1`.

use std::io::{BufRead, BufReader, Write};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use ratebench_system_tests::{
    Kill, LogLines, exclusive, free_port, http, python_with, ratebench_binary, spawn_logged,
    wait_for, write_bench_files,
};

const EDS: &str = include_str!("../../protocol/canopen/tests/data/test_drive.eds");
const SCRIPT: &str = include_str!("../../protocol/canopen/tests/data/python_nodes.py");
/// The python node's ID (the virtual bench's nodes are 1, 5 and 6).
const NODE: u32 = 9;
/// The master's node-ID and period, as the virtual bench's service config sets them.
const MASTER: u32 = 127;

/// Node 9's `[[service.can.node]]` table, expecting `vendor_id`.
fn node_table(vendor_id: u32) -> toml::Table {
    format!(
        r#"
        node_id = {NODE}
        heartbeat_producer_ms = 50
        heartbeat_consumer_ms = 300
        abort_connection = "quick_stop"
        mode = 10

        [identity]
        device_type = 0x00020192
        vendor_id = {vendor_id}
        product_code = 0x1234

        [[rpdo]]
        number = 1
        transmission_type = 1
        event_timer_ms = 300
        mapping = [0x60400010, 0x60710010]

        [[tpdo]]
        number = 1
        transmission_type = 1
        mapping = [0x60410010, 0x606C0020, 0x60770010]
        "#
    )
    .parse()
    .unwrap()
}

/// What python must find in node 9 once the service has configured it.
fn configured() -> String {
    format!(
        r#"{{"0x1600:0": 2, "0x1600:1": {}, "0x1600:2": {},
            "0x1a00:0": 3, "0x1a00:1": {}, "0x1a00:2": {}, "0x1a00:3": {},
            "0x1400:1": {}, "0x1400:2": 1, "0x1400:5": 300,
            "0x1800:1": {}, "0x1800:2": 1,
            "0x1016:1": {}, "0x1017:0": 50, "0x6007:0": 3, "0x6060:0": 10}}"#,
        0x6040_0010u32,
        0x6071_0010u32,
        0x6041_0010u32,
        0x606C_0020u32,
        0x6077_0010u32,
        0x200 + NODE,
        0x180 + NODE,
        (MASTER << 16) | 300,
    )
}

/// What python must find in node 9 when the service kept it out: the EDS defaults.
fn untouched() -> String {
    format!(
        r#"{{"0x1017:0": 0, "0x1600:0": 0, "0x1016:1": 0, "0x1400:1": {}, "0x6007:0": 0}}"#,
        0x8000_0200u32 + NODE
    )
}

/// The python process with node 9 on the tap.
struct PythonNode {
    child: Kill,
    lines: mpsc::Receiver<String>,
}

impl PythonNode {
    fn start(py: &Path, dir: &Path, tap: &str, spec: &str) -> PythonNode {
        let script = dir.join("python_nodes.py");
        let eds = dir.join("test_drive.eds");
        std::fs::write(&script, SCRIPT).unwrap();
        std::fs::write(&eds, EDS).unwrap();
        let mut child: Child = Command::new(py)
            .arg(&script)
            .arg(tap)
            .arg(&eds)
            .arg(spec)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .unwrap();
        let out = child.stdout.take().unwrap();
        let (tx, lines) = mpsc::channel();
        std::thread::spawn(move || {
            for l in BufReader::new(out).lines() {
                let Ok(l) = l else { return };
                if tx.send(l).is_err() {
                    return;
                }
            }
        });
        PythonNode {
            child: Kill(child),
            lines,
        }
    }

    /// Tells python to check, and returns whether every check held, with its output.
    fn check(mut self) -> (bool, Vec<String>) {
        if let Some(mut s) = self.child.0.stdin.take() {
            let _ = s.write_all(b"done\n");
        }
        let mut out = Vec::new();
        let end = Instant::now() + Duration::from_secs(30);
        while let Ok(l) = self
            .lines
            .recv_timeout(end.saturating_duration_since(Instant::now()))
        {
            println!("python: {l}");
            out.push(l);
        }
        let ok = self.child.0.wait().is_ok_and(|s| s.success());
        (ok && out.iter().any(|l| l == "RESULT ok"), out)
    }
}

/// The bench (with its slcan tap), the service (with node 9 added), and `/status` up.
struct Run {
    _bench: Kill,
    _service: Kill,
    /// The service's log, read so its stderr never fills (shown only by a failing wait).
    service_log: LogLines,
    addr: std::net::SocketAddr,
    tap: String,
    dir: tempfile::TempDir,
}

impl Run {
    fn start(vendor_id: u32) -> Run {
        let bin = ratebench_binary().unwrap();
        let dir = tempfile::tempdir().unwrap();
        let profile = write_bench_files(dir.path(), 9).unwrap();
        let svc = dir.path().join("service.toml");
        let (bench, log) = spawn_logged(
            Command::new(&bin)
                .arg("virtual-bench")
                .arg("--config")
                .arg(&profile)
                .arg("--service-config")
                .arg(&svc)
                .arg("--slcan-tap"),
            dir.path(),
        );
        wait_for(&log, &["wrote"], Duration::from_secs(30));
        let (_, open) = wait_for(&log, &["slcan tap open"], Duration::from_secs(10));
        let tap = open
            .split("path=")
            .nth(1)
            .map(|p| p.trim().to_string())
            .unwrap_or_else(|| panic!("no path in {open}"));
        let mut cfg: toml::Table = std::fs::read_to_string(&svc).unwrap().parse().unwrap();
        let can = cfg["service"]["can"].as_table().unwrap();
        assert_eq!(
            can["master"]["node_id"].as_integer(),
            Some(i64::from(MASTER)),
            "{can:?}"
        );
        let nodes = cfg
            .get_mut("service")
            .and_then(|s| s.get_mut("can"))
            .and_then(|c| c.get_mut("node"))
            .and_then(|n| n.as_array_mut())
            .expect("service.can.node in the written config");
        nodes.push(node_table(vendor_id).into());
        std::fs::write(&svc, toml::to_string(&cfg).unwrap()).unwrap();
        let port = free_port().unwrap();
        let addr = std::net::SocketAddr::from(([127, 0, 0, 1], port));
        let (service, service_log) = spawn_logged(
            Command::new(&bin)
                .arg("run")
                .arg("--config")
                .arg(&svc)
                .arg("--listen")
                .arg(addr.to_string()),
            dir.path(),
        );
        Run {
            _bench: bench,
            _service: service,
            service_log,
            addr,
            tap,
            dir,
        }
    }

    /// `/status`, or `None` while the service does not answer.
    async fn status(&self) -> Option<serde_json::Value> {
        http(self.addr, "GET", "/status", None, None)
            .await
            .ok()?
            .json()
            .ok()
    }

    /// Polls `/status` until `pred` holds (or panics after `timeout` with the last one).
    async fn wait(
        &self,
        timeout: Duration,
        what: &str,
        pred: impl Fn(&serde_json::Value) -> bool,
    ) -> serde_json::Value {
        let end = Instant::now() + timeout;
        let mut last = None;
        while Instant::now() < end {
            if let Some(s) = self.status().await {
                if pred(&s) {
                    return s;
                }
                last = Some(s);
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        let log: Vec<String> = self.service_log.try_iter().map(|(_, l)| l).collect();
        let tail = &log[log.len().saturating_sub(30)..];
        panic!(
            "{what}: not within {timeout:?}; last /status: {last:?}; the service's last log lines:\n{}",
            tail.join("\n")
        );
    }
}

/// Node 9's entry of `/status.boot.nodes`.
fn node9(s: &serde_json::Value) -> serde_json::Value {
    s["boot"]["nodes"]
        .as_array()
        .and_then(|n| n.iter().find(|n| n["node"] == NODE))
        .cloned()
        .unwrap_or_default()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_service_boots_a_python_canopen_node() {
    const TEST: &str = "the_service_boots_a_python_canopen_node";
    let Some(py) = python_with(
        TEST,
        "canopen, can, serial",
        "pip install canopen python-can pyserial",
    ) else {
        return;
    };
    let _g = exclusive().await;
    let run = Run::start(0x0A1B);
    // The service waits for node 9 before python sends its boot-up message.
    run.wait(Duration::from_secs(30), "node 9 waiting", |s| {
        node9(s)["state"] == "waiting"
    })
    .await;
    let spec = format!(
        r#"{{"nodes": {{"{NODE}": {{"expect": {}, "state": "OPERATIONAL"}}}},
            "master_heartbeat": {{"cob_id": {}, "period_ms": 100}}}}"#,
        configured(),
        0x700 + MASTER,
    );
    let node = PythonNode::start(&py, run.dir.path(), &run.tap, &spec);
    let s = run
        .wait(Duration::from_secs(30), "node 9 booted", |s| {
            let n = node9(s);
            n["state"] != "waiting" && n["state"] != "configuring" && n["state"] != "starting"
        })
        .await;
    let n = node9(&s);
    println!("/status.boot node 9: {n}");
    assert_eq!(n["state"], "configured", "{s}");
    assert_eq!(n["nmt"], "operational", "{s}");
    assert!(n["error"].is_null(), "{s}");
    println!(
        "boot-up of the python node 9 by the service over two slcan ptys: {} SDO round trips in {:.1} ms",
        n["sdo_requests"],
        n["elapsed_ms"].as_f64().unwrap_or(f64::NAN)
    );
    // Every node ready: the drive may be, and is, enabled.
    run.wait(Duration::from_secs(15), "drive enabled", |s| {
        s["boot"]["ready"] == true && s["armed"] == true && s["drive_state"] == "operation_enabled"
    })
    .await;
    // A second of the master's heartbeat for python to time, then its checks.
    tokio::time::sleep(Duration::from_secs(1)).await;
    let (ok, out) = node.check();
    assert!(ok, "python's checks failed: {out:#?}");
    assert!(
        out.iter()
            .any(|l| l.starts_with(&format!("ok    node {NODE} 0x1600 sub 1"))),
        "the mapping was checked: {out:#?}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_python_node_with_another_vendor_id_stays_out_and_the_drive_disabled() {
    const TEST: &str = "a_python_node_with_another_vendor_id_stays_out_and_the_drive_disabled";
    let Some(py) = python_with(
        TEST,
        "canopen, can, serial",
        "pip install canopen python-can pyserial",
    ) else {
        return;
    };
    let _g = exclusive().await;
    let run = Run::start(0x0B2C);
    run.wait(Duration::from_secs(30), "node 9 waiting", |s| {
        node9(s)["state"] == "waiting"
    })
    .await;
    let spec = format!(
        r#"{{"nodes": {{"{NODE}": {{"expect": {}, "state": "PRE-OPERATIONAL"}}}}}}"#,
        untouched()
    );
    let node = PythonNode::start(&py, run.dir.path(), &run.tap, &spec);
    let s = run
        .wait(Duration::from_secs(30), "node 9 failed", |s| {
            node9(s)["state"] == "failed"
        })
        .await;
    let e = node9(&s)["error"].as_str().unwrap_or_default().to_string();
    println!("node 9 kept out: {e}");
    assert_eq!(
        e, "node 9: identity mismatch: 0x1018 sub 1 (vendor-ID) is 0x00000a1b, expected 0x00000b2c",
        "{s}"
    );
    assert_eq!(s["boot"]["ready"], false, "{s}");
    // The other nodes are booted, yet the drive stays disabled for as long as node 9 is out.
    let end = Instant::now() + Duration::from_secs(2);
    while Instant::now() < end {
        let s = run.status().await.expect("/status");
        assert_eq!(
            s["armed"], false,
            "the drive was armed with node 9 out: {s}"
        );
        assert_ne!(s["drive_state"], "operation_enabled", "{s}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let (ok, out) = node.check();
    assert!(ok, "python's checks failed: {out:#?}");
}
