//! The closed loop of `ratebench run --virtual` with the virtual bench's CANopen nodes (encoder,
//! accelerometer, drive) on a real SocketCAN interface, and the service's CAN link on it through
//! socketcan's tokio socket: 10 °/s for a short time, the true rate within the bounds of
//! `system_loop.rs` (whose module docs derive them: the cogging's ~4e-4 rad/s against the
//! loop's gain; the transport, SocketCAN instead of slcan over a pty, only shortens the delay).
//!
//! Needs a vcan interface, so it is `#[ignore]`d by default; name it in `RATEBENCH_VCAN_IF`:
//!
//! ```text
//! sudo modprobe vcan && sudo ip link add dev vcan0 type vcan && sudo ip link set up vcan0
//! RATEBENCH_VCAN_IF=vcan0 cargo test -p ratebench-system-tests --test vcan_loop -- --ignored
//! ```
//!
//! With `--ignored` but without `RATEBENCH_VCAN_IF` it prints `SKIPPED: ...` and returns, unless
//! `RATEBENCH_REQUIRE_TOOLS=1`, which makes that a failure (CI and the VM runner set it).
//!
//! What the binary needs where it runs (`tests/vcan/run.sh`'s VM): the vcan interface, loopback
//! up (the API listens on 127.0.0.1), a writable temporary folder (`TMPDIR`, for the bench's
//! files, which are compiled in, and the IMU's pty link) and ptys (`/dev/ptmx` with devpts
//! mounted on `/dev/pts`: the KVH IMU is on a pty). No ratebench executable, no source tree.
//!
//! In the VM (`RATEBENCH_VCAN_EMULATED` set by its init), the machine is emulated in software:
//! measured there, the 1 kHz control loop ran at about 550 Hz with thousands of deadline misses
//! and samples arrived late. What the test shows there is that the SocketCAN path closes the
//! loop (drive enabled over vcan, the table held at 10 °/s, no quick stop, a controlled stop),
//! not the bench's precision, which `system_loop.rs` shows on the host: so the bounds are wider
//! (mean error 5e-3, RMS 1.5e-2 rad/s: 3 % and 9 % of the rate) and the uncertainty trip is
//! raised to 0.05 rad/s, since a late window is a wide one.
//!
//! The service boots every node over SDO on the vcan interface before it enables the drive
//! (`DEFAULT_SERVICE` has `[service.can] master`, so the bench's nodes get their
//! `[[service.can.node]]` setups: identity checked, PDOs, heartbeats, 0x1016, 0x6007, 0x6060
//! written and read back, NMT start, operational heartbeat): the test asserts each node
//! `configured` and `operational` in `/status.boot`, and prints its SDO round trips and time.
//!
//! The bench's nodes use CANopen identifiers of node-IDs 1, 5 and 6 (NMT 0x000, SYNC 0x080,
//! PDOs 0x181..0x286, EMCY 0x081..0x086, heartbeats 0x701..0x706): run it alone on its
//! interface (`--test-threads=1`, one binary at a time, as the VM runner does), not beside
//! another CANopen master.

use std::time::{Duration, Instant};

