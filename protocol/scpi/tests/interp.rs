//! The interpreter on the example table: common commands, the status model, the error queue
//! and its overflow, the tree path, protection, and the example's guards.

use std::sync::Arc;

use ratebench_scpi::error::Code;
use ratebench_scpi::example::{self, Bench, Step};
use ratebench_scpi::interp::{Command, Table};
use ratebench_scpi::status::{esr, stb};
use ratebench_scpi::{Error, Interpreter, Status};

fn scpi() -> Interpreter<Bench> {
    Interpreter::new(Arc::new(example::table()), Bench::default())
}

/// The next error's number, read with `SYST:ERR?`.
fn next_error(s: &mut Interpreter<Bench>) -> i16 {
    let r = s.execute("SYST:ERR?\n");
    r.split(',')
        .next()
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("bad SYST:ERR? response {r:?}"))
}

#[test]
fn idn_and_the_common_queries() {
    let mut s = scpi();
    assert_eq!(s.execute("*IDN?\n"), "ratebench,example table,0,0.1.0\n");
    assert_eq!(s.execute("*idn?\n"), "ratebench,example table,0,0.1.0\n");
    assert_eq!(s.execute("*OPC?\n"), "1\n");
    assert_eq!(s.execute("*TST?\n"), "0\n");
    assert_eq!(s.execute("SYST:VERS?\n"), "1999.0\n");
    assert_eq!(s.execute(":system:version?\n"), "1999.0\n");
    // Several queries in one message: one response message, `;` between.
    assert_eq!(s.execute("*OPC?;*ESR?;SYST:ERR?\n"), "1;0;0,\"No error\"\n");
    // Several messages at once.
    assert_eq!(s.execute("*OPC?\n*OPC?\n"), "1\n1\n");
    // Nothing to answer: nothing back.
    assert_eq!(s.execute("*CLS\n"), "");
    assert_eq!(s.execute("\n"), "");
}

#[test]
fn error_codes_in_the_queue() {
    let mut s = scpi();
    let cases: &[(&str, i16)] = &[
        ("FOO:BAR 1", -113),
        ("*FOO", -113),
        ("*RST?", -113),
        ("*IDN", -113),
        ("POS 5", -113),     // query only
        ("PROF:CLE?", -113), // no query form
        ("RATE 1001", -222),
        ("RATE -2000 DEG/S", -222),
        ("RATE 20 RAD/S", -222),
        ("RATE 1 furlong", -131),
        ("RATE \"fast\"", -104),
        ("RATE", -109),
        ("RATE 1,2", -108),
        ("*IDN? 1", -108),
        ("*ESE 256", -222),
        ("*ESE ON", -104),
        ("*ESE", -109),
        ("RATE 1 2", -103),
        ("RATE 1.2.3", -121),
        ("RATE (1)", -102),
        ("PROF:STEP:RATE 10,1", -109),
        ("PROF:STEP:RATE 10,-1 S,5", -222),
        ("PROF:RUN", -221),
        ("SEQ:RUN 5", -104),
        ("SYST:AUTH \"wrong\"", -203),
    ];
    for &(msg, code) in cases {
        assert_eq!(s.execute(&format!("{msg}\n")), "", "{msg}");
        assert_eq!(next_error(&mut s), code, "{msg}");
        assert_eq!(next_error(&mut s), 0, "{msg}: one error only");
    }
}

#[test]
fn an_error_response_names_what_was_wrong() {
    let mut s = scpi();
    s.execute("SOUR:RATE 1500 DEG/S\n");
    assert_eq!(
        s.execute("SYST:ERR?\n"),
        "-222,\"Data out of range;SOUR:RATE parameter 1: 1500 DEG/S outside -1000..=1000 DEG/S\"\n"
    );
    s.execute("MEAS:VOLT?\n");
    assert_eq!(
        s.execute("SYST:ERR?\n"),
        "-113,\"Undefined header;MEAS:VOLT?\"\n"
    );
    // Quotes in the detail are doubled.
    s.execute("SEQ:RUN \"\"\n");
    assert_eq!(
        s.execute("SYST:ERR?\n"),
        "-224,\"Illegal parameter value;SEQ:RUN: an empty file name\"\n"
    );
}

