//! A command whose reader has gone (`ratebench allan … | head`) ends cleanly: exit 0, no panic.

use std::fmt::Write as _;
use std::process::{Command, Stdio};

#[test]
fn allan_into_a_closed_pipe_exits_zero_without_a_panic() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("still.csv");
    let mut text = String::from("t,gyro\n");
    let mut x: u64 = 1;
    for i in 0..4000 {
        x = x
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        let noise = (x >> 11) as f64 / (1u64 << 53) as f64 - 0.5;
        writeln!(text, "{},{}", i as f64 * 0.01, 1e-3 * noise).unwrap();
    }
    std::fs::write(&input, text).unwrap();

    // The read end is closed before the command starts, so its first write meets a closed pipe.
    let (reader, writer) = std::io::pipe().unwrap();
    drop(reader);
    let out = Command::new(env!("CARGO_BIN_EXE_ratebench"))
        .args(["allan", "--input"])
        .arg(&input)
        .stdout(Stdio::from(writer))
        .stderr(Stdio::piped())
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "status {:?}, stderr: {stderr}",
        out.status
    );
    assert!(!stderr.contains("panicked"), "{stderr}");

    // The same run into a live pipe prints the whole table.
    let out = Command::new(env!("CARGO_BIN_EXE_ratebench"))
        .args(["allan", "--input"])
        .arg(&input)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("bias instability"), "{stdout}");
}

#[test]
fn estimate_with_its_stderr_closed_still_writes_the_estimates_and_exits_zero() {
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("bench.toml");
    std::fs::write(
        &config,
        "[bench]\nradius_m = 0.2\nsample_rate_hz = 100\nwindow_s = 0.1\n\
         [channels.gyro]\nsigma = 0.01\n",
    )
    .unwrap();
    let input = dir.path().join("samples.csv");
    let mut text = String::from("t,gyro\n");
    for k in 0..40 {
        let noise = if k % 2 == 0 { 0.004 } else { -0.004 };
        writeln!(text, "{},{}", k as f64 * 0.01, 0.5 + noise).unwrap();
    }
    std::fs::write(&input, text).unwrap();
    let output = dir.path().join("est.csv");

    // The summary goes to stderr; its reader is gone before the command starts.
    let (reader, writer) = std::io::pipe().unwrap();
    drop(reader);
    let status = Command::new(env!("CARGO_BIN_EXE_ratebench"))
        .args(["estimate", "--config"])
        .arg(&config)
        .arg("--input")
        .arg(&input)
        .arg("--output")
        .arg(&output)
        .env("RUST_LOG", "off")
        .stdout(Stdio::null())
        .stderr(Stdio::from(writer))
        .status()
        .unwrap();
    assert!(status.success(), "{status:?}");
    let est = std::fs::read_to_string(&output).unwrap();
    // Header and the 4 windows of 0.1 s.
    assert_eq!(est.lines().count(), 5, "{est}");
}

#[test]
fn simulate_with_its_log_closed_still_writes_the_samples_and_exits_zero() {
    let dir = tempfile::tempdir().unwrap();
    let examples = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../simulator/examples");
    let output = dir.path().join("x.csv");
    // Its `info` log line goes to stderr, whose reader is gone before the command starts.
    let (reader, writer) = std::io::pipe().unwrap();
    drop(reader);
    let status = Command::new(env!("CARGO_BIN_EXE_ratebench"))
        .arg("simulate")
        .arg("--config")
        .arg(examples.join("bench.toml"))
        .arg("--profile")
        .arg(examples.join("profile.toml"))
        .args(["--duration", "0.1", "--output"])
        .arg(&output)
        .env("RUST_LOG", "info")
        .stdout(Stdio::null())
        .stderr(Stdio::from(writer))
        .status()
        .unwrap();
    assert!(status.success(), "{status:?}");
    let text = std::fs::read_to_string(&output).unwrap();
    // Header and 0.1 s of samples at the example's rate.
    assert!(text.lines().count() > 1, "{text}");
}
