//! slcan codec tests: fixed vectors, round trips, streams with garbage, truncation and every
//! read boundary, and the adapter state machine.

mod common;

use common::*;
use embedded_can::Frame;
use proptest::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use ratebench_slcan::{
    Adapter, AdapterDecoder, Bitrate, BusErrorKind, BusState, Command, Decoded, Error, HostDecoder,
    MAX_LINE, Message, OpenMode, StatusFlags, Timestamp,
};
use socketcan::CanFrame;

type Msg = Message<CanFrame>;
type Cmd = Command<CanFrame>;

fn msg(line: &str) -> Result<Msg, Error> {
    Msg::parse(line.as_bytes())
}

fn encoded(m: &Msg) -> String {
    let mut out = Vec::new();
    m.encode(&mut out).expect("encodable");
    String::from_utf8(out).expect("ascii")
}

/// Decodes a whole stream, delivering it in the given read sizes, and ends it.
fn decode_all(bytes: &[u8], cuts: &[usize]) -> Vec<Result<Msg, Error>> {
    let mut dec = HostDecoder::<CanFrame>::new();
    let mut out = Vec::new();
    let mut start = 0;
    for &end in cuts.iter().chain(std::iter::once(&bytes.len())) {
        out.extend(dec.decode_iter(&bytes[start..end]));
        start = end;
    }
    out.extend(dec.finish().map(Err));
    out
}

fn ok(items: Vec<Result<Msg, Error>>) -> Vec<Msg> {
    items
        .into_iter()
        .map(|r| r.expect("every line valid"))
        .collect()
}

#[test]
fn frame_lines_decode_to_the_expected_frames() {
    let cases: Vec<(&str, Msg)> = vec![
        (
            "t1232AABB",
            Message::Frame {
                frame: data_frame(std_id(0x123), &[0xAA, 0xBB]),
                timestamp: None,
            },
        ),
        (
            "t7ff1ab", // lower-case input
            Message::Frame {
                frame: data_frame(std_id(0x7FF), &[0xAB]),
                timestamp: None,
            },
        ),
        (
            "T1FFFFFFF80102030405060708",
            Message::Frame {
                frame: data_frame(ext_id(0x1FFF_FFFF), &[1, 2, 3, 4, 5, 6, 7, 8]),
                timestamp: None,
            },
        ),
        (
            "t0000",
            Message::Frame {
                frame: data_frame(std_id(0), &[]),
                timestamp: None,
            },
        ),
        (
            "r1004",
            Message::Frame {
                frame: remote_frame(std_id(0x100), 4),
                timestamp: None,
            },
        ),
        (
            "R000001238",
            Message::Frame {
                frame: remote_frame(ext_id(0x123), 8),
                timestamp: None,
            },
        ),
        (
            "t1231FFEA5F", // time stamp 59999 ms, the largest
            Message::Frame {
                frame: data_frame(std_id(0x123), &[0xFF]),
                timestamp: Timestamp::new(59_999),
            },
        ),
        (
            "r12300010", // remote frame with time stamp 16 ms
            Message::Frame {
                frame: remote_frame(std_id(0x123), 0),
                timestamp: Timestamp::new(16),
            },
        ),
    ];
    for (line, want) in cases {
        assert_eq!(msg(line).expect(line), want, "{line}");
    }
}

#[test]
fn encoding_is_upper_case_and_fixed_width() {
    let m = Message::Frame {
        frame: data_frame(std_id(0xA), &[0xde, 0xad]),
        timestamp: Timestamp::new(0x00AB),
    };
    assert_eq!(encoded(&m), "t00A2DEAD00AB\r");
    let m = Message::Frame {
        frame: remote_frame(ext_id(0xABC), 3),
        timestamp: None,
    };
    assert_eq!(encoded(&m), "R00000ABC3\r");
    assert_eq!(encoded(&Message::Nack), "\u{7}");
    assert_eq!(encoded(&Message::Ack), "\r");
    let mut out = Vec::new();
    Cmd::SetBitrate(Bitrate::K800).encode(&mut out).expect("ok");
    Cmd::Timestamps(true).encode(&mut out).expect("ok");
    Cmd::SetBtr {
        btr0: 0x03,
        btr1: 0x1C,
    }
    .encode(&mut out)
    .expect("ok");
    Cmd::Transmit(data_frame(ext_id(0x1234_5678), &[0x0F]))
        .encode(&mut out)
        .expect("ok");
    assert_eq!(out, b"S7\rZ1\rs031C\rT1234567810F\r");
}

