#![no_main]
//! Heartbeat decoder and consumer: never panic; decoded heartbeats re-encode to the same frame.

use embedded_can::Frame;
use libfuzzer_sys::fuzz_target;
use ratebench_canopen::NodeId;
use ratebench_canopen::heartbeat::{Heartbeat, HeartbeatConsumer};
use ratebench_canopen_fuzz::{FuzzFrame, frames};
use std::time::Duration;

fuzz_target!(|data: &[u8]| {
    let mut c = HeartbeatConsumer::new();
    for n in 1..=127u8 {
        if let Ok(n) = NodeId::new(n) {
            c.watch(n, Duration::from_millis(u64::from(n.get())), Duration::ZERO);
        }
    }
    for (i, f) in frames(data, 0x700).iter().enumerate() {
        let now = Duration::from_millis(i as u64 * 7);
        if let Ok(hb) = Heartbeat::decode(f) {
            let back: FuzzFrame = hb.encode().expect("a decoded heartbeat encodes");
            assert_eq!(back.data(), f.data());
        }
        let _ = c.on_frame(f, now);
        let _ = c.poll(now);
    }
});