#[test]
fn a_command_error_discards_the_rest_of_the_message_but_an_execution_error_does_not() {
    let mut s = scpi();
    assert_eq!(s.execute("RATE 5;BOGUS;RATE 7\n"), "");
    assert_eq!(s.handler().rate, 5.0);
    assert_eq!(next_error(&mut s), -113);
    assert_eq!(next_error(&mut s), 0);
    // -222 is an execution error: the next unit still runs, the earlier responses stay.
    assert_eq!(
        s.execute("RATE?;RATE 5000;RATE 8;RATE?\n"),
        "5E0,1E-3;8E0,1E-3\n"
    );
    assert_eq!(next_error(&mut s), -222);
    assert_eq!(next_error(&mut s), 0);
}

#[test]
fn long_and_short_forms_optional_nodes_and_the_tree_path() {
    let mut s = scpi();
    for (msg, rate) in [
        ("RATE 1", 1.0),
        ("rate 2", 2.0),
        ("SOUR:RATE 3", 3.0),
        ("source:rate 4", 4.0),
        (":SOURce:RATE 5", 5.0),
        ("SOUR:RATE 6 MDEG/S", 0.006),
        ("RATE 0.5 RPM", 3.0),
    ] {
        assert_eq!(s.execute(&format!("{msg}\n")), "", "{msg}");
        assert!((s.handler().rate - rate).abs() < 1e-12, "{msg}");
    }
    assert_eq!(next_error(&mut s), 0);
    for bad in ["SOU:RATE 1", "SOURC:RATE 1", "RAT 1"] {
        s.execute(&format!("{bad}\n"));
        assert_eq!(next_error(&mut s), -113, "{bad}");
    }
    // SYSTem:ERRor[:NEXT]?: the optional node, both forms.
    s.execute("BOGUS\nBOGUS\n");
    assert_eq!(
        s.execute("SYSTEM:ERROR:NEXT?\n").split(',').next(),
        Some("-113")
    );
    assert_eq!(
        s.execute("syst:err:next?\n").split(',').next(),
        Some("-113")
    );
    // The current path: after PROF:STEP:RATE, `MOVE` is PROF:STEP:MOVE; a leading ':'
    // goes back to the root; common commands do not move the path.
    assert_eq!(
        s.execute("PROF:STEP:RATE 10,1,2;MOVE 90,5;*OPC;COUN?;:POS?\n"),
        "2;0E0\n"
    );
    assert_eq!(
        s.handler().steps,
        vec![
            Step::Rate {
                rate: 10.0,
                ramp: 1.0,
                hold: 2.0
            },
            Step::Move {
                angle: 90.0,
                rate: 5.0
            }
        ]
    );
    // Without the ':', POS? is looked up under PROF:STEP: undefined.
    assert_eq!(s.execute("PROF:STEP:COUN?;POS?\n"), "2\n");
    assert_eq!(next_error(&mut s), -113);
    // Each message starts at the root again.
    assert_eq!(s.execute("POS?\n"), "0E0\n");
}

#[test]
fn the_event_status_register_and_the_status_byte() {
    let mut s = scpi();
    assert_eq!(s.execute("*ESR?;*STB?\n"), "0;0\n");
    s.execute("BOGUS\n"); // command error: CME
    s.execute("RATE 5000\n"); // execution error: EXE
    s.execute("*OPC\n"); // OPC
    // The queue holds errors: EAV; ESE is 0, so no ESB.
    assert_eq!(s.execute("*STB?\n"), format!("{}\n", stb::EAV));
    s.execute("*ESE 32\n");
    assert_eq!(s.execute("*ESE?\n"), "32\n");
    assert_eq!(s.execute("*STB?\n"), format!("{}\n", stb::EAV | stb::ESB));
    // MSS when an enabled bit is set; *SRE ignores bit 6.
    s.execute("*SRE 255\n");
    assert_eq!(s.execute("*SRE?\n"), "191\n");
    assert_eq!(
        s.execute("*STB?\n"),
        format!("{}\n", stb::EAV | stb::ESB | stb::MSS)
    );
    // *ESR? reads and clears.
    assert_eq!(
        s.execute("*ESR?\n"),
        format!("{}\n", esr::CME | esr::EXE | esr::OPC)
    );
    assert_eq!(s.execute("*ESR?\n"), "0\n");
    // *STB? does not clear; the device's own OPER bit shows while running.
    s.execute("PROF:STEP:RATE 1,0,1;:PROF:RUN\n");
    let stb_now: u8 = s.execute("*STB?\n").trim().parse().expect("a number");
    assert_eq!(stb_now & stb::OPER, stb::OPER);
    assert_eq!(stb_now & stb::MSS, stb::MSS);
    // *CLS clears the queue and the ESR, not the enable masks.
    s.execute("*CLS\n");
    assert_eq!(s.status().error_count(), 0);
    assert_eq!(s.execute("*ESR?;*ESE?;*SRE?\n"), "0;32;191\n");
    assert_eq!(s.execute("SYST:ERR?\n"), "0,\"No error\"\n");
}

