//! `SEQuence:RUN` with a `canopen-tpdo` DUT over SCPI (`docs/scpi.md`, `docs/sequence.md`).
//!
//! - `pyvisa_runs_a_sequence_on_a_can_dut`: `ratebench run --virtual --virtual-dut` as a
//!   process (the virtual DUT's parameters in the default ASCII format, so its pty DUT runs
//!   too), driven by pyvisa with the pyvisa-py backend: a sequence whose DUT node-ID is the
//!   bench's encoder's is refused with -224 naming `dut.link.node` (nothing moved, nothing
//!   written); then a short sequence with `dut.link.kind = "canopen-tpdo"` runs to DONE, read
//!   from the service's CAN tap with the virtual CAN DUT node on the bench's bus, and its
//!   fitted SF holds the DUT's true one within 3 u, with one TPDO per SYNC; a second CAN
//!   sequence after it (a fresh subscription to the tap) runs to DONE too, within 3 u.
//!   Skipped (`SKIPPED:`) without python3 + pyvisa + pyvisa-py, a failure then with
//!   `RATEBENCH_REQUIRE_TOOLS=1`.

use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use ratebench_system_tests::{
    TEST_TIMEOUTS, exclusive, find_tool, free_port, ratebench_binary, service_section,
    skip_or_fail, write_bench_files,
};
use tokio::net::TcpStream;

/// The virtual DUT's true parameters (ASCII on its pty; the CAN node takes the same ones).
const DUT: &str = "scale_factor = 1.0005\nasymmetry = 0.0\nbias = 0.02\nwhite_noise = 0.02\n\
    bias_instability = 0.001\nbias_correlation_s = 0.5\nseed = 7\n";

/// Three steps of 3 s dwell, both signs (about 17 s on the table); the DUT's output an i32,
/// big-endian at byte 2 of an 8-byte TPDO 2 of node 0x30 (COB-ID 0x2B0), 1e-6 deg/s per LSB.
fn seq_toml(node: &str) -> String {
    format!(
        "unit = \"deg/s\"\naccel = 60.0\nsettle_s = 1.0\n[dut]\nname = \"can-dut\"\n\
         scale_factor = 1.0\nfull_scale = 100.0\noutput_unit = \"deg/s\"\n\
         link = {{ kind = \"canopen-tpdo\", node = {node}, tpdo = 2, length = 8, rate = \
         {{ byte_offset = 2, type = \"i32\", byte_order = \"big\", scale = 1e-6 }} }}\n\n\
         [[step]]\nrate = 30.0\ndwell_s = 3.0\n[[step]]\nrate = -30.0\ndwell_s = 3.0\n\
         [[step]]\nrate = 60.0\ndwell_s = 3.0\n"
    )
}

/// argv = port, the folder of the sequence files and outputs. A run that a quick stop of
/// the machine's load ends is run again, at most 3 times, for each of the two runs.
const SCRIPT: &str = r#"
import sys, time, os
import pyvisa
port = int(sys.argv[1])
d = sys.argv[2]
rm = pyvisa.ResourceManager("@py")
t = rm.open_resource(f"TCPIP::127.0.0.1::{port}::SOCKET",
                     read_termination="\n", write_termination="\n", timeout=10000)
def out(k, v):
    print(f"{k}={v}", flush=True)
def wait_idle():
    end = time.time() + 60
    state = ""
    while time.time() < end:
        state = t.query("STAT?")
        if state == "IDLE":
            break
        if state == "QSTOP":
            t.write("STOP:RESET")
            t.query("SYST:ERR?")
        time.sleep(0.2)
    return state
path = lambda name: os.path.join(d, name)
out("ready", wait_idle())
t.write("*CLS")
t.write(f'SEQ:RUN "{path("clash.toml")}","{path("out-clash")}"')
out("err_clash", t.query("SYST:ERR?"))
out("state_after_clash", t.query("STAT?"))
out("seq_after_clash", t.query("SEQ:STAT?").split(",")[0])
for run in ("a", "b"):
    for attempt in range(3):
        out(f"ready_{run}", wait_idle())
        t.write(f'SEQ:RUN "{path("seq.toml")}","{path(f"out-{run}-{attempt}")}"')
        out(f"err_run_{run}", t.query("SYST:ERR?"))
        end = time.time() + 120
        while time.time() < end:
            reply = t.query("SEQ:STAT?")
            if not reply.startswith("RUNNING"):
                break
            time.sleep(0.3)
        out(f"attempt_{run}", f"{attempt}: {reply} {t.query('SEQ:STAT:REAS?')}")
        if reply.startswith("DONE"):
            break
    out(f"final_{run}", reply)
    out(f"output_{run}", t.query("SEQ:OUTP?"))
