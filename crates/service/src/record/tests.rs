//! Tests of recording and replay: the recorder's files, the folder check, and replay of
//! recordings cut as a killed run cuts them.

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

#[test]
fn a_folder_that_is_not_empty_is_refused_unless_forced() {
    let root = tempfile::tempdir().unwrap();
    // A new folder, or an empty one: fine.
    check_record_dir(&root.path().join("new"), false).unwrap();
    let empty = root.path().join("empty");
    std::fs::create_dir(&empty).unwrap();
    check_record_dir(&empty, false).unwrap();
    // One that holds a recording: refused, naming the folder, what it holds, and --force.
    let full = root.path().join("full");
    std::fs::create_dir(&full).unwrap();
    std::fs::write(full.join("meta.toml"), "finished = true\n").unwrap();
    let msg = check_record_dir(&full, false).unwrap_err().to_string();
    assert!(
        msg.contains(&full.display().to_string())
            && msg.contains("not empty")
            && msg.contains("meta.toml")
            && msg.contains("--force"),
        "{msg}"
    );
    check_record_dir(&full, true).unwrap();
    // A file where the folder should be: refused even with --force.
    let file = root.path().join("file");
    std::fs::write(&file, "x").unwrap();
    for force in [false, true] {
        let msg = check_record_dir(&file, force).unwrap_err().to_string();
        assert!(msg.contains("not a folder"), "{msg}");
    }
}

#[test]
fn an_added_file_takes_no_name_of_the_recording() {
    let dir = tempfile::tempdir().unwrap();
    let mut w = extra_file(dir.path(), "truth.csv").unwrap();
    w.write_all(b"t,omega\n").unwrap();
    w.flush().unwrap();
    assert_eq!(
        std::fs::read_to_string(dir.path().join("truth.csv")).unwrap(),
        "t,omega\n"
    );
    for bad in [
        "meta.toml",
        "estimates.csv",
        "serial-kvh.cap",
        "can-can0.log",
        "files",
        "../truth.csv",
        "sub/truth.csv",
        "",
        ".hidden",
    ] {
        let msg = match extra_file(dir.path(), bad) {
            Ok(_) => panic!("{bad:?} accepted"),
            Err(e) => e.to_string(),
        };
        assert!(msg.contains(&format!("{bad:?}")), "{msg}");
    }
}

#[test]
fn utc_dates_are_the_civil_ones() {
    assert_eq!(utc(0), "1970-01-01T00:00:00.000000Z");
    // Values from Python's datetime.
    assert_eq!(utc(1_797_466_501_123_456), "2026-12-17T00:15:01.123456Z");
    assert_eq!(utc(951_868_799_999_999), "2000-02-29T23:59:59.999999Z");
}

/// A finished recording of 1.2 s of the fake bench (paused clock), and its settings.
async fn record(dir: &Path) -> (Settings, crate::testbench::Bench) {
    let mut s = crate::testbench::settings(&[]);
    s.profile = ratebench_core::profile::Profile::constant(0.3);
    let bench = run_recording(dir, &s, crate::testbench::BENCH, 1200).await;
    (s, bench)
}

/// The fake bench run with `s` for `ms`, recording to `dir` (the configuration `config_text`
/// in it); the recording finished with nothing dropped. The bench, to replay with its
/// estimator.
async fn run_recording(
    dir: &Path,
    s: &Settings,
    config_text: &str,
    ms: u64,
) -> crate::testbench::Bench {
    use crate::{RecordOptions, RunOptions};
    let bench = crate::testbench::Bench::new();
    bench.start();
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let (stop, rx) = tokio::sync::oneshot::channel::<()>();
    let run = crate::run(
        s.clone(),
        bench.links(s),
        bench.estimator(),
        prometheus::Registry::new(),
        RunOptions {
            listener: Some(listener),
            record: Some(RecordOptions {
                dir: dir.to_path_buf(),
                config_text: config_text.to_string(),
                config_path: "test.toml".into(),
            }),
        },
        async move {
            let _ = rx.await;
        },
    );
    let join = tokio::spawn(run);
    tokio::time::sleep(Duration::from_millis(ms)).await;
    let _ = stop.send(());
    let report = join.await.unwrap().unwrap();
    assert_eq!(report.record_dropped, 0);
    bench
}

