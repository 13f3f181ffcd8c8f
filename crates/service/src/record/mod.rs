//! Recording (`ratebench run --record DIR`) and replay (`ratebench replay DIR`).
//!
//! # Layout
//! A recording folder holds:
//! - `bench.toml`: the bench configuration the run used, each file it names (encoder table,
//!   calibrations, profile: `FILE_KEYS`) copied into `files/` and named there, so the folder
//!   replays on its own (`meta.toml` keeps the `source` it was recorded from, for information);
//! - `files/`: those files;
//! - `serial-<link>.cap`: every read of a serial link, one line each, `<t_us> <hex bytes>`, or
//!   `<t_us> reopen` where the link was reopened (t in µs since the run's epoch);
//! - `can-<link>.log`: every CAN frame received (`R`) and sent (`T`; a SYNC with the time the
//!   writer handed it to the bus and its counter, the others with the time the control loop
//!   queued them), as a candump log
//!   (`candump -L` format) whose time stamps are wall-clock Unix time, as `candump -l` writes
//!   them: `epoch_unix_us + t_us`, so can-utils (`log2asc`, `canplayer`) and python-can date
//!   it right;
//! - `estimates.csv`: the estimates, in the estimates CSV format (times in s since the epoch),
//!   with the `rejected_<ch>` columns: per window and channel, the samples the estimator
//!   refused in it and the channel-windows it left out (`ratebench_estimator::Rejections::total`,
//!   as `ratebench estimate` writes them), plus the channel's TPDOs the service rejected for a
//!   slow SYNC round trip whose SYNC falls in the window (`SampleStore::rejected_in`): what
//!   `ratebench_channel_rejected_samples_total` and `ratebench_channel_rejected_windows_total`
//!   count over the run, window by window;
//! - `meta.toml`: `source`, `self_contained = true`, `epoch_unix_us` (the Unix time of the
//!   run's epoch, µs: t = 0 of the other files, taken as the service starts, within a
//!   millisecond of its monotonic epoch; the CAN log's time stamps less it are the service's
//!   times exactly) and `epoch_utc` (the same, readable), `can_stamps` (with a CAN link: how
//!   its samples were stamped, `"sync"` or `"receipt"`; a recording without it was stamped on
//!   receipt), `round_trip_margin_us` (with a CAN link whose `round_trip_margin_s` is not 0:
//!   the margin over the least round trip beyond which a TPDO was rejected; a recording
//!   without it rejected none for its round trip), `encoder_time_u` (`"round_trip"` where
//!   the encoder's samples carried a time uncertainty from their TPDO's round trip,
//!   `[service.can] encoder_time_u`; absent: they carried none), `window_lag_us` (how long before it was cut each window of `estimates.csv`
//!   ended, `[service.estimator] window_lag_s`; a recording without it had no lag: replay
//!   finds the window cut before each input from the window ends and this lag), and
//!   `finished = false`; at a clean end `finished = true` and how many entries
//!   the recorder `dropped`.
//!
//! Other files (the virtual bench may add its `truth.csv` through [`extra_file`]) are left
//! alone by replay.
//!
//! `ratebench run --record DIR` refuses a `DIR` that exists and is not empty, unless
//! `--force` ([`check_record_dir`]): then the recording's files are written over, and other
//! files stay.
//!
//! # Writing
//! The recorder never blocks the caller: entries go through a bounded queue to a writer thread,
//! and when the queue is full the entry is dropped and counted
//! (`ratebench_record_dropped_total`, and `dropped` in `meta.toml`). The writer appends whole
//! lines to each file through a buffer that it flushes at least every [`FLUSH_EVERY`]; at the
//! end it flushes, syncs every file to disk, and only then rewrites `meta.toml` (atomically:
//! a new file renamed over the old) with `finished = true`.
//!
//! # Crash semantics
//! A run killed (SIGKILL, a crash, power loss) leaves `finished = false`, and its files end at
//! different times: each lost what its buffer and the queue held (about [`FLUSH_EVERY`] and
//! whatever the OS had not written), and a file may end in a torn line (a partial write, no
//! newline). Replay then:
//! - flags the recording as not finished ([`ReplayReport::finished`]), never silently;
//! - drops a torn last line of any file with a note naming the file and the line
//!   ([`ReplayReport::notes`]); a bad line anywhere else is an error naming file and line;
//! - finds the cut ([`ReplayReport::cut`]): the earliest time at which an input file
//!   (`serial-*.cap`, the received frames of `can-*.log`) ends. Each input file is written
//!   in its producer's time order (one link reader each), so every input stamped before the
//!   cut is in the recording. An input file without a line cuts at 0: a link that sent
//!   nothing cannot be told from a file that lost all it held;
//! - replays the windows of `estimates.csv` that end at or before the cut (a window
//!   `[a, b)` holds the samples stamped before `b`), compares them bit for bit, and counts the
//!   windows after the cut as skipped ([`ReplayReport::skipped_after_cut`]).
//!
//! A finished recording has no cut: every window is replayed. A recording without drops
//! replays bit for bit: [`replay()`] decodes the same bytes at the same times into the same
//! samples, builds the same windows (bounds from `estimates.csv`) and runs a fresh estimator
//! over them, and compares its CSV lines with the recorded ones.

