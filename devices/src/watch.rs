//! A stall watch, for diagnosis only: with `RATEBENCH_STALL_WATCH=<dir>` in the environment,
//! the bench's devices record a beat (the physics at every step, the IMU at every frame it
//! writes, each node at every turn of its loop and every frame it sends), and a thread
//! (`virtual-bench-watch`) notices a beat silent for longer than `RATEBENCH_STALL_MS` (default
//! 100 ms). It writes every stall, with its length once it ends, to `<dir>/stalls.txt`, and
//! with `RATEBENCH_STALL_GDB=1` it dumps, for the first few, the stacks of every thread of the
//! process into `<dir>/gdb.txt` with `gdb` (started at once with the binary's symbols loaded,
//! so that it attaches within milliseconds of the trigger, while the stall lasts; the dump
//! itself stops the process for a while, so the stalls after the first are its own). Without the
//! variable it does nothing and a beat costs one relaxed atomic load.

use std::io::Write;
use std::path::PathBuf;
use std::sync::OnceLock;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

/// What beats.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Beat {
    /// The physics thread stepped.
    Physics,
    /// The IMU wrote a frame to its pty.
    ImuFrame,
    /// The encoder node's task turned its loop.
    EncoderLoop,
    /// The encoder node sent a frame.
    EncoderSent,
    /// The accelerometer node's task turned its loop.
    AccelLoop,
    /// The accelerometer node sent a frame.
    AccelSent,
    /// The drive node's task turned its loop.
    DriveLoop,
    /// The drive node sent a frame.
    DriveSent,
}

const BEATS: [(Beat, &str); 8] = [
    (Beat::Physics, "physics step"),
    (Beat::ImuFrame, "imu frame"),
    (Beat::EncoderLoop, "encoder loop"),
    (Beat::EncoderSent, "encoder sent"),
    (Beat::AccelLoop, "accelerometer loop"),
    (Beat::AccelSent, "accelerometer sent"),
    (Beat::DriveLoop, "drive loop"),
    (Beat::DriveSent, "drive sent"),
];

/// How many stack dumps a run takes at most.
const MAX_DUMPS: u32 = 4;

struct Watch {
    base: Instant,
    last: [AtomicU64; BEATS.len()],
}

static WATCH: OnceLock<Option<Watch>> = OnceLock::new();

fn watch() -> Option<&'static Watch> {
    WATCH
        .get_or_init(|| {
            let dir = std::env::var_os("RATEBENCH_STALL_WATCH")?;
            let threshold = std::env::var("RATEBENCH_STALL_MS")
                .ok()
                .and_then(|s| s.parse::<u64>().ok())
                .unwrap_or(100);
            let dir = PathBuf::from(dir);
            if let Err(e) = std::fs::create_dir_all(&dir) {
                tracing::warn!("stall watch: cannot create {}: {e}", dir.display());
                return None;
            }
            let spawned = std::thread::Builder::new()
                .name("virtual-bench-watch".into())
                .spawn(move || run(dir, Duration::from_millis(threshold)));
            if let Err(e) = spawned {
                tracing::warn!("stall watch: cannot start its thread: {e}");
                return None;
            }
            Some(Watch {
                base: Instant::now(),
                last: std::array::from_fn(|_| AtomicU64::new(0)),
            })
        })
        .as_ref()
}

/// Starts the watch if the environment asks for it (idempotent).
pub(crate) fn init() {
    let _ = watch();
}

/// Records a beat (nothing without the watch).
pub(crate) fn beat(b: Beat) {
    if let Some(w) = WATCH.get().and_then(Option::as_ref) {
        let i = BEATS.iter().position(|(x, _)| *x == b).unwrap_or(0);
        let ns = w.base.elapsed().as_nanos() as u64;
        w.last[i].store(ns.max(1), Ordering::Relaxed);
    }
}

