//! Recording (`ratebench run --record DIR`) and replay (`ratebench replay DIR`).
//!
//! A recording folder holds:
//! - `bench.toml`: the bench configuration the run used, each file it names (encoder table,
//!   calibrations, profile: `FILE_KEYS`) copied into `files/` and named there, so the folder
//!   replays on its own (`meta.toml` keeps the `source` it was recorded from, for information);
//! - `files/`: those files;
//! - `serial-<link>.cap`: every read of a serial link, one line each, `<t_us> <hex bytes>`, or
//!   `<t_us> reopen` where the link was reopened (t in µs since the run's epoch);
//! - `can-<link>.log`: every CAN frame received (`R`) and sent (`T`), as a candump log whose
//!   time stamps are µs since the run's epoch (it opens in can-utils and python-can);
//! - `estimates.csv`: the estimates, in the estimates CSV format;
//! - `meta.toml`: `source`, `self_contained = true`, and, written at the end, how many entries
//!   the recorder dropped.
//!
//! The recorder never blocks the caller: entries go through a bounded queue to a writer thread,
//! and when the queue is full the entry is dropped and counted
//! (`ratebench_record_dropped_total`, and `dropped` in `meta.toml`). A recording without drops
//! replays bit for bit: [`replay`] decodes the same bytes at the same times into the same
//! samples, builds the same windows (bounds from `estimates.csv`) and runs a fresh estimator
//! over them, and compares its CSV lines with the recorded ones.

use std::fs::File;
use std::io::{BufRead, BufReader, BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::mpsc::{Receiver, SyncSender, TrySendError, sync_channel};
use std::thread::JoinHandle;

use embedded_can::Frame as _;
use prometheus::IntCounter;
use ratebench_candump::{Direction, Entry as DumpEntry, Record};
use ratebench_core::Channel;
use ratebench_estimator::{EstimatesWriter, RateEstimator, WindowEstimate};
use socketcan::CanFrame;

use crate::config::Settings;
use crate::error::ServiceError;
use crate::links::{CanDispatch, CanMessage, KvhSamples};
use crate::samples::{Sample, SampleStore};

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
    Estimate(Box<WindowEstimate>),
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

impl Recorder {
    /// Creates the folder's files and starts the writer thread.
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
        let write = |name: &str, text: &str| {
            let p = dir.join(name);
            std::fs::write(&p, text).map_err(|e| rec_err(&p, e))
        };
        let source = config_path
            .canonicalize()
            .unwrap_or_else(|_| config_path.to_path_buf());
        let base = source.parent().unwrap_or(Path::new("."));
        write("bench.toml", &self_contained(config_text, base, dir)?)?;
        write(
            "meta.toml",
            &format!(
                "source = {:?}\nself_contained = true\nfinished = false\n",
                source.display().to_string()
            ),
        )?;
        let open = |name: String| -> Result<BufWriter<File>, ServiceError> {
            let p = dir.join(name);
            Ok(BufWriter::new(
                File::create(&p).map_err(|e| rec_err(&p, e))?,
            ))
        };
        let serial: Vec<BufWriter<File>> = settings
            .service
            .serial
            .iter()
            .map(|s| open(format!("serial-{}.cap", s.name)))
            .collect::<Result<_, _>>()?;
        let can = match can_link {
            Some(name) => Some((open(format!("can-{name}.log"))?, name.to_string())),
            None => None,
        };
        let channels: Vec<Channel> = Channel::ALL
            .into_iter()
            .filter(|c| settings.bench.channels.has(*c))
            .collect();
        let est_path = dir.join("estimates.csv");
        let estimates = EstimatesWriter::new(open("estimates.csv".into())?, &channels)
            .map_err(|e| rec_err(&est_path, e))?;
        let (tx, rx) = sync_channel(queue);
        let join = std::thread::Builder::new()
            .name("ratebench-recorder".into())
            .spawn(move || write_loop(rx, serial, can, estimates))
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

    /// An estimate.
    pub fn estimate(&self, e: &WindowEstimate) {
        self.send(Entry::Estimate(Box::new(e.clone())));
    }
}

impl RecordWriter {
    /// Waits for the writer (every [`Recorder`] must be dropped first) and writes `meta.toml`.
    pub fn finish(self) -> Result<u64, ServiceError> {
        let r = self
            .join
            .join()
            .map_err(|_| rec_err(&self.dir, "the writer thread panicked"))?;
        r.map_err(|e| rec_err(&self.dir, e))?;
        let dropped = self.dropped.get();
        let meta = self.dir.join("meta.toml");
        let text = std::fs::read_to_string(&meta).map_err(|e| rec_err(&meta, e))?;
        let text = text.replace(
            "finished = false\n",
            &format!("finished = true\ndropped = {dropped}\n"),
        );
        std::fs::write(&meta, text).map_err(|e| rec_err(&meta, e))?;
        Ok(dropped)
    }
}

fn hex(bytes: &[u8], out: &mut String) {
    use std::fmt::Write as _;
    for b in bytes {
        let _ = write!(out, "{b:02x}");
    }
}

fn write_loop(
    rx: Receiver<Entry>,
    mut serial: Vec<BufWriter<File>>,
    mut can: Option<(BufWriter<File>, String)>,
    mut estimates: EstimatesWriter<BufWriter<File>>,
) -> Result<(), BoxError> {
    let mut line = String::new();
    while let Ok(e) = rx.recv() {
        line.clear();
        match e {
            Entry::Serial { link, t_us, bytes } => {
                if let Some(w) = serial.get_mut(link) {
                    line.push_str(&t_us.to_string());
                    line.push(' ');
                    hex(&bytes, &mut line);
                    line.push('\n');
                    w.write_all(line.as_bytes())?;
                }
            }
            Entry::Reopen { link, t_us } => {
                if let Some(w) = serial.get_mut(link) {
                    writeln!(w, "{t_us} reopen")?;
                }
            }
            Entry::Can { t_us, frame, sent } => {
                if let Some((w, name)) = can.as_mut() {
                    let entry = DumpEntry {
                        timestamp_us: t_us,
                        interface: name.clone(),
                        record: Record::Frame(frame),
                        direction: Some(if sent { Direction::Tx } else { Direction::Rx }),
                    };
                    ratebench_candump::format_line(&entry, &mut line)?;
                    if !line.ends_with('\n') {
                        line.push('\n');
                    }
                    w.write_all(line.as_bytes())?;
                }
            }
            Entry::Estimate(e) => estimates.write(&e)?,
        }
    }
    for mut w in serial {
        w.flush()?;
    }
    if let Some((mut w, _)) = can {
        w.flush()?;
    }
    estimates.finish()?;
    Ok(())
}

/// What a replay found.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ReplayReport {
    /// Windows re-estimated.
    pub windows: usize,
    /// Windows whose CSV line differs from the recorded one (0: bit for bit).
    pub differing: usize,
    /// The first differing window: recorded line, replayed line.
    pub first_difference: Option<(String, String)>,
    /// Entries the recorder had dropped (a recording with drops cannot replay exactly).
    pub dropped: Option<u64>,
}

