//! Record and replay: `ratebench run --virtual` with `--record DIR`, then `ratebench replay DIR`
//! (its library path, and the command itself), gives the live run's estimates bit for bit; a
//! run killed with SIGKILL leaves a recording that replays up to its cut; the CAN log is in
//! Unix time, as can-utils' `log2asc` and `asc2log` take it; a used folder is refused.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use ratebench_service::config::Settings;
use ratebench_service::record::{recording_config, replay};
use ratebench_system_tests::{
    System, SystemOptions, exclusive, find_tool, ratebench_binary, read_can_log, read_estimates,
    recording_epoch_us,
};

/// 3 s at 10 °/s, recorded; the replay re-estimates every window from the recorded frames and
/// must write the same CSV, byte for byte, as the live estimator did.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn recorded_run_replays_to_the_same_estimates_bit_for_bit() {
    let _x = exclusive().await;
    let dir = tempfile::tempdir().expect("temp dir");
    let rec = dir.path().join("rec");
    let mut options = SystemOptions::new(51);
    options.record = Some(rec.clone());
    let sys = System::start_running(options).await;
    sys.post_profile(r#"{"unit":"deg","segment":[{"kind":"constant","rate":10.0}]}"#)
        .await
        .expect("POST /profile");
    tokio::time::sleep(Duration::from_secs(3)).await;
    let registry = sys.registry.clone();
    let stopped = sys.stop(Duration::from_secs(15)).await.expect("stop");
    assert_eq!(
        stopped.report.record_dropped, 0,
        "the recorder dropped entries"
    );

    for f in [
        "bench.toml",
        "meta.toml",
        "estimates.csv",
        "serial-kvh.cap",
        "can-can0.log",
    ] {
        assert!(rec.join(f).is_file(), "the recording has no {f}");
    }
    let live = std::fs::read_to_string(rec.join("estimates.csv")).expect("estimates.csv");
    let rows = read_estimates(&rec.join("estimates.csv")).expect("parse estimates.csv");
    let fused = rows.iter().filter(|r| r.omega.is_some()).count();
    // 100 Hz for the whole run (start-up, 3 s at rate, the stop): well over 300 windows.
    assert!(
        rows.len() > 300 && fused > 300,
        "{} windows, {fused} with a fused rate",
        rows.len()
    );

    // Every rejection counted in the metrics is in a window's `rejected_<ch>`, and no other
    // (docs/recording.md, "What was rejected").
    let counted = rejected_columns(&live);
    for (c, in_file) in &counted {
        assert_eq!(*in_file, rejected_in_metrics(&registry, c), "{c}");
    }
    println!("rejected over the windows, as in /metrics: {counted:?}");

    // The library path of `ratebench replay`.
    let (report, replayed) = replay_lib(&rec);
    assert_eq!(report.dropped, Some(0));
    assert_eq!(report.windows, rows.len());
    assert_eq!(
        report.differing, 0,
        "first difference: {:?}",
        report.first_difference
    );
    // Not only the report: the bytes.
    if replayed != live {
        let (i, (a, b)) = live
            .lines()
            .zip(replayed.lines())
            .enumerate()
            .find(|(_, (a, b))| a != b)
            .unwrap_or((0, ("(length)", "(length)")));
        panic!(
            "the replayed CSV differs from the live one ({} vs {} bytes); line {}:\n  live:     {a}\n  replayed: {b}",
            live.len(),
            replayed.len(),
            i + 1
        );
    }

    // The command itself, as an operator runs it.
    let exe = tokio::task::spawn_blocking(ratebench_binary)
        .await
        .expect("join")
        .expect("the ratebench executable");
    let out_csv = dir.path().join("replayed.csv");
    let out = tokio::process::Command::new(&exe)
        .arg("replay")
        .arg(&rec)
        .arg("--output")
        .arg(&out_csv)
        .output()
        .await
        .expect("run ratebench replay");
    assert!(
        out.status.success(),
        "ratebench replay exited with {}:\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    let by_command = std::fs::read_to_string(&out_csv).expect("replayed.csv");
    assert!(
        by_command == live,
        "ratebench replay wrote other estimates than the live run"
    );
    // The bench's files (the source of the recording's relative paths) lived until here.
    drop(stopped.config_dir);
}

/// Each `rejected_<ch>` column of an estimates CSV and its sum over the windows.
fn rejected_columns(csv: &str) -> Vec<(String, u64)> {
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().expect("a header").split(',').collect();
    let mut sums: Vec<(usize, String, u64)> = header
        .iter()
        .enumerate()
        .filter_map(|(i, h)| Some((i, h.strip_prefix("rejected_")?.to_string(), 0)))
        .collect();
    assert!(!sums.is_empty(), "no rejected_<ch> column: {header:?}");
    for l in lines {
        let f: Vec<&str> = l.split(',').collect();
        for (i, _, sum) in &mut sums {
            *sum += f[*i].parse::<u64>().expect("a count");
        }
    }
    sums.into_iter().map(|(_, c, s)| (c, s)).collect()
}

/// The sum of `channel`'s series of `ratebench_channel_rejected_samples_total` and
/// `ratebench_channel_rejected_windows_total`, every reason.
fn rejected_in_metrics(registry: &prometheus::Registry, channel: &str) -> u64 {
    registry
        .gather()
        .iter()
        .filter(|f| {
            [
                "ratebench_channel_rejected_samples_total",
                "ratebench_channel_rejected_windows_total",
            ]
            .contains(&f.name())
        })
        .flat_map(|f| f.get_metric())
        .filter(|m| {
            m.get_label()
                .iter()
                .any(|l| l.name() == "channel" && l.value() == channel)
        })
        .map(|m| m.get_counter().get_value() as u64)
        .sum()
}

/// Replays `rec` as `ratebench replay` does (crates/cli/src/commands/replay.rs).
fn replay_lib(rec: &std::path::Path) -> (ratebench_service::record::ReplayReport, String) {
    let (text, base) = recording_config(rec).expect("the recording's config");
    let file = rec.join("bench.toml").display().to_string();
    let bench = ratebench_core::BenchConfig::from_toml(&text, &file, &base)
        .unwrap_or_else(|e| panic!("the recording's bench config: {e}"));
    let settings = Settings::from_bench(bench).expect("settings");
    let method = settings.service.estimator.method;
    let estimator = ratebench_estimator::build(method, &settings.bench).expect("estimator");
    let mut out = Vec::new();
    let report = replay(rec, &settings, estimator, &mut out).expect("replay");
    (report, String::from_utf8(out).expect("UTF-8"))
}

/// A recording is a folder an operator can move or send: it replays once the configuration
/// folder it was recorded from is gone (the bench's encoder table, named relative to that
/// folder, must be in the recording).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_recording_replays_without_its_source_folder() {
    let _x = exclusive().await;
    let dir = tempfile::tempdir().expect("temp dir");
    let rec = dir.path().join("rec");
    let mut options = SystemOptions::new(52);
    options.record = Some(rec.clone());
    let sys = System::start(options).await.expect("start");
    tokio::time::sleep(Duration::from_secs(1)).await;
    let stopped = sys.stop(Duration::from_secs(15)).await.expect("stop");
    drop(stopped.config_dir);
    let live = std::fs::read_to_string(rec.join("estimates.csv")).expect("estimates.csv");
    let (report, replayed) = replay_lib(&rec);
    assert_eq!(report.differing, 0, "{:?}", report.first_difference);
    assert!(replayed == live, "the replayed CSV differs");
}