use std::cell::RefCell;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::rc::Rc;
use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender, TrySendError, sync_channel};
use std::thread::JoinHandle;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use prometheus::IntCounter;
use ratebench_candump::{Direction, Entry as DumpEntry, Record};
use ratebench_core::Channel;
use ratebench_core::utc::format_utc_us as utc;
use ratebench_estimator::{EstimatesWriter, WindowEstimate};
use socketcan::CanFrame;

use crate::config::{EncoderTimeU, Settings};
use crate::error::ServiceError;
use crate::samples::CanStamp;

mod files;
mod replay;
mod tail;

pub(crate) use files::FILES_DIR;
pub use files::recording_config;
pub use replay::{Cut, ReplayReport, replay};

/// The writer flushes its files at least this often, so that a killed run loses about this
/// much of each file (plus the queue).
pub const FLUSH_EVERY: Duration = Duration::from_millis(500);

/// The recording's configuration.
pub const BENCH_TOML: &str = "bench.toml";
/// The recording's metadata (epoch, end marker, drops).
pub const META_TOML: &str = "meta.toml";
/// The recorded estimates.
pub const ESTIMATES_CSV: &str = "estimates.csv";
/// Where `ratebench replay` writes its estimates by default.
pub const REPLAYED_CSV: &str = "replayed.csv";

/// What was refused in a window, per channel (indexed by [`Channel::index`]): what the
/// estimator refused in it (`refused`, its counters' increments over the window: samples out
/// of range, stuck or spikes, and 1 when it left the channel out for a suspect edge sample or
/// by the consistency gate) plus the channel's samples the service's store rejected for their
/// TPDO's slow SYNC round trip (`slow_round_trip`, those whose SYNC falls in the window,
/// `SampleStore::rejected_in`). The `rejected_<ch>` columns of `estimates.csv`, live and in
/// replay; the same counts go to `ratebench_channel_rejected_samples_total` and
/// `ratebench_channel_rejected_windows_total`.
pub(crate) fn window_rejections(
    refused: &ratebench_estimator::Rejections,
    slow_round_trip: &[usize; 4],
) -> [u64; 4] {
    Channel::ALL.map(|c| refused.total(c) + slow_round_trip[c.index()] as u64)
}

/// The capture of serial link `link`.
pub fn serial_file(link: &str) -> String {
    format!("serial-{link}.cap")
}

/// The candump log of CAN link `link`.
pub fn can_file(link: &str) -> String {
    format!("can-{link}.log")
}