use ratebench_devices::CanBusChoice;
use ratebench_system_tests::{DEG_PER_S, System, SystemOptions, exclusive, mean_rms, skip_or_fail};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[ignore = "needs a vcan interface: set RATEBENCH_VCAN_IF, run with --ignored"]
async fn vcan_closed_loop_tracks_10_deg_per_s() {
    let test = "vcan_closed_loop_tracks_10_deg_per_s";
    let ifname = match std::env::var("RATEBENCH_VCAN_IF") {
        Ok(name) if !name.trim().is_empty() => name.trim().to_owned(),
        _ => {
            skip_or_fail(
                test,
                "RATEBENCH_VCAN_IF is not set (name a vcan interface, e.g. vcan0)",
            );
            return;
        }
    };
    let _x = exclusive().await;
    let emulated = std::env::var_os("RATEBENCH_VCAN_EMULATED").is_some();
    let (mean_bound, rms_bound) = if emulated {
        (5e-3, 1.5e-2)
    } else {
        (1e-3, 2e-3)
    };
    let mut options = SystemOptions::new(71);
    if emulated {
        // The emulated machine ran the bench's physics at about a sixth of real time (3.6 s
        // in 22.9 s), and the nodes answered SDO that late: with the default 500 ms timeout,
        // node 1 timed out on 0x1016 and a retried write's late reply met node 6's read back.
        options = options.service(
            "[control]\nmax_uncertainty_rad_s = 0.05\n[can]\nsdo_timeout_ms = 3000\nboot_timeout_s = 60.0\n",
        );
    }
    options.can = CanBusChoice::Socketcan(ifname.clone());
    let sys = System::start(options)
        .await
        .unwrap_or_else(|e| panic!("start the service with the nodes on {ifname}: {e}"));
    let running = sys
        .wait_running(Duration::from_secs(if emulated { 60 } else { 20 }))
        .await
        .expect("GET /status");
    if running.is_err() {
        // Say whether the machine kept real time (a VM without acceleration may not).
        let t = sys.bench.true_state();
        let m = sys.scrape().await.expect("scrape");
        let g = |n: &str, l: &[(&str, &str)]| m.get(n, l).unwrap_or(f64::NAN);
        panic!(
            "the service never enabled the drive over {ifname}: {running:?}\n\
             after {:.1} s: physics at {:.2} s ({} resyncs); frames kvh {} can0 {}; \
             estimator {} windows, {:.2e} s each; control {} cycles, {} deadline misses",
            sys.started.elapsed().as_secs_f64(),
            t.true_time_s,
            t.resyncs,
            g("ratebench_link_frames_total", &[("link", "kvh")]),
            g("ratebench_link_frames_total", &[("link", "can0")]),
            g("ratebench_estimator_compute_seconds_count", &[]),
            g("ratebench_estimator_compute_seconds_sum", &[])
                / g("ratebench_estimator_compute_seconds_count", &[]),
            g("ratebench_control_compute_seconds_count", &[]),
            g("ratebench_control_deadline_misses_total", &[]),
        );
    }
    let status = running.expect("checked above");
    assert_boot_over_sdo(&status, &ifname);
    sys.post_profile(r#"{"unit":"deg","segment":[{"kind":"constant","rate":10.0}]}"#)
        .await
        .expect("POST /profile");
    tokio::time::sleep(Duration::from_secs(1)).await;
    let from = Instant::now();
    tokio::time::sleep(Duration::from_secs(1)).await;
    let got = sys.truth.measured(from, Instant::now(), 100);
    let scrape = sys.scrape().await.expect("scrape");
    let stopped = sys.stop(Duration::from_secs(20)).await.expect("stop");

    let got = got.unwrap_or_else(|e| panic!("{e}"));
    let can_frames = scrape
        .get("ratebench_link_frames_total", &[("link", "can0")])
        .unwrap_or(0.0);
    // SYNC at 250 Hz: each of the 3 nodes answers every SYNC; > 2 s of it.
    assert!(
        can_frames > 1000.0,
        "{can_frames} CAN frames received over {ifname}"
    );
    let target = 10.0 * DEG_PER_S;
    let rates: Vec<f64> = got.iter().map(|s| s.state.omega_rad_s).collect();
    let (mean, rms) = mean_rms(&rates, target);
    println!(
        "vcan {ifname}: 10 deg/s, mean error {:.3e} rad/s, rms {rms:.3e} rad/s over {} steps, {can_frames} CAN frames",
        mean - target,
        got.len()
    );
    let stops: Vec<String> = scrape
        .samples
        .iter()
        .filter(|m| m.name == "ratebench_quick_stops_total" && m.value > 0.0)
        .map(|m| format!("{:?} {}", m.labels.get("reason"), m.value))
        .collect();
    assert!(
        stops.is_empty(),
        "quick stops over {ifname}: {stops:?}; tracking: mean error {:.3e}, RMS {rms:.3e} rad/s",
        mean - target
    );
    assert!(
        (mean - target).abs() < mean_bound && rms < rms_bound,
        "10 °/s over {ifname}: mean error {:.3e} rad/s (bound {mean_bound:e}), RMS {rms:.3e} rad/s (bound {rms_bound:e}){}",
        mean - target,
        if emulated { " (emulated machine)" } else { "" }
    );
    assert!(stopped.report.drive_disabled, "{:?}", stopped.report);
}

/// Every node of the bench (1 drive, 5 encoder, 6 accelerometer) was booted over SDO on
/// `ifname`: configured, its heartbeat operational, and the SDO round trips it took.
fn assert_boot_over_sdo(status: &serde_json::Value, ifname: &str) {
    assert_eq!(status["boot"]["ready"], true, "{status}");
    let nodes = status["boot"]["nodes"]
        .as_array()
        .cloned()
        .unwrap_or_default();
    let mut ids: Vec<u64> = nodes.iter().filter_map(|n| n["node"].as_u64()).collect();
    ids.sort_unstable();
    assert_eq!(ids, [1, 5, 6], "the nodes booted over SDO: {status}");
    for n in &nodes {
        assert_eq!(n["state"], "configured", "{n}");
        assert_eq!(n["nmt"], "operational", "{n}");
        let trips = n["sdo_requests"].as_u64().unwrap_or(0);
        // At least the identity (0x1000, 0x1018 subs) and 0x1017 written and read back.
        assert!(trips >= 5, "node {}: {trips} SDO round trips", n["node"]);
        println!(
            "boot-up of node {} over {ifname}: {trips} SDO round trips in {:.1} ms",
            n["node"],
            n["elapsed_ms"].as_f64().unwrap_or(f64::NAN)
        );
    }
}
