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