fn parse_hex(s: &str) -> Option<Vec<u8>> {
    if !s.len().is_multiple_of(2) {
        return None;
    }
    (0..s.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(s.get(i..i + 2)?, 16).ok())
        .collect()
}

fn to_us(s: &str) -> Option<u64> {
    let v: f64 = s.parse().ok()?;
    (v.is_finite() && v >= 0.0).then(|| (v * 1e6).round() as u64)
}

/// The configuration keys that name files, as paths of tables: each is resolved against the
/// configuration's folder.
pub(crate) const FILE_KEYS: [&[&str]; 6] = [
    &["channels", "gyro", "calibration"],
    &["channels", "tangential", "calibration"],
    &["channels", "centripetal", "calibration"],
    &["channels", "encoder", "calibration"],
    &["channels", "encoder", "systematic_table"],
    &["service", "profile"],
];

/// The folder of a recording that holds the files its configuration names.
pub(crate) const FILES_DIR: &str = "files";

/// The value at `key` (a path of tables) in `t`.
fn lookup<'a>(t: &'a mut toml::Table, key: &[&str]) -> Option<&'a mut toml::Value> {
    let (first, rest) = key.split_first()?;
    let v = t.get_mut(*first)?;
    if rest.is_empty() {
        Some(v)
    } else {
        lookup(v.as_table_mut()?, rest)
    }
}