fn meta_value(dir: &Path, key: &str) -> Option<toml::Value> {
    let t: toml::Table = std::fs::read_to_string(dir.join(META_TOML))
        .unwrap()
        .parse()
        .unwrap();
    t.get(key).cloned()
}

/// Cuts `name` as a killed run does: its first `keep` of the lines whole, then half of the
/// next line (a torn write). Returns the whole lines kept.
fn cut_file(dir: &Path, name: &str, keep: usize) -> Vec<String> {
    let p = dir.join(name);
    let text = std::fs::read_to_string(&p).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert!(lines.len() > keep + 1, "{name}: {} lines", lines.len());
    let mut out: String = lines[..keep].iter().map(|l| format!("{l}\n")).collect();
    let next = lines[keep];
    out.push_str(&next[..next.len() / 2]);
    std::fs::write(&p, out).unwrap();
    lines[..keep].iter().map(|l| l.to_string()).collect()
}

fn unfinish(dir: &Path) {
    let p = dir.join(META_TOML);
    let text = std::fs::read_to_string(&p).unwrap();
    let cut = text.replace("finished = true\ndropped = 0\n", "finished = false\n");
    assert_ne!(cut, text);
    std::fs::write(&p, cut).unwrap();
}

fn t_of_serial(line: &str) -> u64 {
    line.split_once(' ').unwrap().0.parse().unwrap()
}

#[tokio::test(start_paused = true)]
async fn the_can_log_is_stamped_in_unix_time_from_the_epoch_in_meta() {
    let dir = tempfile::tempdir().unwrap();
    let before = SystemTime::now().duration_since(UNIX_EPOCH).unwrap();
    record(dir.path()).await;
    let epoch = meta_value(dir.path(), "epoch_unix_us")
        .and_then(|v| v.as_integer())
        .expect("epoch_unix_us in meta.toml") as u64;
    // Taken as the recording started (the paused clock does not move the wall clock much).
    let before = before.as_micros() as u64;
    assert!(
        epoch >= before && epoch - before < 60_000_000,
        "{epoch} vs {before}"
    );
    // A TOML date-time, spelled as `utc` spells it.
    assert!(matches!(
        meta_value(dir.path(), "epoch_utc"),
        Some(toml::Value::Datetime(_))
    ));
    let meta = std::fs::read_to_string(dir.path().join(META_TOML)).unwrap();
    assert!(
        meta.contains(&format!("\nepoch_utc = {}\n", utc(epoch))),
        "{meta}"
    );
    let log = std::fs::read_to_string(dir.path().join("can-can0.log")).unwrap();
    let mut n = 0;
    for (i, line) in log.lines().enumerate() {
        let e: ratebench_candump::Entry<CanFrame> =
            ratebench_candump::parse_line(line, i as u64 + 1).unwrap();
        // Every stamp is the epoch plus the run's time (at most the run's 1.2 s and its stop).
        let t = e
            .timestamp_us
            .checked_sub(epoch)
            .expect("a stamp before the epoch");
        assert!(t < 30_000_000, "line {}: t = {t} µs", i + 1);
        n += 1;
    }
    assert!(n > 100, "{n} frames");
}

