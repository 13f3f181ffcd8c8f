//! `ratebench sequence analyse DIR` on synthetic records: a DUT with a known scale factor and
//! bias, white noise, and an exact table. The binary must write results.json, report.md and
//! three PNGs, and recover the SF and bias within their stated u.

use std::fmt::Write as _;
use std::process::Command;

const SF: f64 = 1.0005;
const BIAS: f64 = 0.02; // deg/s
const RATES: [f64; 7] = [0.0, 10.0, -10.0, 50.0, -50.0, 100.0, -100.0];
const DWELL_S: f64 = 36.0;
const GAP_S: f64 = 10.0;
const NOISE: f64 = 0.01; // deg/s, white, per sample at 50 Hz

/// A uniform deviate in -0.5..0.5 (an LCG: reproducible, no dependency).
fn uniform(x: &mut u64) -> f64 {
    *x = x
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    (*x >> 11) as f64 / (1u64 << 53) as f64 - 0.5
}

fn write_records(dir: &std::path::Path) {
    let mut seq = String::from(
        "unit = \"deg/s\"\naccel = 20.0\nsettle_s = 1.0\n\n[dut]\nname = \"cli-dut\"\n\
         scale_factor = 1.0\nfull_scale = 100.0\noutput_unit = \"deg/s\"\n\
         link = { kind = \"ascii\", path = \"/dev/null\", columns = \"t,rate\" }\n",
    );
    for r in RATES {
        write!(seq, "\n[[step]]\nrate = {r}\ndwell_s = {DWELL_S}\n").unwrap();
    }
    std::fs::write(dir.join("sequence.toml"), seq).unwrap();
    let (mut steps, mut dut, mut reference) = (
        String::from("run,step,dwell_start_s,dwell_end_s\n"),
        String::from("t,output\n"),
        String::from("t,window_s,rate,u\n"),
    );
    let mut x = 11u64;
    for (k, r) in RATES.iter().enumerate() {
        let start = GAP_S + k as f64 * (DWELL_S + GAP_S);
        writeln!(steps, "0,{k},{start},{}", start + DWELL_S).unwrap();
        // Samples and windows also in the gaps (the ramps), at a wrong rate: the command must
        // keep only the dwell's.
        for i in 0..((DWELL_S + GAP_S) * 50.0) as usize {
            // Offset by 5 ms: no sample falls on a dwell's bound.
            let t = start - GAP_S + 0.005 + i as f64 / 50.0;
            let rate = if t < start { 3.0 * r + 7.0 } else { *r };
            // A uniform of width 1 has sd 1/sqrt(12).
            let y = SF * rate + BIAS + NOISE * 12f64.sqrt() * uniform(&mut x);
            writeln!(dut, "{t:.4},{y}").unwrap();
        }
        for i in 1..=((DWELL_S + GAP_S) * 10.0) as usize {
            let t = start - GAP_S + i as f64 / 10.0;
            let rate = if t - 0.1 < start - 1e-9 {
                3.0 * r + 7.0
            } else {
                *r
            };
            writeln!(reference, "{t:.4},0.1,{},{}", rate.to_radians(), 1e-7).unwrap();
        }
    }
    std::fs::write(dir.join("steps.csv"), steps).unwrap();
    std::fs::write(dir.join("dut.csv"), dut).unwrap();
    std::fs::write(dir.join("reference.csv"), reference).unwrap();
}

#[test]
fn analyse_writes_the_results_and_recovers_the_scale_factor() {
    let dir = tempfile::tempdir().unwrap();
    write_records(dir.path());
    let out_dir = dir.path().join("out");
    let out = Command::new(env!("CARGO_BIN_EXE_ratebench"))
        .args(["sequence", "analyse"])
        .arg(dir.path())
        .arg("--output")
        .arg(&out_dir)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "stdout {stdout}\nstderr {stderr}");
    assert!(stdout.contains("cli-dut: scale factor"), "{stdout}");
    for f in [
        "results.json",
        "report.md",
        "output_vs_rate.png",
        "residuals_ppm.png",
        "dut_allan.png",
    ] {
        let p = out_dir.join(f);
        let bytes = std::fs::read(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
        assert!(bytes.len() > 100, "{f}: {} bytes", bytes.len());
        if f.ends_with(".png") {
            assert_eq!(&bytes[1..4], b"PNG", "{f}");
        }
    }
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out_dir.join("results.json")).unwrap())
            .unwrap();
    let get = |k: &str| {
        r[k].as_f64()
            .unwrap_or_else(|| panic!("results.json has no number {k}: {r}"))
    };
    let (sf, sf_u) = (get("scale_factor"), get("scale_factor_u"));
    let (bias, bias_u) = (get("bias"), get("bias_u"));
    // The SF's u: white noise 0.01 deg/s at 50 Hz over 36 s is 2.4e-4 deg/s per step mean;
    // over rates of rms 65 deg/s, seven steps, u_SF ~ 1.4e-6. Allow 4 u (the test is one seed).
    assert!(sf_u > 3e-7 && sf_u < 1e-5, "u_SF = {sf_u}");
    assert!((sf - SF).abs() < 4.0 * sf_u, "SF {sf} ± {sf_u}, true {SF}");
    assert!(
        (bias - BIAS).abs() < 4.0 * bias_u,
        "bias {bias} ± {bias_u}, true {BIAS}"
    );
    let steps = r["steps"].as_array().expect("steps");
    assert_eq!(steps.len(), RATES.len());
    for (s, rate) in steps.iter().zip(RATES) {
        // The ramps' samples and windows (at 3·rate + 7) were left out.
        let x = s["input_rate"].as_f64().unwrap();
        assert!((x - rate).abs() < 1e-9, "input rate {x}, step {rate}");
        let n = s["dut_samples"].as_u64().unwrap();
        assert!(
            (1795..=1801).contains(&n),
            "{n} DUT samples in a 36 s dwell at 50 Hz"
        );
    }
    let md = std::fs::read_to_string(out_dir.join("report.md")).unwrap();
    assert!(md.contains("cli-dut"), "{md}");
}

#[test]
fn a_bad_record_is_an_error_naming_file_and_line() {
    let dir = tempfile::tempdir().unwrap();
    write_records(dir.path());
    let mut dut = std::fs::read_to_string(dir.path().join("dut.csv")).unwrap();
    dut.push_str("400.0,not-a-number\n");
    std::fs::write(dir.path().join("dut.csv"), &dut).unwrap();
    let line = dut.lines().count();
    let out = Command::new(env!("CARGO_BIN_EXE_ratebench"))
        .args(["sequence", "analyse"])
        .arg(dir.path())
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        stderr.contains("dut.csv") && stderr.contains(&format!("line {line}")),
        "{stderr}"
    );
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert!(!dir.path().join("results.json").exists());
}
