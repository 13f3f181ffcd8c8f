//! candump reading: ratebench against python-can's `CanutilsLogReader`, on the same file, in
//! one run, with the ratio.
//!
//! Run: `cargo bench -p ratebench-candump --bench vs_python_can`
//! (`RATEBENCH_CANDUMP_LINES` sets the number of lines, 10^6 by default).
//!
//! It writes a seeded log (standard and extended data frames of 0..=8 bytes, remote frames,
//! error frames, half of the lines with a direction field) to a temporary file, reads it back
//! with [`Reader::next_ref`] (the allocation-free path) and with the `Iterator` (one owned
//! `Entry` a line), best of five runs each, then runs `python_can_read.py` on the same file
//! (python-can's reader, iteration timed inside the interpreter) and prints lines/s and the
//! ratio. The machine's load average is printed with it, since the machine may be shared.
//! Without python3 or python-can it prints `SKIPPED:` for the peer and still times ratebench.

use std::fs::File;
use std::io::{BufReader, BufWriter};
use std::path::Path;
use std::process::Command;
use std::time::Instant;

use embedded_can::{ExtendedId, Frame, Id, StandardId};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use ratebench_candump::{Direction, Entry, ErrorFrame, Reader, Record, Writer};
use socketcan::CanFrame;

fn entry(rng: &mut ChaCha8Rng, i: u64) -> Entry<CanFrame> {
    let id = if rng.random_range(0..10) < 8 {
        Id::Standard(StandardId::new(rng.random_range(0..=0x7FF)).expect("11-bit"))
    } else {
        Id::Extended(ExtendedId::new(rng.random_range(0..=0x1FFF_FFFF)).expect("29-bit"))
    };
    let record = match rng.random_range(0..100) {
        0..=2 => Record::Frame(
            <CanFrame as Frame>::new_remote(id, rng.random_range(0..=8)).expect("remote"),
        ),
        3 => Record::Error(ErrorFrame {
            class: 0x80 | rng.random_range(0..0x100),
            data: rng.random(),
        }),
        _ => {
            let data: [u8; 8] = rng.random();
            let n = rng.random_range(0..=8);
            Record::Frame(<CanFrame as Frame>::new(id, &data[..n]).expect("frame"))
        }
    };
    let direction = match rng.random_range(0..4) {
        0 => Some(Direction::Rx),
        1 => Some(Direction::Tx),
        _ => None,
    };
    Entry {
        timestamp_us: 1_700_000_000_000_000 + i * 250,
        interface: "can0".into(),
        record,
        direction,
    }
}

fn write_log(path: &Path, lines: u64) {
    let mut rng = ChaCha8Rng::seed_from_u64(15);
    let mut w = Writer::new(BufWriter::new(File::create(path).expect("create the log")));
    for i in 0..lines {
        w.write(&entry(&mut rng, i)).expect("write a line");
    }
    w.flush().expect("flush the log");
}

/// Best lines/s of `runs` runs of `read`, which returns the number of entries read.
fn best_rate(runs: usize, lines: u64, mut read: impl FnMut() -> u64) -> f64 {
    let mut best = f64::INFINITY;
    for _ in 0..runs {
        let t = Instant::now();
        let n = read();
        let dt = t.elapsed().as_secs_f64();
        assert_eq!(n, lines, "every line must read back as an entry");
        best = best.min(dt);
    }
    lines as f64 / best
}

fn read_ref(path: &Path) -> u64 {
    let file = File::open(path).expect("open the log");
    let mut r = Reader::<_, CanFrame>::new(BufReader::with_capacity(64 * 1024, file));
    let mut n = 0;
    while let Some(e) = r.next_ref().expect("a good line") {
        std::hint::black_box(&e);
        n += 1;
    }
    n
}

fn read_iter(path: &Path) -> u64 {
    let file = File::open(path).expect("open the log");
    let mut n = 0;
    for e in Reader::<_, CanFrame>::new(BufReader::with_capacity(64 * 1024, file)) {
        std::hint::black_box(e.expect("a good line"));
        n += 1;
    }
    n
}

fn load() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_else(|_| "unknown".into())
}

/// python-can's reader on `path`: lines/s, or why it could not run.
fn python_can(path: &Path, lines: u64) -> Result<f64, String> {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("benches/python_can_read.py");
    let out = Command::new("python3")
        .arg(&script)
        .arg(path)
        .output()
        .map_err(|e| format!("python3 not runnable: {e}"))?;
    if !out.status.success() {
        return Err(String::from_utf8_lossy(&out.stderr).trim().to_string());
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let mut it = text.split_whitespace();
    let n: u64 = it.next().and_then(|s| s.parse().ok()).ok_or("no count")?;
    let dt: f64 = it.next().and_then(|s| s.parse().ok()).ok_or("no time")?;
    if n != lines {
        return Err(format!("python-can read {n} messages of {lines} lines"));
    }
    Ok(n as f64 / dt)
}

fn main() {
    let lines: u64 = std::env::var("RATEBENCH_CANDUMP_LINES")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(1_000_000);
    let dir = tempfile::tempdir().expect("a temporary directory");
    let path = dir.path().join("bench.log");
    write_log(&path, lines);
    let bytes = std::fs::metadata(&path).map(|m| m.len()).unwrap_or(0);
    println!(
        "candump read, {lines} lines ({bytes} bytes), load average {}",
        load()
    );

    // ratebench right before and right after the peer, and the lower figure for the ratio:
    // the machine is shared, and its load changes during the peer's seconds.
    let ours = best_rate(5, lines, || read_ref(&path));
    let iter = best_rate(5, lines, || read_iter(&path));
    println!("ratebench Reader::next_ref:   {ours:>10.0} lines/s (best of 5)");
    println!("ratebench Reader (Iterator):  {iter:>10.0} lines/s (best of 5)");
    match python_can(&path, lines) {
        Ok(py) => {
            println!("python-can CanutilsLogReader: {py:>10.0} lines/s (1 run)");
            let ours_after = best_rate(5, lines, || read_ref(&path));
            let iter_after = best_rate(5, lines, || read_iter(&path));
            println!("ratebench Reader::next_ref:   {ours_after:>10.0} lines/s (best of 5, after)");
            println!("ratebench Reader (Iterator):  {iter_after:>10.0} lines/s (best of 5, after)");
            println!(
                "ratio (lower of before/after): next_ref {:.1}x python-can, Iterator {:.1}x \
                 python-can; load average now {}",
                ours.min(ours_after) / py,
                iter.min(iter_after) / py,
                load()
            );
        }
        Err(why) => println!("SKIPPED: python-can peer: {why}"),
    }
}