/// One thing to record.
#[derive(Debug)]
enum Entry {
    Serial {
        link: usize,
        t_us: u64,
        bytes: Vec<u8>,
    },
    Reopen {
        link: usize,
        t_us: u64,
    },
    Can {
        t_us: u64,
        frame: CanFrame,
        sent: bool,
    },
    /// A window's estimate, and what was refused in it per channel ([`Channel::index`]).
    Estimate(Box<WindowEstimate>, [u64; 4]),
}

/// The live side: cheap to clone, never blocks.
#[derive(Debug, Clone)]
pub(crate) struct Recorder {
    tx: SyncSender<Entry>,
    dropped: IntCounter,
}

/// The writer thread of a recording; [`RecordWriter::finish`] flushes it.
#[derive(Debug)]
pub(crate) struct RecordWriter {
    join: JoinHandle<Result<(), BoxError>>,
    dropped: IntCounter,
    dir: PathBuf,
}

/// Any error, kept as the source of a [`ServiceError::Record`].
type BoxError = Box<dyn std::error::Error + Send + Sync>;

fn rec_err(path: &Path, e: impl Into<BoxError>) -> ServiceError {
    ServiceError::Record {
        path: path.display().to_string(),
        source: e.into(),
    }
}

/// Refuses to record into `dir` when it exists and holds anything, unless `force` (then the
/// recording writes over its own files there, and other files stay). A path that exists and is
/// not a folder is refused either way. Call it before the run starts, so that nothing moves
/// before the refusal.
pub fn check_record_dir(dir: &Path, force: bool) -> Result<(), ServiceError> {
    let entries = match std::fs::read_dir(dir) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) if dir.exists() && !dir.is_dir() => {
            return Err(rec_err(
                dir,
                format!("exists and is not a folder ({e}): name a new folder"),
            ));
        }
        Err(e) => return Err(rec_err(dir, e)),
    };
    let mut names: Vec<String> = Vec::new();
    let mut count = 0usize;
    for e in entries {
        let e = e.map_err(|e| rec_err(dir, e))?;
        count += 1;
        if names.len() < 3 {
            names.push(e.file_name().to_string_lossy().into_owned());
        }
    }
    if count == 0 {
        return Ok(());
    }
    names.sort();
    let more = if count > names.len() { ", ..." } else { "" };
    if force {
        tracing::warn!(
            dir = %dir.display(),
            entries = count,
            "--force: recording into a folder that is not empty, over its recording files"
        );
        return Ok(());
    }
    Err(rec_err(
        dir,
        format!(
            "the folder exists and is not empty ({count} entries: {}{more}): \
             record into a new or empty folder, or pass --force to write over it",
            names.join(", ")
        ),
    ))
}

/// The names of the recording's own files in `settings`' recording, and the prefixes of its
/// per-link files: [`extra_file`] refuses these.
fn reserved(name: &str) -> bool {
    [
        BENCH_TOML,
        META_TOML,
        ESTIMATES_CSV,
        REPLAYED_CSV,
        FILES_DIR,
    ]
    .contains(&name)
        || name.starts_with("serial-")
        || name.starts_with("can-")
        || name.starts_with('.')
}

/// Creates `name` (e.g. `truth.csv`) in the recording folder `dir`, for a file that a caller
/// adds beside the recorder's (replay leaves it alone). `name` is a plain file name that is not
/// one of the recording's own (`bench.toml`, `meta.toml`, `estimates.csv`, `replayed.csv`,
/// `files`, `serial-*`, `can-*`, or hidden).
pub fn extra_file(dir: &Path, name: &str) -> Result<BufWriter<File>, ServiceError> {
    let plain = !name.is_empty() && Path::new(name).file_name() == Some(name.as_ref());
    if !plain || reserved(name) {
        return Err(rec_err(
            &dir.join(name),
            format!(
                "{name:?} is not a name for an added file: a plain file name other than the \
                 recording's own (bench.toml, meta.toml, estimates.csv, replayed.csv, files, \
                 serial-*, can-*, hidden)"
            ),
        ));
    }
    let p = dir.join(name);
    Ok(BufWriter::new(
        File::create(&p).map_err(|e| rec_err(&p, e))?,
    ))
}