/// The crash of issue 13: the files of a killed run end at different times, in torn lines.
/// Without the cut (the same files marked finished) the windows after the earliest end differ;
/// with it, the complete windows replay bit for bit, the others are counted, the torn lines
/// are named.
#[tokio::test(start_paused = true)]
async fn a_recording_cut_by_a_crash_replays_its_complete_windows() {
    let dir = tempfile::tempdir().unwrap();
    let (s, bench) = record(dir.path()).await;
    let whole = std::fs::read_to_string(dir.path().join(ESTIMATES_CSV)).unwrap();
    let n_serial = std::fs::read_to_string(dir.path().join("serial-kvh.cap"))
        .unwrap()
        .lines()
        .count();
    let n_can = std::fs::read_to_string(dir.path().join("can-can0.log"))
        .unwrap()
        .lines()
        .count();
    let n_est = whole.lines().count();
    // The serial capture ends first (60 %), then the CAN log (80 %), then the estimates (90 %).
    let serial = cut_file(dir.path(), "serial-kvh.cap", n_serial * 6 / 10);
    cut_file(dir.path(), "can-can0.log", n_can * 8 / 10);
    let est = cut_file(dir.path(), ESTIMATES_CSV, n_est * 9 / 10);
    let cut_us = t_of_serial(serial.last().unwrap());

    // Reproduced first: marked finished, the cut files replay to other estimates.
    let mut out = Vec::new();
    let r = replay(dir.path(), &s, bench.estimator(), &mut out).unwrap();
    assert!(r.finished && r.cut.is_none());
    assert!(r.differing > 0, "{r:?}");

    unfinish(dir.path());
    let mut out = Vec::new();
    let r = replay(dir.path(), &s, bench.estimator(), &mut out).unwrap();
    assert!(!r.finished);
    assert_eq!(r.dropped, None);
    assert_eq!(
        r.cut,
        Some(Cut {
            t_us: cut_us,
            file: "serial-kvh.cap".into()
        })
    );
    let windows: Vec<&String> = est[1..]
        .iter()
        .filter(|l| {
            let t_end: f64 = l.split(',').nth(1).unwrap().parse().unwrap();
            (t_end * 1e6).round() as u64 <= cut_us
        })
        .collect();
    assert!(
        windows.len() > 100,
        "{} windows before the cut",
        windows.len()
    );
    assert_eq!(r.windows, windows.len());
    assert_eq!(r.skipped_after_cut, est.len() - 1 - windows.len());
    assert!(r.skipped_after_cut > 50, "{r:?}");
    assert_eq!(r.differing, 0, "{:?}", r.first_difference);
    // The bytes: the recorded header and complete windows, nothing else.
    let expected: String = est[..1 + windows.len()]
        .iter()
        .map(|l| format!("{l}\n"))
        .collect();
    assert!(String::from_utf8(out).unwrap() == expected);
    let note = |name: &str, line: usize| {
        let torn = torn_len(dir.path(), name) as u64;
        assert!(torn > 0, "{name}");
        tail::torn_note(Path::new(name), line as u64, torn)
    };
    assert_eq!(
        r.notes,
        vec![
            note("serial-kvh.cap", serial.len() + 1),
            note("can-can0.log", n_can * 8 / 10 + 1),
            note(ESTIMATES_CSV, est.len() + 1),
        ]
    );
}

/// The bytes after the last newline of `name`.
fn torn_len(dir: &Path, name: &str) -> usize {
    let b = std::fs::read(dir.join(name)).unwrap();
    b.len() - b.iter().rposition(|&c| c == b'\n').map_or(0, |i| i + 1)
}

/// Damage in the middle of a file is not a crash's: an error naming the file and the line.
#[tokio::test(start_paused = true)]
async fn a_bad_line_in_the_middle_is_an_error_naming_file_and_line() {
    let dir = tempfile::tempdir().unwrap();
    let (s, bench) = record(dir.path()).await;
    let cases = [
        ("serial-kvh.cap", "12 zz"),
        ("can-can0.log", "(1.000000) can0 12#"),
        (ESTIMATES_CSV, "x,y"),
    ];
    for (name, bad) in cases {
        let p = dir.path().join(name);
        let text = std::fs::read_to_string(&p).unwrap();
        let mut lines: Vec<&str> = text.lines().collect();
        lines[5] = bad;
        let damaged: String = lines.iter().map(|l| format!("{l}\n")).collect();
        std::fs::write(&p, damaged).unwrap();
        let e = replay(dir.path(), &s, bench.estimator(), Vec::new()).unwrap_err();
        let msg = e.to_string();
        assert!(
            msg.contains(name) && msg.contains("line 6"),
            "{name}: {msg}"
        );
        std::fs::write(&p, text).unwrap();
    }
    // Put back, it replays again.
    let r = replay(dir.path(), &s, bench.estimator(), Vec::new()).unwrap();
    assert_eq!(r.differing, 0);
    assert!(r.notes.is_empty(), "{:?}", r.notes);
}

