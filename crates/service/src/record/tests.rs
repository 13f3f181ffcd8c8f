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
    let (bench, _) = run_recording(dir, &s, crate::testbench::BENCH, 1200).await;
    (s, bench)
}

/// The fake bench run with `s` for `ms`, recording to `dir` (the configuration `config_text`
/// in it); the recording finished with nothing dropped. The bench, to replay with its
/// estimator, and the run's metrics.
async fn run_recording(
    dir: &Path,
    s: &Settings,
    config_text: &str,
    ms: u64,
) -> (crate::testbench::Bench, prometheus::Registry) {
    let bench = crate::testbench::Bench::new();
    bench.start();
    let links = (bench.links(s), bench.estimator());
    let registry = run_recording_with(dir, s, links, config_text, ms).await;
    (bench, registry)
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
/// (the CAN samples' receipt times then differ from their SYNCs' by the host's scheduling),
/// and the run's metrics.
async fn record_real(
    dir: &Path,
    text: &str,
    ms: u64,
) -> (Settings, crate::testbench::Bench, prometheus::Registry) {
    let b = BenchConfig::from_toml(text, "test.toml", Path::new("/")).unwrap();
    let mut s = Settings::from_bench(b).unwrap();
    s.profile = ratebench_core::profile::Profile::constant(0.3);
    let (bench, registry) = run_recording(dir, &s, text, ms).await;
    (s, bench, registry)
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
    let (s, bench, _) = record_real(dir.path(), &text, 1500).await;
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
    // The same recording in the layouts before the `rejected_<ch>` counts, and before the
    // uncertainties' split as well, replays on the columns it has.
    for older in [
        without_columns(&recorded, |h| h.starts_with("rejected_")),
        without_columns(&recorded, |h| {
            ["rejected_", "ur_", "us_"].iter().any(|p| h.starts_with(p))
        }),
    ] {
        std::fs::write(dir.join(ESTIMATES_CSV), &older).unwrap();
        let r = replay(dir, s, bench.estimator(), Vec::new()).unwrap();
        std::fs::write(dir.join(ESTIMATES_CSV), &recorded).unwrap();
        assert!(r.windows > 200, "{r:?}");
        assert_eq!(r.differing, 0, "an older layout: {r:?}");
    }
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
    let (s, bench, _) = record_real(dir.path(), &text, 1500).await;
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
    let (s, bench, registry) = record_real(dir.path(), &text, 1500).await;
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
    // The store's rejections are in the encoder's `rejected_encoder` column, window by window,
    // as in the metrics (the test bench's estimator refuses nothing of its own; with sliding
    // windows a sample is counted in every window that holds it, in both).
    let recorded = std::fs::read_to_string(dir.path().join(ESTIMATES_CSV)).unwrap();
    let in_file: u64 = named_rows(&recorded)
        .iter()
        .map(|r| r["rejected_encoder"].parse::<u64>().unwrap())
        .sum();
    let metrics = crate::metrics::encode(&registry);
    let in_metrics = crate::metrics::test_support::value(
        &metrics,
        "ratebench_channel_rejected_samples_total{channel=\"encoder\",reason=\"slow_round_trip\"}",
    );
    println!("rejected_encoder: {in_file} over the windows, {in_metrics} in the metrics");
    assert_eq!(in_file as f64, in_metrics);
    assert_eq!(in_metrics, rejected_in_metrics(&metrics, "encoder"));
    assert!(
        slow == 0 || in_file > 0,
        "{slow} slow TPDOs in the log, none in the file"
    );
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

/// A KVH gyro on a memory pipe for [`a_bad_gyro_sample_is_counted_in_its_window_and_replays`]:
/// a format A frame every ms with the fake bench's rate, but `bad` in its frame number `at`
/// (counted from the first frame sent on each opening).
struct BadGyro {
    plant: std::sync::Arc<std::sync::Mutex<crate::testbench::Plant>>,
    at: u64,
    bad: f32,
}

impl crate::links::SerialOpener for BadGyro {
    fn open(
        &self,
    ) -> crate::links::BoxFuture<'_, Result<crate::links::SerialStream, ratebench_link::LinkError>>
    {
        use tokio::io::AsyncWriteExt as _;
        let (plant, at, bad) = (self.plant.clone(), self.at, self.bad);
        Box::pin(async move {
            let (service, mut device) = tokio::io::duplex(1 << 16);
            tokio::spawn(async move {
                let mut iv = tokio::time::interval(Duration::from_millis(1));
                let mut buf = Vec::new();
                for seq in 0u64.. {
                    iv.tick().await;
                    let w = plant.lock().unwrap().w as f32;
                    let f = ratebench_kvh::Frame {
                        gyro: [0.0, 0.0, if seq == at { bad } else { w }],
                        accel: [0.0, 0.0, 1.0],
                        status: ratebench_kvh::Status::NORMAL,
                        sequence: ratebench_kvh::Sequence::wrapping(seq),
                        temperature: 20,
                        timestamp_us: None,
                    };
                    buf.clear();
                    f.encode(&mut buf);
                    if device.write_all(&buf).await.is_err() {
                        return;
                    }
                }
            });
            Ok(Box::new(service) as crate::links::SerialStream)
        })
    }

    fn describe(&self) -> String {
        "memory pipe with a bad frame".into()
    }
}

/// The fake bench run with `s` and `links` for `ms`, recording to `dir` with `estimator`; the
/// recording finished with nothing dropped. The run's metrics registry (what `/metrics`
/// serves).
async fn run_recording_with(
    dir: &Path,
    s: &Settings,
    (links, estimator): (
        crate::links::Links,
        Box<dyn ratebench_estimator::RateEstimator>,
    ),
    config_text: &str,
    ms: u64,
) -> prometheus::Registry {
    use crate::{RecordOptions, RunOptions};
    let registry = prometheus::Registry::new();
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let (stop, rx) = tokio::sync::oneshot::channel::<()>();
    let run = crate::run(
        s.clone(),
        links,
        estimator,
        registry.clone(),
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
    registry
}

/// A CSV with a header as rows of named fields.
fn named_rows(text: &str) -> Vec<std::collections::HashMap<String, String>> {
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().expect("a header").split(',').collect();
    lines
        .map(|l| {
            header
                .iter()
                .zip(l.split(','))
                .map(|(h, v)| (h.to_string(), v.to_string()))
                .collect()
        })
        .collect()
}

/// The sum of `channel`'s series of `ratebench_channel_rejected_samples_total` and
/// `ratebench_channel_rejected_windows_total` (every reason) in the metrics `text`.
fn rejected_in_metrics(text: &str, channel: &str) -> f64 {
    let mut sum = 0.0;
    for family in [
        "ratebench_channel_rejected_samples_total",
        "ratebench_channel_rejected_windows_total",
    ] {
        let prefix = format!("{family}{{channel=\"{channel}\",");
        for l in text.lines().filter(|l| l.starts_with(&prefix)) {
            sum += l.rsplit(' ').next().unwrap().parse::<f64>().unwrap();
        }
    }
    sum
}

/// `estimates.csv` with the columns whose names `drop` accepts left out: the layout of a
/// recording made before they were added.
fn without_columns(text: &str, drop: impl Fn(&str) -> bool) -> String {
    let keep: Vec<bool> = text
        .lines()
        .next()
        .unwrap()
        .split(',')
        .map(|h| !drop(h))
        .collect();
    text.lines()
        .map(|l| {
            l.split(',')
                .zip(&keep)
                .filter(|(_, k)| **k)
                .map(|(f, _)| f)
                .collect::<Vec<_>>()
                .join(",")
                + "\n"
        })
        .collect()
}

/// Issue 14, "every rejection is counted in the estimates output and in the metrics": the
/// gyro sends one frame holding the f32 maximum, beyond its `range` (10 rad/s). The estimator
/// (`mean`, the crate's, with its screen) refuses it: `rejected_gyro` is 1 in the window that
/// holds its stamp and 0 in every other, and `/metrics` counts it, once, as out of range.
/// Replay gives the same columns bit for bit; a count changed in the file is a difference;
/// the recording cut to the layouts before the counts (and before the uncertainties' split)
/// replays on its own columns.
#[tokio::test(start_paused = true)]
async fn a_bad_gyro_sample_is_counted_in_its_window_and_replays() {
    let dir = tempfile::tempdir().unwrap();
    let text = crate::testbench::BENCH
        .replace("[channels.gyro]\n", "[channels.gyro]\nrange = 10.0\n")
        // The fake gyro reads the plant's rate without noise: identical values are not a
        // stuck output here.
        .replace(
            "[service]\n",
            "[estimator]\nstuck_samples = 0\n\n[service]\n",
        )
        // Windows back to back (sliding ones would each count the sample they hold).
        .replace(
            "method = \"mean\"\nrate_hz = 1000\n",
            "method = \"mean\"\nrate_hz = 100\n",
        );
    assert!(text.contains("rate_hz = 100\n"));
    let b = BenchConfig::from_toml(&text, "test.toml", Path::new("/")).unwrap();
    let mut s = Settings::from_bench(b).unwrap();
    s.profile = ratebench_core::profile::Profile::constant(0.3);
    let estimator = || ratebench_estimator::build(ratebench_estimator::Method::Mean, &s.bench);
    let bench = crate::testbench::Bench::new();
    bench.start();
    let mut links = bench.links(&s);
    links.serial[0].opener = Box::new(BadGyro {
        plant: bench.plant.clone(),
        at: 700,
        bad: f32::MAX,
    });
    let registry =
        run_recording_with(dir.path(), &s, (links, estimator().unwrap()), &text, 1200).await;
    let metrics = crate::metrics::encode(&registry);

    // The bad frame's read, by its gyro field (f32::MAX, big-endian), and its stamp.
    let cap = std::fs::read_to_string(dir.path().join("serial-kvh.cap")).unwrap();
    let reads: Vec<&str> = cap.lines().filter(|l| l.contains("7f7fffff")).collect();
    assert_eq!(reads.len(), 1, "{reads:?}");
    let latency_us = (s.service.serial[0].latency_s * 1e6).round() as u64;
    let stamp = t_of_serial(reads[0]) - latency_us;

    let recorded = std::fs::read_to_string(dir.path().join(ESTIMATES_CSV)).unwrap();
    let rows = named_rows(&recorded);
    assert!(rows.len() > 100, "{} windows", rows.len());
    let us = |r: &std::collections::HashMap<String, String>, k: &str| -> u64 {
        (r[k].parse::<f64>().unwrap() * 1e6).round() as u64
    };
    let count = |r: &std::collections::HashMap<String, String>, c: &str| -> u64 {
        r[&format!("rejected_{c}")].parse().unwrap()
    };
    let holding: Vec<usize> = (0..rows.len())
        .filter(|&i| us(&rows[i], "t_start") <= stamp && stamp < us(&rows[i], "t_end"))
        .collect();
    assert_eq!(holding.len(), 1, "windows holding {stamp} µs: {holding:?}");
    let k = holding[0];
    for (i, r) in rows.iter().enumerate() {
        let expected = u64::from(i == k);
        assert_eq!(count(r, "gyro"), expected, "window {i}: {r:?}");
    }
    // The metrics count it once, as out of range, and every count of the file is in them.
    let out_of_range = crate::metrics::test_support::value(
        &metrics,
        "ratebench_channel_rejected_samples_total{channel=\"gyro\",reason=\"out_of_range\"}",
    );
    assert_eq!(out_of_range, 1.0);
    for c in ["gyro", "encoder"] {
        let in_file: u64 = rows.iter().map(|r| count(r, c)).sum();
        assert_eq!(in_file as f64, rejected_in_metrics(&metrics, c), "{c}");
    }

    println!(
        "the f32 maximum stamped at {stamp} µs: rejected_gyro = 1 in window {k} [{}, {}) of {}, \
         0 in the others; gyro out_of_range in the metrics {out_of_range}",
        rows[k]["t_start"],
        rows[k]["t_end"],
        rows.len()
    );
    // Replay: the same counts, bit for bit.
    let mut out = Vec::new();
    let r = replay(dir.path(), &s, estimator().unwrap(), &mut out).unwrap();
    assert_eq!((r.windows, r.differing), (rows.len(), 0), "{r:?}");
    assert!(String::from_utf8(out).unwrap() == recorded, "byte for byte");

    // A count changed in the file is a difference replay finds.
    let lines: Vec<&str> = recorded.lines().collect();
    let mut fields: Vec<&str> = lines[k + 1].split(',').collect();
    let col = lines[0]
        .split(',')
        .position(|h| h == "rejected_gyro")
        .unwrap();
    assert_eq!(fields[col], "1");
    fields[col] = "0";
    let changed = fields.join(",");
    let tampered: String = lines
        .iter()
        .enumerate()
        .map(|(i, l)| {
            if i == k + 1 {
                format!("{changed}\n")
            } else {
                format!("{l}\n")
            }
        })
        .collect();
    let est = dir.path().join(ESTIMATES_CSV);
    std::fs::write(&est, &tampered).unwrap();
    let r = replay(dir.path(), &s, estimator().unwrap(), Vec::new()).unwrap();
    assert_eq!(r.differing, 1, "{r:?}");
    assert_eq!(
        r.first_difference.as_ref().map(|d| d.0.as_str()),
        Some(changed.as_str())
    );

    // The layouts before the counts, and before the uncertainties' split as well, replay on
    // their own columns.
    let older = [
        without_columns(&recorded, |h| h.starts_with("rejected_")),
        without_columns(&recorded, |h| {
            ["rejected_", "ur_", "us_"].iter().any(|p| h.starts_with(p))
        }),
    ];
    for layout in &older {
        assert!(!layout.lines().next().unwrap().contains("rejected_"));
        std::fs::write(&est, layout).unwrap();
        let r = replay(dir.path(), &s, estimator().unwrap(), Vec::new()).unwrap();
        assert_eq!((r.windows, r.differing), (rows.len(), 0), "{r:?}");
    }
    // A layout that is not an older one (a column renamed) is a difference.
    std::fs::write(&est, recorded.replacen("rejected_gyro", "refused_gyro", 1)).unwrap();
    let r = replay(dir.path(), &s, estimator().unwrap(), Vec::new()).unwrap();
    assert!(r.differing > 0, "{r:?}");
    std::fs::write(&est, &recorded).unwrap();
}

/// The windows an estimator was given: their bounds and rows, in order.
type SeenWindows =
    std::sync::Arc<std::sync::Mutex<Vec<(f64, f64, Vec<ratebench_core::SampleRow>)>>>;

/// An estimator that notes the windows it is given, then asks `inner`.
struct Spy {
    inner: Box<dyn ratebench_estimator::RateEstimator>,
    seen: SeenWindows,
}

impl ratebench_estimator::RateEstimator for Spy {
    fn name(&self) -> &'static str {
        self.inner.name()
    }

    fn estimate(
        &mut self,
        t_start: f64,
        t_end: f64,
        rows: &[ratebench_core::SampleRow],
    ) -> ratebench_estimator::WindowEstimate {
        self.seen
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .push((t_start, t_end, rows.to_vec()));
        self.inner.estimate(t_start, t_end, rows)
    }

    fn rejections(&self) -> ratebench_estimator::Rejections {
        self.inner.rejections()
    }
}

/// The encoder's own time uncertainty from each TPDO's round trip (issue 14) replays bit for
/// bit: on the real-time test bench the round trips vary with the host's scheduling, and the
/// rows replay gives the estimator (their stamps, moved by part of the excess, and their
/// `encoder_time_u`) are the very rows the live run gave it, bit for bit; `meta.toml` says
/// the u was on, and the recording replayed as if it was off gives other rows and estimates.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn round_trip_time_uncertainties_replay_bit_for_bit() {
    time_uncertainties_replay_bit_for_bit("round_trip").await;
}

/// The same with the law learned from the encoder's angles: the learner, fed in stamp order
/// from the recorded frames, gives the same stamps and u bit for bit; replayed as the fixed
/// round-trip model, the rows differ.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn learned_time_uncertainties_replay_bit_for_bit() {
    time_uncertainties_replay_bit_for_bit("learned").await;
}

