//! The HTTP side of `ratebench run --virtual`, over real TCP: `/metrics` in the Prometheus text
//! format (checked with `promtool check metrics`, the reference tool), `/status`, `/profile`,
//! `/stop`, and the access rules: loopback only without a token, a token required elsewhere,
//! refused requests answered 401 and counted.

use std::time::Duration;

use sha2::Digest as _;

use ratebench_service::ServiceError;
use ratebench_system_tests::{
    BusFrame, DEG_PER_S, DRIVE_NODE, HarnessError, System, SystemOptions, exclusive, find_tool,
    http, std_id,
};

const PROMTOOL_INSTALL: &str = "apt-get install -y --no-install-recommends prometheus";

/// A live scrape, after the table has moved, passes `promtool check metrics` (no errors, no
/// lint warnings), carries every family the service documents with its type, and the values
/// agree with `/status`.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn metrics_scrape_passes_promtool_and_agrees_with_status() {
    let test = "metrics_scrape_passes_promtool_and_agrees_with_status";
    let _x = exclusive().await;
    let sys = System::start_running(SystemOptions::new(41)).await;
    sys.post_profile(r#"{"unit":"deg","segment":[{"kind":"constant","rate":10.0}]}"#)
        .await
        .expect("POST /profile");
    tokio::time::sleep(Duration::from_secs(1)).await;
    let raw = sys.get("/metrics").await.expect("GET /metrics");
    // /status and /metrics are two reads of a state that changes every 10 ms: a channel on the
    // edge (the accelerometers at low rates) may change in between; it is compared where the
    // reads before and after the scrape agree.
    let status = sys.status().await.expect("status");
    let scrape = sys.scrape().await.expect("scrape");
    let status_after = sys.status().await.expect("status");
    sys.stop(Duration::from_secs(15)).await.expect("stop");

    assert_eq!(raw.status, 200);
    assert!(
        raw.header("content-type")
            .is_some_and(|c| c.starts_with("text/plain") && c.contains("version=0.0.4")),
        "content type {:?}",
        raw.header("content-type")
    );
    for (name, kind) in [
        ("ratebench_rate_radians_per_second", "gauge"),
        ("ratebench_rate_uncertainty_radians_per_second", "gauge"),
        ("ratebench_channel_weight_ratio", "gauge"),
        ("ratebench_channel_state", "gauge"),
        ("ratebench_link_frames_total", "counter"),
        ("ratebench_link_crc_errors_total", "counter"),
        ("ratebench_quick_stops_total", "counter"),
        ("ratebench_control_loop_period_seconds", "histogram"),
        ("ratebench_control_compute_seconds", "histogram"),
        ("ratebench_control_deadline_misses_total", "counter"),
        ("ratebench_http_requests_rejected_total", "counter"),
    ] {
        assert_eq!(
            scrape.types.get(name).map(String::as_str),
            Some(kind),
            "# TYPE of {name}"
        );
    }
    // Histogram buckets from 10 µs.
    assert!(
        scrape
            .get(
                "ratebench_control_compute_seconds_bucket",
                &[("le", "0.00001")]
            )
            .is_some(),
        "no 10 µs bucket"
    );
    // Frames flowed on both links.
    for link in ["kvh", "can0"] {
        let n = scrape
            .get("ratebench_link_frames_total", &[("link", link)])
            .unwrap_or(0.0);
        assert!(n > 500.0, "{link}: {n} frames after > 1 s");
    }
    // The fused rate (gauge, rad/s) is the table's 10 °/s, as /status says (both are the
    // estimator's latest window: within the rate's 1e-3 rad/s of tracking error).
    let rate = scrape
        .get("ratebench_rate_radians_per_second", &[])
        .unwrap_or(f64::NAN);
    let status_rate = status["rate_rad_s"].as_f64().unwrap_or(f64::NAN);
    assert!(
        (rate - 10.0 * DEG_PER_S).abs() < 2e-3 && (status_rate - 10.0 * DEG_PER_S).abs() < 2e-3,
        "metric {rate}, /status {status_rate}, expected 10 °/s = {}",
        10.0 * DEG_PER_S
    );
    // One state per channel.
    for ch in ["gyro", "tangential", "centripetal", "encoder"] {
        let ones = scrape.sum("ratebench_channel_state", &[("channel", ch)]);
        assert_eq!(ones, 1.0, "{ch}: {ones} states set");
        let st = status["channels"][ch]["state"].as_str().unwrap_or("?");
        if status_after["channels"][ch]["state"] != st {
            continue;
        }
        assert_eq!(
            scrape.get("ratebench_channel_state", &[("channel", ch), ("state", st)]),
            Some(1.0),
            "{ch}: /status says {st}"
        );
    }
    assert_eq!(
        scrape.get("ratebench_drive_state", &[("state", "operation_enabled")]),
        Some(1.0)
    );

    let Some(promtool) = find_tool(test, "promtool", PROMTOOL_INSTALL) else {
        return;
    };
    let mut child = tokio::process::Command::new(&promtool)
        .args(["check", "metrics"])
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap_or_else(|e| panic!("cannot run {}: {e}", promtool.display()));
    {
        use tokio::io::AsyncWriteExt;
        let mut stdin = child.stdin.take().expect("stdin was piped");
        stdin
            .write_all(raw.body.as_bytes())
            .await
            .expect("feeding promtool");
    }
    let out = child.wait_with_output().await.expect("promtool's output");
    let said = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        out.status.success() && said.trim().is_empty(),
        "promtool check metrics ({}):\n{said}",
        out.status
    );
}

