//! candump reader and writer: vectors, errors with line numbers, round trips, and agreement
//! with socketcan's own candump formatting.

use embedded_can::{ExtendedId, Frame, Id, StandardId};
use proptest::prelude::*;
use ratebench_candump::{
    Direction, Entry, Error, ErrorFrame, MAX_LINE, Reader, Record, Writer, format_line, parse_line,
};
use socketcan::CanFrame;

type E = Entry<CanFrame>;

fn std_id(raw: u16) -> Id {
    Id::Standard(StandardId::new(raw).expect("11-bit"))
}

fn ext_id(raw: u32) -> Id {
    Id::Extended(ExtendedId::new(raw).expect("29-bit"))
}

fn data(id: Id, d: &[u8]) -> Record<CanFrame> {
    Record::Frame(<CanFrame as Frame>::new(id, d).expect("data frame"))
}

fn remote(id: Id, dlc: usize) -> Record<CanFrame> {
    Record::Frame(<CanFrame as Frame>::new_remote(id, dlc).expect("remote frame"))
}

fn entry(t: u64, record: Record<CanFrame>, direction: Option<Direction>) -> E {
    Entry {
        timestamp_us: t,
        interface: "can0".into(),
        record,
        direction,
    }
}

fn line_of(e: &E) -> String {
    let mut s = String::new();
    format_line(e, &mut s).expect("encodable");
    s
}

#[test]
fn lines_parse_to_the_expected_records() {
    let cases = vec![
        (
            "(1436509052.249713) can0 123#DEADBEEF",
            entry(
                1_436_509_052_249_713,
                data(std_id(0x123), &[0xDE, 0xAD, 0xBE, 0xEF]),
                None,
            ),
        ),
        (
            "(1436509052.249713) can0 1ABCDEF0#01",
            entry(1_436_509_052_249_713, data(ext_id(0x1ABC_DEF0), &[1]), None),
        ),
        (
            "(0.000001) can0 00000123#",
            entry(1, data(ext_id(0x123), &[]), None),
        ),
        (
            "(5.000000) can0 7FF#R",
            entry(5_000_000, remote(std_id(0x7FF), 0), None),
        ),
        (
            "(5.000000) can0 7ff#R4",
            entry(5_000_000, remote(std_id(0x7FF), 4), None),
        ),
        (
            "(5.000000) can0 1FFFFFFF#R8 T",
            entry(
                5_000_000,
                remote(ext_id(0x1FFF_FFFF), 8),
                Some(Direction::Tx),
            ),
        ),
        (
            "(5.000000) can0 123#0102 R",
            entry(5_000_000, data(std_id(0x123), &[1, 2]), Some(Direction::Rx)),
        ),
        (
            "(5.000000) can0 20000004#000C000000000000",
            entry(
                5_000_000,
                Record::Error(ErrorFrame {
                    class: 0x4,
                    data: [0, 0x0C, 0, 0, 0, 0, 0, 0],
                }),
                None,
            ),
        ),
        (
            // python-can writes error frames with no data bytes.
            "(5.000000) can0 20000080#",
            entry(
                5_000_000,
                Record::Error(ErrorFrame {
                    class: 0x80,
                    data: [0; 8],
                }),
                None,
            ),
        ),
    ];
    for (line, want) in cases {
        assert_eq!(parse_line::<CanFrame>(line, 1).expect(line), want, "{line}");
    }
}

#[test]
fn writer_spells_lines_as_candump_does() {
    let cases = vec![
        (
            entry(
                1_436_509_052_249_713,
                data(std_id(0x123), &[0xDE, 0xAD, 0xBE, 0xEF]),
                None,
            ),
            "(1436509052.249713) can0 123#DEADBEEF\n",
        ),
        (
            entry(7, data(std_id(0x5), &[]), None),
            "(0.000007) can0 005#\n",
        ),
        (
            entry(0, data(ext_id(0x5), &[0xAB]), None),
            "(0.000000) can0 00000005#AB\n",
        ),
        (
            entry(0, remote(std_id(0x10), 0), None),
            "(0.000000) can0 010#R\n",
        ),
        (
            entry(0, remote(ext_id(0x10), 3), Some(Direction::Rx)),
            "(0.000000) can0 00000010#R3 R\n",
        ),
        (
            entry(
                2_000_000,
                Record::Error(ErrorFrame {
                    class: 0xA8,
                    data: [0, 0, 0x9E, 0x08, 0, 0, 0, 0],
                }),
                Some(Direction::Rx),
            ),
            "(2.000000) can0 200000A8#00009E0800000000 R\n",
        ),
    ];
    for (e, want) in cases {
        assert_eq!(line_of(&e), want);
    }
}

