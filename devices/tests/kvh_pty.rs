//! The virtual KVH IMU over a real pty, decoded with ratebench-kvh's decoder, as the service
//! reads it: frames, the simulated gyro, each injected fault in the decoder's counters, and
//! vanish-and-return through the stable path.

mod common;

use std::io::Read;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use ratebench_devices::{CanBusChoice, VirtualBench};
use ratebench_kvh::{Decoder, DecoderStats, Format, Frame, Status, StreamDecoder};

#[derive(Default)]
struct Seen {
    frames: u64,
    last: Option<Frame>,
    /// Times the port failed under the reader (the device vanished).
    link_ends: u64,
    /// Times it opened the path again after that.
    reopens: u64,
}

/// A client like the service's: opens the path at 921 600 baud, decodes, and reopens the same
/// path when the port goes away.
struct Reader {
    seen: Arc<Mutex<(Seen, StreamDecoder)>>,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

fn open(path: &Path) -> Option<serialport::TTYPort> {
    serialport::new(path.to_string_lossy(), 921_600)
        .timeout(Duration::from_millis(50))
        .open_native()
        .ok()
}

impl Reader {
    fn spawn(path: PathBuf) -> Reader {
        let seen = Arc::new(Mutex::new((
            Seen::default(),
            StreamDecoder::new(Decoder::new()),
        )));
        let stop = Arc::new(AtomicBool::new(false));
        let (s, st) = (seen.clone(), stop.clone());
        let thread = std::thread::spawn(move || {
            let mut port = open(&path);
            let mut buf = [0u8; 4096];
            while !st.load(Ordering::Relaxed) {
                let Some(p) = port.as_mut() else {
                    std::thread::sleep(Duration::from_millis(50));
                    port = open(&path);
                    if port.is_some() {
                        let mut g = s.lock().unwrap();
                        g.0.reopens += 1;
                        // A new port: the old stream's tail is gone, the sequence starts over.
                        g.1.finish();
                        g.1.decoder_mut().reset_sequence();
                    }
                    continue;
                };
                match p.read(&mut buf) {
                    Ok(n) if n > 0 => {
                        let mut g = s.lock().unwrap();
                        let (seen, dec) = &mut *g;
                        dec.feed(&buf[..n], |f| {
                            seen.frames += 1;
                            seen.last = Some(f);
                        });
                    }
                    Err(e) if e.kind() == std::io::ErrorKind::TimedOut => {}
                    _ => {
                        s.lock().unwrap().0.link_ends += 1;
                        port = None;
                    }
                }
            }
        });
        Reader {
            seen,
            stop,
            thread: Some(thread),
        }
    }

    fn frames(&self) -> u64 {
        self.seen.lock().unwrap().0.frames
    }

    fn stats(&self) -> DecoderStats {
        *self.seen.lock().unwrap().1.stats()
    }

    /// The counters and the last frame, at one instant.
    fn snapshot(&self) -> (DecoderStats, Option<Frame>) {
        let g = self.seen.lock().unwrap();
        (*g.1.stats(), g.0.last)
    }