async fn time_uncertainties_replay_bit_for_bit(mode: &str) {
    let dir = tempfile::tempdir().unwrap();
    let text = crate::testbench::BENCH.replace(
        "[service.can]\n",
        &format!("[service.can]\nsync_rate_hz = 500\nencoder_time_u = \"{mode}\"\n"),
    );
    let b = BenchConfig::from_toml(&text, "test.toml", Path::new("/")).unwrap();
    let mut s = Settings::from_bench(b).unwrap();
    s.profile = ratebench_core::profile::Profile::constant(0.3);
    let bench = crate::testbench::Bench::new();
    bench.start();
    let live: SeenWindows = Default::default();
    let spy = Spy {
        inner: bench.estimator(),
        seen: live.clone(),
    };
    run_recording_with(
        dir.path(),
        &s,
        (bench.links(&s), Box::new(spy)),
        &text,
        1500,
    )
    .await;
    assert_eq!(
        meta_value(dir.path(), "encoder_time_u").and_then(|v| v.as_str().map(String::from)),
        Some(mode.into())
    );
    replays_bit_for_bit(dir.path(), &s, &bench);
    let replay_rows = |meta: Option<&str>| {
        let seen: SeenWindows = Default::default();
        let spy = Spy {
            inner: bench.estimator(),
            seen: seen.clone(),
        };
        let kept = std::fs::read_to_string(dir.path().join(META_TOML)).unwrap();
        if let Some(m) = meta {
            std::fs::write(dir.path().join(META_TOML), m).unwrap();
        }
        let r = replay(dir.path(), &s, Box::new(spy), Vec::new()).unwrap();
        std::fs::write(dir.path().join(META_TOML), kept).unwrap();
        let seen = seen.lock().unwrap().clone();
        (r, seen)
    };
    let (r, replayed) = replay_rows(None);
    assert_eq!(r.differing, 0, "{r:?}");
    let live = live.lock().unwrap().clone();
    // The live run gave the estimator the certified windows (and no other); replay gives
    // the same ones, with the same rows, bit for bit.
    let bits = |w: &[(f64, f64, Vec<ratebench_core::SampleRow>)]| -> Vec<Vec<u64>> {
        w.iter()
            .map(|(a, b, rows)| {
                let mut v = vec![a.to_bits(), b.to_bits()];
                for r in rows {
                    v.push(r.t.to_bits());
                    v.extend(
                        [
                            r.gyro,
                            r.accel_tangential,
                            r.accel_centripetal,
                            r.encoder,
                            r.encoder_time_u,
                        ]
                        .map(|x| x.map_or(u64::MAX, f64::to_bits)),
                    );
                }
                v
            })
            .collect()
    };
    assert!(live.len() > 200, "{} windows", live.len());
    assert_eq!(live.len(), replayed.len());
    assert!(bits(&live) == bits(&replayed), "the rows differ");
    // Every encoder row carries a u, the u varies with the round trip, and no other row has one.
    let enc: Vec<f64> = live
        .iter()
        .flat_map(|w| w.2.iter())
        .filter(|r| r.encoder.is_some())
        .map(|r| r.encoder_time_u.expect("an encoder row's u"))
        .collect();
    assert!(
        live.iter()
            .flat_map(|w| w.2.iter())
            .all(|r| r.encoder.is_some() || r.encoder_time_u.is_none())
    );
    let mut distinct: Vec<u64> = enc.iter().map(|u| u.to_bits()).collect();
    distinct.sort_unstable();
    distinct.dedup();
    let max = enc.iter().copied().fold(0.0, f64::max);
    println!(
        "{} encoder rows, {} distinct u, up to {max:e} s",
        enc.len(),
        distinct.len()
    );
    assert!(enc.len() > 300, "{} encoder rows", enc.len());
    assert!(
        distinct.len() >= 5,
        "the round trips did not vary: {distinct:?}"
    );
    assert!(enc.iter().all(|u| u.is_finite() && *u >= 0.0));
    // Replayed as if the u was off: no u, the stamps the SYNCs', other estimates.
    let m = std::fs::read_to_string(dir.path().join(META_TOML)).unwrap();
    let off: String = m
        .lines()
        .filter(|l| !l.starts_with("encoder_time_u"))
        .map(|l| format!("{l}\n"))
        .collect();
    assert_ne!(off, m);
    let (r, rows_off) = replay_rows(Some(&off));
    assert!(
        rows_off
            .iter()
            .flat_map(|w| w.2.iter())
            .all(|r| r.encoder_time_u.is_none())
    );
    assert!(bits(&rows_off) != bits(&live), "the shift changed no stamp");
    assert!(r.differing > 0, "the u and shift change no estimate: {r:?}");
    if mode == "learned" {
        let fixed = m.replace(
            "encoder_time_u = \"learned\"",
            "encoder_time_u = \"round_trip\"",
        );
        let (_, rows_fixed) = replay_rows(Some(&fixed));
        assert!(
            bits(&rows_fixed) != bits(&live),
            "the learned law gave the fixed model's rows"
        );
    }
    // A bad value in meta.toml is an error naming the key.
    let bad = m.replace(
        &format!("encoder_time_u = \"{mode}\""),
        "encoder_time_u = \"maybe\"",
    );
    let e = replay_with_meta(dir.path(), &bad, &s, &bench).unwrap_err();
    std::fs::write(dir.path().join(META_TOML), &m).unwrap();
    assert!(e.to_string().contains("encoder_time_u"), "{e}");
}