/// A finished recording of `ms` of real time of the fake bench with the configuration `text`
/// (the CAN samples' receipt times then differ from their SYNCs' by the host's scheduling).
async fn record_real(dir: &Path, text: &str, ms: u64) -> (Settings, crate::testbench::Bench) {
    let b = BenchConfig::from_toml(text, "test.toml", Path::new("/")).unwrap();
    let mut s = Settings::from_bench(b).unwrap();
    s.profile = ratebench_core::profile::Profile::constant(0.3);
    let bench = run_recording(dir, &s, text, ms).await;
    (s, bench)
}

/// The SYNC stamps of issue 14 replay bit for bit: the writer records each SYNC (with its
/// counter) as it goes out, the reader each frame, in the order the stamps were decided, and
/// replay decides them again from that order. The same recording replayed as if stamped on
/// receipt gives other estimates: the SYNC stamps are what the estimates were made of.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sync_stamps_replay_bit_for_bit() {
    let dir = tempfile::tempdir().unwrap();
    let text = crate::testbench::BENCH.replace(
        "[service.can]\n",
        "[service.can]\nsync_counter = 8\nsync_rate_hz = 500\n",
    );
    let (s, bench) = record_real(dir.path(), &text, 1500).await;
    assert_eq!(
        meta_value(dir.path(), "can_stamps").and_then(|v| v.as_str().map(String::from)),
        Some("sync".into())
    );
    // Every SYNC is recorded once, by the writer, with its counter 1..=8 in turn.
    let log = std::fs::read_to_string(dir.path().join("can-can0.log")).unwrap();
    let syncs: Vec<u8> = log
        .lines()
        .filter(|l| l.contains(" can0 080#"))
        .map(|l| {
            assert!(l.ends_with(" T"), "{l}");
            let hex = l.split('#').nth(1).unwrap().split(' ').next().unwrap();
            u8::from_str_radix(hex, 16).unwrap()
        })
        .collect();
    assert!(syncs.len() > 200, "{} SYNCs", syncs.len());
    for w in syncs.windows(2) {
        assert_eq!(w[1], w[0] % 8 + 1, "counter sequence {w:?}");
    }
    // Encoder frames are read after the SYNC they answer: stamps differ from receipt times.
    replays_bit_for_bit(dir.path(), &s, &bench);
    let text = std::fs::read_to_string(dir.path().join(META_TOML)).unwrap();
    let stamps = |to: &str| {
        let with = text.replace("can_stamps = \"sync\"", &format!("can_stamps = \"{to}\""));
        replay_with_meta(dir.path(), &with, &s, &bench)
    };
    let r = stamps("receipt").unwrap();
    assert!(r.differing > 0, "receipt stamps replay the same: {r:?}");
    // A bad value is an error naming the key.
    let e = stamps("soon").unwrap_err();
    assert!(e.to_string().contains("can_stamps"), "{e}");
}

/// A real-time recording in `dir` replays bit for bit: more than 200 windows, none
/// differing, and the replayed CSV the recorded one, byte for byte.
fn replays_bit_for_bit(dir: &Path, s: &Settings, bench: &crate::testbench::Bench) {
    let mut out = Vec::new();
    let r = replay(dir, s, bench.estimator(), &mut out).unwrap();
    assert!(r.windows > 200, "{r:?}");
    assert_eq!(r.differing, 0, "{r:?}");
    let recorded = std::fs::read_to_string(dir.join(ESTIMATES_CSV)).unwrap();
    assert_eq!(String::from_utf8(out).unwrap(), recorded, "byte for byte");
    // The same recording in the layout before the uncertainties' split (its columns, from
    // `ur_omega` on, appended at the end) replays on the columns it has.
    let n = recorded
        .lines()
        .next()
        .unwrap()
        .split(',')
        .position(|h| h == "ur_omega")
        .expect("the split's columns");
    let older: String = recorded
        .lines()
        .map(|l| l.split(',').take(n).collect::<Vec<_>>().join(",") + "\n")
        .collect();
    std::fs::write(dir.join(ESTIMATES_CSV), &older).unwrap();
    let r = replay(dir, s, bench.estimator(), Vec::new()).unwrap();
    std::fs::write(dir.join(ESTIMATES_CSV), &recorded).unwrap();
    assert!(r.windows > 200, "{r:?}");
    assert_eq!(r.differing, 0, "the older layout: {r:?}");
}