async fn exe() -> PathBuf {
    tokio::task::spawn_blocking(ratebench_binary)
        .await
        .expect("join")
        .expect("the ratebench executable")
}

/// `ratebench replay DIR --output OUT`: (exit status, stdout, stderr).
async fn replay_command(rec: &Path, out: &Path) -> (std::process::ExitStatus, String, String) {
    let o = tokio::process::Command::new(exe().await)
        .arg("replay")
        .arg(rec)
        .arg("--output")
        .arg(out)
        .output()
        .await
        .expect("run ratebench replay");
    (
        o.status,
        String::from_utf8_lossy(&o.stdout).into_owned(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

/// `(N, M)` from "N complete windows replayed, M after the cut skipped".
fn cut_counts(stdout: &str) -> Option<(usize, usize)> {
    let l = stdout
        .lines()
        .find(|l| l.contains(" complete windows replayed, "))?;
    let (n, rest) = l.split_once(" complete windows replayed, ")?;
    let (m, _) = rest.split_once(" after the cut skipped")?;
    Some((n.trim().parse().ok()?, m.trim().parse().ok()?))
}

/// The first `n` lines of `text` after its header, with the header, as a file holds them.
fn head_lines(text: &str, n: usize) -> String {
    text.lines().take(n + 1).map(|l| format!("{l}\n")).collect()
}

/// Copies the recording folder `from` (its files and `files/`) to `to`.
fn copy_recording(from: &Path, to: &Path) {
    std::fs::create_dir_all(to.join("files")).expect("mkdir");
    for sub in ["", "files"] {
        for e in std::fs::read_dir(from.join(sub)).expect("read_dir") {
            let e = e.expect("entry");
            if e.file_type().expect("type").is_file() {
                std::fs::copy(e.path(), to.join(sub).join(e.file_name())).expect("copy");
            }
        }
    }
}

/// Issue 13: a run killed with SIGKILL while it records leaves files that end at different
/// times. `ratebench replay` exits 0, flags the recording as not finished, reports the cut,
/// and its windows are the recorded ones byte for byte; a torn last line (the kill's, if any,
/// and one made on purpose) is dropped with a note naming file and line. The run records with
/// `--force` into a folder that holds another file, which stays.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_run_killed_while_recording_replays_its_complete_windows() {
    let _x = exclusive().await;
    let dir = tempfile::tempdir().expect("temp dir");
    let rec = dir.path().join("rec");
    std::fs::create_dir(&rec).expect("mkdir");
    std::fs::write(rec.join("notes.txt"), "operator's notes\n").expect("notes");
    let log_path = dir.path().join("ratebench.log");
    let log_file = std::fs::File::create(&log_path).expect("log file");
    let mut child = tokio::process::Command::new(exe().await)
        .args([
            "run",
            "--virtual",
            "--listen",
            "127.0.0.1:0",
            "--force",
            "--record",
        ])
        .arg(&rec)
        .stdout(std::process::Stdio::null())
        .stderr(log_file)
        .kill_on_drop(true)
        .spawn()
        .expect("start ratebench run");
    // Recording: estimates on disk (the writer flushes every 0.5 s), then 3 s more.
    let est = rec.join("estimates.csv");
    let deadline = Instant::now() + Duration::from_secs(30);
    while std::fs::read_to_string(&est).map_or(0, |t| t.lines().count()) < 20 {
        assert!(
            Instant::now() < deadline,
            "no estimates recorded within 30 s; its log:\n{}",
            std::fs::read_to_string(&log_path).unwrap_or_default()
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    tokio::time::sleep(Duration::from_secs(3)).await;
    child.start_kill().expect("SIGKILL");
    let status = child.wait().await.expect("wait");
    use std::os::unix::process::ExitStatusExt as _;
    assert_eq!(status.signal(), Some(9), "not killed by SIGKILL: {status}");
    assert!(
        rec.join("notes.txt").is_file(),
        "--force removed another file"
    );
    let meta = std::fs::read_to_string(rec.join("meta.toml")).expect("meta.toml");
    assert!(meta.contains("finished = false"), "{meta}");

    let recorded = std::fs::read_to_string(&est).expect("estimates.csv");
    let out = dir.path().join("replayed.csv");
    let (status, stdout, stderr) = replay_command(&rec, &out).await;
    println!("replay of the killed run:\n{stdout}");
    assert!(
        status.success(),
        "replay exited {status}:\n{stdout}\n{stderr}"
    );
    assert!(stdout.contains("NOT FINISHED"), "not flagged:\n{stdout}");
    assert!(stdout.contains("cut at t = "), "no cut:\n{stdout}");
    assert!(stdout.contains("bit for bit"), "{stdout}");
    let (n, m) = cut_counts(&stdout).unwrap_or_else(|| panic!("no counts in\n{stdout}"));
    // 100 Hz for 3 s and more: the complete part holds well over 200 windows.
    assert!(n > 200, "{n} complete windows");
    let recorded_windows = recorded.lines().count().saturating_sub(1);
    let torn_est = !recorded.is_empty() && !recorded.ends_with('\n');
    assert_eq!(n + m, recorded_windows - usize::from(torn_est), "{stdout}");
    for note in stdout.lines().filter(|l| l.starts_with("note: ")) {
        assert!(
            note.contains(" line ") && note.contains("torn last line"),
            "{note}"
        );
    }
    let replayed = std::fs::read_to_string(&out).expect("replayed.csv");
    assert!(
        replayed == head_lines(&recorded, n),
        "the replayed windows are not the recorded ones"
    );

    // A torn line made on purpose: the serial capture cut in the middle of a line, well
    // before its end (so it is the earliest end and the cut moves there).
    let torn = dir.path().join("torn");
    copy_recording(&rec, &torn);
    let cap = torn.join("serial-kvh.cap");
    let text = std::fs::read_to_string(&cap).expect("serial capture");
    let lines: Vec<&str> = text.lines().collect();
    let keep = lines.len() / 2;
    let mut cut: String = lines[..keep].iter().map(|l| format!("{l}\n")).collect();
    cut.push_str(&lines[keep][..lines[keep].len() / 2]);
    std::fs::write(&cap, cut).expect("truncate");
    let out2 = dir.path().join("replayed-torn.csv");
    let (status, stdout, stderr) = replay_command(&torn, &out2).await;
    println!("replay with a torn serial line:\n{stdout}");
    assert!(
        status.success(),
        "replay exited {status}:\n{stdout}\n{stderr}"
    );
    let note = format!("note: serial-kvh.cap line {}: torn last line (", keep + 1);
    assert!(stdout.contains(&note), "no `{note}` in\n{stdout}");
    assert!(stdout.contains("where serial-kvh.cap ends"), "{stdout}");
    let (n2, m2) = cut_counts(&stdout).unwrap_or_else(|| panic!("no counts in\n{stdout}"));
    assert!(n2 < n && n2 > 50, "{n2} windows (uncut {n})");
    assert_eq!(n2 + m2, n + m);
    let replayed = std::fs::read_to_string(&out2).expect("replayed.csv");
    assert!(replayed == head_lines(&recorded, n2));
}

/// `--record` into a folder that holds something: refused before anything starts, the error
/// naming the folder and `--force`, and the folder left as it was.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn recording_into_a_used_folder_is_refused() {
    let dir = tempfile::tempdir().expect("temp dir");
    let rec = dir.path().join("rec");
    std::fs::create_dir(&rec).expect("mkdir");
    std::fs::write(rec.join("estimates.csv"), "an earlier recording\n").expect("write");
    let o = tokio::time::timeout(
        Duration::from_secs(20),
        tokio::process::Command::new(exe().await)
            .args(["run", "--virtual", "--listen", "127.0.0.1:0", "--record"])
            .arg(&rec)
            .kill_on_drop(true)
            .output(),
    )
    .await
    .expect("ratebench run did not refuse within 20 s")
    .expect("run ratebench");
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "accepted: {stderr}");
    assert!(
        stderr.contains(&rec.display().to_string())
            && stderr.contains("not empty")
            && stderr.contains("--force"),
        "{stderr}"
    );
    let names: Vec<_> = std::fs::read_dir(&rec)
        .expect("read_dir")
        .map(|e| e.expect("entry").file_name())
        .collect();
    assert_eq!(names, ["estimates.csv"]);
    assert_eq!(
        std::fs::read_to_string(rec.join("estimates.csv")).expect("read"),
        "an earlier recording\n"
    );
}

/// The CAN log in Unix time: can-utils' `log2asc` writes one header dated this year (the
/// year of the run's epoch in `meta.toml`), and `asc2log` of that gives the same frames, in
/// the same directions, at the same intervals (asc2log dates its output itself).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_can_log_round_trips_through_can_utils() {
    const TEST: &str = "the_can_log_round_trips_through_can_utils";
    let install = "apt-get install can-utils";
    let (Some(log2asc), Some(asc2log)) = (
        find_tool(TEST, "log2asc", install),
        find_tool(TEST, "asc2log", install),
    ) else {
        return;
    };
    let _x = exclusive().await;
    let dir = tempfile::tempdir().expect("temp dir");
    let rec = dir.path().join("rec");
    let mut options = SystemOptions::new(53);
    options.record = Some(rec.clone());
    let sys = System::start(options).await.expect("start");
    tokio::time::sleep(Duration::from_secs(1)).await;
    let stopped = sys.stop(Duration::from_secs(15)).await.expect("stop");
    drop(stopped.config_dir);
    let log = rec.join("can-can0.log");
    let asc = dir.path().join("can0.asc");
    let back = dir.path().join("back.log");
    let run = |cmd: std::process::Command| {
        let mut cmd = cmd;
        let o = cmd.output().expect("run can-utils");
        assert!(
            o.status.success(),
            "{cmd:?}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
    };
    let mut c = std::process::Command::new(&log2asc);
    c.arg("-I").arg(&log).arg("-O").arg(&asc).arg("can0");
    run(c);
    let text = std::fs::read_to_string(&asc).expect("asc");
    let dates: Vec<&str> = text.lines().filter(|l| l.starts_with("date ")).collect();
    assert_eq!(dates.len(), 1, "log2asc headers: {dates:?}");
    let meta = std::fs::read_to_string(rec.join("meta.toml")).expect("meta.toml");
    let year = meta
        .lines()
        .find_map(|l| l.strip_prefix("epoch_utc = "))
        .and_then(|d| d.get(..4))
        .expect("epoch_utc in meta.toml");
    assert!(year.parse::<u32>().is_ok_and(|y| y >= 2025), "{year}");
    assert!(dates[0].ends_with(year), "{} is not in {year}", dates[0]);
    let mut c = std::process::Command::new(&asc2log);
    c.arg("-I").arg(&asc).arg("-O").arg(&back);
    run(c);
    let ours = read_can_log(&log).expect("our log");
    assert!(ours.len() > 100, "{} frames", ours.len());
    let epoch = recording_epoch_us(&rec).expect("epoch");
    assert!(epoch > 1_700_000_000_000_000, "epoch {epoch} µs");
    // asc2log's log: its own date, our frames; compare intervals from the first frame.
    let theirs: Vec<ratebench_candump::Entry<socketcan::CanFrame>> = std::fs::read_to_string(&back)
        .expect("back.log")
        .lines()
        .enumerate()
        .map(|(i, l)| {
            ratebench_candump::parse_line(l, i as u64 + 1)
                .unwrap_or_else(|e| panic!("asc2log wrote {l:?}: {e}"))
        })
        .collect();
    assert_eq!(theirs.len(), ours.len());
    let (t0, u0) = (ours[0].t_us, theirs[0].timestamp_us);
    for (i, (a, b)) in ours.iter().zip(&theirs).enumerate() {
        let ratebench_candump::Record::Frame(f) = &b.record else {
            panic!("line {}: not a frame", i + 1);
        };
        assert_eq!(
            (
                embedded_can::Frame::id(&a.frame),
                embedded_can::Frame::data(&a.frame)
            ),
            (embedded_can::Frame::id(f), embedded_can::Frame::data(f)),
            "line {}",
            i + 1
        );
        let dir = if a.sent {
            ratebench_candump::Direction::Tx
        } else {
            ratebench_candump::Direction::Rx
        };
        assert_eq!(b.direction, Some(dir), "line {}", i + 1);
        assert_eq!(a.t_us - t0, b.timestamp_us - u0, "line {}", i + 1);
    }
}
