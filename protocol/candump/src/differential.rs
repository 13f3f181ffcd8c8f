//! The fast path against the general parser (socketcan's reader with this crate's checks, the
//! parser before the fast path existed): on generated lines, near the grammar and off it,
//! both must give the same entry or the same error, alone and through the [`Reader`] at any
//! buffer size.

use std::io::BufReader;

use proptest::prelude::*;
use socketcan::CanFrame;

use super::*;

fn ts() -> impl Strategy<Value = String> {
    prop_oneof![
        4 => "\\([0-9]{1,10}\\.[0-9]{6}\\)",
        1 => "\\(\\+?[0-9]{0,21}\\.\\+?[0-9]{4,7}\\)",
        1 => "\\(?[0-9.+]{0,9}\\)?",
        1 => Just("(18446744073709.551615)".to_string()),
        1 => Just("(18446744073709.551616)".to_string()),
        1 => Just("(18446744073709551615.000000)".to_string()),
        1 => Just("(99999999999999999999.000000)".to_string()),
        1 => Just("(9999999999999999999.000000)".to_string()),
        1 => Just("(0018446744073709.551615)".to_string()),
    ]
}

fn sep() -> impl Strategy<Value = String> {
    prop_oneof![
        12 => Just(" ".to_string()),
        1 => Just("  ".to_string()),
        1 => Just("\t".to_string()),
        1 => Just("\u{a0}".to_string()),
        1 => Just(String::new()),
    ]
}

fn iface() -> impl Strategy<Value = String> {
    prop_oneof![
        6 => "(v?can|slcan)[0-9]",
        2 => "[!-~]{0,16}",
        1 => "[a-z\u{17}\u{e9}#(]{1,4}",
    ]
}

fn id() -> impl Strategy<Value = String> {
    prop_oneof![
        4 => "[0-7][0-9A-Fa-f]{2}",
        2 => "[01][0-9A-Fa-f]{7}",
        2 => "[2-9A-Fa-f][0-9A-Fa-f]{7}",
        2 => "[+0-9A-Fa-f]{0,9}",
    ]
}

fn body() -> impl Strategy<Value = String> {
    prop_oneof![
        6 => "#([0-9A-Fa-f]{2}){0,9}",
        1 => "#[0-9A-Fa-f]{0,17}",
        2 => "#R[0-9A-F+]{0,2}",
        1 => "#r[0-9]?",
        1 => "##[0-9A-F]{0,6}",
        1 => "#[0-9A-F]{0,4}_[0-9A-F]",
        1 => "[#R0-9]{0,3}",
    ]
}

fn dir() -> impl Strategy<Value = String> {
    prop_oneof![
        4 => Just(String::new()),
        4 => " [RTrt]",
        1 => " [RTx]{0,2}",
        1 => " R extra",
        1 => "[ \t]{1,2}[RT]",
    ]
}

fn end() -> impl Strategy<Value = String> {
    prop_oneof![
        4 => Just(String::new()),
        4 => Just("\n".to_string()),
        2 => Just("\r\n".to_string()),
        1 => Just("\r".to_string()),
        1 => Just(" ".to_string()),
        1 => Just("\n(1.000000) can0 123##0".to_string()),
        1 => Just("\r(junk)".to_string()),
    ]
}

/// A line in the usual spelling (most read; some ids and DLCs are out of range).
fn clean_line() -> impl Strategy<Value = String> {
    (
        "\\([0-9]{1,10}\\.[0-9]{6}\\) (v?can|slcan)[0-9] ",
        prop_oneof!["[0-7][0-9A-F]{2}", "[0-9A-F]{3}", "[0-3][0-9A-F]{7}"],
        prop_oneof![3 => "#([0-9A-Fa-f]{2}){0,8}", 1 => "#R[0-9]?"],
        prop_oneof![Just(""), Just(" R"), Just(" T")],
        prop_oneof![Just(""), Just("\n"), Just("\r\n")],
    )
        .prop_map(|(head, id, body, dir, end)| format!("{head}{id}{body}{dir}{end}"))
}

fn line() -> impl Strategy<Value = String> {
    let any = (ts(), sep(), iface(), sep(), id(), body(), dir(), end()).prop_map(
        |(t, s1, name, s2, id, body, dir, end)| format!("{t}{s1}{name}{s2}{id}{body}{dir}{end}"),
    );
    prop_oneof![1 => clean_line(), 2 => any]
}

fn debug<T: core::fmt::Debug>(r: &Result<T, Error>) -> String {
    format!("{r:?}")
}

