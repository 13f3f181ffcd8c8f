//! The sequence file: parsing, the errors that name the key, the profile and the duration.

use ratebench_core::profile::Segment;
use ratebench_sequence::{DutLink, Dwell, Sequence, SequenceError};

const GOOD: &str = r#"
unit = "deg/s"
accel = 10.0
settle_s = 2.0
runs = 2

[dut]
name = "fog-1"
scale_factor = 1.0
full_scale = 100.0
output_unit = "deg/s"
link = { kind = "ascii", path = "/dev/ttyUSB2", columns = "t,rate" }

[[step]]
rate = 10.0
dwell_turns = 2

[[step]]
rate = -20.0
dwell_turns = 1
settle_s = 0.5

[[step]]
rate = 0.0
dwell_s = 30.0
"#;

fn replace(from: &str, to: &str) -> String {
    assert!(GOOD.contains(from), "{from}");
    GOOD.replacen(from, to, 1)
}

fn err(text: &str) -> String {
    Sequence::from_toml(text, "seq.toml")
        .unwrap_err()
        .to_string()
}

#[test]
fn a_good_file_parses_into_rad_per_s() {
    let s = Sequence::from_toml(GOOD, "seq.toml").unwrap();
    assert_eq!(s.steps.len(), 3);
    let d2r = std::f64::consts::PI / 180.0;
    assert!((s.steps[1].rate_rad_s + 20.0 * d2r).abs() < 1e-15);
    assert_eq!(s.steps[0].dwell, Dwell::Turns(2));
    assert_eq!(s.steps[2].dwell, Dwell::Seconds(30.0));
    assert_eq!(s.steps[0].settle_s, 2.0);
    assert_eq!(s.steps[1].settle_s, 0.5);
    // 2 turns at 10 °/s: 72 s; 1 turn at 20 °/s: 18 s
    assert!((s.steps[0].dwell_seconds() - 72.0).abs() < 1e-9);
    assert!((s.steps[1].dwell_seconds() - 18.0).abs() < 1e-9);
    assert!(matches!(s.dut.link, DutLink::Ascii { baud: 115_200, .. }));
}

#[test]
fn the_profile_respects_ramp_settle_and_dwell_and_the_duration_adds_up() {
    let s = Sequence::from_toml(GOOD, "seq.toml").unwrap();
    let (p, timings) = s.to_profile();
    // 3 steps × 2 runs + the final ramp to rest
    assert_eq!(p.segments.len(), 7);
    assert_eq!(timings.len(), 6);
    let d2r = std::f64::consts::PI / 180.0;
    // step 1 of run 1: ramp 0 -> 10 at 10 °/s² = 1 s, settle 2, dwell 72
    assert_eq!(timings[0].dwell_start_s, 3.0);
    assert!((timings[0].dwell_end_s - 75.0).abs() < 1e-9);
    match p.segments[0] {
        Segment::Ramp {
            rate,
            accel,
            duration,
        } => {
            assert!((rate - 10.0 * d2r).abs() < 1e-15);
            assert!((accel - 10.0 * d2r).abs() < 1e-15);
            assert!((duration.unwrap() - 75.0).abs() < 1e-9);
        }
        ref other => panic!("{other:?}"),
    }
    // step 2: ramp 10 -> -20 = 3 s, settle 0.5, dwell 18 => 21.5 s
    assert!((timings[1].start_s - 75.0).abs() < 1e-9);
    assert!((timings[1].dwell_start_s - 78.5).abs() < 1e-9);
    // step 3: ramp -20 -> 0 = 2 s, settle 2, dwell 30 => 34 s; run 2 starts by ramping 0 -> 10
    let run = 75.0 + 21.5 + 34.0;
    assert!((timings[3].start_s - run).abs() < 1e-9);
    assert_eq!(timings[3].run, 1);
    // the second run's first ramp starts from 0 (the last step's rate): same as the first
    let total = 2.0 * run + ratebench_core::profile::MIN_SEGMENT_S;
    assert!(
        (s.expected_duration_s() - total).abs() < 1e-9,
        "{}",
        s.expected_duration_s()
    );
    // it validates as a profile too (the service will run it)
    let text = toml::to_string(&p).unwrap();
    ratebench_core::profile::Profile::from_toml(&text, "generated").unwrap();
    let (k, n, left) = s.progress(80.0);
    assert_eq!((k, n), (2, 6));
    assert!((left - (total - 80.0)).abs() < 1e-9);
}