/// `/status` over HTTP describes the run; `POST /profile` changes it (and a bad one is refused
/// with 400 and counted, the run unchanged); `POST /stop` ramps the table to rest.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn status_profile_and_stop_over_http() {
    let _x = exclusive().await;
    let sys = System::start_running(SystemOptions::new(42)).await;
    let s = sys.status().await.expect("status");
    for key in [
        "rate_rad_s",
        "uncertainty_rad_s",
        "reference_rad_s",
        "channels",
        "drive_state",
        "profile",
        "quick_stop",
        "armed",
        "stopping",
    ] {
        assert!(s.get(key).is_some(), "/status has no {key}: {s}");
    }
    assert!(
        s["uncertainty_rad_s"]
            .as_f64()
            .is_some_and(|u| u > 0.0 && u < 1e-3),
        "{s}"
    );

    let accepted = sys
        .post(
            "/profile",
            r#"{"unit":"deg","segment":[{"kind":"ramp","rate":5.0,"accel":50.0,"duration":30.0}]}"#,
        )
        .await
        .expect("POST /profile");
    assert_eq!(accepted.status, 202, "{}", accepted.body);
    let at_rate = sys
        .wait_status(Duration::from_secs(5), |s| {
            s["profile"]["kind"] == "ramp"
                && s["reference_rad_s"]
                    .as_f64()
                    .is_some_and(|r| (r - 5.0 * DEG_PER_S).abs() < 1e-9)
                && s["rate_rad_s"]
                    .as_f64()
                    .is_some_and(|r| (r - 5.0 * DEG_PER_S).abs() < 2e-3)
        })
        .await
        .expect("status");
    assert!(at_rate.is_some(), "/status never showed the ramp's 5 °/s");

    // Refused: not JSON, an unknown segment kind, a bad value.
    for (body, what) in [
        ("{not json", "malformed JSON"),
        (
            r#"{"segment":[{"kind":"spin","rate":1.0}]}"#,
            "unknown kind",
        ),
        (
            r#"{"segment":[{"kind":"sinusoid","amplitude":1.0,"frequency_hz":-2.0}]}"#,
            "negative frequency",
        ),
    ] {
        let r = sys.post("/profile", body).await.expect("POST /profile");
        assert_eq!(r.status, 400, "{what}: {} {}", r.status, r.body);
        assert!(!r.body.trim().is_empty(), "{what}: a 400 without a reason");
    }
    let scrape = sys.scrape().await.expect("scrape");
    assert_eq!(
        scrape.get(
            "ratebench_http_requests_rejected_total",
            &[("reason", "bad_request")]
        ),
        Some(3.0)
    );
    let s = sys.status().await.expect("status");
    assert_eq!(
        s["profile"]["kind"], "ramp",
        "a refused profile replaced the running one: {s}"
    );
    let p = sys.get("/profile").await.expect("GET /profile");
    p.expect_status(200, "GET /profile").expect("GET /profile");
    let p = p.json().expect("GET /profile");
    assert_eq!(p["segment"][0]["kind"], "ramp", "{p}");
    assert_eq!(p["segment"][0]["duration"], 30.0, "{p}");

    let r = sys.post("/stop", "").await.expect("POST /stop");
    assert_eq!(r.status, 202, "{}", r.body);
    let rest = sys
        .wait_status(Duration::from_secs(5), |s| {
            s["reference_rad_s"] == 0.0 && s["rate_rad_s"].as_f64().is_some_and(|r| r.abs() < 1e-3)
        })
        .await
        .expect("status");
    let stopped = sys.stop(Duration::from_secs(15)).await.expect("stop");
    assert!(rest.is_some(), "POST /stop did not bring the table to rest");
    assert!(
        stopped.last.omega_rad_s.abs() < 3e-3,
        "the table at {} rad/s at the end",
        stopped.last.omega_rad_s
    );
    assert_eq!(
        stopped.report.quick_stops, 0,
        "{:?}",
        stopped.report.quick_stop_reasons
    );
}