#[test]
fn bitrate_codes_follow_lawicel_and_linux() {
    let bps: Vec<u32> = Bitrate::ALL.iter().map(|b| b.bits_per_second()).collect();
    assert_eq!(
        bps,
        [
            10_000, 20_000, 50_000, 100_000, 125_000, 250_000, 500_000, 800_000, 1_000_000
        ]
    );
    for (i, b) in Bitrate::ALL.iter().enumerate() {
        assert_eq!(usize::from(b.code()), i);
        assert_eq!(Bitrate::from_code(b.code()), Some(*b));
        assert_eq!(Bitrate::from_bits_per_second(b.bits_per_second()), Some(*b));
    }
    assert_eq!(Bitrate::from_code(9), None);
    assert_eq!(Bitrate::from_bits_per_second(750_000), None);
    assert!(matches!(
        Cmd::parse(b"S9"),
        Err(Error::BadCharacter { column: 1, .. })
    ));
}

#[test]
fn state_and_error_reports_parse_into_values() {
    assert_eq!(
        msg("sb256256").expect("state"),
        Message::State {
            state: BusState::BusOff,
            rx_errors: 256,
            tx_errors: 256
        }
    );
    assert_eq!(
        msg("sa057033").expect("state"),
        Message::State {
            state: BusState::ErrorActive,
            rx_errors: 57,
            tx_errors: 33
        }
    );
    assert_eq!(
        msg("e3bcO").expect("errors"),
        Message::BusErrors(vec![
            BusErrorKind::Bit0,
            BusErrorKind::Crc,
            BusErrorKind::TxOverrun
        ])
    );
    assert_eq!(
        msg("F0A").expect("flags"),
        Message::Status(StatusFlags(0x0A))
    );
    assert!(StatusFlags(0x0A).contains(StatusFlags::DATA_OVERRUN));
    assert_eq!(
        msg("V1013").expect("version"),
        Message::Version("1013".into())
    );
    assert_eq!(
        msg("NA123").expect("serial"),
        Message::Serial("A123".into())
    );
    assert_eq!(
        msg("z").expect("ack"),
        Message::TransmitAck { extended: false }
    );
    assert_eq!(
        msg("Z").expect("ack"),
        Message::TransmitAck { extended: true }
    );
}

#[test]
fn bad_lines_are_named_errors() {
    type Check = fn(&Error) -> bool;
    let cases: &[(&str, Check)] = &[
        ("t8000", |e| {
            matches!(
                e,
                Error::IdOutOfRange {
                    id: 0x800,
                    max: 0x7FF,
                    ..
                }
            )
        }),
        ("T200000000", |e| {
            matches!(
                e,
                Error::IdOutOfRange {
                    id: 0x2000_0000,
                    max: 0x1FFF_FFFF,
                    ..
                }
            )
        }),
        ("t1239", |e| {
            matches!(e, Error::DlcOutOfRange { dlc: 9, .. })
        }),
        ("t123F", |e| {
            matches!(e, Error::DlcOutOfRange { dlc: 15, .. })
        }),
        ("t123x", |e| {
            matches!(e, Error::BadCharacter { column: 4, .. })
        }),
        ("t1G30", |e| {
            matches!(
                e,
                Error::BadCharacter {
                    column: 2,
                    found: 'G',
                    ..
                }
            )
        }),
        ("t1232AAB", |e| matches!(e, Error::BadLength { got: 8, .. })),
        ("t1232AABBC", |e| matches!(e, Error::BadLength { .. })),
        ("t1231FFEA60", |e| {
            matches!(e, Error::TimestampOutOfRange { ms: 60_000, .. })
        }),
        ("t12", |e| matches!(e, Error::BadLength { got: 3, .. })),
        ("sx256256", |e| {
            matches!(e, Error::BadCharacter { column: 1, .. })
        }),
        ("sb25625", |e| matches!(e, Error::BadLength { .. })),
        ("e2a", |e| matches!(e, Error::BadLength { .. })),
        ("e1q", |e| {
            matches!(
                e,
                Error::BadCharacter {
                    column: 2,
                    found: 'q',
                    ..
                }
            )
        }),
        ("F1", |e| matches!(e, Error::BadLength { .. })),
        ("V", |e| matches!(e, Error::BadLength { .. })),
        ("V10 3", |e| {
            matches!(e, Error::BadCharacter { column: 3, .. })
        }),
        ("hello", |e| matches!(e, Error::UnknownLine { .. })),
        ("\n", |e| matches!(e, Error::UnknownLine { .. })),
    ];
    for (line, check) in cases {
        let err = msg(line).expect_err(line);
        assert!(check(&err), "{line}: got {err:?}");
        let text = err.to_string();
        assert!(text.contains("slcan line"), "{line}: message {text}");
    }
    // The message names the line and what was allowed.
    let text = msg("t1239").expect_err("dlc").to_string();
    assert!(
        text.contains("\"t1239\"") && text.contains("0..=8"),
        "{text}"
    );
    // Commands: host lines carry no time stamp, and unknown letters are errors.
    assert!(matches!(
        Cmd::parse(b"t1231FF0001"),
        Err(Error::BadLength { .. })
    ));
    assert!(matches!(Cmd::parse(b"X1"), Err(Error::UnknownLine { .. })));
    assert!(matches!(Cmd::parse(b"Z2"), Err(Error::BadCharacter { .. })));
    assert!(matches!(Cmd::parse(b"O1"), Err(Error::BadLength { .. })));
}

