//! The CAN link is lost while the table turns (issue 11's "vanish" scenario), with the
//! virtual bench and the service in processes of their own, as on a real bench: the bench's
//! slcan adapter vanishes (its pty closed, fault event `vanish` on `slcan`) while the service
//! turns the table at 10 °/s. Nothing the service sends reaches the drive any more, and
//! nothing the drive sends reaches the service.
//!
//! What must happen:
//! - `/status` says the drive is `lost` within the service's `heartbeat_timeout_s` (0.5 s)
//!   plus half of it for the TPDO silence, plus a poll;
//! - the drive, no longer hearing the master's heartbeat (100 ms, consumer time 300 ms),
//!   takes its own quick stop (0x6007 = quick stop) and the table comes to rest: the service
//!   could not have stopped it, its frames go nowhere;
//! - the quick stop is counted with reason `drive_lost`;
//! - on SIGTERM, the service cannot confirm the drive disabled: it exits with status 3, says
//!   so once, and does not log the stop timeout once per control cycle.
//!
//! The vanish lasts the 40 s; everything above happens within 3 s of its start and the
//! service has exited (SIGTERM 3 s after the start) long before the link comes back, so the
//! test does not wait for it.

use std::process::Command;
use std::time::{Duration, Instant};

use ratebench_system_tests::{
    Scrape, drain_for, field, free_port, http, merge, ramp_profile, ratebench_binary, spawn_logged,
    wait_for, write_bench_files,
};

/// When the slcan adapter vanishes, s after the bench started: time for the service to start,
/// boot the three nodes over SDO, check the KVH and ramp to 10 °/s (about 6 s on a quiet host).
const VANISH_AT_S: f64 = 16.0;
/// How long it stays away.
const VANISH_S: f64 = 40.0;

/// The sensors' timeouts of the written service configuration raised to 1 s (as the in-process
/// tests run, `TEST_TIMEOUTS`): on a loaded host the defaults (0.15 s) can stop the table
/// before the link goes. The drive's `heartbeat_timeout_s` (0.5 s), which this test measures,
/// is kept.
fn relax_sensor_timeouts(path: &std::path::Path) {
    let mut cfg: toml::Table = std::fs::read_to_string(path).unwrap().parse().unwrap();
    let over: toml::Table = "[service.channel_timeout_s]\ngyro = 1.0\ntangential = 1.0\ncentripetal = 1.0\nencoder = 1.0\n[service.control]\nestimate_timeout_s = 1.0\n"
        .parse()
        .unwrap();
    merge(&mut cfg, &over);
    assert_eq!(cfg["service"]["heartbeat_timeout_s"].as_float(), Some(0.5));
    std::fs::write(path, toml::to_string(&cfg).unwrap()).unwrap();
}

