//! Record and replay: `ratebench run --virtual` with `--record DIR`, then `ratebench replay DIR`
//! (its library path, and the command itself), gives the live run's estimates bit for bit.

use std::time::Duration;

use ratebench_service::config::Settings;
use ratebench_service::record::{recording_config, replay};
use ratebench_system_tests::{System, SystemOptions, exclusive, ratebench_binary, read_estimates};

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
