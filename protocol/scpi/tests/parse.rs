//! The program message parser: units, headers, parameters, and the error of each misfit.

use ratebench_scpi::args::mnemonic_matches;
use ratebench_scpi::parse::{Header, Param, units};
use ratebench_scpi::{Args, Code, Numeric, Units};

fn one(msg: &str) -> ratebench_scpi::parse::Unit<'_> {
    let mut it = units(msg);
    let u = it.next().expect("a unit").expect("parses");
    assert!(it.next().is_none(), "{msg:?}: one unit only");
    u
}

fn error(msg: &str) -> Code {
    units(msg)
        .find_map(Result::err)
        .unwrap_or_else(|| panic!("{msg:?} should not parse"))
        .code
}

#[test]
fn headers_common_compound_absolute_query() {
    assert_eq!(
        one("*IDN?").header,
        Header::Common {
            mnemonic: "IDN",
            query: true
        }
    );
    assert_eq!(
        one("*rst").header,
        Header::Common {
            mnemonic: "rst",
            query: false
        }
    );
    assert_eq!(
        one(":SYST:ERR:NEXT?").header,
        Header::Compound {
            absolute: true,
            mnemonics: vec!["SYST", "ERR", "NEXT"],
            query: true
        }
    );
    assert_eq!(
        one("  sour:rate 5  \r\n").header,
        Header::Compound {
            absolute: false,
            mnemonics: vec!["sour", "rate"],
            query: false
        }
    );
    assert!(!one("OUTP2:STAT ON").header.is_query());
    assert!(one("OUTP2:STAT?").header.is_query());
}

#[test]
fn units_are_split_on_semicolons_and_a_message_ends_at_its_newline() {
    let all: Vec<_> = units("*CLS; RATE 5 ;:POS?;\nIGNORED").collect();
    assert_eq!(all.len(), 3, "{all:?}");
    assert!(all.iter().all(Result::is_ok));
    assert_eq!(all[1].as_ref().expect("ok").text, "RATE 5");
    // Nothing at all is no unit.
    assert_eq!(units("   \r\n").count(), 0);
    assert_eq!(units("").count(), 0);
}

#[test]
fn after_an_error_the_rest_of_the_message_is_discarded() {
    let all: Vec<_> = units("RATE 1;RATE 1 2;*IDN?").collect();
    assert_eq!(all.len(), 2);
    assert!(all[0].is_ok());
    assert_eq!(
        all[1].as_ref().expect_err("bad separator").code,
        Code::INVALID_SEPARATOR
    );
}

#[test]
fn numbers_with_exponents_signs_and_suffixes() {
    let cases: &[(&str, f64, Option<&str>)] = &[
        ("RATE 5", 5.0, None),
        ("RATE -1.5E3", -1500.0, None),
        ("RATE +.5", 0.5, None),
        ("RATE 2.", 2.0, None),
        ("RATE 1e-3", 1e-3, None),
        ("RATE 10 DEG/S", 10.0, Some("DEG/S")),
        ("RATE 10deg/s", 10.0, Some("deg/s")),
        ("RATE 5MS", 5.0, Some("MS")),
        ("RATE 5E", 5.0, Some("E")),
        ("RATE #HFF", 255.0, None),
        ("RATE #q17", 15.0, None),
        ("RATE #B101", 5.0, None),
    ];
    for &(msg, value, suffix) in cases {
        let u = one(msg);
        match &u.params[..] {
            [
                Param::Number {
                    value: v,
                    suffix: s,
                    ..
                },
            ] => {
                assert_eq!(*v, value, "{msg}");
                assert_eq!(*s, suffix, "{msg}");
            }
            other => panic!("{msg}: {other:?}"),
        }
    }
}

#[test]
fn strings_characters_and_lists() {
    let u = one("SEQ:RUN \"a \"\"b\"\" c\", 'it''s', ON, 3");
    assert_eq!(u.params.len(), 4);
    assert_eq!(u.params[0], Param::Str("a \"b\" c".into()));
    assert_eq!(u.params[1], Param::Str("it's".into()));
    assert_eq!(u.params[2], Param::Chars("ON"));
    assert!(matches!(u.params[3], Param::Number { value: 3.0, .. }));
    // A ';' inside a string is data, not a separator.
    let all: Vec<_> = units("SEQ:RUN \"a;b\";*IDN?").collect();
    assert_eq!(all.len(), 2);
    assert_eq!(
        all[0].as_ref().expect("ok").params[0],
        Param::Str("a;b".into())
    );
}