async fn status(addr: std::net::SocketAddr) -> serde_json::Value {
    http(addr, "GET", "/status", None, None)
        .await
        .expect("GET /status")
        .json()
        .expect("/status is JSON")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn slcan_link_lost_drive_stops_itself_service_exits_3() {
    let bin = ratebench_binary().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let profile = write_bench_files(dir.path(), 11).unwrap();
    let mut text = std::fs::read_to_string(&profile).unwrap();
    text.push_str(&format!(
        "\n[[events]]\nat_s = {VANISH_AT_S:.1}\ndevice = \"slcan\"\nfault = \"vanish\"\nduration_s = {VANISH_S:.1}\n"
    ));
    std::fs::write(&profile, text).unwrap();
    let svc = dir.path().join("service.toml");
    let p10 = ramp_profile(dir.path(), "p10.toml", 10.0);
    let (bench, bench_log) = spawn_logged(
        Command::new(&bin)
            .arg("virtual-bench")
            .arg("--config")
            .arg(&profile)
            .arg("--service-config")
            .arg(&svc),
        dir.path(),
    );
    wait_for(&bench_log, &["wrote"], Duration::from_secs(30));
    relax_sensor_timeouts(&svc);
    let port = free_port().unwrap();
    let addr = std::net::SocketAddr::from(([127, 0, 0, 1], port));
    let (mut service, service_log) = spawn_logged(
        Command::new(&bin)
            .arg("run")
            .arg("--config")
            .arg(&svc)
            .arg("--profile")
            .arg(&p10)
            .arg("--listen")
            .arg(addr.to_string()),
        dir.path(),
    );
    let spawned = Instant::now();
    let (t_enabled, _) = wait_for(
        &bench_log,
        &["bench: drive state", "OperationEnabled"],
        Duration::from_secs_f64(VANISH_AT_S),
    );
    println!(
        "drive in operation enabled {:.1} s after the service was started",
        t_enabled.duration_since(spawned).as_secs_f64()
    );
    // Turning, booted, before the link goes (the service hears of it a TPDO later).
    let mut before = status(addr).await;
    while before["drive_state"] != "operation_enabled"
        && t_enabled.elapsed() < Duration::from_secs(3)
    {
        tokio::time::sleep(Duration::from_millis(20)).await;
        before = status(addr).await;
    }
    assert_eq!(before["drive_state"], "operation_enabled", "{before}");
    assert_eq!(before["boot"]["ready"], true, "{before}");
    assert!(before["quick_stop"].is_null(), "{before}");
    // Until the vanish, the drive stays in operation enabled (a change before it is a stop
    // of the service's own, not the link's loss: named, with the service's reasons).
    let t_vanish = loop {
        let (t, l) = wait_for(
            &bench_log,
            &[""],
            Duration::from_secs_f64(VANISH_AT_S + 5.0),
        );
        if l.contains("slcan") && l.contains("vanished for") {
            break t;
        }
        if l.contains("bench: drive state") {
            let s = status(addr).await;
            let m = http(addr, "GET", "/metrics", None, None)
                .await
                .unwrap()
                .body;
            let stops: Vec<&str> = m
                .lines()
                .filter(|l| l.starts_with("ratebench_quick_stops_total") && !l.ends_with(" 0"))
                .collect();
            panic!(
                "the drive left operation enabled before the link vanished: {l}\n/status: {s}\nquick stops: {stops:?}"
            );
        }
    };
    assert!(
        t_vanish.duration_since(t_enabled) > Duration::from_secs(1),
        "the link vanished {:?} after the drive was enabled: not yet at 10 °/s",
        t_vanish.duration_since(t_enabled)
    );

    // The drive's own protection: its consumer heartbeat (300 ms) sees the master gone.
    let (t_qs, qs) = wait_for(
        &bench_log,
        &["bench: drive state", "QuickStopActive"],
        Duration::from_secs(3),
    );
    let rate = field(&qs, "rate_rad_s").unwrap_or_else(|| panic!("no rate in {qs}"));
    let (t_rest, rest) = wait_for(
        &bench_log,
        &["bench: table at rest"],
        Duration::from_secs(5),
    );

    // The service's view: `lost` within the heartbeat timeout (0.5 s) and its TPDO silence.
    let mut lost_at = None;
    let mut last = serde_json::Value::Null;
    while t_vanish.elapsed() < Duration::from_secs(3) {
        last = status(addr).await;
        if last["drive_state"] == "lost" {
            lost_at = Some(Instant::now());
            break;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let lost_at = lost_at.unwrap_or_else(|| panic!("/status never said lost: {last}"));
    let m = http(addr, "GET", "/metrics", None, None).await.unwrap();
    let scrape = Scrape::parse(&m.body).unwrap();
    let drive_lost = scrape.sum("ratebench_quick_stops_total", &[("reason", "drive_lost")]);
    let state_lost = scrape.get("ratebench_drive_state", &[("state", "lost")]);

    // SIGTERM, with the link still gone.
    let pid = service.0.id().to_string();
    let term = Instant::now();
    let killed = Command::new("kill").args(["-TERM", &pid]).status().unwrap();
    assert!(killed.success(), "kill -TERM {pid}");
    let logged = drain_for(&service_log, Duration::from_secs(6));
    let code = service.0.wait().unwrap();
    let exited = term.elapsed();
    let timeouts = logged
        .iter()
        .filter(|l| l.to_ascii_lowercase().contains("timed out"))
        .count();
    let unconfirmed = logged
        .iter()
        .filter(|l| l.contains("could not be confirmed disabled"))
        .count();
    let ms = |t: Instant| t.duration_since(t_vanish).as_secs_f64() * 1e3;
    println!(
        "slcan vanished at {rate:.4} rad/s: drive quick stop after {:.0} ms, table at rest after {:.0} ms ({:.4} rad/s), /status lost after {:.0} ms; SIGTERM: exit {code} after {:.0} ms, {timeouts} line(s) with \"timed out\", {unconfirmed} with \"could not be confirmed disabled\"",
        ms(t_qs),
        ms(t_rest),
        field(&rest, "rate_rad_s").unwrap_or(f64::NAN),
        ms(lost_at),
        exited.as_secs_f64() * 1e3
    );
    assert!(
        (rate - 10f64.to_radians()).abs() < 0.02,
        "not at 10 °/s when the link vanished: {rate} rad/s"
    );
    // Consumer time 300 ms after the last heartbeat (at most 100 ms before the vanish); 100 ms
    // for the pty and the log pipe.
    assert!(
        t_qs.duration_since(t_vanish) <= Duration::from_millis(400),
        "the drive's quick stop after {:?}",
        t_qs.duration_since(t_vanish)
    );
    assert!(
        t_rest.duration_since(t_qs) <= Duration::from_secs(1),
        "at rest {:?} after the quick stop",
        t_rest.duration_since(t_qs)
    );
    // heartbeat_timeout_s = 0.5 s, the TPDO silence is half of it, and 0.3 s for the poll
    // and the loaded host.
    assert!(
        lost_at.duration_since(t_vanish) <= Duration::from_millis(800),
        "/status lost after {:?}",
        lost_at.duration_since(t_vanish)
    );
    assert!(
        drive_lost >= 1.0,
        "no quick stop with reason drive_lost: {drive_lost}"
    );
    assert_eq!(
        state_lost,
        Some(1.0),
        "ratebench_drive_state{{state=\"lost\"}}"
    );
    assert_eq!(
        code.code(),
        Some(3),
        "exit status: {code}; log:\n{}",
        logged.join("\n")
    );
    assert!(
        exited < Duration::from_secs(5),
        "the service took {exited:?} to exit"
    );
    assert_eq!(
        unconfirmed,
        1,
        "\"could not be confirmed disabled\" once: log:\n{}",
        logged.join("\n")
    );
    assert!(
        timeouts <= 3,
        "the stop timeout logged {timeouts} times:\n{}",
        logged.join("\n")
    );
    drop(bench);
}