/// The `Reader` before the fast path, on a whole log: the reference for [`Reader`].
fn reference_reader(log: &[u8]) -> Vec<String> {
    let mut out = Vec::new();
    let mut line_no = 0;
    for seg in log.split_inclusive(|&b| b == b'\n') {
        line_no += 1;
        let Ok(text) = std::str::from_utf8(seg) else {
            out.push(debug::<Entry<CanFrame>>(&Err(Error::NotText {
                line: line_no,
            })));
            continue;
        };
        if text.trim().is_empty() {
            continue;
        }
        out.push(debug(&parse_line_slow::<CanFrame>(text, line_no)));
    }
    out
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(3000))]

    #[test]
    fn fast_and_general_parsers_agree(line in line()) {
        let fast = parse_line::<CanFrame>(&line, 7);
        let slow = parse_line_slow::<CanFrame>(&line, 7);
        prop_assert_eq!(debug(&fast), debug(&slow), "line {:?}", line);
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(500))]

    #[test]
    fn reader_agrees_with_the_general_parser_at_any_buffer_size(
        lines in proptest::collection::vec(line(), 0..12),
        cap in 1usize..96,
    ) {
        let log: String = lines.iter().map(|l| format!("{l}\n")).collect();
        let want = reference_reader(log.as_bytes());
        let small: Vec<String> = Reader::<_, CanFrame>::new(BufReader::with_capacity(cap, log.as_bytes()))
            .map(|r| debug(&r))
            .collect();
        prop_assert_eq!(&small, &want, "log {:?} capacity {}", log, cap);
        let mut whole = Reader::<_, CanFrame>::new(log.as_bytes());
        let mut got = Vec::new();
        loop {
            match whole.next_ref() {
                Ok(None) => break,
                Ok(Some(e)) => got.push(debug::<Entry<CanFrame>>(&Ok(e.into_entry()))),
                Err(e) => got.push(debug::<Entry<CanFrame>>(&Err(e))),
            }
        }
        prop_assert_eq!(&got, &want, "log {:?}", log);
    }
}

/// The generator does reach both paths: lines the fast path reads, and lines only the
/// general parser accepts (so the comparison above is not between two rejections).
#[test]
fn the_generated_lines_exercise_both_paths() {
    use proptest::strategy::ValueTree;
    use proptest::test_runner::{Config, RngAlgorithm, TestRng, TestRunner};
    let mut runner = TestRunner::new_with_rng(
        Config::default(),
        TestRng::from_seed(RngAlgorithm::ChaCha, &[15; 32]),
    );
    let strategy = line();
    let (mut fast, mut slow_only, mut bad) = (0, 0, 0);
    for _ in 0..5000 {
        let line = strategy.new_tree(&mut runner).expect("a line").current();
        let scanned = scan::<CanFrame>(line.as_bytes()).is_some_and(|s| s.len == line.len());
        match (scanned, parse_line_slow::<CanFrame>(&line, 1).is_ok()) {
            (true, true) => fast += 1,
            (false, true) => slow_only += 1,
            (false, false) => bad += 1,
            (true, false) => panic!("the fast path accepted a bad line {line:?}"),
        }
    }
    assert!(fast > 1000, "fast {fast}, slow only {slow_only}, bad {bad}");
    assert!(
        slow_only > 50,
        "fast {fast}, slow only {slow_only}, bad {bad}"
    );
    assert!(bad > 500, "fast {fast}, slow only {slow_only}, bad {bad}");
}

/// The usual spellings take the fast path (the speed depends on it); unusual but valid ones
/// go to the general parser and still read.
#[test]
fn usual_spellings_take_the_fast_path() {
    for line in [
        "(1436509052.249713) can0 123#DEADBEEF",
        "(1436509052.249713) can0 123#deadbeef\n",
        "(0.000001) vcan0 00000123#\r\n",
        "(1.000000) can0 1ABCDEF0#01 R",
        "(1.000000) can0 7FF#R",
        "(1.000000) can0 7FF#R8 T\n",
        "(1.000000) can0 20000080#0000080000000000",
        "(1.000000) a-b_c.d:1 123#0102030405060708 t",
    ] {
        assert!(
            scan::<CanFrame>(line.as_bytes()).is_some_and(|s| s.len == line.len()),
            "{line:?}"
        );
        assert!(parse_line::<CanFrame>(line, 1).is_ok(), "{line:?}");
    }
    for line in [
        "  (1.000000) can0 123#01",
        "(1.000000) can0 123#01 R extra",
        "(1.000000) can0 123#R08",
        "(+1.000000) can0 123#01",
        "(1.000000) can0 +23#01",
        "(1.000000) can0 123#01   ",
        "(1.000000) cän0 123#01",
    ] {
        assert!(scan::<CanFrame>(line.as_bytes()).is_none(), "{line:?}");
        assert!(parse_line::<CanFrame>(line, 1).is_ok(), "{line:?}");
    }
}
