//! `ratebench run --virtual` as a process driven over SCPI by pyvisa (the independent client,
//! with the pyvisa-py backend): the set-up `system_scpi.rs` and `system_scpi_can.rs` share.
//!
//! - [`python_with_pyvisa`]: python3 with pyvisa and pyvisa-py, or `None` after
//!   [`skip_or_fail`](crate::skip_or_fail) (`SKIPPED:`, a failure with `RATEBENCH_REQUIRE_TOOLS=1`);
//! - [`ScpiService`]: the service with SCPI on a free port, its log in the test's folder;
//!   [`ScpiService::client`] runs a pyvisa script after [`PYVISA_PRELUDE`];
//! - [`value`]: a `key=value` line of the script's output; [`json`], [`fitted_sf`]: the
//!   sequence's outputs and the check of its fitted SF against the DUT's truth.
//!
//! These are test helpers: a failure is an assertion (a panic naming what was wrong).

use std::ffi::OsString;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use tokio::net::TcpStream;

use crate::write_bench_files;
use crate::{TEST_TIMEOUTS, exclusive, free_port, ratebench_binary, service_section};

/// What every pyvisa script starts with: `port` (argv 1), the connection `t`
/// (`TCPIP::127.0.0.1::<port>::SOCKET`, LF-terminated, 10 s timeout), `out(k, v)` printing one
/// `key=value` line, and `wait_idle()`: `STAT?` until IDLE within 60 s, a latched quick stop
/// (a debug build on a loaded machine can miss its deadlines) cleared on the way as an operator
/// would, once the table is at rest (`resets` counts the clears `SYST:ERR?` accepted); the last
/// state.
pub const PYVISA_PRELUDE: &str = r#"
import sys, time, os
import pyvisa
port = int(sys.argv[1])
rm = pyvisa.ResourceManager("@py")
t = rm.open_resource(f"TCPIP::127.0.0.1::{port}::SOCKET",
                     read_termination="\n", write_termination="\n", timeout=10000)
def out(k, v):
    print(f"{k}={v}", flush=True)
resets = 0
def wait_idle():
    global resets
    end = time.time() + 60
    state = ""
    while time.time() < end:
        state = t.query("STAT?")
        if state == "IDLE":
            break
        if state == "QSTOP":
            t.write("STOP:RESET")
            if t.query("SYST:ERR?").startswith("0,"):
                resets += 1
        time.sleep(0.2)
    return state
"#;

/// What a pyvisa test holds while it runs: python3 with pyvisa, the bench to itself
/// ([`exclusive`]) and a temporary folder.
#[derive(Debug)]
pub struct PyvisaTest {
    /// python3, with pyvisa and pyvisa-py.
    pub python: PathBuf,
    /// The test's folder: the service's files and log, the client script, its outputs.
    pub dir: tempfile::TempDir,
    _exclusive: tokio::sync::MutexGuard<'static, ()>,
}

/// [`python_with_pyvisa`] (`None`: skipped, as it says), then [`exclusive`] and a temporary
/// folder.
///
/// # Panics
/// When the folder cannot be made (or, through [`skip_or_fail`](crate::skip_or_fail), a tool is missing with
/// `RATEBENCH_REQUIRE_TOOLS=1`).
pub async fn pyvisa_test(test: &str) -> Option<PyvisaTest> {
    let python = python_with_pyvisa(test)?;
    let exclusive = exclusive().await;
    let dir = tempfile::tempdir().expect("temp dir");
    Some(PyvisaTest {
        python,
        dir,
        _exclusive: exclusive,
    })
}

/// python3 with pyvisa and pyvisa-py; `None` after [`skip_or_fail`](crate::skip_or_fail) when any is missing.
pub fn python_with_pyvisa(test: &str) -> Option<PathBuf> {
    crate::python_with(test, "pyvisa, pyvisa_py", "pip install pyvisa pyvisa-py")
}

/// The last `key=` line's value (a retried step reports each attempt; the last one counts).
///
/// # Panics
/// When no line has the key (the output is in the message).
pub fn value<'a>(out: &'a str, key: &str) -> &'a str {
    out.lines()
        .rev()
        .find_map(|l| l.strip_prefix(&format!("{key}=")))
        .unwrap_or_else(|| panic!("no {key}= in the pyvisa output:\n{out}"))
}

