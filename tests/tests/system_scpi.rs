//! The SCPI server (`[service.scpi]`, `docs/scpi.md`) on the virtual bench.
//!
//! - `pyvisa_drives_the_table_over_scpi`: `ratebench run --virtual` as a process, driven by
//!   pyvisa with the pyvisa-py backend (`TCPIP::127.0.0.1::<port>::SOCKET`, the independent
//!   client): `*IDN?`, a commanded rate reached within the fused rate's uncertainty, a short
//!   profile polled to its end, -113 and -222 in `SYSTem:ERRor?`, and a quick stop that a
//!   motion command cannot cancel (-221). Skipped (`SKIPPED:`) without python3 + pyvisa +
//!   pyvisa-py, a failure then with `RATEBENCH_REQUIRE_TOOLS=1`.
//! - `pyvisa_runs_a_sequence_and_polls_it`: pyvisa starts a short DUT sequence (3 steps of
//!   3 s) with `SEQ:RUN` on `run --virtual --virtual-dut`, polls `SEQ:STAT?` to DONE (the
//!   steps 1, 2, 3 of 3 in order, the time left counting down), finds `results.json` with the
//!   DUT's true SF within 3 u and `SEQ:STAT?`/`SEQ:RES?` reporting its figures; before that,
//!   the refusals (-224 a bad key, named; -222 beyond the limits; -256 no file; -257 a folder
//!   that is not empty; -221 nothing to abort), with nothing moved or written; a second
//!   `SEQ:RUN` during the run is -213; `SEQ:ABOR` during a dwell ends it ABORTED with the
//!   table at rest and holding; a quick stop during one ends it FAILED, and the stop stays
//!   (`SEQ:RUN` and `RATE` then -221). Same skip rule.
//! - `pyvisa_runs_a_sequence_on_a_kvh_dut`: the same over a virtual DUT writing KVH format B
//!   frames, read by the sequence's `dut.link.kind = "kvh"`: the SF within 3 u.
//! - `scpi_off_loopback_without_a_token_refuses_to_start`: `run --scpi-listen 0.0.0.0:PORT`
//!   without a token exits with an error naming `service.scpi.listen` and `service.token`.
//! - `hostile_clients_leave_the_service_and_other_sessions_alone`: the service in-process, with
//!   a token: a 1 MB line, a client that never sends a newline, binary garbage, 100
//!   connections at once, and the token's rule; the table keeps running throughout.

use std::net::SocketAddr;
use std::time::{Duration, Instant};

use ratebench_system_tests::scpi::{ScpiOptions, ScpiService, fitted_sf, json, pyvisa_test, value};
use ratebench_system_tests::{Scrape, SystemOptions, exclusive, free_port, http, ratebench_binary};
use tokio::io::{AsyncReadExt, AsyncWriteExt, BufReader};
use tokio::net::TcpStream;

const TOKEN: &str = "scpi-test-token-1";

/// One SCPI connection: write a line, read a response line.
struct Client {
    r: BufReader<tokio::net::tcp::OwnedReadHalf>,
    w: tokio::net::tcp::OwnedWriteHalf,
}

impl Client {
    async fn connect(addr: SocketAddr) -> Client {
        let s = TcpStream::connect(addr).await.expect("connect to SCPI");
        let (r, w) = s.into_split();
        Client {
            r: BufReader::new(r),
            w,
        }
    }

    async fn send(&mut self, bytes: &[u8]) {
        self.w.write_all(bytes).await.expect("write to SCPI");
    }

    /// The next response line (without its LF), within 10 s.
    async fn line(&mut self) -> String {
        use tokio::io::AsyncBufReadExt;
        let mut l = String::new();
        let n = tokio::time::timeout(Duration::from_secs(10), self.r.read_line(&mut l))
            .await
            .expect("an SCPI response within 10 s")
            .expect("read from SCPI");
        assert!(n > 0, "the SCPI connection closed while a response was due");
        l.trim_end_matches('\n').to_string()
    }

    async fn query(&mut self, q: &str) -> String {
        self.send(format!("{q}\n").as_bytes()).await;
        self.line().await
    }

    /// Whether the server closes the connection within `within` (reads return 0 or reset).
    async fn closed_within(&mut self, within: Duration) -> bool {
        let mut buf = [0u8; 256];
        let end = tokio::time::Instant::now() + within;
        loop {
            match tokio::time::timeout_at(end, self.r.read(&mut buf)).await {
                Err(_) => return false,
                Ok(Ok(0) | Err(_)) => return true,
                Ok(Ok(_)) => {}
            }
        }
    }
}

fn scrape(sys: &ratebench_system_tests::System) -> Scrape {
    let text = ratebench_service::prometheus::TextEncoder::new()
        .encode_to_string(&sys.registry.gather())
        .expect("encode the registry");
    Scrape::parse(&text).expect("parse the registry")
}

