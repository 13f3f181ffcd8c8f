//! Helpers of the device tests: profiles, and a CANopen master on a CAN link.

#![allow(dead_code)]

use std::path::Path;
use std::time::Duration;

use embedded_can::Frame as _;
use ratebench_canopen::standard_data_id;
use ratebench_devices::{CanBusChoice, MEMORY_BUS_CAPACITY, VirtualBench, VirtualBenchConfig};
use ratebench_link::{CanEvent, CanFrame, CanRx, CanTx, MemoryBus};
use tokio::time::Instant;

/// A profile on the crate's own bench.toml, with `body` for the devices.
pub fn profile(body: &str) -> VirtualBenchConfig {
    let bench = concat!(env!("CARGO_MANIFEST_DIR"), "/bench.toml");
    let text = format!("bench = \"{bench}\"\nseed = 11\n{body}");
    VirtualBenchConfig::from_toml(&text, "test-profile.toml", Path::new("."))
        .unwrap_or_else(|e| panic!("test profile refused: {e}"))
}

/// The three CANopen nodes on an in-memory bus: the encoder (node 5, 2^24 units per
/// revolution), the accelerometer (node 6, two f32 in g) and the drive (node 1), each with a
/// 50 ms heartbeat.
pub const MEMORY_NODES: &str = r#"
[can]
bus = "memory"

[can.encoder]
node = 5
units_per_revolution = 16777216
heartbeat_ms = 50

[can.accelerometer]
node = 6
tangential = { byte_offset = 0, type = "f32", scale = 1.0 }
centripetal = { byte_offset = 4, type = "f32", scale = 1.0 }
heartbeat_ms = 50

[can.drive]
node = 1
heartbeat_ms = 50
"#;

/// The virtual bench of `profile` on a fresh in-memory bus named `name`, and a test master
/// on that bus.
pub async fn start_on_memory(name: &str, profile: VirtualBenchConfig) -> (VirtualBench, Master) {
    let bus = MemoryBus::new(name, MEMORY_BUS_CAPACITY);
    let (tx, rx) = bus.open();
    let bench = VirtualBench::start(profile, CanBusChoice::Memory(bus))
        .await
        .unwrap();
    (bench, Master::new(tx, rx))
}

/// A frame with a standard id.
pub fn frame(id: u16, data: &[u8]) -> CanFrame {
    ratebench_canopen::build_frame(id, data).expect("a valid test frame")
}

/// The COB-ID of a frame (0xFFFF for extended or remote ones).
pub fn id_of(f: &CanFrame) -> u16 {
    standard_data_id(f).unwrap_or(0xFFFF)
}

/// The bus master of a test: sends NMT, SYNC, RPDOs and SDO requests; keeps what it hears.
pub struct Master {
    pub tx: CanTx,
    pub rx: CanRx,
    pub epoch: Instant,
    /// Lines the link rejected (slcan garbage).
    pub rejected: u64,
    /// Frames lost by a lagging receiver (memory bus).
    pub lost: u64,
}

impl Master {
    pub fn new(tx: CanTx, rx: CanRx) -> Self {
        Master {
            tx,
            rx,
            epoch: Instant::now(),
            rejected: 0,
            lost: 0,
        }
    }

    pub fn now(&self) -> Duration {
        self.epoch.elapsed()
    }

    pub async fn send(&self, id: u16, data: &[u8]) {
        self.tx.send(frame(id, data)).await.expect("send");
    }

    pub async fn nmt_start_all(&self) {
        self.send(0x000, &[0x01, 0]).await;
    }

    /// The next frame or `None` after `timeout`; counts rejections; `Err` if the link ended.
    pub async fn recv(
        &mut self,
        timeout: Duration,
    ) -> Result<Option<(CanFrame, Duration)>, String> {
        let deadline = Instant::now() + timeout;
        loop {
            match tokio::time::timeout_at(deadline, self.rx.recv()).await {
                Err(_) => return Ok(None),
                Ok(Err(e)) => return Err(e.to_string()),
                Ok(Ok(CanEvent::Frame { frame, at })) => {
                    return Ok(Some((frame, at.duration_since(self.epoch))));
                }
                Ok(Ok(CanEvent::Rejected(_))) => self.rejected += 1,
                Ok(Ok(CanEvent::Lost(n))) => self.lost += n,
                Ok(Ok(CanEvent::BusError { .. })) => {}
            }
        }
    }

    /// Waits up to `timeout` for a frame `pred` accepts.
    pub async fn wait_for(
        &mut self,
        timeout: Duration,
        mut pred: impl FnMut(&CanFrame) -> bool,
    ) -> Option<CanFrame> {
        let deadline = Instant::now() + timeout;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            match self.recv(left).await {
                Ok(Some((f, _))) if pred(&f) => return Some(f),
                Ok(Some(_)) => {}
                Ok(None) | Err(_) => return None,
            }
        }
    }

    /// Everything heard for `d`.
    pub async fn collect(&mut self, d: Duration) -> Vec<(CanFrame, Duration)> {
        let deadline = Instant::now() + d;
        let mut out = Vec::new();
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            match self.recv(left).await {
                Ok(Some(f)) => out.push(f),
                Ok(None) | Err(_) => return out,
            }
        }
    }

    /// The frames heard for `d`, without their times.
    pub async fn frames(&mut self, d: Duration) -> Vec<CanFrame> {
        self.collect(d).await.into_iter().map(|(f, _)| f).collect()
    }

    /// The burst most tests use: 20 SYNCs 10 ms apart and nothing else, then 300 ms to settle.
    pub async fn sync_burst(&mut self) -> Vec<CanFrame> {
        self.syncs(
            20,
            Duration::from_millis(10),
            Duration::from_millis(300),
            |_| vec![],
        )
        .await
    }

    /// Sends `n` SYNCs `every` apart, calling `each(k)` for extra frames to send after SYNC k,
    /// and returns every frame heard meanwhile and `settle` after.
    pub async fn syncs(
        &mut self,
        n: usize,
        every: Duration,
        settle: Duration,
        mut each: impl FnMut(usize) -> Vec<CanFrame>,
    ) -> Vec<CanFrame> {
        let mut out = Vec::new();
        let mut next = Instant::now();
        let mut sent = 0;
        while sent < n {
            match tokio::time::timeout_at(next, self.rx.recv()).await {
                Err(_) => {
                    self.send(0x080, &[]).await;
                    for f in each(sent) {
                        self.tx.send(f).await.expect("send");
                    }
                    sent += 1;
                    next += every;
                }
                Ok(Err(e)) => panic!("the link ended: {e}"),
                Ok(Ok(CanEvent::Frame { frame, .. })) => out.push(frame),
                Ok(Ok(CanEvent::Rejected(_))) => self.rejected += 1,
                Ok(Ok(CanEvent::Lost(n))) => self.lost += n,
                Ok(Ok(CanEvent::BusError { .. })) => {}
            }
        }
        out.extend(self.collect(settle).await.into_iter().map(|(f, _)| f));
        out
    }
}

/// How many frames have COB-ID `id`.
pub fn count(frames: &[CanFrame], id: u16) -> usize {
    frames.iter().filter(|f| id_of(f) == id).count()
}

/// The data of the frames with COB-ID `id`.
pub fn data_of(frames: &[CanFrame], id: u16) -> Vec<Vec<u8>> {
    frames
        .iter()
        .filter(|f| id_of(f) == id)
        .map(|f| f.data().to_vec())
        .collect()
}