#[test]
fn unencodable_values_are_errors_and_write_nothing() {
    let fd = socketcan::CanFdFrame::new(std_id(1), &[0u8; 12]).expect("fd frame");
    let mut out = b"keep".to_vec();
    let e = Message::Frame {
        frame: fd,
        timestamp: None,
    }
    .encode(&mut out)
    .expect_err("12 bytes");
    assert!(matches!(e, Error::Unencodable { .. }), "{e:?}");
    assert!(Msg::Version("a\rb".into()).encode(&mut out).is_err());
    assert!(Msg::Version(String::new()).encode(&mut out).is_err());
    assert!(
        Msg::State {
            state: BusState::BusOff,
            rx_errors: 1000,
            tx_errors: 0
        }
        .encode(&mut out)
        .is_err()
    );
    assert!(Msg::BusErrors(vec![]).encode(&mut out).is_err());
    assert_eq!(out, b"keep");
}

/// A fixed mixed stream used by the stream tests.
fn sample_messages() -> Vec<Msg> {
    vec![
        Message::Ack,
        Message::Frame {
            frame: data_frame(std_id(0x123), &[1, 2, 3]),
            timestamp: Timestamp::new(1234),
        },
        Message::Nack,
        Message::Nack,
        Message::Frame {
            frame: remote_frame(ext_id(0x1ABC_DEF0), 2),
            timestamp: None,
        },
        Message::State {
            state: BusState::ErrorPassive,
            rx_errors: 128,
            tx_errors: 0,
        },
        Message::TransmitAck { extended: true },
        Message::Frame {
            frame: data_frame(ext_id(0x0000_0001), &[0xFF; 8]),
            timestamp: Timestamp::new(59_999),
        },
    ]
}

#[test]
fn a_stream_split_at_every_boundary_decodes_the_same() {
    let msgs = sample_messages();
    let bytes = encode_messages(&msgs);
    for i in 0..=bytes.len() {
        assert_eq!(ok(decode_all(&bytes, &[i])), msgs, "one cut at {i}");
        for j in i..=bytes.len() {
            assert_eq!(ok(decode_all(&bytes, &[i, j])), msgs, "cuts at {i}, {j}");
        }
    }
    let one_by_one: Vec<usize> = (1..bytes.len()).collect();
    assert_eq!(ok(decode_all(&bytes, &one_by_one)), msgs, "byte by byte");
}

