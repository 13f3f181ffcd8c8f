//! The virtual bench from any folder (issue 11 item 7): the built `ratebench` executable
//! (`ratebench_binary()`, the debug build) is copied into an empty temporary folder and run
//! there, with that folder as its working directory, so nothing of the repository (no
//! `devices/`) is reachable by a relative path. This stands in for `cargo install --path
//! crates/cli --root TMP`, which builds the whole binary again in release and is too slow for
//! a test; the executable is the same code.
//!
//! - `ratebench run --virtual` comes up on the embedded bench (GET /status answers) and stops
//!   on SIGINT with exit status 0;
//! - `ratebench virtual-bench --print-config DIR` writes the embedded files, refuses to write
//!   them again, and `ratebench run --virtual --virtual-config DIR/virtual-bench.toml` runs on
//!   them the same way.

use std::io::{Read, Write};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use ratebench_system_tests::{free_port, ratebench_binary};

struct Kill(Child);
impl Drop for Kill {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// GET `path` on 127.0.0.1:`port`: the status code and the body, or None if nothing answers.
fn get(port: u16, path: &str) -> Option<(u16, String)> {
    let mut s = std::net::TcpStream::connect(("127.0.0.1", port)).ok()?;
    s.set_read_timeout(Some(Duration::from_secs(5))).ok()?;
    write!(
        s,
        "GET {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n"
    )
    .ok()?;
    let mut text = String::new();
    s.read_to_string(&mut text).ok()?;
    let code = text.split_whitespace().nth(1)?.parse().ok()?;
    let body = text.split_once("\r\n\r\n").map(|(_, b)| b.to_string())?;
    Some((code, body))
}

/// Runs `ratebench run --virtual <extra>` in `cwd` until GET /status answers 200, then sends
/// SIGINT and asserts exit status 0 within 30 s. Returns the /status body.
fn run_virtual_until_status(bin: &Path, cwd: &Path, extra: &[&str]) -> String {
    let port = free_port().unwrap();
    let mut child = Kill(
        Command::new(bin)
            .arg("run")
            .arg("--virtual")
            .args(extra)
            .arg("--listen")
            .arg(format!("127.0.0.1:{port}"))
            .current_dir(cwd)
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap(),
    );
    let end = Instant::now() + Duration::from_secs(60);
    let body = loop {
        if let Some((200, body)) = get(port, "/status") {
            break body;
        }
        if let Some(status) = child.0.try_wait().unwrap() {
            let mut err = String::new();
            let _ = child.0.stderr.take().unwrap().read_to_string(&mut err);
            panic!(
                "ratebench run --virtual {extra:?} in {cwd:?} exited {status} before /status answered:\n{err}"
            );
        }
        assert!(Instant::now() < end, "/status did not answer within 60 s");
        std::thread::sleep(Duration::from_millis(200));
    };
    let kill = Command::new("kill")
        .arg("-INT")
        .arg(child.0.id().to_string())
        .status()
        .unwrap();
    assert!(kill.success());
    let end = Instant::now() + Duration::from_secs(30);
    let status = loop {
        if let Some(s) = child.0.try_wait().unwrap() {
            break s;
        }
        assert!(Instant::now() < end, "no exit within 30 s of SIGINT");
        std::thread::sleep(Duration::from_millis(100));
    };
    let mut err = String::new();
    let _ = child.0.stderr.take().unwrap().read_to_string(&mut err);
    assert_eq!(status.code(), Some(0), "exit after SIGINT:\n{err}");
    body
}

#[test]
fn the_virtual_bench_runs_from_an_empty_folder() {
    let built = ratebench_binary().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let bin = dir.path().join("ratebench");
    std::fs::copy(&built, &bin).unwrap();
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);

    let status = run_virtual_until_status(&bin, dir.path(), &[]);
    let json: serde_json::Value = serde_json::from_str(&status).unwrap();
    assert!(json.is_object(), "/status: {status}");

    // --print-config writes the four embedded files, byte for byte the repository's.
    let cfg = dir.path().join("cfg");
    let out = Command::new(&bin)
        .args(["virtual-bench", "--print-config"])
        .arg(&cfg)
        .current_dir(dir.path())
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let devices = Path::new(env!("CARGO_MANIFEST_DIR")).join("../devices");
    for name in [
        "virtual-bench.toml",
        "bench.toml",
        "encoder_sys.csv",
        "virtual-service.toml",
    ] {
        assert_eq!(
            std::fs::read(cfg.join(name)).unwrap(),
            std::fs::read(devices.join(name)).unwrap(),
            "{name}"
        );
    }
    // Refuses to overwrite, and names the file.
    let again = Command::new(&bin)
        .args(["virtual-bench", "--print-config"])
        .arg(&cfg)
        .current_dir(dir.path())
        .output()
        .unwrap();
    assert!(!again.status.success());
    let err = String::from_utf8_lossy(&again.stderr);
    assert!(
        err.contains("refusing to overwrite") && err.contains("bench.toml"),
        "{err}"
    );

    let profile = cfg.join("virtual-bench.toml");
    run_virtual_until_status(
        &bin,
        dir.path(),
        &["--virtual-config", profile.to_str().unwrap()],
    );
}