/// The recording in `dir` replayed with `meta` as its `meta.toml`.
fn replay_with_meta(
    dir: &Path,
    meta: &str,
    s: &Settings,
    bench: &crate::testbench::Bench,
) -> Result<ReplayReport, ServiceError> {
    std::fs::write(dir.join(META_TOML), meta).unwrap();
    replay(dir, s, bench.estimator(), Vec::new())
}

/// With a window lag, the windows end `window_lag_s` before they are cut, `meta.toml` says by
/// how much, and the recording replays bit for bit: replay finds the window cut before each
/// read from the window ends and the lag. Replayed as if cut without a lag, the reads would
/// see later cuts (and drop the samples stamped before them): other estimates.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_window_lag_replays_bit_for_bit() {
    let dir = tempfile::tempdir().unwrap();
    let text = crate::testbench::BENCH
        .replace("window_lag_s = 0.0\n", "window_lag_s = 0.003\n")
        .replace("[service.can]\n", "[service.can]\nsync_rate_hz = 500\n");
    assert!(text.contains("window_lag_s = 0.003"));
    let (s, bench) = record_real(dir.path(), &text, 1500).await;
    assert_eq!(s.window_lag_us(), 3000);
    assert_eq!(
        meta_value(dir.path(), "window_lag_us").and_then(|v| v.as_integer()),
        Some(3000)
    );
    replays_bit_for_bit(dir.path(), &s, &bench);
    let m = std::fs::read_to_string(dir.path().join(META_TOML)).unwrap();
    let with = m.replace("window_lag_us = 3000", "window_lag_us = 0");
    let r = replay_with_meta(dir.path(), &with, &s, &bench).unwrap();
    assert!(r.differing > 0, "the lag changes nothing: {r:?}");
}

/// The round-trip check (issue 14) replays bit for bit: `meta.toml` keeps the margin, and
/// replay rejects the same TPDOs from the recorded SYNC and receipt times. With a margin of
/// 100 µs over the least round trip the real-time test bench's host jitter trips it; the
/// recording counted as if without the check then gives other estimates. Prints how many
/// encoder TPDOs were beyond the margin (found from the log: its SYNCs and receipts).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn round_trip_rejections_replay_bit_for_bit() {
    let dir = tempfile::tempdir().unwrap();
    let text = crate::testbench::BENCH.replace(
        "[service.can]\n",
        "[service.can]\nsync_rate_hz = 500\nround_trip_margin_s = 1e-4\n",
    );
    let (s, bench) = record_real(dir.path(), &text, 1500).await;
    assert_eq!(
        meta_value(dir.path(), "round_trip_margin_us").and_then(|v| v.as_integer()),
        Some(100)
    );
    replays_bit_for_bit(dir.path(), &s, &bench);
    // The encoder's round trips, from the log: receipt less the last SYNC sent before it.
    let epoch = meta_value(dir.path(), "epoch_unix_us")
        .and_then(|v| v.as_integer())
        .unwrap() as u64;
    let log = std::fs::read_to_string(dir.path().join("can-can0.log")).unwrap();
    let (mut last_sync, mut least, mut slow, mut answered) = (None, u64::MAX, 0, 0);
    for l in log.lines() {
        let t = l[1..l.find(')').unwrap()]
            .replace('.', "")
            .parse::<u64>()
            .unwrap()
            - epoch;
        if l.contains(" can0 080#") && l.ends_with(" T") {
            last_sync = Some(t);
        } else if l.contains(" can0 185#") && l.ends_with(" R") {
            let Some(s) = last_sync.filter(|s| *s <= t) else {
                continue;
            };
            answered += 1;
            least = least.min(t - s);
            slow += u64::from(t - s > least + 100);
        }
    }
    println!(
        "{slow} of {answered} encoder TPDOs beyond the least round trip ({least} µs) + 100 µs"
    );
    assert!(answered > 300, "{answered} encoder TPDOs");
    if slow > 0 {
        let m = std::fs::read_to_string(dir.path().join(META_TOML)).unwrap();
        let without: String = m
            .lines()
            .filter(|l| !l.starts_with("round_trip_margin_us"))
            .map(|l| format!("{l}\n"))
            .collect();
        let r = replay_with_meta(dir.path(), &without, &s, &bench).unwrap();
        assert!(r.differing > 0, "the rejections change nothing: {r:?}");
    }
}