t.close()
"#;

fn python_with_pyvisa(test: &str) -> Option<PathBuf> {
    let python = find_tool(test, "python3", "apt-get install python3")?;
    let ok = std::process::Command::new(&python)
        .args(["-c", "import pyvisa, pyvisa_py"])
        .output()
        .is_ok_and(|o| o.status.success());
    if !ok {
        skip_or_fail(
            test,
            "pyvisa or pyvisa-py not installed (pip install pyvisa pyvisa-py)",
        );
        return None;
    }
    Some(python)
}

/// The last `key=` line's value (a retried run reports each attempt; the last one counts).
fn value<'a>(out: &'a str, key: &str) -> &'a str {
    out.lines()
        .rev()
        .find_map(|l| l.strip_prefix(&format!("{key}=")))
        .unwrap_or_else(|| panic!("no {key}= in the pyvisa output:\n{out}"))
}

/// `ratebench run --virtual --virtual-dut dir/dut.toml` with SCPI on a free port, its log in
/// `dir`; killed when dropped.
struct Service {
    child: tokio::process::Child,
    scpi_port: u16,
    log_path: PathBuf,
}

impl Service {
    async fn start(dir: &Path) -> Service {
        let exe = ratebench_binary().expect("the ratebench executable");
        let profile = write_bench_files(dir, 65).expect("bench files");
        let bench = std::fs::read_to_string(dir.join("bench.toml")).expect("bench.toml");
        // As in system_scpi.rs: the master's heartbeat every 500 ms (a loaded machine).
        let service = service_section(&format!(
            "{TEST_TIMEOUTS}\n[can]\nmaster = {{ node_id = 127, period_ms = 500 }}\n"
        ))
        .expect("service section");
        let config = dir.join("service.toml");
        std::fs::write(&config, format!("{bench}\n{service}")).expect("service config");
        std::fs::write(dir.join("dut.toml"), DUT).expect("dut.toml");
        let (scpi_port, http_port) = (free_port().expect("port"), free_port().expect("port"));
        let log_path = dir.join("ratebench.log");
        let log_file = std::fs::File::create(&log_path).expect("log file");
        let child = tokio::process::Command::new(&exe)
            .args(["run", "--virtual", "--virtual-config"])
            .arg(&profile)
            .arg("--virtual-dut")
            .arg(dir.join("dut.toml"))
            .arg("--config")
            .arg(&config)
            .arg("--listen")
            .arg(format!("127.0.0.1:{http_port}"))
            .arg("--scpi-listen")
            .arg(format!("127.0.0.1:{scpi_port}"))
            .stdout(std::process::Stdio::null())
            .stderr(log_file)
            .kill_on_drop(true)
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {}: {e}", exe.display()));
        let s = Service {
            child,
            scpi_port,
            log_path,
        };
        let t0 = Instant::now();
        while TcpStream::connect(("127.0.0.1", scpi_port)).await.is_err() {
            assert!(
                t0.elapsed() < Duration::from_secs(60),
                "no SCPI listener within 60 s; the log:\n{}",
                s.log()
            );
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
        s
    }

    fn log(&self) -> String {
        std::fs::read_to_string(&self.log_path).unwrap_or_default()
    }

    /// Runs the client script; its stdout, checked to have exited 0.
    async fn client(&self, python: &Path, dir: &Path) -> String {
        let path = dir.join("client.py");
        std::fs::File::create(&path)
            .and_then(|mut f| f.write_all(SCRIPT.as_bytes()))
            .expect("the client script");
        let client = tokio::process::Command::new(python)
            .arg(&path)
            .arg(self.scpi_port.to_string())
            .arg(dir)
            .output();
        let within = Duration::from_secs(600);
        let client = tokio::time::timeout(within, client)
            .await
            .unwrap_or_else(|_| panic!("the pyvisa client within {within:?}"))
            .expect("run the pyvisa client");
        let out = String::from_utf8_lossy(&client.stdout).to_string();
        assert!(
            client.status.success(),
            "the pyvisa client failed:\n{out}\n{}\nthe service's log:\n{}",
            String::from_utf8_lossy(&client.stderr),
            self.log()
        );
        println!("{out}");
        for l in self.log().lines().filter(|l| {
            l.contains("quick stop") || l.contains("refused") || l.contains("SCPI: sequence")
        }) {
            println!("service: {l}");
        }
        out
    }

    /// SIGTERM, and a clean exit within 30 s.
    async fn stop(mut self) {
        let pid = self.child.id().expect("the child's pid");
        let kill = std::process::Command::new("kill")
            .arg("-TERM")
            .arg(pid.to_string())
            .status()
            .expect("run kill");
        assert!(kill.success());
        let status = tokio::time::timeout(Duration::from_secs(30), self.child.wait())
            .await
            .expect("ratebench exits within 30 s of SIGTERM")
            .expect("wait for ratebench");
        assert!(status.success(), "exit {status}; the log:\n{}", self.log());
    }
}

fn json(p: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

/// One run's checks: DONE 3 of 3, the true SF within 3 u, the DUT read from its TPDOs.
fn check_run(out: &str, run: &str, d: &Path) {
    assert!(
        value(out, &format!("err_run_{run}")).starts_with("0,"),
        "{out}"
    );
    let f: Vec<&str> = value(out, &format!("final_{run}")).split(',').collect();
    assert_eq!(f[..3], ["DONE", "3", "3"], "run {run}: {f:?}");
    let output = PathBuf::from(value(out, &format!("output_{run}")).trim_matches('"'));
    assert!(output.starts_with(d), "{}", output.display());
    let results = json(&output.join("results.json"));
    let sf = results["scale_factor"].as_f64().expect("scale_factor");
    let sf_u = results["scale_factor_u"].as_f64().expect("scale_factor_u");
    println!("CAN DUT over SCPI, run {run}: SF {sf} ± {sf_u}, true 1.0005");
    // As in system_scpi.rs: the truth within 3 u; u under 5 % only says the fit means
    // something.
    assert!(sf_u > 0.0 && sf_u < 5e-2, "u(SF) = {sf_u}");
    assert!(
        (sf - 1.0005).abs() <= 3.0 * sf_u,
        "SF {sf} ± {sf_u}: the true 1.0005 is outside 3 u"
    );
    let r = json(&output.join("run.json"));
    assert_eq!(r["complete"], true);
    assert_eq!(r["virtual_dut"]["scale_factor"], 1.0005);
    // One TPDO per SYNC (250 Hz) over about 20 s: thousands, none refused.
    let lines = r["dut_lines"].as_u64().expect("dut_lines");
    let rejected = r["dut_lines_rejected"]
        .as_u64()
        .expect("dut_lines_rejected");
    println!("run {run}: {lines} TPDOs decoded, {rejected} rejected");
    assert!(lines > 2000, "{lines} TPDOs");
    assert_eq!(rejected, 0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn pyvisa_runs_a_sequence_on_a_can_dut() {
    let test = "pyvisa_runs_a_sequence_on_a_can_dut";
    let Some(python) = python_with_pyvisa(test) else {
        return;
    };
    let _x = exclusive().await;
    let dir = tempfile::tempdir().expect("temp dir");
    let d = dir.path();
    std::fs::write(d.join("seq.toml"), seq_toml("0x30")).expect("seq.toml");
    // Node 5 is the bench's encoder.
    std::fs::write(d.join("clash.toml"), seq_toml("5")).expect("clash.toml");
    let service = Service::start(d).await;
    let out = service.client(&python, d).await;
    assert_eq!(value(&out, "ready"), "IDLE");
    let e = value(&out, "err_clash");
    assert!(
        e.starts_with("-224,\"Illegal parameter value;SEQ:RUN: ")
            && e.contains("dut.link.node = 5")
            && e.contains("encoder"),
        "{e}"
    );
    assert_eq!(value(&out, "state_after_clash"), "IDLE");
    assert_eq!(value(&out, "seq_after_clash"), "IDLE");
    assert!(!d.join("out-clash").exists(), "the refused run wrote");
    check_run(&out, "a", d);
    check_run(&out, "b", d);
    service.stop().await;
}