/// `config_text` with every file it names ([`FILE_KEYS`], resolved against `base`) copied into
/// `dir/files/` and named there, relative to `dir`: so the recording replays from its own
/// folder once the one it was recorded from is gone. A named file that cannot be read is an
/// error naming the key and the path (the recording would not replay).
fn self_contained(config_text: &str, base: &Path, dir: &Path) -> Result<String, ServiceError> {
    let mut table: toml::Table = config_text
        .parse()
        .map_err(|e: toml::de::Error| rec_err(&dir.join("bench.toml"), e))?;
    // (name in files/, source) of the files copied so far.
    let mut copied: Vec<(String, PathBuf)> = Vec::new();
    for key in FILE_KEYS {
        let Some(value) = lookup(&mut table, key) else {
            continue;
        };
        let Some(name) = value.as_str() else {
            // Not a string: the config's own validation names it; leave it as it is.
            continue;
        };
        let src = base.join(name);
        let stored = match copied.iter().find(|(_, s)| *s == src) {
            Some((n, _)) => n.clone(),
            None => {
                let file_name = src
                    .file_name()
                    .map(|f| f.to_string_lossy().into_owned())
                    .unwrap_or_else(|| "file".into());
                let mut n = file_name.clone();
                let mut i = 1;
                while copied.iter().any(|(c, _)| *c == n) {
                    i += 1;
                    n = format!("{i}-{file_name}");
                }
                let files = dir.join(FILES_DIR);
                std::fs::create_dir_all(&files).map_err(|e| rec_err(&files, e))?;
                std::fs::copy(&src, files.join(&n)).map_err(|e| {
                    rec_err(
                        &src,
                        format!(
                            "`{}` names this file, which the recording must hold: {e}",
                            key.join(".")
                        ),
                    )
                })?;
                copied.push((n.clone(), src));
                n
            }
        };
        *value = toml::Value::String(format!("{FILES_DIR}/{stored}"));
    }
    toml::to_string(&table).map_err(|e| rec_err(&dir.join("bench.toml"), e))
}

/// The settings of a recording: its `bench.toml`, and the folder its relative paths resolve
/// against: the recording's own for a self-contained recording (`self_contained = true` in
/// `meta.toml`: the files it names were copied into `files/`), else (an older recording) the
/// folder of the configuration it was recorded from (`meta.toml`'s `source`), or the
/// recording's own folder when that is gone.
pub fn recording_config(dir: &Path) -> Result<(String, PathBuf), ServiceError> {
    let bench = dir.join("bench.toml");
    let text = std::fs::read_to_string(&bench).map_err(|e| rec_err(&bench, e))?;
    let meta = dir.join("meta.toml");
    let meta = std::fs::read_to_string(&meta)
        .ok()
        .and_then(|m| m.parse::<toml::Table>().ok());
    let self_contained = meta
        .as_ref()
        .and_then(|t| t.get("self_contained"))
        .and_then(toml::Value::as_bool)
        .unwrap_or(false);
    if self_contained {
        return Ok((text, dir.to_path_buf()));
    }
    let source = meta
        .as_ref()
        .and_then(|t| t.get("source").and_then(|s| s.as_str()).map(PathBuf::from));
    let base = source
        .as_ref()
        .and_then(|s| s.parent())
        .filter(|p| p.is_dir())
        .map(Path::to_path_buf)
        .unwrap_or_else(|| dir.to_path_buf());
    Ok((text, base))
}