#[test]
fn bad_lines_are_errors_with_line_numbers_and_reading_goes_on() {
    let log = "(1.000000) can0 123#01\n\
               \n\
               (1.5) can0 123#01\n\
               (2.000000) can0 800#01\n\
               (3.000000) can0 123##1DEAD\n\
               (4.000000) can0 123#0\n\
               (5.000000) can0 123#01 X\n\
               (6.000000) can0\n\
               (7.000000) can0 123#R9\n\
               (8.000000) can0 123#010203040506070809\n\
               (9.000000) can0 456#02\n";
    let items: Vec<_> = Reader::<_, CanFrame>::new(log.as_bytes()).collect();
    assert_eq!(items.len(), 10, "{items:?}");
    assert_eq!(items[0].as_ref().expect("good").timestamp_us, 1_000_000);
    assert_eq!(items[9].as_ref().expect("good").timestamp_us, 9_000_000);
    let lines: Vec<u64> = items[1..9]
        .iter()
        .map(|r| match r {
            Err(Error::Syntax { line, .. }) | Err(Error::Unsupported { line, .. }) => *line,
            other => panic!("expected a line error, got {other:?}"),
        })
        .collect();
    assert_eq!(lines, [3, 4, 5, 6, 7, 8, 9, 10]);
    let msg = items[1].as_ref().expect_err("bad time stamp").to_string();
    assert!(
        msg.contains("line 3") && msg.contains("(1.5)") && msg.contains("six digits"),
        "{msg}"
    );
    assert!(matches!(items[3], Err(Error::Unsupported { line: 5, .. })));
    // A lower-case `r` is no remote frame in can-utils' grammar (nor in socketcan's).
    assert!(matches!(
        parse_line::<CanFrame>("(5.000000) can0 7FF#r4", 12),
        Err(Error::Syntax { line: 12, .. })
    ));
    let msg = items[2].as_ref().expect_err("bad id").to_string();
    assert!(msg.contains("7FF"), "{msg}");
}

/// Found by the fuzzer: socketcan splits fields on ' ' only, so an interface name with a
/// control character was read, and then could not be written back.
#[test]
fn interface_names_with_control_characters_are_rejected() {
    for line in ["(1.000000) can\u{17}1 123#01", "(1.000000) can\t1 123#01"] {
        assert!(
            matches!(
                parse_line::<CanFrame>(line, 4),
                Err(Error::Syntax { line: 4, .. })
            ),
            "{line:?}"
        );
    }
}

#[test]
fn overlong_and_non_text_lines_are_skipped_with_an_error() {
    let mut log = b"(1.000000) can0 123#01\n".to_vec();
    log.extend(std::iter::repeat_n(b'x', 3 * MAX_LINE));
    log.extend_from_slice(b"\n(2.000000) can0 123#\xff\n(3.000000) can0 123#02");
    let mut r = Reader::<_, CanFrame>::new(&log[..]);
    assert!(r.next_entry().expect("good").is_some());
    assert!(matches!(
        r.next_entry(),
        Err(Error::LineTooLong { line: 2, .. })
    ));
    assert!(matches!(r.next_entry(), Err(Error::NotText { line: 3 })));
    let last = r
        .next_entry()
        .expect("good")
        .expect("a line without a newline");
    assert_eq!(last.timestamp_us, 3_000_000);
    assert!(r.next_entry().expect("end").is_none());
}

#[test]
fn unwritable_entries_are_errors() {
    let mut e = entry(0, data(std_id(1), &[]), None);
    e.interface = "can 0".into();
    let mut s = String::from("keep");
    assert!(matches!(
        format_line(&e, &mut s),
        Err(Error::Unencodable { .. })
    ));
    e.interface = String::new();
    assert!(format_line(&e, &mut s).is_err());
    let e = entry(
        0,
        Record::Error(ErrorFrame {
            class: 0x2000_0000,
            data: [0; 8],
        }),
        None,
    );
    assert!(format_line(&e, &mut s).is_err());
    let fd: Entry<socketcan::CanFdFrame> = Entry {
        timestamp_us: 0,
        interface: "can0".into(),
        record: Record::Frame(socketcan::CanFdFrame::new(std_id(1), &[0; 12]).expect("fd")),
        direction: None,
    };
    assert!(format_line(&fd, &mut s).is_err());
    assert_eq!(s, "keep");
}

#[test]
fn writer_output_reads_back() {
    let entries = vec![
        entry(1, data(std_id(1), &[1]), None),
        entry(2, remote(ext_id(2), 2), Some(Direction::Tx)),
        entry(
            3,
            Record::Error(ErrorFrame {
                class: 0x40,
                data: [0; 8],
            }),
            None,
        ),
    ];
    let mut w = Writer::new(Vec::new());
    for e in &entries {
        w.write(e).expect("write");
    }
    w.flush().expect("flush");
    let bytes = w.into_inner();
    let back: Vec<E> = Reader::new(&bytes[..])
        .collect::<Result<_, _>>()
        .expect("all lines valid");
    assert_eq!(back, entries);
}