/// Writes `text` to `path` atomically: a temporary file in the same folder, synced, renamed
/// over `path`. A crash leaves the old file or the new one, never a torn one.
fn write_atomic(path: &Path, text: &str) -> Result<(), ServiceError> {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let tmp = path.with_file_name(format!(".{name}.tmp"));
    let mut f = File::create(&tmp).map_err(|e| rec_err(&tmp, e))?;
    f.write_all(text.as_bytes()).map_err(|e| rec_err(&tmp, e))?;
    f.sync_all().map_err(|e| rec_err(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| rec_err(path, e))
}

/// The text of a new recording's `meta.toml`; `can_stamps` is how its CAN samples were
/// stamped (`[service.can] stamp`) and the round-trip margin they were judged by
/// (`round_trip_margin_s`, µs; `None`, off), when it has a CAN link.
fn meta_text(
    source: &Path,
    epoch_unix_us: u64,
    can_stamps: Option<(CanStamp, Option<u64>, EncoderTimeU)>,
    window_lag_us: u64,
) -> String {
    let stamps = can_stamps.map_or(String::new(), |(s, margin, time_u)| {
        let margin = margin.map_or(String::new(), |m| {
            format!(
                "# TPDOs whose round trip from their SYNC exceeded the least seen by more than\n\
                 # this (µs, [service.can] round_trip_margin_s) were rejected.\n\
                 round_trip_margin_us = {m}\n"
            )
        });
        let time_u = match time_u {
            EncoderTimeU::Off => String::new(),
            u => format!(
                "# The encoder's samples carried a time uncertainty from their TPDO's round trip\n\
                 # ([service.can] encoder_time_u).\n\
                 encoder_time_u = \"{}\"\n",
                u.name()
            ),
        };
        format!(
            "# CAN samples stamped by the SYNC they answer (\"sync\") or on receipt.\n\
             can_stamps = \"{}\"\n{margin}{time_u}",
            s.name()
        )
    });
    format!(
        "source = {:?}\nself_contained = true\n\
         # t = 0 of serial-*.cap and estimates.csv in Unix time; the can-*.log time stamps are\n\
         # epoch_unix_us + t.\n\
         epoch_unix_us = {epoch_unix_us}\nepoch_utc = {}\n{stamps}\
         # The windows of estimates.csv ended this long (µs) before they were cut\n\
         # ([service.estimator] window_lag_s): replay finds the cut before each input by it.\n\
         window_lag_us = {window_lag_us}\nfinished = false\n",
        source.display().to_string(),
        utc(epoch_unix_us)
    )
}

impl Recorder {
    /// Creates the folder's files and starts the writer thread. The run's epoch in Unix time
    /// is taken last, as the service's epoch is taken right after.
    pub fn create(
        dir: &Path,
        settings: &Settings,
        config_text: &str,
        config_path: &Path,
        can_link: Option<&str>,
        queue: usize,
        dropped: IntCounter,
    ) -> Result<(Recorder, RecordWriter), ServiceError> {
        std::fs::create_dir_all(dir).map_err(|e| rec_err(dir, e))?;
        let source = config_path
            .canonicalize()
            .unwrap_or_else(|_| config_path.to_path_buf());
        let base = source.parent().unwrap_or(Path::new("."));
        let bench = dir.join(BENCH_TOML);
        let text = files::self_contained(config_text, base, dir)?;
        std::fs::write(&bench, text).map_err(|e| rec_err(&bench, e))?;
        let mut paths = Vec::new();
        let mut open = |name: String| -> Result<BufWriter<File>, ServiceError> {
            let p = dir.join(name);
            let f = File::create(&p).map_err(|e| rec_err(&p, e))?;
            paths.push(p);
            Ok(BufWriter::new(f))
        };
        let serial: Vec<BufWriter<File>> = settings
            .service
            .serial
            .iter()
            .map(|s| open(serial_file(&s.name)))
            .collect::<Result<_, _>>()?;
        let can = match can_link {
            Some(name) => Some((open(can_file(name))?, name.to_string())),
            None => None,
        };
        let estimates = open(ESTIMATES_CSV.into())?;
        let channels: Vec<Channel> = Channel::ALL
            .into_iter()
            .filter(|c| settings.bench.channels.has(*c))
            .collect();
        let epoch_unix_us = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map(|d| d.as_micros() as u64)
            .map_err(|e| rec_err(dir, format!("the system clock is before 1970: {e}")))?;
        let stamps = settings
            .service
            .can
            .as_ref()
            .map(|c| (c.stamp, c.round_trip_margin_us(), c.encoder_time_u));
        write_atomic(
            &dir.join(META_TOML),
            &meta_text(&source, epoch_unix_us, stamps, settings.window_lag_us()),
        )?;
        let (tx, rx) = sync_channel(queue);
        let files = Files {
            serial,
            can,
            estimates,
            channels,
            epoch_unix_us,
            paths,
        };
        let join = std::thread::Builder::new()
            .name("ratebench-recorder".into())
            .spawn(move || write_loop(rx, files))
            .map_err(|e| rec_err(dir, e))?;
        Ok((
            Recorder {
                tx,
                dropped: dropped.clone(),
            },
            RecordWriter {
                join,
                dropped,
                dir: dir.to_path_buf(),
            },
        ))
    }

    fn send(&self, e: Entry) {
        match self.tx.try_send(e) {
            Ok(()) => {}
            Err(TrySendError::Full(_)) | Err(TrySendError::Disconnected(_)) => {
                self.dropped.inc();
            }
        }
    }

    /// A serial read of link `link` at `t_us`.
    pub fn serial(&self, link: usize, t_us: u64, bytes: &[u8]) {
        self.send(Entry::Serial {
            link,
            t_us,
            bytes: bytes.to_vec(),
        });
    }

    /// Serial link `link` was reopened at `t_us`.
    pub fn reopen(&self, link: usize, t_us: u64) {
        self.send(Entry::Reopen { link, t_us });
    }

    /// A CAN frame received (`sent = false`) or sent at `t_us`.
    pub fn can(&self, t_us: u64, frame: &CanFrame, sent: bool) {
        self.send(Entry::Can {
            t_us,
            frame: *frame,
            sent,
        });
    }

    /// A window's estimate, with what was refused in it per channel (indexed by
    /// [`Channel::index`]): the `rejected_<ch>` columns of `estimates.csv`.
    pub fn estimate(&self, e: &WindowEstimate, rejected: [u64; 4]) {
        self.send(Entry::Estimate(Box::new(e.clone()), rejected));
    }
}

impl RecordWriter {
    /// Waits for the writer (every [`Recorder`] must be dropped first: it then flushes and
    /// syncs every file) and marks `meta.toml` finished, with the drop count.
    pub fn finish(self) -> Result<u64, ServiceError> {
        let r = self
            .join
            .join()
            .map_err(|_| rec_err(&self.dir, "the writer thread panicked"))?;
        r.map_err(|e| rec_err(&self.dir, e))?;
        let dropped = self.dropped.get();
        let meta = self.dir.join(META_TOML);
        let text = std::fs::read_to_string(&meta).map_err(|e| rec_err(&meta, e))?;
        if !text.contains("finished = false\n") {
            return Err(rec_err(
                &meta,
                "no `finished = false` line to mark finished",
            ));
        }
        let text = text.replace(
            "finished = false\n",
            &format!("finished = true\ndropped = {dropped}\n"),
        );
        write_atomic(&meta, &text)?;
        Ok(dropped)
    }
}

/// A `Write` onto a buffered file that the writer thread can also flush while an
/// [`EstimatesWriter`] owns it.
struct SharedFile(Rc<RefCell<BufWriter<File>>>);

impl SharedFile {
    fn with<T>(
        &self,
        f: impl FnOnce(&mut BufWriter<File>) -> std::io::Result<T>,
    ) -> std::io::Result<T> {
        let mut w = self
            .0
            .try_borrow_mut()
            .map_err(|_| std::io::Error::other("the estimates file is in use"))?;
        f(&mut w)
    }
}

impl Write for SharedFile {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.with(|w| w.write(buf))
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.with(|w| w.flush())
    }
}