/// Off loopback without a token the service does not start: the configuration is refused
/// (`service.token`) and, given a non-loopback listener anyway, `run` refuses it and nothing
/// answers on it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn non_loopback_without_a_token_refuses_to_start() {
    let _x = exclusive().await;
    let by_config = System::start(SystemOptions::new(43).service("listen = \"0.0.0.0:0\"")).await;
    match by_config {
        Err(HarnessError::Service(ServiceError::Config(e))) => {
            let msg = e.to_string();
            assert!(msg.contains("service.token"), "{msg}");
        }
        Err(other) => panic!("expected a refusal naming service.token, got {other}"),
        Ok(_) => panic!("the service accepted listen = 0.0.0.0 without a token"),
    }

    let mut options = SystemOptions::new(43);
    options.bind = std::net::SocketAddr::from(([0, 0, 0, 0], 0));
    let sys = System::start(options).await.expect("start");
    let addr = sys.addr;
    let mut ended = false;
    for _ in 0..100 {
        if sys.service_ended() {
            ended = true;
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let answer = http(addr, "GET", "/status", None, None).await;
    let result = sys.stop(Duration::from_secs(5)).await;
    assert!(
        ended,
        "the service is still running on a non-loopback listener without a token"
    );
    match result {
        Err(HarnessError::Service(e)) => {
            assert!(e.to_string().contains("service.token"), "{e}");
        }
        other => panic!("expected a refusal naming service.token, got {other:?}"),
    }
    assert!(
        answer.is_err(),
        "something answered on {addr}: {:?}",
        answer.map(|r| r.status)
    );
}

/// Bound to every interface with a token: a request without it, or with a wrong one, gets 401
/// (with `WWW-Authenticate: Bearer`) and is counted in
/// `ratebench_http_requests_rejected_total{reason="unauthorized"}`; with it, the API answers.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn with_a_token_requests_without_it_get_401_and_are_counted() {
    let _x = exclusive().await;
    let token = "s3cret-system-test";
    let mut options = SystemOptions::new(44).service(&format!("token = \"{token}\""));
    options.bind = std::net::SocketAddr::from(([0, 0, 0, 0], 0));
    let sys = System::start(options).await.expect("start");
    let addr = sys.addr;
    tokio::time::sleep(Duration::from_millis(300)).await;
    assert!(!sys.service_ended(), "the service ended with a token set");
    let none = http(addr, "GET", "/status", None, None).await.expect("GET");
    let wrong = http(addr, "GET", "/metrics", Some("not-the-token"), None)
        .await
        .expect("GET");
    let post = http(addr, "POST", "/stop", None, Some(""))
        .await
        .expect("POST");
    let ok = http(addr, "GET", "/status", Some(token), None)
        .await
        .expect("GET");
    let metrics = http(addr, "GET", "/metrics", Some(token), None)
        .await
        .expect("GET");
    let stopped = sys.stop(Duration::from_secs(15)).await.expect("stop");
    for (r, what) in [
        (&none, "no token"),
        (&wrong, "wrong token"),
        (&post, "POST without"),
    ] {
        assert_eq!(r.status, 401, "{what}: {} {}", r.status, r.body);
        assert_eq!(r.header("www-authenticate"), Some("Bearer"), "{what}");
    }
    assert_eq!(ok.status, 200, "{}", ok.body);
    assert!(ok.json().is_ok(), "{}", ok.body);
    assert_eq!(metrics.status, 200);
    let scrape = ratebench_system_tests::Scrape::parse(&metrics.body).expect("parse");
    assert_eq!(
        scrape.get(
            "ratebench_http_requests_rejected_total",
            &[("reason", "unauthorized")]
        ),
        Some(3.0),
        "{}",
        metrics.body
    );
    // The refused POST /stop did nothing.
    assert_eq!(stopped.report.quick_stops, 0);
}