fn arb_id() -> impl Strategy<Value = Id> {
    prop_oneof![
        (0u16..=0x7FF).prop_map(std_id),
        (0u32..=0x1FFF_FFFF).prop_map(ext_id),
    ]
}

fn arb_record() -> impl Strategy<Value = Record<CanFrame>> {
    prop_oneof![
        (arb_id(), proptest::collection::vec(any::<u8>(), 0..=8)).prop_map(|(id, d)| data(id, &d)),
        (arb_id(), 0usize..=8).prop_map(|(id, dlc)| remote(id, dlc)),
        (0u32..=0x1FFF_FFFF, any::<[u8; 8]>())
            .prop_map(|(class, data)| Record::Error(ErrorFrame { class, data })),
    ]
}

fn arb_entry() -> impl Strategy<Value = E> {
    (
        0u64..=u64::MAX / 2,
        "[a-z][a-z0-9_.-]{0,14}",
        arb_record(),
        proptest::option::of(prop_oneof![Just(Direction::Rx), Just(Direction::Tx)]),
    )
        .prop_map(|(timestamp_us, interface, record, direction)| Entry {
            timestamp_us,
            interface,
            record,
            direction,
        })
}

proptest! {
    #[test]
    fn entry_round_trip(e in arb_entry()) {
        let line = line_of(&e);
        prop_assert!(line.ends_with('\n'));
        prop_assert_eq!(parse_line::<CanFrame>(&line, 1).expect("valid"), e);
    }

    /// socketcan's `CanDumpRecord` Display (its own candump writer) spells every line the
    /// way ours does.
    #[test]
    fn lines_match_socketcan_formatting(e in arb_entry()) {
        let line = line_of(&e);
        let rec = socketcan::dump::Reader::from_reader(line.as_bytes())
            .next_record()
            .expect("socketcan parses our line")
            .expect("a record");
        prop_assert_eq!(format!("{rec}\n"), line);
    }

    #[test]
    fn logs_round_trip_through_reader_and_writer(entries in proptest::collection::vec(arb_entry(), 0..30)) {
        let mut w = Writer::new(Vec::new());
        for e in &entries {
            w.write(e).expect("write");
        }
        let bytes = w.into_inner();
        let back: Vec<E> = Reader::new(&bytes[..]).collect::<Result<_, _>>().expect("valid");
        prop_assert_eq!(back, entries);
    }

    #[test]
    fn arbitrary_lines_never_panic(line in "\\PC{0,80}", bytes in proptest::collection::vec(any::<u8>(), 0..300)) {
        let _ = parse_line::<CanFrame>(&line, 1);
        let n = Reader::<_, CanFrame>::new(&bytes[..]).count();
        prop_assert!(n <= bytes.iter().filter(|&&b| b == b'\n').count() + 1);
    }
}

#[cfg(feature = "codec")]
#[tokio::test]
async fn codec_reads_a_log_with_bad_lines() {
    use futures::StreamExt;
    use ratebench_candump::codec::CandumpCodec;
    use tokio_util::codec::FramedRead;
    let log: &[u8] = b"(1.000000) can0 123#01\n\nbad\n(2.000000) can0 124#02";
    let items: Vec<_> = FramedRead::new(log, CandumpCodec::<CanFrame>::new())
        .collect()
        .await;
    assert_eq!(items.len(), 3);
    let items: Vec<_> = items.into_iter().map(|r| r.expect("no IO error")).collect();
    assert_eq!(items[0].as_ref().expect("good").timestamp_us, 1_000_000);
    assert!(matches!(items[1], Err(Error::Syntax { line: 3, .. })));
    assert_eq!(items[2].as_ref().expect("good").timestamp_us, 2_000_000);
}

#[cfg(feature = "codec")]
mod codec_round_trip {
    use super::*;
    use bytes::BytesMut;
    use ratebench_candump::codec::CandumpCodec;
    use tokio_util::codec::{Decoder, Encoder};

    proptest! {
        /// Encoder -> decoder over a buffer fed in two pieces, the last line with or without
        /// its newline.
        #[test]
        fn codec_round_trip(
            entries in proptest::collection::vec(arb_entry(), 0..20),
            cut in any::<prop::sample::Index>(),
            drop_last_newline in any::<bool>(),
        ) {
            let mut codec = CandumpCodec::<CanFrame>::new();
            let mut wire = BytesMut::new();
            for e in &entries {
                codec.encode(e.clone(), &mut wire).expect("encodable");
            }
            if drop_last_newline && !wire.is_empty() {
                wire.truncate(wire.len() - 1);
            }
            let rest = wire.split_off(cut.index(wire.len() + 1));
            let mut got = Vec::new();
            while let Some(item) = codec.decode(&mut wire).expect("no IO error") {
                got.push(item.expect("valid"));
            }
            wire.unsplit(rest);
            while let Some(item) = codec.decode_eof(&mut wire).expect("no IO error") {
                got.push(item.expect("valid"));
            }
            prop_assert_eq!(got, entries);
        }
    }
}