/// What the writer thread writes to.
struct Files {
    serial: Vec<BufWriter<File>>,
    can: Option<(BufWriter<File>, String)>,
    estimates: BufWriter<File>,
    channels: Vec<Channel>,
    epoch_unix_us: u64,
    /// Every file, to sync at the end.
    paths: Vec<PathBuf>,
}

fn hex(bytes: &[u8], out: &mut String) {
    use std::fmt::Write as _;
    for b in bytes {
        let _ = write!(out, "{b:02x}");
    }
}

fn write_loop(rx: Receiver<Entry>, files: Files) -> Result<(), BoxError> {
    let Files {
        mut serial,
        mut can,
        estimates,
        channels,
        epoch_unix_us,
        paths,
    } = files;
    let est_file = Rc::new(RefCell::new(estimates));
    let mut estimates =
        EstimatesWriter::with_rejections(SharedFile(Rc::clone(&est_file)), &channels)?;
    let mut line = String::new();
    let mut flushed = Instant::now();
    loop {
        let e = match rx.recv_timeout(FLUSH_EVERY) {
            Ok(e) => Some(e),
            Err(RecvTimeoutError::Timeout) => None,
            Err(RecvTimeoutError::Disconnected) => break,
        };
        line.clear();
        match e {
            None => {}
            Some(Entry::Serial { link, t_us, bytes }) => {
                if let Some(w) = serial.get_mut(link) {
                    line.push_str(&t_us.to_string());
                    line.push(' ');
                    hex(&bytes, &mut line);
                    line.push('\n');
                    w.write_all(line.as_bytes())?;
                }
            }
            Some(Entry::Reopen { link, t_us }) => {
                if let Some(w) = serial.get_mut(link) {
                    writeln!(w, "{t_us} reopen")?;
                }
            }
            Some(Entry::Can { t_us, frame, sent }) => {
                if let Some((w, name)) = can.as_mut() {
                    let entry = DumpEntry {
                        timestamp_us: epoch_unix_us.saturating_add(t_us),
                        interface: name.clone(),
                        record: Record::Frame(frame),
                        direction: Some(if sent { Direction::Tx } else { Direction::Rx }),
                    };
                    ratebench_candump::format_line(&entry, &mut line)?;
                    w.write_all(line.as_bytes())?;
                }
            }
            Some(Entry::Estimate(e, rejected)) => estimates.write_totals(&e, &rejected)?,
        }
        if flushed.elapsed() >= FLUSH_EVERY {
            for w in &mut serial {
                w.flush()?;
            }
            if let Some((w, _)) = can.as_mut() {
                w.flush()?;
            }
            SharedFile(Rc::clone(&est_file)).flush()?;
            flushed = Instant::now();
        }
    }
    for mut w in serial {
        w.flush()?;
    }
    if let Some((mut w, _)) = can {
        w.flush()?;
    }
    estimates.finish()?;
    // A finished recording is on disk before `meta.toml` says so.
    for p in paths {
        File::open(&p)
            .and_then(|f| f.sync_all())
            .map_err(|e| format!("syncing {}: {e}", p.display()))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests;
