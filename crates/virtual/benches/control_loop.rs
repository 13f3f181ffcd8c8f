//! The control loop on the virtual bench (in this process: its KVH IMU on a pty, its CANopen
//! nodes on a memory bus, the real `ml` estimator), at 1 kHz and 10 kHz, for
//! `RATEBENCH_LOOP_SECONDS` (default 60) each, holding a 0.5 Hz sinusoid of 0.2 rad/s:
//! compute time p50/p99/max, period p50/p99/max and jitter, deadline misses, and the latency
//! from a frame's receipt to the command that follows it.
//!
//! `RATEBENCH_LOOP_PRIORITIES` (default `0`) lists the control thread's
//! `service.control.realtime_priority` values to run each rate with, comma-separated: `0,50`
//! compares ordinary scheduling with `SCHED_FIFO` at 50 in one run (that needs root or
//! `CAP_SYS_NICE`).
//!
//! `cargo bench -p ratebench-virtual --bench control_loop`

use std::path::Path;
use std::time::Duration;

use ratebench_core::profile::{Profile, Segment};
use ratebench_service::prometheus::Registry;
use ratebench_service::{RunOptions, run};
use ratebench_virtual::{DEFAULT_SERVICE, start_virtual};

fn main() {
    let secs: u64 = std::env::var("RATEBENCH_LOOP_SECONDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(60);
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .expect("a tokio runtime");
    let priorities: Vec<u8> = std::env::var("RATEBENCH_LOOP_PRIORITIES")
        .unwrap_or_else(|_| "0".into())
        .split(',')
        .map(|p| {
            p.trim()
                .parse()
                .expect("RATEBENCH_LOOP_PRIORITIES: comma-separated priorities 0 to 99")
        })
        .collect();
    for rate in [1000.0, 10_000.0] {
        for &priority in &priorities {
            let stats = rt.block_on(one(rate, priority, secs));
            println!(
                "control loop at {rate} Hz, realtime_priority {priority}, for {secs} s on the virtual bench:\n{stats}\n"
            );
        }
    }
}

async fn one(rate: f64, priority: u8, secs: u64) -> String {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../devices/virtual-bench.toml");
    let mut service: toml::Table = DEFAULT_SERVICE.parse().expect("DEFAULT_SERVICE");
    service["control"]
        .as_table_mut()
        .expect("[control]")
        .insert("rate_hz".into(), rate.into());
    service["control"]
        .as_table_mut()
        .expect("[control]")
        .insert("realtime_priority".into(), i64::from(priority).into());
    let bus = ratebench_link::MemoryBus::new("bench", ratebench_devices::MEMORY_BUS_CAPACITY);
    let v = start_virtual(
        &path,
        Some(service),
        ratebench_devices::CanBusChoice::Memory(bus),
    )
    .await
    .expect("the virtual bench");
    let mut s = v.settings;
    s.profile = Profile {
        unit: Default::default(),
        repeat: false,
        segments: vec![Segment::Sinusoid {
            amplitude: 0.2,
            frequency_hz: 0.5,
            phase: 0.0,
            offset: 0.0,
            duration: None,
        }],
    };
    let method = s.service.estimator.method;
    let est = ratebench_estimator::build(method, &s.bench).expect("estimator");
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
        .await
        .expect("a port");
    let report = run(
        s,
        v.links,
        est,
        Registry::new(),
        RunOptions {
            listener: Some(listener),
            record: None,
        },
        tokio::time::sleep(Duration::from_secs(secs)),
    )
    .await
    .expect("the run");
    v.bench.shutdown().await;
    format!(
        "{}\nquick stops        {:?}",
        report.loop_stats, report.quick_stop_reasons
    )
}