#[test]
fn garbage_lines_are_counted_and_the_decoder_resyncs() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let msgs = sample_messages();
    let garbage: &[&[u8]] = &[
        b"hello\r",
        b"t12\r",
        b"\x00\xff\xfe\r",
        b"T1234567Z\r",
        b"\n\r",
        b"t1239AABB\r",
    ];
    for round in 0..50 {
        let mut bytes = Vec::new();
        let mut n_garbage = 0;
        for m in &msgs {
            if rng.random_bool(0.5) {
                bytes.extend_from_slice(garbage[rng.random_range(0..garbage.len())]);
                n_garbage += 1;
            }
            m.encode(&mut bytes).expect("encodable");
        }
        let cuts: Vec<usize> = {
            let mut c: Vec<usize> = (0..3).map(|_| rng.random_range(0..=bytes.len())).collect();
            c.sort_unstable();
            c
        };
        let items = decode_all(&bytes, &cuts);
        let good: Vec<Msg> = items
            .iter()
            .filter_map(|r| r.as_ref().ok().cloned())
            .collect();
        let bad = items.iter().filter(|r| r.is_err()).count();
        assert_eq!(good, msgs, "round {round}: every good line survives");
        assert_eq!(bad, n_garbage, "round {round}: one error per garbage line");
    }
}

#[test]
fn error_offsets_point_at_the_bad_line() {
    let bytes = b"t0010\rjunk\rt0020\r";
    let items = decode_all(bytes, &[7]);
    assert_eq!(items.len(), 3);
    match &items[1] {
        Err(Error::UnknownLine { offset, line, .. }) => {
            assert_eq!(*offset, 6);
            assert_eq!(line, "junk");
        }
        other => panic!("expected an unknown line, got {other:?}"),
    }
}

#[test]
fn truncated_lines_are_reported() {
    // A frame cut short and followed by the next one: the two run together into one bad
    // line, and the decoder resyncs at its CR.
    let items = decode_all(b"t1232AAt4561BB\rt7890\r", &[]);
    assert!(items[0].is_err(), "{:?}", items[0]);
    assert_eq!(
        items[1].as_ref().expect("resynced"),
        &Message::Frame {
            frame: data_frame(std_id(0x789), &[]),
            timestamp: None
        }
    );
    assert_eq!(items.len(), 2);
    // A partial line at the end of the stream.
    let items = decode_all(b"t0010\rt12", &[]);
    assert!(matches!(
        &items[1],
        Err(Error::Truncated { offset: 6, by: "end of stream", line }) if line == "t12"
    ));
    // A BEL in the middle of a line ends it, and is itself a NACK.
    let items = decode_all(b"t12\x07t0010\r", &[2]);
    assert!(matches!(&items[0], Err(Error::Truncated { by: "BEL", .. })));
    assert_eq!(items[1].as_ref().expect("nack"), &Message::Nack);
    assert!(items[2].is_ok());
    assert_eq!(items.len(), 3);
}

#[test]
fn an_overlong_line_is_one_error_and_bounded() {
    let mut bytes = vec![b'a'; 10 * MAX_LINE];
    bytes.extend_from_slice(b"\rt0010\r");
    for cut in [0, 1, MAX_LINE, 5 * MAX_LINE] {
        let items = decode_all(&bytes, &[cut]);
        assert_eq!(items.len(), 2, "cut {cut}");
        assert!(
            matches!(&items[0], Err(Error::LineTooLong { offset: 0, .. })),
            "cut {cut}"
        );
        assert!(items[1].is_ok());
    }
    let mut dec = HostDecoder::<CanFrame>::new();
    let (used, d) = dec.decode(&bytes[..5 * MAX_LINE]);
    assert_eq!(used, 5 * MAX_LINE);
    assert!(matches!(d, Decoded::NeedMore));
    assert_eq!(dec.pending(), 5 * MAX_LINE as u64);
    // The same line ended by the end of the stream, or by a BEL (itself a NACK).
    assert!(matches!(
        dec.finish(),
        Some(Error::LineTooLong { offset: 0, .. })
    ));
    assert_eq!(dec.pending(), 0);
    let mut bel = vec![b'a'; 2 * MAX_LINE];
    bel.extend_from_slice(b"\x07t0010\r");
    let items = decode_all(&bel, &[MAX_LINE]);
    assert_eq!(items.len(), 3, "{items:?}");
    assert!(matches!(
        &items[0],
        Err(Error::LineTooLong { offset: 0, .. })
    ));
    assert_eq!(items[1].as_ref().expect("nack"), &Message::Nack);
    assert!(items[2].is_ok());
}