#[test]
fn each_misfit_has_its_code() {
    let cases: &[(&str, Code)] = &[
        ("RATE 1 2", Code::INVALID_SEPARATOR),
        ("RATE 1,", Code::SYNTAX_ERROR),
        ("RATE ,1", Code::SYNTAX_ERROR),
        ("RATE 1.2.3", Code::INVALID_CHARACTER_IN_NUMBER),
        ("RATE +", Code::INVALID_CHARACTER_IN_NUMBER),
        ("RATE 1E999", Code::EXPONENT_TOO_LARGE),
        ("RATE \"open", Code::INVALID_STRING_DATA),
        ("RATE #15hello", Code::BLOCK_DATA_NOT_ALLOWED),
        ("RATE #HZZ", Code::INVALID_CHARACTER_IN_NUMBER),
        ("RATE (@1)", Code::SYNTAX_ERROR),
        ("RATE 5 ABCDEFGHIJKLM", Code::SUFFIX_TOO_LONG),
        ("RATE ABCDEFGHIJKLM", Code::CHARACTER_DATA_TOO_LONG),
        ("ABCDEFGHIJKLM", Code::MNEMONIC_TOO_LONG),
        ("RATE?5", Code::SYNTAX_ERROR),
        ("SOUR::RATE", Code::SYNTAX_ERROR),
        ("SOUR:", Code::SYNTAX_ERROR),
        ("*", Code::SYNTAX_ERROR),
        ("*IDN?;;*RST", Code::SYNTAX_ERROR),
        (";", Code::SYNTAX_ERROR),
        ("9RATE", Code::SYNTAX_ERROR),
        ("RÄTE 1", Code::INVALID_CHARACTER),
        ("RATE\u{7f}1", Code::INVALID_CHARACTER),
        // 488.2 white space includes the control characters: this is `RATE 1`.
        ("RATE\u{1}1;RATE \u{7f}", Code::INVALID_CHARACTER),
    ];
    for &(msg, code) in cases {
        assert_eq!(error(msg), code, "{msg:?}");
    }
}

#[test]
fn long_and_short_forms_as_scpi_defines_them() {
    for (spec, typed) in [
        ("SOURce", "SOUR"),
        ("SOURce", "sour"),
        ("SOURce", "SOURCE"),
        ("SOURce", "Source"),
        ("AUTHenticate", "auth"),
        ("RATE", "rate"),
        ("IMMediate", "IMM"),
    ] {
        assert!(mnemonic_matches(spec, typed), "{spec} {typed}");
    }
    for (spec, typed) in [
        ("SOURce", "SOU"),
        ("SOURce", "SOURC"),
        ("SOURce", "SOURCES"),
        ("RATE", "RAT"),
        ("QUICk", "QUI"),
    ] {
        assert!(!mnemonic_matches(spec, typed), "{spec} {typed}");
    }
}

fn args_of<'u>(u: &'u ratebench_scpi::parse::Unit<'u>) -> Args<'u, 'u> {
    Args::new(&u.params, "RATE", &[])
}

#[test]
fn typed_parameters_and_their_errors() {
    let u = one("RATE 1 RAD/S, 36 deg/h, MAX, \"x\", 7 furlong, 2 MS, OFF, 0.4, maybe, quic");
    let a = args_of(&u);
    let rad = a.number(0, &Units::RATE).expect("rad/s");
    assert!((rad - 57.295_779_513_082_32).abs() < 1e-12, "{rad}");
    assert!((a.number(1, &Units::RATE).expect("deg/h") - 0.01).abs() < 1e-15);
    assert_eq!(a.numeric(2, &Units::RATE).expect("max"), Numeric::Max);
    assert_eq!(a.number_in(2, &Units::RATE, -5.0..=5.0).expect("max"), 5.0);
    assert_eq!(
        a.number(3, &Units::RATE).expect_err("string").code,
        Code::DATA_TYPE_ERROR
    );
    let e = a.number(4, &Units::RATE).expect_err("unit");
    assert_eq!(e.code, Code::INVALID_SUFFIX);
    assert!(
        e.info.contains("furlong") && e.info.contains("DEG/S"),
        "{}",
        e.info
    );
    assert_eq!(
        a.number(5, &Units::NONE).expect_err("no unit").code,
        Code::SUFFIX_NOT_ALLOWED
    );
    assert!((a.number(5, &Units::TIME).expect("ms") - 2e-3).abs() < 1e-18);
    assert!(!a.boolean(6).expect("off"));
    assert!(!a.boolean(7).expect("0.4 rounds to 0"));
    assert_eq!(
        a.boolean(8).expect_err("maybe").code,
        Code::ILLEGAL_PARAMETER_VALUE
    );
    assert_eq!(a.choice(9, &["IMMediate", "QUICk"]).expect("quick"), 1);
    assert_eq!(
        a.choice(8, &["IMMediate", "QUICk"])
            .expect_err("maybe")
            .code,
        Code::ILLEGAL_PARAMETER_VALUE
    );
    let e = a
        .number_in(0, &Units::RATE, -10.0..=10.0)
        .expect_err("range");
    assert_eq!(e.code, Code::DATA_OUT_OF_RANGE);
    assert!(e.info.contains("-10..=10"), "{}", e.info);
    assert_eq!(
        a.count(0, 3).expect_err("too many").code,
        Code::PARAMETER_NOT_ALLOWED
    );
    assert_eq!(
        a.count(11, 12).expect_err("too few").code,
        Code::MISSING_PARAMETER
    );
    assert_eq!(
        a.number(10, &Units::RATE).expect_err("missing").code,
        Code::MISSING_PARAMETER
    );
    assert_eq!(a.integer_in(7, 0..=255).expect("rounds"), 0);
}