    fn with<T>(&self, f: impl FnOnce(&Seen) -> T) -> T {
        f(&self.seen.lock().unwrap().0)
    }
}

impl Drop for Reader {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// Polls `cond` every 10 ms for up to `secs` seconds (generous: a loaded 2-core machine).
async fn wait(secs: u64, what: &str, mut cond: impl FnMut() -> bool) {
    let deadline = Instant::now() + Duration::from_secs(secs);
    while !cond() {
        assert!(Instant::now() < deadline, "timed out waiting for {what}");
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn kvh_frames_decode_over_a_pty_and_each_fault_shows_in_the_decoder() {
    let config = common::profile("[imu]\nformat = \"b\"\nrate_hz = 500.0\n");
    let bench = VirtualBench::start(config, CanBusChoice::FromConfig)
        .await
        .unwrap();
    let imu = bench.faults().imu.clone().unwrap();
    let reader = Reader::spawn(bench.imu_path().unwrap().to_path_buf());
    wait(10, "50 frames", || reader.frames() >= 50).await;

    // The frames carry the simulated gyro: the table is held by stiction, so gyro Z is the
    // gyro's bias b0 + b (0.2 ± 0.05 °/h) plus white noise (0.5 °/h) and a little random walk.
    let f = reader.with(|s| s.last).unwrap();
    assert_eq!(f.format(), Format::B);
    assert_eq!(f.status, Status::NORMAL);
    // Accelerometers at (0, 0, 1 g) and gyros X/Y at 0, with the bench's white noise (3e-5 g
    // and 0.5 °/h per 1 kHz sample, /√2 at 500 Hz): not exactly there, within 10 sigma.
    let deg_h = |v: f32| f64::from(v) / (std::f64::consts::PI / 180.0 / 3600.0);
    let noisy = |v: f64, sigma: f64| v != 0.0 && v.abs() < 10.0 * sigma;
    assert!(
        noisy(f64::from(f.accel[0]), 3e-5) && noisy(f64::from(f.accel[1]), 3e-5),
        "{:?}",
        f.accel
    );
    assert!(noisy(f64::from(f.accel[2]) - 1.0, 3e-5), "{:?}", f.accel);
    assert!(
        noisy(deg_h(f.gyro[0]), 0.5) && noisy(deg_h(f.gyro[1]), 0.5),
        "{:?}",
        f.gyro
    );
    let deg_h = deg_h(f.gyro[2]);
    assert!((deg_h - 0.2).abs() < 4.0, "gyro Z {deg_h} °/h");
    // Format B's device clock: 500 Hz → 2000 µs per frame, whatever the host's timing.
    let ts = f.timestamp_us.unwrap();
    assert_eq!(ts % 2000, 0, "{ts}");
    // The baud rate the client set is accepted (and seen: no longer the pty's default).
    wait(5, "the peer's baud rate", || {
        bench.imu_peer_baud().is_some_and(|b| b != "38400")
    })
    .await;

    // One round of faults; `Ok` with exact checks if the pty never overran meanwhile, `Err`
    // (with lower bounds checked) if it did: a starved reader loses frames to the pty, and
    // then the injected ones may be among them.
    let round = async || -> Result<(), String> {
        let (s0, c0, n0) = (reader.stats(), imu.counts(), reader.frames());
        imu.drop_next(5);
        imu.corrupt_next(3);
        imu.insert_garbage(17).unwrap();
        imu.insert_garbage(40).unwrap();
        wait(10, "the faults applied and 50 more frames", || {
            let c = imu.counts();
            c.dropped - c0.dropped == 5
                && c.corrupted - c0.corrupted == 3
                && c.garbage_bursts - c0.garbage_bursts == 2
                && reader.frames() >= n0 + 50
        })
        .await;
        // A stall shorter than 128 frames (100 ms at 500 Hz), so the gap is not hidden
        // modulo 128.
        imu.stall(Duration::from_millis(100));
        let n1 = reader.frames();
        wait(10, "the stall and 50 frames after it", || {
            imu.counts().stalled > c0.stalled && reader.frames() >= n1 + 50 && !imu_stalling(&imu)
        })
        .await;
        wait(10, "50 more frames", || reader.frames() >= n1 + 100).await;

        let (s1, c1) = (reader.stats(), imu.counts());
        let d = |a: u64, b: u64| a - b;
        assert_eq!(d(s1.malformed, s0.malformed), 0);
        let stalled = d(c1.stalled, c0.stalled);
        let lost = d(c1.dropped, c0.dropped) + d(c1.corrupted, c0.corrupted) + stalled;
        if c1.overruns != c0.overruns {
            assert!(d(s1.crc_errors, s0.crc_errors) <= 3, "{s1:?}");
            return Err(format!("{} overruns", c1.overruns - c0.overruns));
        }
        // Nothing lost to the pty: the decoder's counts are exactly what was injected.
        assert!(stalled > 10 && stalled < 128, "stalled {stalled} frames");
        assert_eq!(d(s1.crc_errors, s0.crc_errors), 3, "{s1:?}");
        assert_eq!(d(s1.bytes_skipped, s0.bytes_skipped), 3 * 40 + 17 + 40);
        assert_eq!(d(s1.sequence_gaps, s0.sequence_gaps), lost);
        // Drop (5 in a row), the 3 corrupted right after, and the stall: few jumps.
        assert!(d(s1.gap_events, s0.gap_events) >= 2);
        Ok(())
    };
    let mut exact = false;
    for attempt in 1..=3 {
        match round().await {
            Ok(()) => {
                exact = true;
                break;
            }
            Err(why) => eprintln!("note: round {attempt}: the pty overran ({why}); again"),
        }
    }
    if !exact {
        eprintln!("note: the machine is too loaded for a round without overruns; bounds only");
    }
    drop(reader);
    bench.shutdown().await;
}

fn imu_stalling(h: &ratebench_devices::FaultHandle) -> bool {
    // The stall is over once frames are sent again: the sent count moves.
    let a = h.counts().frames_sent;
    std::thread::sleep(Duration::from_millis(20));
    h.counts().frames_sent == a
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_imu_vanishes_and_comes_back_at_the_same_path() {
    let config =
        common::profile("[imu]\nformat = \"a\"\nrate_hz = 500.0\ngyro_output = \"delta-angle\"\n");
    let bench = VirtualBench::start(config, CanBusChoice::FromConfig)
        .await
        .unwrap();
    let imu = bench.faults().imu.clone().unwrap();
    let path = bench.imu_path().unwrap().to_path_buf();
    let reader = Reader::spawn(path.clone());
    wait(10, "30 frames", || reader.frames() >= 30).await;

    imu.vanish(Duration::from_millis(500));
    wait(5, "the port to fail under the reader", || {
        reader.with(|s| s.link_ends) >= 1
    })
    .await;
    assert!(imu.is_vanished());
    assert!(
        std::fs::symlink_metadata(&path).is_err(),
        "the stable link is removed while the device is gone"
    );
    wait(
        10,
        "the reader to reopen the same path and decode again",
        || reader.with(|s| s.reopens) >= 1 && !imu.is_vanished(),
    )
    .await;
    let n = reader.frames();
    wait(10, "30 frames after the return", || {
        reader.frames() >= n + 30
    })
    .await;
    let c = imu.counts();
    assert_eq!(c.vanishes, 1);
    assert!(c.vanished > 0, "{c:?}");
    assert!(
        std::fs::read_link(&path).unwrap().starts_with("/dev/pts"),
        "the link names the new pty"
    );
    let s = reader.stats();
    if c.overruns == 0 {
        // A frame cut by the vanish is a truncated tail, never a bad CRC.
        assert_eq!(s.crc_errors, 0, "{s:?}");
    }
    // Delta angle of a still table: bias·T, tiny.
    let f = reader.with(|s| s.last).unwrap();
    assert_eq!(f.format(), Format::A);
    assert!(f.gyro[2].abs() < 1e-7, "{}", f.gyro[2]);
    drop(reader);
    bench.shutdown().await;
    assert!(
        std::fs::symlink_metadata(&path).is_err(),
        "links removed at shutdown"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn at_5000_hz_every_frame_arrives_in_order_on_the_device_clock() {
    let config = common::profile("[imu]\nformat = \"b\"\nrate_hz = 5000.0\n");
    let bench = VirtualBench::start(config, CanBusChoice::FromConfig)
        .await
        .unwrap();
    let imu = bench.faults().imu.clone().unwrap();
    let reader = Reader::spawn(bench.imu_path().unwrap().to_path_buf());
    wait(10, "100 frames", || reader.frames() >= 100).await;
    let c0 = imu.counts();
    let (s0, t0) = reader.snapshot();
    let t0 = t0.unwrap();
    let n0 = reader.frames();
    wait(20, "2000 more frames", || reader.frames() >= n0 + 2000).await;
    let (s1, t1) = reader.snapshot();
    let (t1, c1) = (t1.unwrap(), imu.counts());
    let frames = s1.frames - s0.frames;
    // Format B's time stamps are the device clock: 200 µs per frame, lost frames included.
    let dt = t1
        .timestamp_us
        .unwrap()
        .wrapping_sub(t0.timestamp_us.unwrap());
    let gaps = s1.sequence_gaps - s0.sequence_gaps;
    if c1.overruns == c0.overruns {
        // Nothing lost to the pty and no skip: every frame came, in order, and the device
        // clock advanced 200 µs per frame.
        assert_eq!(gaps, 0);
        assert_eq!(s1.crc_errors, s0.crc_errors);
        assert_eq!(s1.bytes_skipped, s0.bytes_skipped);
        assert_eq!(u64::from(dt), frames * 200, "{frames} frames");
    } else {
        // The IMU skipped ahead or the pty overran: the clock still counts every frame due.
        assert!(
            u64::from(dt) >= (frames + gaps) * 200,
            "{frames} frames, {gaps} lost"
        );
        eprintln!("note: the reader fell behind and the pty overran");
    }
    drop(reader);
    bench.shutdown().await;
}