#[test]
fn adapter_side_decodes_the_host_stream() {
    let cmds = vec![
        Cmd::Close,
        Cmd::SetBitrate(Bitrate::K500),
        Cmd::Empty,
        Cmd::Timestamps(true),
        Cmd::Open,
        Cmd::Transmit(data_frame(std_id(0x321), &[9, 8])),
        Cmd::Transmit(remote_frame(ext_id(0x42), 1)),
        Cmd::ReadVersion,
        Cmd::Close,
    ];
    let mut bytes = Vec::new();
    for (i, c) in cmds.iter().enumerate() {
        if i == 5 {
            bytes.extend_from_slice(b"?\r"); // an unknown command between two good ones
        }
        c.encode(&mut bytes).expect("encodable");
    }
    for cut in 0..=bytes.len() {
        let mut dec = AdapterDecoder::<CanFrame>::new();
        let mut got = Vec::new();
        got.extend(dec.decode_iter(&bytes[..cut]));
        got.extend(dec.decode_iter(&bytes[cut..]));
        let bad = got.iter().filter(|r| r.is_err()).count();
        let good: Vec<Cmd> = got.into_iter().filter_map(Result::ok).collect();
        assert_eq!(good, cmds, "cut {cut}");
        assert_eq!(bad, 1, "cut {cut}");
    }
    // A BEL from the host is no command.
    let mut dec = AdapterDecoder::<CanFrame>::new();
    let items: Vec<_> = dec.decode_iter(b"\x07O\r").collect();
    assert!(matches!(
        items[0],
        Err(Error::UnknownLine { offset: 0, .. })
    ));
    assert_eq!(items[1].as_ref().expect("open"), &Cmd::Open);
}

#[test]
fn adapter_state_machine_follows_lawicel() {
    let mut a = Adapter::new("1013", "RB01");
    let f = data_frame(std_id(0x100), &[1]);
    assert_eq!(a.handle(Cmd::Open).reply, Message::Nack, "no bit rate yet");
    assert_eq!(a.handle(Cmd::Close).reply, Message::Nack, "already closed");
    assert_eq!(a.handle(Cmd::Transmit(f)).reply, Message::Nack, "closed");
    assert_eq!(a.received(f, 5), None, "closed: nothing to the host");
    assert_eq!(a.handle(Cmd::SetBitrate(Bitrate::M1)).reply, Message::Ack);
    assert_eq!(a.bitrate(), Some(Bitrate::M1));
    assert_eq!(a.handle(Cmd::Timestamps(true)).reply, Message::Ack);
    assert_eq!(a.handle(Cmd::ListenOnly).reply, Message::Ack);
    assert_eq!(a.open_mode(), Some(OpenMode::ListenOnly));
    assert_eq!(
        a.handle(Cmd::Transmit(f)).reply,
        Message::Nack,
        "listen-only"
    );
    assert_eq!(a.handle(Cmd::Open).reply, Message::Nack, "already open");
    assert_eq!(
        a.handle(Cmd::SetBitrate(Bitrate::K10)).reply,
        Message::Nack,
        "open"
    );
    assert_eq!(
        a.handle(Cmd::Timestamps(false)).reply,
        Message::Nack,
        "open"
    );
    assert_eq!(a.handle(Cmd::Close).reply, Message::Ack);
    assert_eq!(a.handle(Cmd::Open).reply, Message::Ack);
    let r = a.handle(Cmd::Transmit(f));
    assert_eq!(r.reply, Message::TransmitAck { extended: false });
    assert_eq!(r.transmit, Some(f));
    assert_eq!(
        a.received(f, 60_005),
        Some(Message::Frame {
            frame: f,
            timestamp: Timestamp::new(5)
        })
    );
    assert_eq!(
        a.handle(Cmd::ReadVersion).reply,
        Message::Version("1013".into())
    );
    assert_eq!(
        a.handle(Cmd::ReadSerial).reply,
        Message::Serial("RB01".into())
    );
    a.raise_status(StatusFlags::DATA_OVERRUN);
    assert_eq!(
        a.handle(Cmd::ReadStatus).reply,
        Message::Status(StatusFlags(0x08))
    );
    assert_eq!(
        a.handle(Cmd::ReadStatus).reply,
        Message::Status(StatusFlags(0)),
        "cleared"
    );
    assert_eq!(a.handle(Cmd::Empty).reply, Message::Ack);
}

