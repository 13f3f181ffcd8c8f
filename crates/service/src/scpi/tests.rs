use super::*;

fn msg(s: &str) -> Frame {
    Frame::Message(s.as_bytes().to_vec())
}

#[test]
fn the_framer_splits_at_lf_across_reads() {
    let mut f = Framer::new(64);
    assert_eq!(f.push(b"*IDN?\r\nRAT"), vec![msg("*IDN?\r\n")]);
    assert_eq!(f.push(b"E 10"), vec![]);
    assert_eq!(
        f.push(b"\n\nPOS?\n"),
        vec![msg("RATE 10\n"), msg("\n"), msg("POS?\n")]
    );
    assert!(f.pending.is_empty());
}

#[test]
fn an_overlong_message_is_one_overrun_and_the_next_one_is_kept() {
    let mut f = Framer::new(16);
    // 40 bytes without LF in three reads: one overrun, nothing held.
    assert_eq!(f.push(&[b'A'; 10]), vec![]);
    assert_eq!(f.push(&[b'A'; 10]), vec![Frame::Overrun]);
    assert_eq!(f.push(&[b'A'; 20]), vec![]);
    assert!(f.pending.is_empty(), "discarded bytes are not held");
    // Its end, then a message that fits.
    assert_eq!(f.push(b"AAAA\n*IDN?\n"), vec![msg("*IDN?\n")]);
    // Exactly at the limit (LF included) is a message; one byte more is an overrun.
    let fits = format!("{}\n", "B".repeat(15));
    assert_eq!(f.push(fits.as_bytes()), vec![msg(&fits)]);
    let over = format!("{}\n", "B".repeat(16));
    assert_eq!(f.push(over.as_bytes()), vec![Frame::Overrun]);
    assert!(!f.discarding, "the overlong message ended at its LF");
    assert_eq!(f.push(b"X\n"), vec![msg("X\n")]);
}

#[test]
fn the_framer_holds_at_most_its_limit_whatever_the_bytes() {
    let mut f = Framer::new(100);
    let mut x: u32 = 12345;
    for _ in 0..2000 {
        let bytes: Vec<u8> = (0..97)
            .map(|_| {
                x = x.wrapping_mul(1_103_515_245).wrapping_add(12_345);
                (x >> 16) as u8
            })
            .collect();
        for frame in f.push(&bytes) {
            if let Frame::Message(m) = frame {
                assert!(m.len() <= 100 && m.ends_with(b"\n"));
            }
        }
        assert!(f.pending.len() <= 100);
    }
}

#[test]
fn every_command_of_the_table_is_in_it() {
    let t = commands::table();
    let patterns: Vec<&str> = t.entries().map(|e| e.pattern).collect();
    // 5 built-ins and the 28 commands of commands::table (an invalid or repeated pattern
    // would be missing).
    assert_eq!(patterns.len(), 5 + 28, "{patterns:?}");
    for p in [
        "[SOURce]:RATE",
        "MEASure:RATE",
        "MOVE[:ABSolute]",
        "STOP:QUICk",
        "PROFile:RUN",
        "SEQuence:RUN",
        "SEQuence:STATus",
        "SEQuence:STATus:REASon",
        "SEQuence:RESult",
    ] {
        assert!(patterns.contains(&p), "{p} missing from {patterns:?}");
    }
    // Every command that moves or stops the table is protected, and nothing else (the
    // profile's steps are the session's own until PROFile:RUN).
    let moves = [
        "[SOURce]:RATE",
        "MOVE[:ABSolute]",
        "PROFile:RUN",
        "STOP:QUICk",
        "STOP:RESet",
        "STOP[:IMMediate]",
        "SEQuence:RUN",
        "SEQuence:ABORt",
    ];
    for e in t.entries() {
        assert_eq!(e.protected, moves.contains(&e.pattern), "{e:?}");
    }
}