#[test]
fn a_bad_sequence_file_names_the_step_the_key_and_the_value() {
    let cases = [
        (
            replace("dwell_turns = 2", "dwell_turns = 0.5"),
            "seq.toml: sequence step 1: dwell_turns = 0.5: must be a whole number >= 1 (at most 1e6)",
        ),
        (
            replace("rate = -20.0", "rate = -200.0"),
            "sequence step 2: rate = -200: must be a finite rate within dut.full_scale = ±100",
        ),
        (
            replace("dwell_s = 30.0", "dwell_turns = 3"),
            "sequence step 3: dwell_turns = 3: must be used with a non-zero rate (at rate 0, give dwell_s)",
        ),
        (
            replace("dwell_s = 30.0", "dwell_s = 30.0\ndwell_turns = 1"),
            "sequence step 3: dwell_turns = Some(1.0), dwell_s = Some(30.0): must be given alone",
        ),
        (
            replace("dwell_s = 30.0", "dwell_s = -1.0"),
            "sequence step 3: dwell_s = -1: must be a finite number > 0",
        ),
        (
            replace("settle_s = 0.5", "settle_s = -0.5"),
            "sequence step 2: settle_s = -0.5: must be a finite number >= 0",
        ),
        (
            replace("accel = 10.0", "accel = 0.0"),
            "sequence: accel = 0: must be a finite number > 0",
        ),
        (
            replace("runs = 2", "runs = 0"),
            "sequence: runs = 0: must be 1..=100",
        ),
        (
            replace("scale_factor = 1.0", "scale_factor = 0.0"),
            "sequence: dut.scale_factor = 0: must be a finite, non-zero number",
        ),
        (
            replace(
                r#"link = { kind = "ascii", path = "/dev/ttyUSB2", columns = "t,rate" }"#,
                r#"link = { kind = "canopen-tpdo", node = 0, rate = { byte_offset = 0, type = "f32", scale = 1.0 } }"#,
            ),
            "sequence: dut.link.node = 0: must be 1..=127",
        ),
        (
            replace(
                r#"link = { kind = "ascii", path = "/dev/ttyUSB2", columns = "t,rate" }"#,
                r#"link = { kind = "canopen-tpdo", node = 48, rate = { byte_offset = 6, type = "i32", scale = 1.0 } }"#,
            ),
            "sequence: dut.link.rate.byte_offset = 6: must be 0..=4 for this type",
        ),
        (
            replace(
                r#"link = { kind = "ascii", path = "/dev/ttyUSB2", columns = "t,rate" }"#,
                r#"link = { kind = "kvh", path = "/dev/ttyUSB1", field = "accel_x" }"#,
            ),
            "sequence: dut.link.field = accel_x: must be gyro_x, gyro_y or gyro_z",
        ),
        (
            replace("[[step]]\nrate = 10.0", "[[step]]\nrat = 10.0"),
            "unknown field `rat`",
        ),
        (
            replace("unit = \"deg/s\"", "unit = \"deg/h\""),
            "unknown variant `deg/h`",
        ),
        (
            replace("columns = \"t,rate\"", "columns = \"rate,t\""),
            "unknown variant `rate,t`",
        ),
        (
            replace("full_scale = 100.0", "full_scal = 100.0"),
            "unknown field `full_scal`",
        ),
    ];
    for (text, want) in &cases {
        let got = err(text);
        assert!(got.contains(want), "got  {got}\nwant {want}");
    }
    let none = GOOD.split("[[step]]").next().unwrap();
    assert!(err(none).contains("sequence: step = []: must be at least one [[step]]"));
    let e = Sequence::load(std::path::Path::new("/nonexistent/seq.toml")).unwrap_err();
    assert!(matches!(e, SequenceError::Io { .. }), "{e}");
}

#[test]
fn every_link_kind_parses() {
    let kvh = replace(
        r#"link = { kind = "ascii", path = "/dev/ttyUSB2", columns = "t,rate" }"#,
        r#"link = { kind = "kvh", path = "/dev/ttyUSB1", baud = 921600, field = "gyro_x", gyro_output = "delta-angle", gyro_angle_unit = "deg", sample_rate_hz = 1000.0 }"#,
    );
    let s = Sequence::from_toml(&kvh, "seq.toml").unwrap();
    assert!(matches!(
        s.dut.link,
        DutLink::Kvh {
            field: ratebench_kvh::Field::GyroX,
            ..
        }
    ));
    let can = replace(
        r#"link = { kind = "ascii", path = "/dev/ttyUSB2", columns = "t,rate" }"#,
        r#"link = { kind = "canopen-tpdo", node = 0x30, tpdo = 2, rate = { byte_offset = 4, type = "i32", byte_order = "big", scale = 1e-6 } }"#,
    );
    let s = Sequence::from_toml(&can, "seq.toml").unwrap();
    match s.dut.link {
        DutLink::CanopenTpdo {
            node, tpdo, rate, ..
        } => {
            assert_eq!((node, tpdo, rate.byte_offset), (0x30, 2, 4));
            assert_eq!(rate.scale, 1e-6);
        }
        other => panic!("{other:?}"),
    }
}