/// Stopping is final: after the shutdown request (the `shutdown` future, as SIGTERM triggers
/// it) at 10 °/s, `POST /profile` with a ramp to 5 rad/s is refused with 409 naming the
/// shutdown, every time it is tried during the stop; the table decelerates to rest under the
/// 5 rad/s² limit of `DEFAULT_SERVICE` (+ 5 % over any 50 ms, as in
/// `controlled_stop_decelerates_under_the_acceleration_limit`), never faster than 10 °/s, and
/// the drive ends disabled. (Before the fix the ramp got 202 and the table ran up to 5 rad/s.)
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_profile_posted_during_the_shutdown_stop_is_refused() {
    let _x = exclusive().await;
    let mut sys = System::start_running(SystemOptions::new(47)).await;
    sys.post_profile(r#"{"unit":"deg","segment":[{"kind":"constant","rate":10.0}]}"#)
        .await
        .expect("POST /profile");
    let at_rate = sys
        .wait_status(Duration::from_secs(5), |s| {
            s["rate_rad_s"]
                .as_f64()
                .is_some_and(|r| (r - 10.0 * DEG_PER_S).abs() < 2e-3)
        })
        .await
        .expect("status");
    assert!(at_rate.is_some(), "the table never reached 10 °/s");
    sys.request_stop();
    // Within the limits (10 rad/s, 5 rad/s²): refused only because the service is stopping.
    let ramp = r#"{"segment":[{"kind":"ramp","rate":5.0,"accel":5.0,"duration":30.0}]}"#;
    let mut refused = 0;
    let mut saw_stopping = false;
    // Tried until the service has ended (the API closes with it).
    while !sys.service_ended() {
        let Ok(r) = sys.post("/profile", ramp).await else {
            break;
        };
        assert_eq!(r.status, 409, "POST /profile during the stop: {}", r.body);
        assert!(r.body.contains("stopping"), "{}", r.body);
        refused += 1;
        if let Ok(s) = sys.status().await {
            saw_stopping |= s["stopping"] == true;
            assert!(
                s["reference_rad_s"]
                    .as_f64()
                    .is_some_and(|r| r <= 10.0 * DEG_PER_S + 1e-9),
                "the reference rose during the stop: {s}"
            );
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let stopped = sys.stop(Duration::from_secs(15)).await.expect("stop");
    let v: Vec<(f64, f64)> = stopped
        .truth
        .iter()
        .map(|s| (s.state.true_time_s, s.state.omega_rad_s))
        .collect();
    let top = v
        .iter()
        .rposition(|p| (p.1 - 10.0 * DEG_PER_S).abs() < 0.005)
        .expect("the table at 10 °/s");
    let fastest = v[top..].iter().map(|p| p.1.abs()).fold(0.0, f64::max);
    let mut steepest = 0.0f64;
    for w in v[top..].windows(50) {
        let (a, b) = (w[0], w[w.len() - 1]);
        steepest = steepest.max(-(b.1 - a.1) / (b.0 - a.0));
    }
    println!(
        "shutdown stop: {refused} profiles refused (409), fastest {fastest:.4} rad/s after the \
         top, steepest 50 ms deceleration {steepest:.3} rad/s², end {:.5} rad/s",
        stopped.last.omega_rad_s
    );
    assert!(refused >= 3, "only {refused} requests made during the stop");
    assert!(saw_stopping, "/status never said stopping");
    assert!(
        fastest < 10.0 * DEG_PER_S + 0.005,
        "the table ran up to {fastest} rad/s during the stop"
    );
    assert!(stopped.report.drive_disabled, "{:?}", stopped.report);
    assert!(stopped.last.omega_rad_s.abs() < 0.003, "{:?}", stopped.last);
    assert!(
        steepest <= 5.0 * 1.05,
        "the table decelerated at {steepest:.3} rad/s² over 50 ms, above the 5 rad/s² limit"
    );
}

/// `clients` concurrent clients polling `/status` and `/metrics` back to back on `addr` for
/// `phase`: the responses they got.
async fn poll_for(addr: std::net::SocketAddr, clients: u64, phase: Duration) -> u64 {
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let mut pollers = Vec::new();
    for i in 0..clients {
        let stop = stop.clone();
        pollers.push(tokio::spawn(async move {
            let mut n = 0u64;
            while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                let path = if (i + n).is_multiple_of(2) {
                    "/status"
                } else {
                    "/metrics"
                };
                if http(addr, "GET", path, None, None).await.is_ok() {
                    n += 1;
                }
            }
            n
        }));
    }
    tokio::time::sleep(phase).await;
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let mut served = 0;
    for p in pollers {
        served += p.await.unwrap_or(0);
    }
    served
}

/// What the drive's watch on the master saw, from the bench's bus (each frame at the instant
/// it went on the bus): the drive's EMCYs (code, s from the first frame) and, for each error
/// EMCY, the master's last heartbeat gap before it; the longest gaps of the master's
/// heartbeat, of the SYNC (the control loop's own sending) and of the drive's own heartbeat
/// (its task's timer: a gap there is the bench's runtime held up, not the service). A heartbeat gap on the
/// bus above the consumer time (300 ms) means the master (or the adapter) lapsed; none, with an
/// EMCY 0x8130, means the drive misjudged.
fn master_watch(bus: &[BusFrame]) -> String {
    let Some(t0) = bus.first().map(|f| f.at) else {
        return "bus: no frame".into();
    };
    let secs = |at: std::time::Instant| (at - t0).as_secs_f64();
    let mut heartbeats = Vec::new();
    let mut syncs = Vec::new();
    let mut own = Vec::new();
    let mut emcys = Vec::new();
    for f in bus {
        match std_id(&f.frame) {
            Some(0x77F) => heartbeats.push(f.at),
            Some(0x080) => syncs.push(f.at),
            Some(id) if u32::from(id) == 0x700 + DRIVE_NODE => own.push(f.at),
            Some(id) if u32::from(id) == 0x80 + DRIVE_NODE => {
                let d = embedded_can::Frame::data(&f.frame);
                if d.len() >= 2 {
                    emcys.push((u16::from_le_bytes([d[0], d[1]]), f.at));
                }
            }
            _ => {}
        }
    }
    let longest = |ts: &[std::time::Instant]| {
        ts.windows(2)
            .map(|w| (w[1] - w[0], secs(w[0])))
            .max_by(|a, b| a.0.cmp(&b.0))
            .map_or("none".to_string(), |(g, at)| {
                format!("{:.1} ms at {at:.3} s", g.as_secs_f64() * 1e3)
            })
    };
    let mut out = format!(
        "bus: master heartbeats {}, longest gap {}; SYNCs {}, longest gap {}; the drive's \
         heartbeats {}, longest gap {}; drive EMCYs:",
        heartbeats.len(),
        longest(&heartbeats),
        syncs.len(),
        longest(&syncs),
        own.len(),
        longest(&own)
    );
    // The master's lapses (heartbeat gaps above the consumer time), and how many of them the
    // drive's own heartbeat shares (a gap of it above 200 ms overlapping): those are the
    // whole runtime held up; the rest are the service's sending alone.
    let lapses: Vec<_> = heartbeats
        .windows(2)
        .filter(|w| w[1] - w[0] > Duration::from_millis(300))
        .collect();
    let shared = lapses
        .iter()
        .filter(|m| {
            own.windows(2)
                .any(|o| o[1] - o[0] > Duration::from_millis(200) && o[0] < m[1] && m[0] < o[1])
        })
        .count();
    out.push_str(&format!(
        " master lapses {} (the drive's heartbeat lapsed too in {shared}):",
        lapses.len()
    ));
    // Each lapse: its length, and the longest gap of the drive's heartbeat and of the SYNC
    // that overlaps it, ms.
    let overlapping = |ts: &[std::time::Instant], m: &[std::time::Instant]| {
        ts.windows(2)
            .filter(|o| o[0] < m[1] && m[0] < o[1])
            .map(|o| (o[1] - o[0]).as_secs_f64() * 1e3)
            .fold(0.0, f64::max)
    };
    for m in &lapses {
        out.push_str(&format!(
            " {:.0}/{:.0}/{:.0}",
            (m[1] - m[0]).as_secs_f64() * 1e3,
            overlapping(&own, m),
            overlapping(&syncs, m)
        ));
    }
    out.push(';');
    for (code, at) in &emcys {
        out.push_str(&format!(" {code:#06x} at {:.3} s", secs(*at)));
        if *code != 0 {
            let before: Vec<_> = heartbeats.iter().filter(|h| *h <= at).collect();
            if let Some(last) = before.last() {
                let gap = before
                    .len()
                    .checked_sub(2)
                    .map(|i| (**last - *before[i]).as_secs_f64() * 1e3);
                out.push_str(&format!(
                    " (last heartbeat {:.1} ms before, after a gap of {gap:.1?} ms)",
                    (*at - **last).as_secs_f64() * 1e3
                ));
            }
        }
    }
    if emcys.is_empty() {
        out.push_str(" none");
    }
    out
}

/// Readers never stall the loop: with a profile at the size limit (65 536 segments, 2.7 MB of
/// JSON), 30 s without pollers, then 30 s with 200 concurrent clients polling `/status` (the
/// summary the loop publishes) and `/metrics` back to back: no quick stop in either, and the
/// deadline misses with the pollers within 1.5 times those without (plus 100, for a 2-core
/// machine shared with other work: the defect this guards against gave thousands, below). `GET /profile` gives the profile's bytes, whose length
/// and SHA-256 are the summary's.
///
/// Before `/status` carried a summary (each serialised the whole profile), measured (two runs)
/// 213 and 802 misses quiet, 2 074 and 2 032 with pollers, and 1 quick stop (`no_estimate`).
///
/// The loop runs under `SCHED_FIFO` (`control.realtime_priority = 20`) when the process may
/// (root or `CAP_SYS_NICE`, probed with util-linux's `chrt`), as a bench PC would run it: the
/// pollers (in this process, on the same 2 cores) then take CPU time from the other threads,
/// not from the loop. Without it, on a 2-core machine already loaded (load 8 to 12), the
/// pollers take the cores from a loop of ordinary priority, and the bound is 4 times plus 100
/// (measured: 673 misses quiet, 2 015 with the pollers, 18 764 responses; with `SCHED_FIFO`:
/// 31 and 66). The margin was 30 with `SCHED_FIFO` until a fresh-clone CI run on 2026-12-17
/// (load 1.6-1.9, the CI's own build and tests) gave 52 with the pollers against 4 without,
/// with no quick stop; idle on the same machine it gave 10/2 and 6/2, and 37/34 the session
/// before; with a release build running beside it (load 3), 275/12, which fails either way.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn pollers_do_not_stall_the_loop_with_a_profile_at_the_size_limit() {
    let _x = exclusive().await;
    let realtime = std::process::Command::new("chrt")
        .args(["-f", "20", "true"])
        .output()
        .is_ok_and(|o| o.status.success());
    let mut service = "max_profile_bytes = 3145728\n".to_string();
    if realtime {
        service.push_str("[control]\nrealtime_priority = 20\n");
    } else {
        println!("SCHED_FIFO not permitted (chrt -f 20 failed): the loop at ordinary priority");
    }
    let sys = System::start_running(SystemOptions::new(48).service(&service)).await;
    let seg = r#"{"kind":"constant","rate":0.1,"duration":1}"#;
    let profile = format!(r#"{{"segment":[{}]}}"#, vec![seg; 65_536].join(","));
    let r = sys.post("/profile", &profile).await.expect("POST /profile");
    let watch = || master_watch(&sys.bus.as_ref().map(|b| b.all()).unwrap_or_default());
    assert_eq!(r.status, 202, "{}; {}", r.body, watch());
    let summary = sys.status().await.expect("status")["profile"].clone();
    let served_profile = sys.get("/profile").await.expect("GET /profile");
    assert_eq!(summary["segments"], 65_536, "{summary}");
    assert_eq!(summary["bytes"], served_profile.body.len(), "{summary}");
    let digest: String = sha2::Sha256::digest(served_profile.body.as_bytes())
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect();
    assert_eq!(summary["sha256"], digest, "{summary}");
    let phase = Duration::from_secs(30);
    let misses = |s: &ratebench_system_tests::Scrape| {
        s.get("ratebench_control_deadline_misses_total", &[])
            .unwrap_or(f64::NAN)
    };
    let quick = |s: &ratebench_system_tests::Scrape| s.sum("ratebench_quick_stops_total", &[]);
    let s0 = sys.scrape().await.expect("scrape");
    tokio::time::sleep(phase).await;
    let s1 = sys.scrape().await.expect("scrape");
    // The pollers are other programs on the bench PC: they run on their own thread and
    // runtime, not on the workers that carry the service's links.
    let addr = sys.addr;
    let pollers = std::thread::spawn(move || {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .expect("the pollers' runtime");
        rt.block_on(poll_for(addr, 200, phase))
    });
    let served = tokio::task::spawn_blocking(move || pollers.join())
        .await
        .expect("join")
        .expect("the pollers' thread");
    let s2 = sys.scrape().await.expect("scrape");
    let (quiet, busy) = (misses(&s1) - misses(&s0), misses(&s2) - misses(&s1));
    println!(
        "size-limit profile (SCHED_FIFO: {realtime}): deadline misses {quiet} in 30 s without \
         pollers, {busy} in 30 s with 200 pollers ({served} responses); quick stops {} then {}",
        quick(&s1) - quick(&s0),
        quick(&s2) - quick(&s1)
    );
    let stopped = sys.stop(Duration::from_secs(15)).await.expect("stop");
    println!("quick stops: {:?}", stopped.report.quick_stop_reasons);
    let bus = master_watch(&stopped.bus);
    println!("{bus}");
    assert_eq!(quick(&s2), 0.0, "quick stops during the run; {bus}");
    assert!(served > 200, "the pollers were served only {served} times");
    let (factor, plus) = if realtime { (1.5, 100.0) } else { (4.0, 100.0) };
    assert!(
        busy <= factor * quiet + plus,
        "deadline misses {busy} with pollers, {quiet} without (bound {factor} × + {plus}, \
         SCHED_FIFO: {realtime})"
    );
}

/// Half-open and slow connections are closed (`service.http_read_timeout_ms = 500`): a
/// header sent in half, then dribbled a byte every 100 ms (slowloris), is cut within the
/// timeout of its first byte; a `POST /profile` whose body stops short gets 408. Each is
/// counted with `reason="timeout"`, and the API still answers.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn half_sent_headers_and_bodies_are_cut_after_the_read_timeout() {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let _x = exclusive().await;
    let sys =
        System::start_running(SystemOptions::new(49).service("http_read_timeout_ms = 500")).await;
    let mut conn = tokio::net::TcpStream::connect(sys.addr)
        .await
        .expect("connect");
    let start = std::time::Instant::now();
    conn.write_all(format!("GET /status HTTP/1.1\r\nHost: {}\r\n", sys.addr).as_bytes())
        .await
        .expect("half a header");
    // Dribble: one header byte every 100 ms, until the service closes the connection.
    let mut got = Vec::new();
    let closed_after = loop {
        let mut buf = [0u8; 512];
        match tokio::time::timeout(Duration::from_millis(100), conn.read(&mut buf)).await {
            Ok(Ok(0)) | Ok(Err(_)) => break start.elapsed(),
            Ok(Ok(n)) => got.extend_from_slice(&buf[..n]),
            Err(_) => {
                if conn.write_all(b"X").await.is_err() {
                    break start.elapsed();
                }
            }
        }
        assert!(
            start.elapsed() < Duration::from_secs(10),
            "the half-sent header was still open after 10 s"
        );
    };
    println!(
        "half-sent header closed after {:.3} s (timeout 0.5 s); it got {:?}",
        closed_after.as_secs_f64(),
        String::from_utf8_lossy(&got)
    );
    assert!(
        closed_after >= Duration::from_millis(450) && closed_after < Duration::from_secs(3),
        "closed after {closed_after:?}, timeout 500 ms"
    );
    assert!(
        !String::from_utf8_lossy(&got).contains("200 OK"),
        "a half-sent header was answered"
    );

    // A body that stops short.
    let mut conn = tokio::net::TcpStream::connect(sys.addr)
        .await
        .expect("connect");
    conn.write_all(
        format!(
            "POST /profile HTTP/1.1\r\nHost: {}\r\nContent-Type: application/json\r\n\
             Content-Length: 100\r\nConnection: close\r\n\r\n{{\"segment\":",
            sys.addr
        )
        .as_bytes(),
    )
    .await
    .expect("half a body");
    let mut answer = Vec::new();
    let read = tokio::time::timeout(Duration::from_secs(10), conn.read_to_end(&mut answer)).await;
    let answer = String::from_utf8_lossy(&answer).into_owned();
    assert!(read.is_ok(), "the half-sent body was still open after 10 s");
    assert!(answer.starts_with("HTTP/1.1 408"), "{answer}");
    assert!(answer.contains("http_read_timeout_ms"), "{answer}");

    let scrape = sys.scrape().await.expect("scrape");
    let status = sys.get("/status").await.expect("GET /status");
    sys.stop(Duration::from_secs(15)).await.expect("stop");
    assert_eq!(
        scrape.get(
            "ratebench_http_requests_rejected_total",
            &[("reason", "timeout")]
        ),
        Some(2.0),
        "{}",
        scrape.text
    );
    assert_eq!(status.status, 200, "{}", status.body);
}