#[test]
fn the_error_queue_overflows_as_scpi_says() {
    let mut s = scpi();
    let cap = s.status().capacity();
    for _ in 0..cap - 1 {
        s.execute("BOGUS\n");
    }
    s.execute("RATE 5000\n"); // the queue is now full; its last entry is -222
    s.execute("RATE\n");
    s.execute("RATE 1,2\n");
    assert_eq!(s.execute("SYST:ERR:COUN?\n"), format!("{cap}\n"));
    for _ in 0..cap - 1 {
        assert_eq!(next_error(&mut s), -113);
    }
    // The newest entry became -350; the errors after it were discarded.
    assert_eq!(s.execute("SYST:ERR?\n"), "-350,\"Queue overflow\"\n");
    assert_eq!(next_error(&mut s), 0);
    // And the queue takes errors again.
    s.execute("RATE\n");
    assert_eq!(
        s.execute("SYST:ERR:ALL?\n"),
        "-109,\"Missing parameter;RATE takes 1 parameter(s), got 0\"\n"
    );
    assert_eq!(s.execute("SYST:ERR:ALL?\n"), "0,\"No error\"\n");
    // Every error was counted, the discarded ones too, and *CLS does not reset the count.
    assert_eq!(s.status().errors_total(), cap as u64 + 2 + 1);
    s.execute("*CLS\n");
    assert_eq!(s.status().errors_total(), cap as u64 + 3);
}

#[test]
fn the_servers_codes_have_their_class() {
    let mut st = Status::default();
    st.push_error(Error::bare(Code::INPUT_BUFFER_OVERRUN));
    assert_eq!(st.esr(), esr::DDE);
    st.push_error(Error::bare(Code::TOO_MUCH_DATA));
    assert_eq!(st.esr(), esr::DDE | esr::EXE);
    assert_eq!(st.pop_error().response(), "-363,\"Input buffer overrun\"");
    assert_eq!(st.pop_error().response(), "-223,\"Too much data\"");
}

#[test]
fn status_queue_model_directly() {
    let mut st = Status::new(2);
    st.push_error(Error::bare(Code::SYNTAX_ERROR));
    st.push_error(Error::bare(Code::DATA_OUT_OF_RANGE));
    st.push_error(Error::bare(Code::QUERY_INTERRUPTED));
    st.push_error(Error::bare(Code::DEVICE_SPECIFIC_ERROR));
    assert_eq!(st.error_count(), 2);
    assert_eq!(st.esr(), esr::CME | esr::EXE | esr::QYE | esr::DDE);
    assert_eq!(st.pop_error().code, Code::SYNTAX_ERROR);
    assert_eq!(st.pop_error().code, Code::QUEUE_OVERFLOW);
    assert_eq!(st.pop_error().code, Code::NO_ERROR);
    // "No error" is never queued.
    st.push_error(Error::bare(Code::NO_ERROR));
    assert_eq!(st.error_count(), 0);
    // Every code's class.
    for c in Code::ALL {
        let bit = c.esr_bit();
        match c.number {
            0 => assert_eq!(bit, 0),
            -199..=-100 => assert_eq!(bit, esr::CME, "{c:?}"),
            -299..=-200 => assert_eq!(bit, esr::EXE, "{c:?}"),
            -399..=-300 => assert_eq!(bit, esr::DDE, "{c:?}"),
            -499..=-400 => assert_eq!(bit, esr::QYE, "{c:?}"),
            _ => panic!("unexpected {c:?}"),
        }
    }
}

#[test]
fn protected_commands_need_authentication_off_loopback() {
    let mut s = scpi();
    s.require_authentication(true);
    // Queries are free.
    assert_eq!(
        s.execute("RATE?;*IDN?\n"),
        "0E0,1E-3;ratebench,example table,0,0.1.0\n"
    );
    // State changes are refused, and the state does not change.
    for msg in ["RATE 5", "PROF:CLE", "SEQ:RUN \"a.toml\"", "*RST"] {
        s.execute(&format!("{msg}\n"));
        assert_eq!(next_error(&mut s), -203, "{msg}");
    }
    assert_eq!(s.handler().rate, 0.0);
    // A stop is never refused.
    s.execute("STOP\n");
    assert_eq!(next_error(&mut s), 0);
    assert!(s.handler().stopped);
    // A bad token: still closed.
    s.execute("SYST:AUTH \"guess\"\n");
    assert_eq!(next_error(&mut s), -203);
    assert!(!s.may_change_state());
    s.execute("SYST:AUTH 'secret'\n");
    assert_eq!(next_error(&mut s), 0);
    assert!(s.may_change_state());
    s.execute("*RST;RATE 5\n");
    assert_eq!(next_error(&mut s), 0);
    assert_eq!(s.handler().rate, 5.0);
}