/// Re-runs `estimator` over the recording in `dir` made with `settings`, writes the estimates
/// CSV to `out`, and compares it with the recorded one line by line.
pub fn replay(
    dir: &Path,
    settings: &Settings,
    mut estimator: Box<dyn RateEstimator>,
    out: impl Write,
) -> Result<ReplayReport, ServiceError> {
    let timeouts = settings.timeouts_us();
    let mut store = SampleStore::new(timeouts, u64::MAX);
    let mut samples: Vec<Sample> = Vec::new();
    for s in &settings.service.serial {
        let path = dir.join(format!("serial-{}.cap", s.name));
        let file = File::open(&path).map_err(|e| rec_err(&path, e))?;
        let gyro_unit = settings.gyro_unit();
        let mut kvh = KvhSamples::new(s, gyro_unit);
        for (i, line) in BufReader::new(file).lines().enumerate() {
            let line = line.map_err(|e| rec_err(&path, e))?;
            let bad = || rec_err(&path, format!("line {}: expected `<t_us> <hex>`", i + 1));
            let (t, rest) = line.split_once(' ').ok_or_else(bad)?;
            let t: u64 = t.parse().map_err(|_| bad())?;
            if rest == "reopen" {
                kvh.reopened();
            } else {
                kvh.feed(&parse_hex(rest).ok_or_else(bad)?, t, &mut samples);
            }
        }
    }
    if let Some(can) = &settings.service.can {
        let path = dir.join(format!("can-{}.log", can.name));
        let file = File::open(&path).map_err(|e| rec_err(&path, e))?;
        let mut dispatch = CanDispatch::from_settings(settings)?;
        let mut reader = ratebench_candump::Reader::<_, CanFrame>::new(BufReader::new(file));
        loop {
            match reader.next_entry() {
                Ok(None) => break,
                Ok(Some(e)) => {
                    if e.direction == Some(Direction::Tx) {
                        continue;
                    }
                    if let Record::Frame(f) = e.record
                        && !f.is_remote_frame()
                        && let CanMessage::Samples(s) = dispatch.dispatch(&f, e.timestamp_us)
                    {
                        samples.extend(s);
                    }
                }
                Err(e) => return Err(rec_err(&path, e)),
            }
        }
    }
    // The live store took samples in receipt order; per channel that is time order.
    samples.sort_by_key(|s| s.t_us);
    for s in samples {
        store.push(s);
    }
    let est_path = dir.join("estimates.csv");
    let text = std::fs::read_to_string(&est_path).map_err(|e| rec_err(&est_path, e))?;
    let mut lines = text.lines();
    let header = lines.next().unwrap_or_default();
    let channels: Vec<Channel> = Channel::ALL
        .into_iter()
        .filter(|c| settings.bench.channels.has(*c))
        .collect();
    let mut replayed: Vec<u8> = Vec::new();
    let mut w = EstimatesWriter::new(&mut replayed, &channels).map_err(|e| rec_err(dir, e))?;
    let mut report = ReplayReport {
        windows: 0,
        differing: 0,
        first_difference: None,
        dropped: None,
    };
    let mut recorded_lines = Vec::new();
    for (i, line) in lines.enumerate() {
        let mut f = line.split(',');
        let (Some(a), Some(b)) = (f.next().and_then(to_us), f.next().and_then(to_us)) else {
            return Err(rec_err(
                &est_path,
                format!("line {}: expected t_start,t_end in s", i + 2),
            ));
        };
        let (rows, _) = store.window(a, b);
        let est = estimator.estimate(
            crate::samples::seconds(a),
            crate::samples::seconds(b),
            &rows,
        );
        w.write(&est).map_err(|e| rec_err(dir, e))?;
        recorded_lines.push(line);
        report.windows += 1;
    }
    w.finish().map_err(|e| rec_err(dir, e))?;
    let replayed_text = String::from_utf8_lossy(&replayed).into_owned();
    let mut rl = replayed_text.lines();
    if rl.next() != Some(header) {
        report.differing += 1;
    }
    for (rec, rep) in recorded_lines.iter().zip(rl) {
        if *rec != rep {
            report.differing += 1;
            if report.first_difference.is_none() {
                report.first_difference = Some((rec.to_string(), rep.to_string()));
            }
        }
    }
    let mut out = out;
    out.write_all(&replayed).map_err(|e| rec_err(dir, e))?;
    report.dropped = std::fs::read_to_string(dir.join("meta.toml"))
        .ok()
        .and_then(|m| m.parse::<toml::Table>().ok())
        .and_then(|t| t.get("dropped").and_then(|d| d.as_integer()))
        .map(|d| d as u64);
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;
    use ratebench_core::BenchConfig;

    #[test]
    fn a_recording_that_cannot_be_read_keeps_the_os_error() {
        let dir = tempfile::tempdir().unwrap();
        let missing = dir.path().join("nothing-here");
        let err = recording_config(&missing).unwrap_err();
        let ServiceError::Record { path, .. } = &err else {
            panic!("expected a recording error, got {err:?}");
        };
        assert_eq!(path, &missing.join("bench.toml").display().to_string());
        let source = std::error::Error::source(&err).expect("a source");
        let io = source
            .downcast_ref::<std::io::Error>()
            .expect("the OS error as the source");
        assert_eq!(io.kind(), std::io::ErrorKind::NotFound);
    }

    #[test]
    fn a_full_queue_drops_and_counts_instead_of_blocking() {
        let dir = tempfile::tempdir().unwrap();
        let settings = crate::testbench::settings(&[]);
        let dropped = IntCounter::new("d", "d").unwrap();
        let (rec, writer) = Recorder::create(
            dir.path(),
            &settings,
            crate::testbench::BENCH,
            Path::new("test.toml"),
            Some("can0"),
            16,
            dropped.clone(),
        )
        .unwrap();
        let chunk = vec![0xA5u8; 4096];
        let n = 20_000u64;
        let t0 = std::time::Instant::now();
        for t in 0..n {
            rec.serial(0, t, &chunk);
        }
        let send_time = t0.elapsed();
        drop(rec);
        let d = writer.finish().unwrap();
        let written = std::fs::read_to_string(dir.path().join("serial-kvh.cap"))
            .unwrap()
            .lines()
            .count() as u64;
        // Nothing lost silently: every entry is either written or counted.
        assert_eq!(written + d, n, "written {written}, dropped {d}");
        assert_eq!(dropped.get(), d);
        let meta = std::fs::read_to_string(dir.path().join("meta.toml")).unwrap();
        assert!(meta.contains(&format!("dropped = {d}")), "{meta}");
        // 80 MB of hex cannot be written as fast as it is offered: the sender did not wait.
        assert!(d > 0, "no drop in {send_time:?}");
    }

    /// A recording holds the files its configuration names (here the encoder's systematic
    /// table, named relative to the source folder, and a profile in a subfolder, named twice
    /// the same way is copied once), and its configuration names them there: it loads, with
    /// the same table, once the source folder is gone.
    #[test]
    fn a_recording_holds_the_files_its_configuration_names() {
        let src = tempfile::tempdir().unwrap();
        let table = "angle,error\n0.0,1e-6\n3.0,-2e-6\n6.0,1e-6\n";
        std::fs::write(src.path().join("encoder_sys.csv"), table).unwrap();
        std::fs::create_dir(src.path().join("profiles")).unwrap();
        let profile = "[[segment]]\nkind = \"constant\"\nrate = 0.1\n";
        std::fs::write(src.path().join("profiles/slow.toml"), profile).unwrap();
        let text = crate::testbench::BENCH
            .replace(
                "[channels.encoder]\n",
                "[channels.encoder]\nsystematic_table = \"encoder_sys.csv\"\n",
            )
            .replace(
                "[service]\n",
                "[service]\nprofile = \"profiles/slow.toml\"\n",
            );
        assert!(text.contains("systematic_table") && text.contains("profile ="));
        let config_path = src.path().join("bench.toml");
        std::fs::write(&config_path, &text).unwrap();
        let live = Settings::from_bench(BenchConfig::load(&config_path).unwrap()).unwrap();
        let rec = tempfile::tempdir().unwrap();
        let dropped = IntCounter::new("d", "d").unwrap();
        let (r, writer) =
            Recorder::create(rec.path(), &live, &text, &config_path, None, 16, dropped).unwrap();
        drop(r);
        writer.finish().unwrap();
        drop(src);
        assert!(!config_path.exists());

        let stored = std::fs::read_to_string(rec.path().join("files/encoder_sys.csv")).unwrap();
        assert_eq!(stored, table);
        let (text, base) = recording_config(rec.path()).unwrap();
        assert_eq!(base, rec.path());
        assert!(text.contains("files/encoder_sys.csv"), "{text}");
        let file = rec.path().join("bench.toml").display().to_string();
        let bench = BenchConfig::from_toml(&text, &file, &base).unwrap();
        assert_eq!(bench.encoder_systematic, live.bench.encoder_systematic);
        assert!(bench.encoder_systematic.is_some());
        let replayed = Settings::from_bench(bench).unwrap();
        assert_eq!(replayed.profile, live.profile);

        // A file that cannot be copied is an error naming the key.
        let bad = crate::testbench::BENCH.replace(
            "[channels.encoder]\n",
            "[channels.encoder]\ncalibration = \"gone.toml\"\n",
        );
        let rec2 = tempfile::tempdir().unwrap();
        let e = match Recorder::create(
            rec2.path(),
            &live,
            &bad,
            &rec.path().join("x.toml"),
            None,
            16,
            IntCounter::new("d", "d").unwrap(),
        ) {
            Err(e) => e,
            Ok(_) => panic!("a missing file is not an error"),
        };
        let msg = e.to_string();
        assert!(
            msg.contains("channels.encoder.calibration") && msg.contains("gone.toml"),
            "{msg}"
        );
    }
}