/// gdb, waiting on its standard input with the binary's symbols loaded.
fn start_gdb(out: &std::path::Path) -> Option<std::process::Child> {
    let exe = std::fs::read_link("/proc/self/exe").ok()?;
    let log = std::fs::File::create(out).ok()?;
    std::process::Command::new("gdb")
        .args([
            "-q",
            "-nx",
            "-ex",
            "set pagination off",
            "-ex",
            "set confirm off",
        ])
        .arg(exe)
        .stdin(std::process::Stdio::piped())
        .stdout(log.try_clone().ok()?)
        .stderr(log)
        .spawn()
        .ok()
}

/// The host's CLOCK_MONOTONIC at `at`, s (what `perf record -k mono` stamps with): read from
/// the `Debug` form of the `Instant` (on Linux, `Instant { tv_sec: .., tv_nsec: .. }`), a
/// diagnostic's shortcut; NaN if it has another form.
fn monotonic_s(at: Instant) -> f64 {
    let text = format!("{at:?}");
    let field = |name: &str| {
        let rest = &text[text.find(name)? + name.len()..];
        let digits: String = rest
            .chars()
            .skip_while(|c| !c.is_ascii_digit())
            .take_while(char::is_ascii_digit)
            .collect();
        digits.parse::<f64>().ok()
    };
    match (field("tv_sec"), field("tv_nsec")) {
        (Some(s), Some(ns)) => s + ns * 1e-9,
        _ => f64::NAN,
    }
}

fn run(dir: PathBuf, threshold: Duration) {
    // Let the beats start.
    let Some(w) = (loop {
        if let Some(w) = WATCH.get() {
            break w.as_ref();
        }
        std::thread::sleep(Duration::from_millis(10));
    }) else {
        return;
    };
    // gdb ends when the process does (its standard input closes).
    let mut gdb = std::env::var_os("RATEBENCH_STALL_GDB")
        .is_some()
        .then(|| start_gdb(&dir.join("gdb.txt")))
        .flatten();
    let mut stalls = std::fs::File::create(dir.join("stalls.txt")).ok();
    let mut dumps = 0u32;
    let mut stalled: [Option<u64>; BEATS.len()] = [None; BEATS.len()];
    let pid = std::process::id();
    loop {
        std::thread::sleep(Duration::from_millis(5));
        let now = w.base.elapsed().as_nanos() as u64;
        let mut newly = Vec::new();
        for (i, (_, name)) in BEATS.iter().enumerate() {
            let last = w.last[i].load(Ordering::Relaxed);
            if last == 0 {
                continue;
            }
            let gap = now.saturating_sub(last);
            match stalled[i] {
                None if gap > threshold.as_nanos() as u64 => {
                    stalled[i] = Some(last);
                    newly.push(*name);
                }
                Some(from) if last != from => {
                    // It beat again: the stall's length is from the last beat before it to
                    // the first after.
                    if let Some(f) = &mut stalls {
                        let _ = writeln!(
                            f,
                            "{name}: silent {:.1} ms, from t={:.3} s (monotonic {:.6} s)",
                            (last - from) as f64 * 1e-6,
                            from as f64 * 1e-9,
                            monotonic_s(w.base + Duration::from_nanos(from))
                        );
                        let _ = f.flush();
                    }
                    stalled[i] = None;
                }
                _ => {}
            }
        }
        if newly.is_empty() {
            continue;
        }
        if let Some(f) = &mut stalls {
            let _ = writeln!(
                f,
                "t={:.3} s (monotonic {:.6} s): silent > {threshold:?}: {newly:?}",
                now as f64 * 1e-9,
                monotonic_s(Instant::now())
            );
            let _ = f.flush();
        }
        // Not the start-up (the nodes boot, the service configures them).
        if gdb.is_none() || dumps >= MAX_DUMPS || now < 3_000_000_000 {
            continue;
        }
        dumps += 1;
        if let Some(g) = gdb.as_mut().and_then(|g| g.stdin.as_mut()) {
            let cmd = format!(
                "echo \\n=== dump {dumps} at t={:.3} s: {newly:?}\\n\nattach {pid}\nthread apply all bt\ndetach\n",
                now as f64 * 1e-9
            );
            let _ = g.write_all(cmd.as_bytes());
            let _ = g.flush();
        }
        if let Some(f) = &mut stalls {
            let _ = writeln!(f, "  stacks: dump {dumps} in gdb.txt");
        }
    }
}