#[test]
fn a_stop_cannot_be_cancelled() {
    let mut s = scpi();
    s.execute("PROF:STEP:RATE 100,1,10;:PROF:RUN\n");
    assert_eq!(s.execute("STAT?\n"), "RUNNING\n");
    s.execute("STOP:QUIC\n");
    assert_eq!(s.execute("STAT?\n"), "QUICKSTOP\n");
    for msg in ["RATE 10", "PROF:RUN", "SEQ:RUN \"x.toml\""] {
        s.execute(&format!("{msg}\n"));
        assert_eq!(next_error(&mut s), -221, "{msg}");
    }
    assert_eq!(s.execute("STAT?\n"), "QUICKSTOP\n");
    s.execute("*RST\n");
    assert_eq!(s.execute("STAT?\n"), "IDLE\n");
    s.execute("RATE 10\n");
    assert_eq!(next_error(&mut s), 0);
    s.execute("STOP:IMM\n");
    assert_eq!(s.execute("STATE?\n"), "STOPPED\n");
}

#[test]
fn tables_refuse_bad_patterns() {
    fn q(
        _: &mut Bench,
        _: &ratebench_scpi::Args<'_, '_>,
        _: &mut ratebench_scpi::Response,
    ) -> Result<(), Error> {
        Ok(())
    }
    let mut t: Table<Bench> = Table::new();
    assert!(t.add(Command::new("GOOD:NODE").query(q)).is_ok());
    for bad in [
        "",
        "[OPT]",
        "A::B",
        "9A",
        "A[",
        "TOOLONGMNEMONIC",
        "A B",
        "Ä",
    ] {
        assert!(t.add(Command::new(bad).query(q)).is_err(), "{bad:?}");
    }
    assert!(
        t.add(Command::new("GOOD:NODE").query(q)).is_err(),
        "duplicate"
    );
    assert!(t.add(Command::new("NOFORM")).is_err(), "no form");
    let entries: Vec<_> = example::table().entries().collect();
    assert!(
        entries
            .iter()
            .any(|e| e.pattern == "SYSTem:ERRor[:NEXT]" && e.query)
    );
    assert!(
        entries
            .iter()
            .any(|e| e.pattern == "[SOURce]:RATE" && e.set && e.query && e.protected)
    );
    assert!(
        entries
            .iter()
            .any(|e| e.pattern == "STOP:QUICk" && !e.protected)
    );
}

#[test]
fn numeric_suffix_nodes() {
    fn set(b: &mut Bench, a: &ratebench_scpi::Args<'_, '_>) -> Result<(), Error> {
        b.position =
            f64::from(a.node_suffix(0)) * 1000.0 + a.number(0, &ratebench_scpi::Units::NONE)?;
        Ok(())
    }
    let mut t: Table<Bench> = Table::new();
    t.add(Command::new("OUTPut#:LEVel").set(set))
        .expect("pattern");
    let mut s = Interpreter::new(Arc::new(t), Bench::default());
    s.execute("OUTP2:LEV 5\n");
    assert_eq!(s.handler().position, 2005.0);
    s.execute("OUTPUT:LEV 7\n");
    assert_eq!(s.handler().position, 1007.0);
    s.execute("OUTP0:LEV 7\n");
    assert_eq!(next_error(&mut s), -113);
}

#[test]
fn bytes_that_are_not_utf8_are_invalid_characters() {
    let mut s = scpi();
    assert_eq!(s.execute_bytes(b"*IDN\xff?\n"), "");
    assert_eq!(next_error(&mut s), -101);
    // Inside a string they are data (replaced by U+FFFD).
    s.execute_bytes(b"SEQ:RUN \"\xff.toml\"\n");
    assert_eq!(next_error(&mut s), 0);
    assert_eq!(s.handler().sequence.as_deref(), Some("\u{fffd}.toml"));
}

#[test]
fn control_characters_are_white_space_and_errors_name_the_header_alone() {
    let mut s = scpi();
    s.execute("RATE\u{1}7\n");
    assert_eq!(s.handler().rate, 7.0);
    s.execute("BOGUS\t1\n");
    assert_eq!(
        s.execute("SYST:ERR?\n"),
        "-113,\"Undefined header;BOGUS\"\n"
    );
}
