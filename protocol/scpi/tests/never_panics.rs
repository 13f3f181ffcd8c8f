//! The parser and the interpreter never panic, on any bytes, and keep their invariants.

use std::sync::Arc;

use proptest::prelude::*;
use ratebench_scpi::Interpreter;
use ratebench_scpi::example::{self, Bench};
use ratebench_scpi::parse::units;

/// Text near SCPI: headers, separators, numbers, quotes, suffixes.
fn scpi_like() -> impl Strategy<Value = String> {
    proptest::collection::vec(
        prop_oneof![
            Just("*IDN?"),
            Just("*RST"),
            Just("*ESE"),
            Just("*STB?"),
            Just("SYST:ERR?"),
            Just("RATE"),
            Just("SOUR:"),
            Just(":"),
            Just(";"),
            Just(","),
            Just(" "),
            Just("?"),
            Just("\""),
            Just("'"),
            Just("#H"),
            Just("#1"),
            Just("1.5E3"),
            Just("-"),
            Just("."),
            Just("DEG/S"),
            Just("MAX"),
            Just("\n"),
            Just("\t"),
            Just("PROF:STEP:RATE"),
            Just("STOP:QUIC"),
            Just("SYST:AUTH"),
            Just("["),
            Just("E"),
            Just("99999999999999999999"),
        ],
        0..24,
    )
    .prop_map(|v| v.concat())
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(2000))]

    #[test]
    fn parsing_arbitrary_text_never_panics(text in "\\PC{0,120}") {
        let n = units(&text).count();
        // At most one unit per ';' plus one.
        prop_assert!(n <= text.matches(';').count() + 1);
    }

    #[test]
    fn executing_arbitrary_bytes_never_panics(bytes in proptest::collection::vec(any::<u8>(), 0..200)) {
        let mut s = Interpreter::new(Arc::new(example::table()), Bench::default());
        s.require_authentication(bytes.first().is_some_and(|b| b % 2 == 0));
        let out = s.execute_bytes(&bytes);
        prop_assert!(out.is_empty() || out.ends_with('\n'));
        prop_assert!(s.status().error_count() <= s.status().capacity());
        // The queue still reads, and ends with "No error".
        for _ in 0..=s.status().capacity() {
            let _ = s.execute("SYST:ERR?\n");
        }
        prop_assert_eq!(s.execute("SYST:ERR?\n"), "0,\"No error\"\n");
    }

    #[test]
    fn executing_scpi_like_text_never_panics(text in scpi_like()) {
        let mut s = Interpreter::new(Arc::new(example::table()), Bench::default());
        let out = s.execute(&text);
        // One response line at most per message.
        prop_assert!(out.matches('\n').count() <= text.split_inclusive('\n').count());
        prop_assert!(s.handler().rate.abs() <= example::RATE_LIMIT);
    }
}
