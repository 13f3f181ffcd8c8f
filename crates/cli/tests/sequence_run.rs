//! `ratebench sequence run` refuses, before anything starts, what it cannot run: a bad sequence
//! file (naming the file, the step and the key), a DUT link it does not open (canopen-tpdo;
//! ascii and kvh are opened), a virtual DUT that does not write what the link reads, a non-empty
//! output folder without `--force`. In every case no output folder is made and no bench is
//! started (the command fails within a second).

use std::path::Path;
use std::process::{Command, Output};
use std::time::{Duration, Instant};

const GOOD: &str = r#"
unit = "deg/s"
accel = 60.0
[dut]
scale_factor = 1.0
full_scale = 100.0
link = { kind = "ascii", path = "/dev/null", columns = "t,rate" }
[[step]]
rate = 10.0
dwell_turns = 1
"#;

fn run(dir: &Path, seq: &str, extra: &[&str]) -> (Output, Duration) {
    let p = dir.join("seq.toml");
    std::fs::write(&p, seq).unwrap();
    let t = Instant::now();
    let out = Command::new(env!("CARGO_BIN_EXE_ratebench"))
        .args(["sequence", "run", "--virtual", "--sequence"])
        .arg(&p)
        .arg("--output")
        .arg(dir.join("out"))
        .args(extra)
        .output()
        .expect("running ratebench");
    (out, t.elapsed())
}

fn refused(dir: &Path, seq: &str, want: &[&str]) {
    let (out, took) = run(dir, seq, &[]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "accepted:\n{seq}\n{err}");
    for w in want {
        assert!(err.contains(w), "{w:?} not in: {err}");
    }
    // Refused before the bench (and the output folder): nothing was started.
    assert!(!err.contains("virtual bench started"), "{err}");
    assert!(
        !dir.join("out").exists(),
        "an output folder was made: {err}"
    );
    assert!(took < Duration::from_secs(5), "took {took:?}");
}

#[test]
fn a_bad_sequence_file_is_refused_naming_the_key_and_nothing_starts() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    refused(
        d,
        &GOOD.replace("rate = 10.0", "rate = 200.0"),
        &["seq.toml", "step 1", "rate = 200", "dut.full_scale"],
    );
    refused(
        d,
        &GOOD.replace("dwell_turns = 1", "dwell_turns = 0.5"),
        &["step 1", "dwell_turns = 0.5", "whole number"],
    );
    refused(
        d,
        &GOOD.replace("accel = 60.0", "accel = 60.0\nacel = 1.0"),
        &["seq.toml", "acel"],
    );
    refused(
        d,
        &GOOD.replace("accel = 60.0", "accel = -1.0"),
        &["accel = -1"],
    );
    refused(
        d,
        &GOOD.replace(
            r#"link = { kind = "ascii", path = "/dev/null", columns = "t,rate" }"#,
            r#"link = { kind = "canopen-tpdo", node = 9, rate = { byte_offset = 0, type = "i16", scale = 0.01 } }"#,
        ),
        &["dut.link.kind", "ascii", "kvh", "canopen-tpdo"],
    );
    // A KVH link with a virtual DUT that writes ASCII lines.
    let dut = d.join("dut.toml");
    std::fs::write(&dut, "format = \"ascii\"\n").unwrap();
    let kvh = GOOD.replace(
        r#"link = { kind = "ascii", path = "/dev/null", columns = "t,rate" }"#,
        r#"link = { kind = "kvh", path = "/dev/null" }"#,
    );
    let p = d.join("seq.toml");
    std::fs::write(&p, kvh).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_ratebench"))
        .args(["sequence", "run", "--virtual", "--sequence"])
        .arg(&p)
        .arg("--output")
        .arg(d.join("out"))
        .arg("--virtual-dut")
        .arg(&dut)
        .output()
        .expect("running ratebench");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{err}");
    assert!(
        err.contains("dut.link") && err.contains("virtual DUT") && err.contains("Ascii"),
        "{err}"
    );
    assert!(!err.contains("virtual bench started"), "{err}");
    assert!(!d.join("out").exists());
}

#[test]
fn a_non_empty_output_folder_is_refused_without_force() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::create_dir(dir.path().join("out")).unwrap();
    std::fs::write(dir.path().join("out/results.json"), "{}").unwrap();
    let (out, _) = run(dir.path(), GOOD, &[]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("not empty") && err.contains("--force"),
        "{err}"
    );
    assert!(!err.contains("virtual bench started"), "{err}");
    assert_eq!(
        std::fs::read_to_string(dir.path().join("out/results.json")).unwrap(),
        "{}"
    );
}
