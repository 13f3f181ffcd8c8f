//! The shipped profile starts; bad profiles are refused with the key, the value and what is
//! allowed; scheduled fault events fire.

mod common;

use std::path::Path;
use std::time::{Duration, Instant};

use ratebench_devices::{CanBusChoice, CanEndpoint, VirtualBench, VirtualBenchConfig};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_shipped_profile_starts_and_shuts_down_cleanly() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("virtual-bench.toml");
    let config = VirtualBenchConfig::load(&path).unwrap();
    let bench = VirtualBench::start(config, CanBusChoice::FromConfig)
        .await
        .unwrap();
    let imu = bench.imu_path().unwrap().to_path_buf();
    let Some(CanEndpoint::Slcan { path: slcan, .. }) = bench.can().cloned() else {
        panic!("the shipped profile puts the nodes behind an slcan pty");
    };
    assert!(imu.exists() && slcan.exists());
    let d = bench.describe();
    for want in [
        imu.display().to_string(),
        slcan.display().to_string(),
        "node 5 (encoder)".into(),
        "node 6 (accelerometer)".into(),
        "node 1 (drive)".into(),
    ] {
        assert!(d.contains(&want), "{want} missing from:\n{d}");
    }
    let s = bench
        .wait_until(Duration::from_secs(5), |s| s.index >= 100)
        .await
        .expect("the physics runs");
    assert_eq!(s.drive_state.map(|_| ()), Some(()));
    let dir = bench.link_dir().to_path_buf();
    bench.shutdown().await;
    assert!(!imu.exists() && !slcan.exists());
    assert!(!dir.exists(), "the temporary link folder is removed");
}

fn refused(body: &str) -> String {
    let bench = concat!(env!("CARGO_MANIFEST_DIR"), "/bench.toml");
    let text = format!("bench = \"{bench}\"\n{body}");
    VirtualBenchConfig::from_toml(&text, "bad.toml", Path::new("."))
        .expect_err("a bad profile must be refused")
        .to_string()
}

#[test]
fn bad_profiles_are_refused_by_key_value_and_what_is_allowed() {
    for (body, want) in [
        (
            "[imu]\nrate_hz = 6000.0\n",
            &["bad.toml", "imu.rate_hz", "6000", "1..=5000"][..],
        ),
        ("[imu]\nformat = \"c\"\n", &["bad.toml", "format"][..]),
        ("[imu]\nbaud = 9600\n", &["bad.toml", "baud"][..]),
        (
            "[imu.faults]\ndrop_probability = 2.0\n",
            &["imu.faults.drop_probability", "2", "0..=1"][..],
        ),
        (
            "[can]\n[can.encoder]\nnode = 6\n[can.accelerometer]\nnode = 6\n\
             tangential = { byte_offset = 0, type = \"f32\", scale = 1.0 }\n\
             centripetal = { byte_offset = 4, type = \"f32\", scale = 1.0 }\n",
            &["can.accelerometer.node", "6", "can.encoder.node"][..],
        ),
        (
            "[can]\n[can.encoder]\nnode = 5\nfaults = { garbage_probability = 0.1 }\n",
            &["can.encoder.faults.garbage_probability", "0.1"][..],
        ),
        (
            "[can]\n[can.encoder]\nnode = 5\ntransmission = 254\n",
            &["can.encoder.cyclic_timer_ms", "0"][..],
        ),
        (
            "[can]\n[can.encoder]\nnode = 5\nheartbeat = 3\n",
            &["can.encoder", "heartbeat"][..],
        ),
        (
            "[can]\n[can.drive]\nrpdo1 = [0x20000010]\n",
            &["can.drive.rpdo1", "0x20000010"][..],
        ),
        (
            "[can]\n[can.drive]\nrated_torque_nm = -1.0\n",
            &["can.drive.rated_torque_nm", "-1"][..],
        ),
        (
            "[can]\nbus = \"socketcan\"\n",
            &["can.interface", "socketcan"][..],
        ),
        (
            "[imu]\n[[events]]\nat_s = 1.0\ndevice = \"drive\"\nfault = \"stall\"\nduration_s = 1.0\n",
            &["events[0].device", "drive", "imu"][..],
        ),
        (
            "[imu]\n[[events]]\nat_s = 1.0\ndevice = \"imu\"\nfault = \"vanish\"\n",
            &["events[0].duration_s"][..],
        ),
        // Times beyond what a Duration or an Instant holds: they panicked the event's task.
        (
            "[imu]\n[[events]]\nat_s = 1e20\ndevice = \"imu\"\nfault = \"drop\"\ncount = 1\n",
            &["events[0].at_s", "100000000000000000000", "at most 1e9 s"][..],
        ),
        (
            "[imu]\n[[events]]\nat_s = 1.0\ndevice = \"imu\"\nfault = \"stall\"\nduration_s = 1e20\n",
            &[
                "events[0].duration_s",
                "100000000000000000000",
                "at most 1e9 s",
            ][..],
        ),
    ] {
        let e = refused(body);
        for w in want {
            assert!(
                e.contains(w),
                "`{w}` missing from the error for\n{body}\n=> {e}"
            );
        }
    }
}

/// A bench config whose true sample period no clock can hold is refused by key (it panicked the
/// physics thread, leaving a bench whose truth never moved).
#[test]
fn a_sample_period_beyond_the_clock_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let shipped = Path::new(env!("CARGO_MANIFEST_DIR")).join("bench.toml");
    let text = std::fs::read_to_string(&shipped).unwrap();
    let scale = "oscillator_scale = 1.000001";
    assert!(text.contains(scale));
    let bench = dir.path().join("bench.toml");
    std::fs::write(&bench, text.replace(scale, "oscillator_scale = 1e-300")).unwrap();
    std::fs::copy(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("encoder_sys.csv"),
        dir.path().join("encoder_sys.csv"),
    )
    .unwrap();
    let profile = format!("bench = {:?}\n[imu]\n", bench.display().to_string());
    let e = VirtualBenchConfig::from_toml(&profile, "p.toml", Path::new("."))
        .expect_err("refused")
        .to_string();
    for w in [
        "bench.sample_rate_hz",
        "oscillator_scale = 0.000",
        "at most 1e9 s",
    ] {
        assert!(e.contains(w), "`{w}` missing from {e}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn scheduled_fault_events_fire() {
    let config = common::profile(
        "[imu]\nrate_hz = 200.0\n\
         [[events]]\nat_s = 0.1\ndevice = \"imu\"\nfault = \"drop\"\ncount = 4\n\
         [[events]]\nat_s = 0.2\ndevice = \"imu\"\nfault = \"garbage\"\nbytes = 9\n",
    );
    let bench = VirtualBench::start(config, CanBusChoice::FromConfig)
        .await
        .unwrap();
    let imu = bench.faults().imu.clone().unwrap();
    let deadline = Instant::now() + Duration::from_secs(10);
    while !(imu.counts().dropped == 4 && imu.counts().garbage_bytes == 9) {
        assert!(Instant::now() < deadline, "{:?}", imu.counts());
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    bench.shutdown().await;
}
