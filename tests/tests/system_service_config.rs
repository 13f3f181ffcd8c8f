//! `ratebench virtual-bench --service-config PATH` on the embedded bench, from an empty folder:
//! every file the written configuration names (the encoder's `systematic_table`) exists, holds
//! the embedded contents, and is still there after the bench has stopped (it lives in
//! `<PATH stem>-bench/` beside PATH, not in a temporary folder removed with the bench); and
//! `ratebench run --config PATH` runs on it (the drive enabled).

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use ratebench_system_tests::{BENCH_FILES, free_port, ratebench_binary, spawn_logged, wait_for};

/// Every string of `v` that names an absolute path.
fn paths_in(v: &toml::Value, out: &mut Vec<PathBuf>) {
    match v {
        toml::Value::String(s) if Path::new(s).is_absolute() => out.push(PathBuf::from(s)),
        toml::Value::Table(t) => t.values().for_each(|v| paths_in(v, out)),
        toml::Value::Array(a) => a.iter().for_each(|v| paths_in(v, out)),
        _ => {}
    }
}

#[test]
fn the_written_service_config_names_files_that_exist_and_stay() {
    let bin = ratebench_binary().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let svc = dir.path().join("svc.toml");
    let (mut bench, log) = spawn_logged(
        Command::new(&bin)
            .arg("virtual-bench")
            .arg("--service-config")
            .arg(&svc),
        dir.path(),
    );
    wait_for(&log, &["wrote"], Duration::from_secs(30));
    let cfg: toml::Table = std::fs::read_to_string(&svc).unwrap().parse().unwrap();
    let table = cfg["channels"]["encoder"]["systematic_table"]
        .as_str()
        .map(PathBuf::from)
        .expect("channels.encoder.systematic_table");
    let embedded_csv = BENCH_FILES
        .iter()
        .find(|(n, _)| *n == "encoder_sys.csv")
        .map(|(_, t)| *t)
        .unwrap();
    assert_eq!(
        table,
        dir.path().join("svc-bench").join("encoder_sys.csv"),
        "the table beside the service configuration"
    );
    assert_eq!(std::fs::read_to_string(&table).unwrap(), embedded_csv);
    // Every other absolute path is a file that exists or a link of the running bench.
    let mut paths = Vec::new();
    paths_in(&toml::Value::Table(cfg), &mut paths);
    for p in &paths {
        assert!(
            p.exists(),
            "{} named by {}, missing",
            p.display(),
            svc.display()
        );
    }

    // The service runs on it: the drive enabled.
    let port = free_port().unwrap();
    let (mut service, _service_log) = spawn_logged(
        Command::new(&bin)
            .arg("run")
            .arg("--config")
            .arg(&svc)
            .arg("--listen")
            .arg(format!("127.0.0.1:{port}")),
        dir.path(),
    );
    wait_for(
        &log,
        &["bench: drive state", "OperationEnabled"],
        Duration::from_secs(30),
    );
    let _ = service.0.kill();
    let _ = service.0.wait();

    // The bench stops; the files the configuration names stay.
    let pid = bench.0.id().to_string();
    assert!(
        Command::new("kill")
            .args(["-TERM", &pid])
            .status()
            .unwrap()
            .success()
    );
    let end = Instant::now() + Duration::from_secs(10);
    let status = loop {
        if let Some(s) = bench.0.try_wait().unwrap() {
            break s;
        }
        assert!(Instant::now() < end, "the bench did not stop on SIGTERM");
        std::thread::sleep(Duration::from_millis(50));
    };
    assert!(status.success(), "virtual-bench: {status}");
    assert_eq!(
        std::fs::read_to_string(&table).unwrap(),
        embedded_csv,
        "{} after the bench stopped",
        table.display()
    );
}