/// The first `SYSTem:ERRor?` entry's number.
fn code(entry: &str) -> i32 {
    entry
        .split(',')
        .next()
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("not an error entry: {entry:?}"))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn hostile_clients_leave_the_service_and_other_sessions_alone() {
    let _x = exclusive().await;
    let port = free_port().expect("a free port");
    let scpi = SocketAddr::from(([127, 0, 0, 1], port));
    let options = SystemOptions::new(61).service(&format!(
        "token = \"{TOKEN}\"\n[scpi]\nlisten = \"{scpi}\"\nmax_clients = 16\n\
         max_line_bytes = 4096\nidle_timeout_s = 5.0\n"
    ));
    let sys = ratebench_system_tests::System::start(options)
        .await
        .expect("start the service on the virtual bench");

    // Wait for the drive to be enabled, through SCPI (the HTTP API now needs the token).
    let t0 = Instant::now();
    while TcpStream::connect(scpi).await.is_err() {
        assert!(t0.elapsed() < Duration::from_secs(30), "no SCPI listener");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let mut c = Client::connect(scpi).await;
    let mut state = String::new();
    while t0.elapsed() < Duration::from_secs(30) {
        state = c.query("STAT?").await;
        if state == "IDLE" {
            break;
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    assert_eq!(state, "IDLE", "the table never became ready");

    // The token's rule: queries are open, state changes are not until SYST:AUTH.
    c.send(b"RATE 2\n").await;
    let e = c.query("SYST:ERR?").await;
    assert_eq!(code(&e), -203, "{e}");
    c.send(b"SYST:AUTH \"wrong-token-xx\"\n").await;
    let e = c.query("SYST:ERR?").await;
    assert_eq!(code(&e), -203, "{e}");
    c.send(format!("SYST:AUTH \"{TOKEN}\";:RATE 2\n").as_bytes())
        .await;
    assert_eq!(c.query("SYST:ERR?").await, "0,\"No error\"");
    let reference: f64 = c.query("RATE?").await.parse().expect("RATE? is a number");
    assert!(
        reference > 0.0,
        "the reference ramps toward 2 °/s: {reference}"
    );
    // The HTTP API agrees, with its bearer token (and only with it).
    let st = http(sys.addr, "GET", "/status", Some(TOKEN), None)
        .await
        .expect("GET /status")
        .json()
        .expect("JSON");
    assert!(st["profile"].to_string().contains("ramp"), "{st}");
    let refused = http(sys.addr, "GET", "/status", None, None)
        .await
        .expect("GET /status");
    assert_eq!(refused.status, 401);

    // A 1 MB line: discarded, -363 queued, the session goes on.
    let mut big = vec![b'A'; 1 << 20];
    big.push(b'\n');
    c.send(&big).await;
    assert_eq!(c.query("*IDN?").await.split(',').count(), 4);
    let e = c.query("SYST:ERR?").await;
    assert_eq!(code(&e), -363, "{e}");
    assert!(e.contains("max_line_bytes = 4096"), "{e}");

    // Binary garbage with newlines in it: errors, no response, no harm.
    let mut x: u32 = 7;
    let garbage: Vec<u8> = (0..65_536)
        .map(|_| {
            x = x.wrapping_mul(1_103_515_245).wrapping_add(12_345);
            (x >> 16) as u8
        })
        .collect();
    let mut g = Client::connect(scpi).await;
    g.send(&garbage).await;
    g.send(b"\n*CLS\n").await;
    assert!(g.query("*IDN?").await.starts_with("ratebench,"));
    // Nothing in it moved the table: it was never authenticated.
    assert_eq!(g.query("SYST:ERR?").await, "0,\"No error\"");

    assert_eq!(c.query("*OPC?").await, "1");

    // 100 connections at once: 16 sessions at most (c and g are open), the rest closed at
    // once; each admitted one answers.
    let mut many = Vec::new();
    for _ in 0..100 {
        many.push(Client::connect(scpi).await);
    }
    let mut answered = 0;
    let mut closed = 0;
    for m in &mut many {
        m.send(b"*IDN?\n").await;
        use tokio::io::AsyncBufReadExt;
        let mut l = String::new();
        match tokio::time::timeout(Duration::from_secs(10), m.r.read_line(&mut l)).await {
            Ok(Ok(n)) if n > 0 => {
                assert!(l.starts_with("ratebench,"), "{l:?}");
                answered += 1;
            }
            Ok(_) => closed += 1,
            Err(_) => panic!("a connection neither answered nor was closed"),
        }
    }
    assert_eq!(answered, 16 - 2, "sessions beside c and g");
    assert_eq!(closed, 100 - answered);
    drop(many);
    tokio::time::sleep(Duration::from_millis(300)).await;
    // The slots are free again.
    let mut again = Client::connect(scpi).await;
    assert!(again.query("*IDN?").await.starts_with("ratebench,"));

    // Through all that the first session and the table went on: the mean of 10 readings
    // over 1 s within 0.1 °/s of the commanded 2 °/s (the loop's tracking error on this
    // loaded machine, a debug build, was seen at 0.07 °/s in a single reading).
    let mut sum = 0.0;
    for _ in 0..10 {
        let rate = c.query("MEAS:RATE?").await;
        let v: Vec<f64> = rate
            .split(',')
            .map(|s| s.parse().expect("a number"))
            .collect();
        assert_eq!(v.len(), 2, "{rate}");
        assert!(v[1] > 0.0 && v[1] < 0.5, "u in {rate}");
        sum += v[0];
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let mean = sum / 10.0;
    assert!(
        (mean - 2.0).abs() < 0.1,
        "mean rate {mean}, commanded 2 °/s"
    );
    assert_eq!(c.query("STAT?").await, "RUNNING");

    let m = scrape(&sys);
    let rejected = |r: &str| m.get("ratebench_scpi_rejected_total", &[("reason", r)]);
    assert_eq!(rejected("line_too_long"), Some(1.0));
    assert_eq!(rejected("idle_timeout"), Some(0.0));
    assert_eq!(rejected("too_many_clients"), Some(closed as f64));
    assert_eq!(
        m.get("ratebench_scpi_connections_total", &[]),
        // The probe that waited for the listener, c, g, the admitted ones, again.
        Some((1 + 2 + answered + 1) as f64)
    );
    assert_eq!(m.get("ratebench_scpi_connections", &[]), Some(3.0));
    let errors = m.get("ratebench_scpi_errors_total", &[]).unwrap_or(0.0);
    assert!(
        errors >= 3.0 + 100.0,
        "the garbage's errors are counted: {errors}"
    );
    assert_eq!(m.sum("ratebench_quick_stops_total", &[]), 0.0);

    // A client that never ends its line is closed after idle_timeout_s (5 s); so, by then,
    // are c, g and again, silent since.
    let mut silent = Client::connect(scpi).await;
    silent.send(b"*IDN?").await;
    let t = Instant::now();
    assert!(
        silent.closed_within(Duration::from_secs(20)).await,
        "a client without a newline was not closed"
    );
    let waited = t.elapsed();
    assert!(
        waited >= Duration::from_millis(4900) && waited < Duration::from_secs(15),
        "closed after {waited:?}, idle_timeout_s = 5"
    );
    assert!(c.closed_within(Duration::from_secs(1)).await);
    tokio::time::sleep(Duration::from_millis(200)).await;
    let m = scrape(&sys);
    assert_eq!(
        m.get(
            "ratebench_scpi_rejected_total",
            &[("reason", "idle_timeout")]
        ),
        Some(4.0)
    );
    assert_eq!(m.get("ratebench_scpi_connections", &[]), Some(0.0));

    // A new session stops the table; the service's stop then ends it.
    let mut last = Client::connect(scpi).await;
    last.send(format!("SYST:AUTH \"{TOKEN}\";:STOP\n").as_bytes())
        .await;
    assert_eq!(last.query("SYST:ERR?").await, "0,\"No error\"");
    let stopped = sys.stop(Duration::from_secs(30)).await.expect("stop");
    assert!(stopped.report.drive_disabled);
    assert!(last.closed_within(Duration::from_secs(5)).await);
}

/// The pyvisa client's script: prints one `key=value` line per result, the Rust side checks.
const PYVISA_SCRIPT: &str = r#"
out("idn", t.query("*IDN?"))
# Ready when IDLE (a quick stop latched during start-up cleared on the way).
out("ready", wait_idle())
out("startup_resets", resets)
out("rate0", t.query("MEAS:RATE?"))
t.write("*CLS")
t.write("SOURce:RATE 10")
out("err_rate", t.query("SYST:ERR?"))
out("reference", t.query("SOUR:RATE?"))
time.sleep(4.0)
readings = []
for _ in range(20):
    readings.append(t.query_ascii_values("MEAS:RATE?"))
    time.sleep(0.1)
out("readings", ";".join(f"{r},{u}" for r, u in readings))
out("pos1", t.query("POS?"))
t.write("FOO:BAR 1")
out("err_undefined", t.query("SYST:ERR?"))
t.write("rate 5000 deg/s")
out("err_range", t.query("SYST:ERR?"))
out("reference_after", t.query("RATE?"))
# A short profile: to 20 deg/s at 20 deg/s^2 for 2 s, back to 10 deg/s for 1 s, then hold.
t.write("PROF:CLE;STEP:RAMP 20,20,2;RAMP 10,20,1;:PROF:STEP:HOLD")
out("steps", t.query("PROF:STEP:COUN?"))
t.write("PROF:RUN")
out("err_run", t.query("SYST:ERR?"))
seen = []
end = time.time() + 10
while time.time() < end:
    k, n = t.query_ascii_values("PROF:SEGM?", converter="d")
    if not seen or seen[-1] != k:
        seen.append(k)
    if k == 3:
        break
    time.sleep(0.05)
out("segments", ",".join(str(k) for k in seen))
t.write("STOP:QUICK")
out("err_qs", t.query("SYST:ERR?"))
out("state_qs", t.query("STAT?"))
out("reason_qs", t.query("STAT:REAS?"))
t.write("RATE 1")
out("err_move_during_stop", t.query("SYST:ERR?"))
t.write("MOVE 90")
out("err_move2", t.query("SYST:ERR?"))
out("esr", t.query("*ESR?"))
out("state_after", t.query("STAT?"))
t.close()
"#;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn pyvisa_drives_the_table_over_scpi() {
    // Held to the end: the bench to this test alone, and the folder.
    let Some(t) = pyvisa_test("pyvisa_drives_the_table_over_scpi").await else {
        return;
    };
    let d = t.dir.path();
    // The supervisor's uncertainty bound lifted (0.01 rad/s -> 1e9): on this 2-core machine
    // at a load average of 10 to 13, the bench in its own debug-build process published
    // windows with u = 1.4e4 to 2.3e6 rad/s (a channel set that cannot see the rate), which
    // latched the "uncertainty" quick stop during the start or the ramp in 4 runs of 4.
    // This test is about the SCPI path; the quick stop it checks is the operator's. (Not
    // for a sequence: such windows would be its reference.)
    let options = ScpiOptions {
        seed: 62,
        lift_uncertainty: true,
        ..ScpiOptions::default()
    };
    let service = ScpiService::start(d, &options).await;
    let out = service
        .client(&t, PYVISA_SCRIPT, &[], Duration::from_secs(120))
        .await;
    check_pyvisa_results(&out);
    service.stop().await;
}

/// Off loopback without a token, `run` refuses to start and names the key.
#[test]
fn scpi_off_loopback_without_a_token_refuses_to_start() {
    let exe = ratebench_binary().expect("the ratebench executable");
    let port = free_port().expect("a free port");
    let out = std::process::Command::new(&exe)
        .args(["run", "--virtual", "--scpi-listen"])
        .arg(format!("0.0.0.0:{port}"))
        .arg("--listen")
        .arg(format!("127.0.0.1:{}", free_port().expect("a free port")))
        .output()
        .expect("run ratebench");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "it started: {err}");
    assert!(
        err.contains("service.scpi.listen") && err.contains("service.token"),
        "{err}"
    );
}

fn check_pyvisa_results(out: &str) {
    let idn: Vec<&str> = value(out, "idn").split(',').collect();
    assert_eq!(
        idn,
        ["ratebench", "ratebench", "0", env!("CARGO_PKG_VERSION")],
        "*IDN?"
    );
    assert_eq!(value(out, "ready"), "IDLE");
    assert_eq!(value(out, "err_rate"), "0,\"No error\"");
    // Commanded 10 °/s, read back at once (the loop may not have stepped yet) and 4 s later
    // (ramp at 5 rad/s² ≈ 286 °/s²: 35 ms).
    let reference: f64 = value(out, "reference").parse().expect("a number");
    assert!((0.0..=10.0).contains(&reference), "reference {reference}");
    let readings: Vec<(f64, f64)> = value(out, "readings")
        .split(';')
        .map(|p| {
            let (r, u) = p.split_once(',').expect("rate,u");
            (r.parse().expect("rate"), u.parse().expect("u"))
        })
        .collect();
    assert_eq!(readings.len(), 20);
    // Each reading is at the commanded rate (1 % of it: the loop's tracking error on a
    // loaded machine, seen up to 0.03 °/s), with an uncertainty within the supervisor's
    // bound (0.01 rad/s).
    for (r, u) in &readings {
        assert!(
            *u > 0.0 && *u < 0.01 * 180.0 / std::f64::consts::PI,
            "u = {u} °/s"
        );
        assert!(
            (r - 10.0).abs() < 0.1,
            "fused rate {r} ± {u} °/s, commanded 10 °/s"
        );
    }
    // Their mean agrees with the commanded rate within 3 times its standard uncertainty:
    // the readings' scatter over √n (the loop's tracking noise, which u does not cover)
    // combined with their mean u (the estimate's own).
    let n = readings.len() as f64;
    let mean = readings.iter().map(|(r, _)| r).sum::<f64>() / n;
    let var = readings
        .iter()
        .map(|(r, _)| (r - mean).powi(2))
        .sum::<f64>()
        / (n - 1.0);
    let u_mean = readings.iter().map(|(_, u)| u).sum::<f64>() / n;
    let bound = 3.0 * (var / n + u_mean * u_mean).sqrt();
    println!(
        "fused rate: mean {mean:.6} °/s, sd {:.6}, mean u {u_mean:.2e}, bound {bound:.6}",
        var.sqrt()
    );
    assert!(
        (mean - 10.0).abs() <= bound,
        "mean fused rate {mean} °/s, commanded 10 °/s, bound {bound}"
    );
    let e = value(out, "err_undefined");
    assert!(e.starts_with("-113,\"Undefined header;FOO:BAR"), "{e}");
    let e = value(out, "err_range");
    // The header as it was sent (lower case: the forms are case-insensitive).
    assert!(
        e.starts_with("-222,\"Data out of range;rate parameter 1: 5000 DEG/S outside"),
        "{e}"
    );
    // The refused rate changed nothing.
    let after: f64 = value(out, "reference_after").parse().expect("a number");
    assert!(
        (after - 10.0).abs() < 1e-6,
        "reference after the refusal: {after}"
    );
    assert_eq!(value(out, "steps"), "3");
    assert_eq!(value(out, "err_run"), "0,\"No error\"");
    // Polled: step 1 (to 20 °/s, 2 s), step 2 (back to 10 °/s, 1 s), then 3 (the hold).
    assert_eq!(value(out, "segments"), "1,2,3");
    assert_eq!(value(out, "err_qs"), "0,\"No error\"");
    assert_eq!(value(out, "state_qs"), "QSTOP");
    assert_eq!(value(out, "reason_qs"), "\"operator\"");
    for key in ["err_move_during_stop", "err_move2"] {
        let e = value(out, key);
        assert!(
            e.starts_with("-221,\"Settings conflict;") && e.contains("quick stop (operator)"),
            "{key}: {e}"
        );
    }
    // ESR: the execution errors (bit 4) and the command error (bit 5) since *CLS.
    assert_eq!(value(out, "esr"), "48");
    assert_eq!(value(out, "state_after"), "QSTOP");
}

/// The DUT's true parameters for the sequence test: 500 ppm over its nominal SF 1.
const SEQ_DUT: &str = "scale_factor = 1.0005\nasymmetry = 0.0\nbias = 0.02\nwhite_noise = 0.02\n\
    bias_instability = 0.001\nbias_correlation_s = 0.5\nrate_hz = 100.0\nseed = 7\n";

/// A short sequence: three steps of 3 s dwell, both signs, about 17 s on the table. Its DUT
/// link names /dev/null: `run --virtual` reads its virtual DUT in its place.
fn seq_toml(first_rate: f64, extra: &str) -> String {
    let full_scale = first_rate.abs().max(100.0);
    format!(
        "unit = \"deg/s\"\naccel = 60.0\nsettle_s = 1.0\n{extra}\n[dut]\nname = \"virtual-dut\"\n\
         scale_factor = 1.0\nfull_scale = {full_scale}\noutput_unit = \"deg/s\"\n\
         link = {{ kind = \"ascii\", path = \"/dev/null\", columns = \"t,rate\" }}\n\n\
         [[step]]\nrate = {first_rate}\ndwell_s = 3.0\n[[step]]\nrate = -30.0\ndwell_s = 3.0\n\
         [[step]]\nrate = 60.0\ndwell_s = 3.0\n"
    )
}

/// The sequence client: argv = port, then the folder of the sequence files and outputs.
const PYVISA_SEQUENCE_SCRIPT: &str = r#"
d = sys.argv[2]
def q(s):
    return t.query(s)
def err(cmd):
    t.write(cmd)
    return q("SYST:ERR?")
def poll(until_step=None, limit=120):
    """SEQ:STAT? every 0.2 s while RUNNING (or until the step reaches until_step)."""
    seen = []
    lefts = []
    end = time.time() + limit
    reply = ""
    while time.time() < end:
        reply = q("SEQ:STAT?")
        f = reply.split(",")
        state, k, n, left = f[0], int(f[1]), int(f[2]), float(f[3])
        if not seen or seen[-1] != (state, k, n):
            seen.append((state, k, n))
        if state == "RUNNING":
            lefts.append(left)
        if state != "RUNNING" or (until_step is not None and k >= until_step):
            break
        time.sleep(0.2)
    return reply, seen, lefts
path = lambda name: os.path.join(d, name)

out("ready", wait_idle())
out("seq_idle", q("SEQ:STAT?"))
out("res_idle", q("SEQ:RES?"))
t.write("*CLS")
# Refused before anything moves: a bad key, a rate beyond the limit, a missing file, an
# output folder that is not empty; SEQ:ABOR with nothing running.
out("err_bad_key", err(f'SEQ:RUN "{path("bad.toml")}","{path("out-bad")}"'))
out("err_fast", err(f'SEQ:RUN "{path("fast.toml")}","{path("out-fast")}"'))
out("err_missing", err(f'SEQ:RUN "{path("none.toml")}","{path("out-none")}"'))
out("err_not_empty", err(f'SEQ:RUN "{path("seq.toml")}","{d}"'))
out("err_abort_idle", err("SEQ:ABOR"))
out("state_after_refusals", q("STAT?"))
out("segment_after_refusals", q("PROF:SEGM?"))
out("seq_after_refusals", q("SEQ:STAT?").split(",")[0])
# The sequence, polled to its end; a second RUN during it is refused. A run that a quick
# stop of the machine's load ends (a debug build on a loaded 2-core machine can miss its
# deadlines: "no_estimate", "emcy") is run again, at most 3 times, each attempt reported.
for attempt in range(3):
    out("ready_run", wait_idle())
    o = path(f"out1-{attempt}")
    out("err_run", err(f'SEQ:RUN "{path("seq.toml")}","{o}"'))
    out("err_second", err(f'SEQ:RUN "{path("seq.toml")}","{path("out2")}"'))
    reply, seen, lefts = poll()
    out("attempt", f"{attempt}: {reply} {q('SEQ:STAT:REAS?')}")
    if reply.startswith("DONE"):
        break
out("final", reply)
out("seen", ";".join(f"{s}:{k}/{n}" for s, k, n in seen))
out("lefts", ",".join(f"{x:.1f}" for x in lefts))
out("result", q("SEQ:RES?"))
out("output", q("SEQ:OUTP?"))
out("reason_done", q("SEQ:STAT:REAS?"))
# Aborted during its first dwell: the table brought to rest and held.
for attempt in range(3):
    out("ready_abort", wait_idle())
    out("err_run3", err(f'SEQ:RUN "{path("seq.toml")}","{path(f"out3-{attempt}")}"'))
    reply, seen, _ = poll(until_step=1)
    time.sleep(3.0)
    out("err_abort", err("SEQ:ABOR"))
    reply, seen, _ = poll()
    out("attempt_abort", f"{attempt}: {reply} {q('SEQ:STAT:REAS?')}")
    if reply.startswith("ABORTED"):
        break
out("out3", q("SEQ:OUTP?"))
out("final_abort", reply)
out("reason_abort", q("SEQ:STAT:REAS?"))
time.sleep(3.0)
out("state_abort", q("STAT?"))
out("rate_abort", ";".join(q("MEAS:RATE?") for _ in range(9)))
# A quick stop during a sequence ends it as failed; the stop stays.
for attempt in range(3):
    out("ready_qs", wait_idle())
    out("err_run4", err(f'SEQ:RUN "{path("seq.toml")}","{path(f"out4-{attempt}")}"'))
    reply, seen, _ = poll(until_step=1)
    time.sleep(3.0)
    if not reply.startswith("RUNNING"):
        continue
    out("err_qs", err("STOP:QUICK"))
    break
reply, seen, _ = poll()
out("final_qs", reply)
out("reason_qs", q("SEQ:STAT:REAS?"))
out("state_qs", q("STAT?"))
out("err_run_qs", err(f'SEQ:RUN "{path("seq.toml")}","{path("out5")}"'))
out("err_rate_qs", err("RATE 1"))
out("state_qs_after", q("STAT?"))
t.close()
"#;

/// The reply's fields, split at commas.
fn fields(s: &str) -> Vec<&str> {
    s.split(',').collect()
}

/// A field as a number.
fn num(s: &str) -> f64 {
    s.parse()
        .unwrap_or_else(|e| panic!("{s:?} is not a number: {e}"))
}

/// The service on the bench of `seed` with the virtual DUT `dut` (`--virtual-dut`).
fn with_dut(seed: u64, dut: &str) -> ScpiOptions {
    ScpiOptions {
        seed,
        dut: Some(dut.into()),
        ..ScpiOptions::default()
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn pyvisa_runs_a_sequence_and_polls_it() {
    // Held to the end: the bench to this test alone, and the folder.
    let Some(t) = pyvisa_test("pyvisa_runs_a_sequence_and_polls_it").await else {
        return;
    };
    let d = t.dir.path();
    std::fs::write(d.join("seq.toml"), seq_toml(30.0, "")).expect("seq.toml");
    std::fs::write(d.join("bad.toml"), seq_toml(30.0, "setle_s = 2.0")).expect("bad.toml");
    std::fs::write(d.join("fast.toml"), seq_toml(5000.0, "")).expect("fast.toml");
    let service = ScpiService::start(d, &with_dut(63, SEQ_DUT)).await;
    let out = service
        .client(
            &t,
            PYVISA_SEQUENCE_SCRIPT,
            &[d.as_os_str()],
            Duration::from_secs(240),
        )
        .await;
    let nan = "9.91E37";
    assert_eq!(value(&out, "ready"), "IDLE");
    assert_eq!(
        value(&out, "seq_idle"),
        format!("IDLE,0,0,{nan},{nan},{nan}")
    );
    assert_eq!(fields(value(&out, "res_idle")), [nan; 7]);
    let e = value(&out, "err_bad_key");
    assert!(
        e.starts_with("-224,\"Illegal parameter value;SEQ:RUN: ") && e.contains("setle_s"),
        "{e}"
    );
    let e = value(&out, "err_fast");
    assert!(
        e.starts_with("-222,\"Data out of range;SEQ:RUN: ")
            && e.contains("step 1")
            && e.contains("control.max_rate_rad_s"),
        "{e}"
    );
    let e = value(&out, "err_missing");
    assert!(
        e.starts_with("-256,\"File name not found;") && e.contains("none.toml"),
        "{e}"
    );
    let e = value(&out, "err_not_empty");
    assert!(
        e.starts_with("-257,\"File name error;") && e.contains("not empty"),
        "{e}"
    );
    let e = value(&out, "err_abort_idle");
    assert!(
        e.starts_with("-221,\"Settings conflict;SEQ:ABOR: no sequence is running"),
        "{e}"
    );
    // Nothing moved, nothing started, nothing written.
    assert_eq!(value(&out, "state_after_refusals"), "IDLE");
    assert_eq!(value(&out, "seq_after_refusals"), "IDLE");
    for o in ["out-bad", "out-fast", "out-none"] {
        assert!(!d.join(o).exists(), "{o} was created");
    }

    assert_eq!(value(&out, "err_run"), "0,\"No error\"");
    let e = value(&out, "err_second");
    assert!(
        e.starts_with("-213,\"Init ignored;SEQ:RUN: a sequence is running"),
        "{e}"
    );
    assert!(
        !d.join("out2").exists(),
        "the refused second run wrote out2"
    );
    // Polled: RUNNING through steps 1, 2, 3 of 3 in order (step 0 while the service gets
    // ready), then DONE with 3 of 3.
    let seen: Vec<&str> = value(&out, "seen").split(';').collect();
    let last = *seen.last().expect("polled");
    assert_eq!(last, "DONE:3/3", "{seen:?}");
    let running: Vec<&str> = seen[..seen.len() - 1].to_vec();
    let steps: Vec<&str> = running
        .iter()
        .filter_map(|s| s.strip_prefix("RUNNING:"))
        .filter(|s| *s != "0/3")
        .collect();
    assert_eq!(steps, ["1/3", "2/3", "3/3"], "{seen:?}");
    // The time left counts down (polled every 0.2 s: never up by more than rounding).
    let lefts: Vec<f64> = value(&out, "lefts").split(',').map(num).collect();
    assert!(lefts.len() >= 20, "{lefts:?}");
    assert!(lefts.windows(2).all(|w| w[1] <= w[0] + 0.05), "{lefts:?}");
    assert!(
        lefts[0] > 10.0 && *lefts.last().expect("a left") < 5.0,
        "{lefts:?}"
    );

    // results.json in the output folder; SEQ:STAT? and SEQ:RES? report its figures.
    let output = value(&out, "output");
    let out1 = std::path::PathBuf::from(output.trim_matches('"'));
    assert!(
        out1.starts_with(d) && out1.display().to_string().contains("out1-"),
        "SEQ:OUTP? {output}"
    );
    // The check that matters is the truth within 3 u; the bound on u only says the fit means
    // something (under 5 %). Measured u: 2.1e-5 to 8.2e-5 typically, 2.9e-3 to 1.3e-2 at a
    // load average of 11 when the table's fused reference had outlier windows in a dwell
    // (that step's input_rate_u 0.71 °/s); the analysis carries them into u, as it should.
    let (sf, sf_u, results) = fitted_sf(&out1, "ASCII DUT", 1.0005);
    let f = fields(value(&out, "final"));
    assert_eq!(f[..4], ["DONE", "3", "3", nan], "{f:?}");
    assert!((num(f[4]) - sf).abs() <= 1e-9 * sf, "{f:?} vs {sf}");
    assert!((num(f[5]) - sf_u).abs() <= 1e-6 * sf_u, "{f:?} vs {sf_u}");
    let r = fields(value(&out, "result"));
    assert_eq!(r.len(), 7, "{r:?}");
    for (i, key) in [
        "scale_factor",
        "scale_factor_u",
        "bias",
        "bias_u",
        "nonlinearity_ppm",
        "asymmetry_ppm",
        "asymmetry_u_ppm",
    ]
    .iter()
    .enumerate()
    {
        let want = results[key].as_f64().unwrap_or_else(|| panic!("{key}"));
        let got = num(r[i]);
        assert!(
            (got - want).abs() <= 1e-6 * want.abs().max(1e-12),
            "SEQ:RES? field {i} ({key}): {got}, results.json {want}"
        );
    }
    assert_eq!(value(&out, "reason_done"), "\"\"");
    let run = json(&out1.join("run.json"));
    assert_eq!(run["complete"], true);
    assert_eq!(run["virtual_dut"]["scale_factor"], 1.0005);

    // Aborted: ABORTED at its step, the table brought to rest and holding, the completed
    // steps recorded and flagged.
    assert_eq!(value(&out, "err_run3"), "0,\"No error\"");
    assert_eq!(value(&out, "err_abort"), "0,\"No error\"");
    let f = fields(value(&out, "final_abort"));
    assert_eq!(f[0], "ABORTED", "{f:?}");
    assert!(["1", "2"].contains(&f[1]) && f[2] == "3", "{f:?}");
    assert!(f[3..].iter().all(|x| *x == nan), "{f:?}");
    let reason = value(&out, "reason_abort");
    assert!(
        reason.contains("aborted (SEQuence:ABORt)") && reason.contains("POST /stop"),
        "{reason}"
    );
    assert_eq!(value(&out, "state_abort"), "IDLE");
    // The median of 9 readings (one window's fused rate can be an outlier on a loaded
    // machine: -6.6 °/s was read once, with the table holding).
    let mut rates: Vec<f64> = value(&out, "rate_abort")
        .split(';')
        .map(|r| num(fields(r)[0]))
        .collect();
    rates.sort_by(f64::total_cmp);
    let rate_abort = rates[rates.len() / 2];
    assert!(
        rate_abort.abs() < 0.5,
        "rate after the abort: {rate_abort} °/s ({rates:?})"
    );
    let out3 = std::path::PathBuf::from(value(&out, "out3").trim_matches('"'));
    let run3 = json(&out3.join("run.json"));
    assert_eq!(run3["complete"], false);
    assert!(!out3.join("results.json").exists());

    // A quick stop: FAILED, naming it; the stop stays (another sequence and a rate are
    // refused with -221).
    assert_eq!(value(&out, "err_run4"), "0,\"No error\"");
    assert_eq!(value(&out, "err_qs"), "0,\"No error\"");
    let f = fields(value(&out, "final_qs"));
    assert_eq!(f[0], "FAILED", "{f:?}");
    let reason = value(&out, "reason_qs");
    assert!(
        reason.contains("quick stop") && reason.contains("operator"),
        "{reason}"
    );
    assert_eq!(value(&out, "state_qs"), "QSTOP");
    for key in ["err_run_qs", "err_rate_qs"] {
        let e = value(&out, key);
        assert!(
            e.starts_with("-221,\"Settings conflict;") && e.contains("quick stop (operator)"),
            "{key}: {e}"
        );
    }
    assert!(!d.join("out5").exists());
    assert_eq!(value(&out, "state_qs_after"), "QSTOP");
    service.stop().await;
}

/// The KVH DUT: the same true parameters, as KVH 1775 format B frames at 200 Hz.
const KVH_DUT: &str = "format = \"kvh\"\nscale_factor = 1.0005\nbias = 0.02\nwhite_noise = 0.02\n\
    bias_instability = 0.001\nbias_correlation_s = 0.5\nrate_hz = 200.0\nseed = 8\n";

/// The sequence client for the KVH DUT: argv = port, the sequence file, the output prefix.
const PYVISA_KVH_SCRIPT: &str = r#"
seq, prefix = sys.argv[2], sys.argv[3]
# A run that a quick stop of the machine's load ends is run again, at most 3 times.
for attempt in range(3):
    out("ready", wait_idle())
    t.write(f'SEQ:RUN "{seq}","{prefix}-{attempt}"')
    out("err_run", t.query("SYST:ERR?"))
    end = time.time() + 120
    while time.time() < end:
        reply = t.query("SEQ:STAT?")
        if not reply.startswith("RUNNING"):
            break
        time.sleep(0.3)
    out("attempt", f"{attempt}: {reply} {t.query('SEQ:STAT:REAS?')}")
    if reply.startswith("DONE"):
        break
out("final", reply)
out("output", t.query("SEQ:OUTP?"))
t.close()
"#;

/// The KVH DUT link end to end: `run --virtual` with a virtual DUT writing KVH format B
/// frames, a sequence with `dut.link.kind = "kvh"` started over SCPI: the frames are decoded
/// (gyro Z, a rate in °/s), placed by their own time stamps, and the fitted SF holds the true
/// one within 3 u.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn pyvisa_runs_a_sequence_on_a_kvh_dut() {
    // Held to the end: the bench to this test alone, and the folder.
    let Some(t) = pyvisa_test("pyvisa_runs_a_sequence_on_a_kvh_dut").await else {
        return;
    };
    let d = t.dir.path();
    let seq = seq_toml(30.0, "").replace(
        "link = { kind = \"ascii\", path = \"/dev/null\", columns = \"t,rate\" }",
        "link = { kind = \"kvh\", path = \"/dev/null\", field = \"gyro_z\", \
         gyro_output = \"rate\", gyro_angle_unit = \"deg\", sample_rate_hz = 200.0 }",
    );
    assert!(seq.contains("kvh"), "{seq}");
    std::fs::write(d.join("kvh-seq.toml"), &seq).expect("kvh-seq.toml");
    let service = ScpiService::start(d, &with_dut(64, KVH_DUT)).await;
    let seq_path = d.join("kvh-seq.toml");
    let prefix = d.join("kvh-out");
    let out = service
        .client(
            &t,
            PYVISA_KVH_SCRIPT,
            &[seq_path.as_os_str(), prefix.as_os_str()],
            Duration::from_secs(400),
        )
        .await;
    assert_eq!(value(&out, "err_run"), "0,\"No error\"");
    let f = fields(value(&out, "final"));
    assert_eq!(f[..3], ["DONE", "3", "3"], "{f:?}");
    let output = std::path::PathBuf::from(value(&out, "output").trim_matches('"'));
    // As in pyvisa_runs_a_sequence_and_polls_it: u under 5 % (2.1e-5 and 6.7e-5 measured at a
    // load average of 11 to 14; 2.9e-3 and 1.3e-2 in runs whose reference had outlier
    // windows).
    fitted_sf(&output, "KVH DUT", 1.0005);
    let run = json(&output.join("run.json"));
    // 200 frames/s over the whole run (about 20 s): thousands decoded, next to none lost to
    // a bad CRC (a frame cut when the port was opened mid-stream at most).
    let lines = run["dut_lines"].as_u64().expect("dut_lines");
    let rejected = run["dut_lines_rejected"].as_u64().expect("rejected");
    println!("KVH DUT: {lines} frames decoded, {rejected} rejected");
    assert!(lines > 2000, "{lines} frames");
    assert!(
        rejected <= 2,
        "{rejected} rejected: {}",
        run["dut_rejections"]
    );
    assert_eq!(run["virtual_dut"]["scale_factor"], 1.0005);
    service.stop().await;
}