#[test]
fn an_adapter_with_a_preset_bit_rate_opens_on_o_alone() {
    let mut a = Adapter::new("1013", "RB01").with_bitrate(Bitrate::K125);
    assert_eq!(a.bitrate(), Some(Bitrate::K125));
    assert_eq!(a.handle(Cmd::Open).reply, Message::Ack);
    assert_eq!(a.open_mode(), Some(OpenMode::Normal));
}

#[test]
fn timestamps_roll_over_at_60000() {
    assert_eq!(Timestamp::new(60_000), None);
    assert_eq!(Timestamp::from_millis(60_000).millis(), 0);
    assert_eq!(Timestamp::from_millis(123_456).millis(), 3_456);
    let a = Timestamp::new(59_990).expect("valid");
    let b = Timestamp::new(10).expect("valid");
    assert_eq!(b.since(a), 20);
    assert_eq!(a.since(b), 59_980);
}

proptest! {
    #[test]
    fn message_round_trip(m in arb_message()) {
        let mut bytes = Vec::new();
        m.encode(&mut bytes).expect("encodable");
        let mut dec = HostDecoder::<CanFrame>::new();
        let items: Vec<_> = dec.decode_iter(&bytes).collect();
        prop_assert_eq!(items.len(), 1);
        prop_assert_eq!(items[0].as_ref().expect("valid"), &m);
        prop_assert_eq!(dec.pending(), 0);
    }

    #[test]
    fn command_round_trip(c in arb_command()) {
        let mut bytes = Vec::new();
        c.encode(&mut bytes).expect("encodable");
        prop_assert_eq!(bytes.last(), Some(&b'\r'));
        let line = &bytes[..bytes.len() - 1];
        prop_assert_eq!(Cmd::parse(line).expect("valid"), c.clone());
        // Lower-case hex decodes to the same command.
        let lower: Vec<u8> = line
            .iter()
            .enumerate()
            .map(|(i, b)| if i > 0 { b.to_ascii_lowercase() } else { *b })
            .collect();
        if matches!(c, Command::Transmit(_) | Command::SetBtr { .. }) {
            prop_assert_eq!(Cmd::parse(&lower).expect("valid lower-case"), c);
        }
    }

    #[test]
    fn message_streams_survive_any_chunking(
        msgs in proptest::collection::vec(arb_message(), 0..20),
        cuts in proptest::collection::vec(any::<prop::sample::Index>(), 0..8),
    ) {
        let bytes = encode_messages(&msgs);
        let mut cuts: Vec<usize> = cuts.iter().map(|c| c.index(bytes.len() + 1)).collect();
        cuts.sort_unstable();
        prop_assert_eq!(ok(decode_all(&bytes, &cuts)), msgs);
    }

    #[test]
    fn arbitrary_bytes_never_panic_and_stay_bounded(bytes in proptest::collection::vec(any::<u8>(), 0..512)) {
        let mut host = HostDecoder::<CanFrame>::new();
        let mut adapter = AdapterDecoder::<CanFrame>::new();
        let n_host = host.decode_iter(&bytes).count();
        let n_adapter = adapter.decode_iter(&bytes).count();
        let terminators = bytes.iter().filter(|&&b| b == b'\r' || b == 0x07).count();
        // One item per CR or BEL, plus one per line cut short by a BEL.
        prop_assert!(n_host >= terminators && n_host <= 2 * terminators);
        prop_assert!(n_adapter >= terminators && n_adapter <= 2 * terminators);
        prop_assert!(host.pending() as usize <= bytes.len());
        prop_assert_eq!(host.offset() as usize, bytes.len());
    }

    #[test]
    fn frame_accessors_survive_the_trip(frame in arb_frame(), ts in proptest::option::of(0u16..60_000)) {
        let m = Message::Frame { frame, timestamp: ts.and_then(Timestamp::new) };
        let mut bytes = Vec::new();
        m.encode(&mut bytes).expect("encodable");
        match Msg::parse(&bytes[..bytes.len() - 1]).expect("valid") {
            Message::Frame { frame: back, timestamp } => {
                prop_assert_eq!(back.id(), frame.id());
                prop_assert_eq!(back.is_remote_frame(), frame.is_remote_frame());
                prop_assert_eq!(back.dlc(), frame.dlc());
                prop_assert_eq!(back.data(), frame.data());
                prop_assert_eq!(timestamp.map(|t| t.millis()), ts);
            }
            other => prop_assert!(false, "not a frame: {:?}", other),
        }
    }
}