/// A JSON file, parsed.
///
/// # Panics
/// When it cannot be read or is not JSON (the path is in the message).
pub fn json(p: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

/// The fitted SF and its u from `output/results.json`, checked against the DUT's true SF:
/// the truth within 3 u (the check that matters), and u under 5 % (the fit means something).
/// `label` heads the printed figures. Returns (SF, u, the parsed results).
///
/// # Panics
/// When the file or its figures are missing, or a check fails.
pub fn fitted_sf(output: &Path, label: &str, true_sf: f64) -> (f64, f64, serde_json::Value) {
    let results = json(&output.join("results.json"));
    let sf = results["scale_factor"].as_f64().expect("scale_factor");
    let sf_u = results["scale_factor_u"].as_f64().expect("scale_factor_u");
    println!("{label}: SF {sf} ± {sf_u}, true {true_sf}");
    assert!(sf_u > 0.0 && sf_u < 5e-2, "u(SF) = {sf_u}");
    assert!(
        (sf - true_sf).abs() <= 3.0 * sf_u,
        "SF {sf} ± {sf_u}: the true {true_sf} is outside 3 u"
    );
    (sf, sf_u, results)
}

/// How [`ScpiService::start`] runs the service.
#[derive(Debug, Clone, Default)]
pub struct ScpiOptions {
    /// The bench's seed.
    pub seed: u64,
    /// The supervisor's uncertainty bound lifted (`max_uncertainty_rad_s = 1e9`): for a test
    /// about the SCPI path on a loaded machine, not for a sequence (such windows would be its
    /// reference).
    pub lift_uncertainty: bool,
    /// A virtual DUT's parameters: written to `dut.toml` in the folder and passed as
    /// `--virtual-dut`.
    pub dut: Option<String>,
    /// Further arguments of `ratebench run`.
    pub extra: Vec<OsString>,
}

/// `ratebench run --virtual` as a process with SCPI on a free port (`--scpi-listen`, not from
/// the config), its log in the test's folder; killed when dropped.
#[derive(Debug)]
pub struct ScpiService {
    child: tokio::process::Child,
    /// The SCPI port on 127.0.0.1.
    pub scpi_port: u16,
    log_path: PathBuf,
}

impl ScpiService {
    /// Starts it in `dir` and waits (60 s at most) for its SCPI port to answer.
    ///
    /// The master's heartbeat every 500 ms (the drive's consumer time is 3 periods): a starved
    /// process on a loaded machine has been seen to miss 300 ms, which the drive answers with
    /// an EMCY and the service with a quick stop (as in `system_sequence.rs`).
    ///
    /// # Panics
    /// When the files cannot be written, the process not started, or SCPI not reached.
    pub async fn start(dir: &Path, options: &ScpiOptions) -> ScpiService {
        let exe = ratebench_binary().expect("the ratebench executable");
        let profile = write_bench_files(dir, options.seed).expect("bench files");
        let bench = std::fs::read_to_string(dir.join("bench.toml")).expect("bench.toml");
        let service = service_section(&format!(
            "{TEST_TIMEOUTS}\n[can]\nmaster = {{ node_id = 127, period_ms = 500 }}\n"
        ))
        .expect("service section");
        let mut service: toml::Table = service.parse().expect("the service section");
        if options.lift_uncertainty {
            service["service"]["control"]
                .as_table_mut()
                .expect("[service.control]")
                .insert("max_uncertainty_rad_s".into(), 1e9.into());
        }
        let config = dir.join("service.toml");
        std::fs::write(&config, format!("{bench}\n{service}")).expect("service config");
        let mut extra = Vec::new();
        if let Some(dut) = &options.dut {
            std::fs::write(dir.join("dut.toml"), dut).expect("dut.toml");
            extra.push(OsString::from("--virtual-dut"));
            extra.push(dir.join("dut.toml").into_os_string());
        }
        extra.extend(options.extra.iter().cloned());
        let (scpi_port, http_port) = (free_port().expect("port"), free_port().expect("port"));
        let log_path = dir.join("ratebench.log");
        let log_file = std::fs::File::create(&log_path).expect("log file");
        let child = tokio::process::Command::new(&exe)
            .args(["run", "--virtual", "--virtual-config"])
            .arg(&profile)
            .arg("--config")
            .arg(&config)
            .arg("--listen")
            .arg(format!("127.0.0.1:{http_port}"))
            .arg("--scpi-listen")
            .arg(format!("127.0.0.1:{scpi_port}"))
            .args(&extra)
            .stdout(std::process::Stdio::null())
            .stderr(log_file)
            .kill_on_drop(true)
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {}: {e}", exe.display()));
        let s = ScpiService {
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

    /// The service's log so far (empty when unreadable).
    pub fn log(&self) -> String {
        std::fs::read_to_string(&self.log_path).unwrap_or_default()
    }

    /// Runs [`PYVISA_PRELUDE`] then `script` (written to `client.py` in the test's folder) with
    /// `t`'s python, `args` after the port, within `within`; its stdout, checked to have exited 0. The service's quick stops
    /// and refusals are printed, to read beside a failure.
    ///
    /// # Panics
    /// When the client cannot run, runs over `within`, or exits non-zero.
    pub async fn client(
        &self,
        t: &PyvisaTest,
        script: &str,
        args: &[&std::ffi::OsStr],
        within: Duration,
    ) -> String {
        let (python, path) = (&t.python, t.dir.path().join("client.py"));
        std::fs::File::create(&path)
            .and_then(|mut f| f.write_all(format!("{PYVISA_PRELUDE}{script}").as_bytes()))
            .expect("the client script");
        let client = tokio::process::Command::new(python)
            .arg(&path)
            .arg(self.scpi_port.to_string())
            .args(args)
            .output();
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
            l.contains("quick stop")
                || l.contains("refused")
                || l.contains("QUICK")
                || l.contains("SCPI: sequence")
        }) {
            println!("service: {l}");
        }
        out
    }

    /// SIGTERM, and a clean exit within 30 s.
    ///
    /// # Panics
    /// When it cannot be signalled, does not exit in time, or exits non-zero.
    pub async fn stop(mut self) {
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
