//! Segmented SDO: codec round trips of the segment messages, the object-dictionary server's
//! segmented upload and download (strings, domains, numbers), and every abort path of it.

use proptest::prelude::*;
use ratebench_canopen::sdo::{
    AbortCode, Access, MAX_TRANSFER_LEN, ObjectDictionary, SdoRequest, SdoResponse, SegmentData,
    Value,
};
use socketcan::CanFrame;

mod common;
use common::{frame, node};

fn config() -> ProptestConfig {
    common::proptest_config(0x5E6_0E47)
}

fn arb_segment() -> impl Strategy<Value = SegmentData> {
    proptest::collection::vec(any::<u8>(), 0..=7).prop_map(|d| SegmentData::new(&d).unwrap())
}

/// The segmented messages of one direction of `$ty`: the initiation (index, subindex,
/// size), a segment (toggle, last, data), a segment's acknowledgement (toggle).
macro_rules! arb_segmented {
    ($ty:ident, $initiate:ident, $segment:ident, $ack:ident) => {
        prop_oneof![
            (
                any::<u16>(),
                any::<u8>(),
                proptest::option::of(any::<u32>())
            )
                .prop_map(|(index, subindex, size)| $ty::$initiate {
                    index,
                    subindex,
                    size
                }),
            (any::<bool>(), any::<bool>(), arb_segment())
                .prop_map(|(toggle, last, data)| $ty::$segment { toggle, last, data }),
            any::<bool>().prop_map(|toggle| $ty::$ack { toggle }),
        ]
    };
}

fn arb_request() -> impl Strategy<Value = SdoRequest> {
    arb_segmented!(SdoRequest, InitiateDownload, DownloadSegment, UploadSegment)
}

fn arb_response() -> impl Strategy<Value = SdoResponse> {
    arb_segmented!(SdoResponse, InitiateUpload, UploadSegment, DownloadSegment)
}

proptest! {
    #![proptest_config(config())]

    #[test]
    fn segmented_request_round_trip(req in arb_request(), n in 1u8..=127) {
        let f: CanFrame = req.encode(node(n)).unwrap();
        prop_assert_eq!(SdoRequest::decode(&f).unwrap(), (node(n), req));
    }

    #[test]
    fn segmented_response_round_trip(resp in arb_response(), n in 1u8..=127) {
        let f: CanFrame = resp.encode(node(n)).unwrap();
        prop_assert_eq!(SdoResponse::decode(&f).unwrap(), (node(n), resp));
    }

    /// Any value uploaded segmented and downloaded segmented back comes out the same.
    #[test]
    fn domain_upload_download_round_trip(data in proptest::collection::vec(any::<u8>(), 0..200)) {
        let mut od = ObjectDictionary::new();
        od.insert(0x2100, 0, Value::Domain(Vec::new()), Access::ReadWrite);
        download(&mut od, 0x2100, 0, &data, true).unwrap();
        prop_assert_eq!(od.get(0x2100, 0), Some(Value::Domain(data.clone())));
        prop_assert_eq!(upload(&mut od, 0x2100, 0).unwrap(), data);
    }
}

/// Sends one request to node 5's server and decodes the reply.
fn ask(od: &mut ObjectDictionary, req: SdoRequest) -> Option<(SdoResponse, Option<(u16, u8)>)> {
    let f: CanFrame = req.encode(node(5)).unwrap();
    let action = od.serve(node(5), &f)?.unwrap();
    let (n, resp) = SdoResponse::decode(&action.reply).unwrap();
    assert_eq!(n, node(5));
    Some((resp, action.written))
}

fn abort_of(resp: SdoResponse) -> (u16, u8, AbortCode) {
    match resp {
        SdoResponse::Abort {
            index,
            subindex,
            code,
        } => (index, subindex, code),
        other => panic!("expected an abort, got {other:?}"),
    }
}

/// Uploads an object frame by frame, checking the protocol on the way; the bytes or the abort.
fn upload(od: &mut ObjectDictionary, index: u16, subindex: u8) -> Result<Vec<u8>, AbortCode> {
    let (resp, _) = ask(od, SdoRequest::Upload { index, subindex }).unwrap();
    let size = match resp {
        SdoResponse::Upload { data, .. } => return Ok(data.as_bytes().to_vec()),
        SdoResponse::InitiateUpload {
            index: i,
            subindex: s,
            size,
        } => {
            assert_eq!((i, s), (index, subindex));
            size.expect("the server indicates the size") as usize
        }
        SdoResponse::Abort { code, .. } => return Err(code),
        other => panic!("unexpected {other:?}"),
    };
    let mut out = Vec::new();
    let mut toggle = false;
    loop {
        let (resp, _) = ask(od, SdoRequest::UploadSegment { toggle }).unwrap();
        match resp {
            SdoResponse::UploadSegment {
                toggle: t,
                last,
                data,
            } => {
                assert_eq!(t, toggle, "the server echoes the toggle bit");
                out.extend_from_slice(data.as_bytes());
                if last {
                    assert_eq!(out.len(), size, "size indicated = bytes sent");
                    assert!(!od.transfer_in_progress());
                    return Ok(out);
                }
                assert_eq!(data.as_bytes().len(), 7, "only the last segment is short");
            }
            SdoResponse::Abort { code, .. } => return Err(code),
            other => panic!("unexpected {other:?}"),
        }
        toggle = !toggle;
    }
}

/// Downloads `data` segmented, frame by frame; `Ok` once the last segment is confirmed.
fn download(
    od: &mut ObjectDictionary,
    index: u16,
    subindex: u8,
    data: &[u8],
    indicate: bool,
) -> Result<(), AbortCode> {
    let size = indicate.then_some(data.len() as u32);
    let (resp, written) = ask(
        od,
        SdoRequest::InitiateDownload {
            index,
            subindex,
            size,
        },
    )
    .unwrap();
    assert_eq!(written, None);
    match resp {
        SdoResponse::Download {
            index: i,
            subindex: s,
        } => assert_eq!((i, s), (index, subindex)),
        SdoResponse::Abort { code, .. } => return Err(code),
        other => panic!("unexpected {other:?}"),
    }
    let chunks: Vec<&[u8]> = if data.is_empty() {
        vec![&[]]
    } else {
        data.chunks(7).collect()
    };
    for (k, chunk) in chunks.iter().enumerate() {
        let toggle = k % 2 == 1;
        let last = k + 1 == chunks.len();
        let (resp, written) = ask(
            od,
            SdoRequest::DownloadSegment {
                toggle,
                last,
                data: SegmentData::new(chunk).unwrap(),
            },
        )
        .unwrap();
        match resp {
            SdoResponse::DownloadSegment { toggle: t } => {
                assert_eq!(t, toggle);
                assert_eq!(written, last.then_some((index, subindex)));
            }
            SdoResponse::Abort { code, .. } => return Err(code),
            other => panic!("unexpected {other:?}"),
        }
    }
    Ok(())
}

fn strings_od() -> ObjectDictionary {
    let mut od = common::string_objects("ratebench virtual drive", "name", 7);
    od.insert(0x2001, 0, Value::OctetString(vec![0; 6]), Access::ReadWrite)
        .insert(0x2002, 0, Value::Domain(vec![1, 2, 3]), Access::WriteOnly)
        .insert(0x2003, 1, Value::I16(0), Access::ReadWrite);
    od.set_range(0x2003, 1, -100, 100).unwrap();
    od
}

#[test]
fn segmented_upload_of_strings() {
    let mut od = strings_od();
    // 23 characters: initiate with size 23, segments of 7, 7, 7, 2 with toggles 0, 1, 0, 1
    let f: CanFrame = SdoRequest::Upload {
        index: 0x1008,
        subindex: 0,
    }
    .encode(node(5))
    .unwrap();
    let reply = od.serve(node(5), &f).unwrap().unwrap().reply;
    use embedded_can::Frame;
    assert_eq!(reply.data(), &[0x41, 0x08, 0x10, 0, 23, 0, 0, 0]);
    let seg = |t: u8| frame(0x605, &[0x60 | t, 0, 0, 0, 0, 0, 0, 0]);
    let r1 = od.serve(node(5), &seg(0)).unwrap().unwrap().reply;
    assert_eq!(r1.data(), b"\x00rateben");
    let r2 = od.serve(node(5), &seg(0x10)).unwrap().unwrap().reply;
    assert_eq!(r2.data(), b"\x10ch virt");
    let r3 = od.serve(node(5), &seg(0)).unwrap().unwrap().reply;
    assert_eq!(r3.data(), b"\x00ual dri");
    let r4 = od.serve(node(5), &seg(0x10)).unwrap().unwrap().reply;
    // toggle 1, n = 5 unused bytes, c = 1: 0x10 | 5 << 1 | 1 (2 data bytes)
    assert_eq!(r4.data(), &[0x1B, b'v', b'e', 0, 0, 0, 0, 0]);
    assert!(!od.transfer_in_progress());
    // a short string is expedited, an empty one segmented with size 0
    assert_eq!(upload(&mut od, 0x1009, 0).unwrap(), b"1.0");
    assert_eq!(upload(&mut od, 0x100A, 0).unwrap(), b"");
    assert_eq!(
        upload(&mut od, 0x1008, 0).unwrap(),
        b"ratebench virtual drive"
    );
}

#[test]
fn segmented_download_of_strings_and_numbers() {
    let mut od = strings_od();
    let text = b"a longer name than four bytes";
    download(&mut od, 0x2000, 0, text, true).unwrap();
    assert_eq!(
        od.get(0x2000, 0),
        Some(Value::VisibleString("a longer name than four bytes".into()))
    );
    // size not indicated, and NUL padding dropped
    download(&mut od, 0x2000, 0, b"padded\0\0\0", false).unwrap();
    assert_eq!(
        od.get(0x2000, 0),
        Some(Value::VisibleString("padded".into()))
    );
    assert_eq!(upload(&mut od, 0x2000, 0).unwrap(), b"padded");
    // an octet string of its own length
    download(&mut od, 0x2001, 0, &[1, 2, 3, 4, 5, 6], true).unwrap();
    assert_eq!(
        od.get(0x2001, 0),
        Some(Value::OctetString(vec![1, 2, 3, 4, 5, 6]))
    );
    // a number may be downloaded segmented too
    download(&mut od, 0x2003, 0, &0xDEAD_BEEFu32.to_le_bytes(), true).unwrap();
    assert_eq!(od.get(0x2003, 0), Some(Value::U32(0xDEAD_BEEF)));
    // a domain, write only, of MAX_TRANSFER_LEN bytes exactly
    let big = vec![0xA5; MAX_TRANSFER_LEN];
    download(&mut od, 0x2002, 0, &big, true).unwrap();
    assert_eq!(od.get(0x2002, 0), Some(Value::Domain(big)));
}

#[test]
fn segmented_abort_paths() {
    let mut od = strings_od();
    // downloads refused, each with its abort code, in turn
    let too_long = vec![0; MAX_TRANSFER_LEN + 1];
    let refused = |od: &mut ObjectDictionary, cases: &[(u16, u8, &[u8], bool, AbortCode)]| {
        for &(index, sub, data, indicate, code) in cases {
            assert_eq!(
                download(od, index, sub, data, indicate),
                Err(code),
                "{index:#06x} sub {sub}: {data:?}, size indicated: {indicate}"
            );
        }
    };
    refused(
        &mut od,
        &[
            // initiate checks
            (0x1008, 0, b"12345", true, AbortCode::WriteReadOnly),
            (0x3000, 0, b"12345", true, AbortCode::ObjectDoesNotExist),
            (0x2003, 9, b"12345", true, AbortCode::SubindexDoesNotExist),
        ],
    );
    assert_eq!(upload(&mut od, 0x2002, 0), Err(AbortCode::ReadWriteOnly));
    refused(
        &mut od,
        &[
            (0x2003, 0, &[1, 2, 3, 4, 5], true, AbortCode::LengthTooHigh),
            (0x2003, 0, &[1, 2, 3], true, AbortCode::LengthTooLow),
            (0x2001, 0, &[1; 7], true, AbortCode::LengthTooHigh),
            // size not indicated: the length is checked at the end
            (0x2003, 0, &[1, 2, 3, 4, 5], false, AbortCode::LengthTooHigh),
            (0x2001, 0, &[1, 2], false, AbortCode::LengthTooLow),
            (
                0x2003,
                1,
                &1000i16.to_le_bytes(),
                false,
                AbortCode::ValueTooHigh,
            ),
            // not a visible string
            (0x2000, 0, b"tab\there", true, AbortCode::ValueRangeExceeded),
            (
                0x2000,
                0,
                b"nul\0then text",
                true,
                AbortCode::ValueRangeExceeded,
            ),
            // too long to hold
            (0x2002, 0, &too_long, true, AbortCode::OutOfMemory),
            (0x2002, 0, &too_long, false, AbortCode::OutOfMemory),
        ],
    );
    // nothing failed was stored
    assert_eq!(od.get(0x2003, 0), Some(Value::U32(7)));
    assert_eq!(od.get(0x2000, 0), Some(Value::VisibleString("name".into())));
    assert!(!od.transfer_in_progress());

    let init_down = |size| SdoRequest::InitiateDownload {
        index: 0x2000,
        subindex: 0,
        size,
    };
    let upload_1008 = SdoRequest::Upload {
        index: 0x1008,
        subindex: 0,
    };
    let seg = |toggle, last, d: &[u8]| SdoRequest::DownloadSegment {
        toggle,
        last,
        data: SegmentData::new(d).unwrap(),
    };
    // more segment data than indicated
    ask(&mut od, init_down(Some(8))).unwrap();
    ask(&mut od, seg(false, false, b"1234567")).unwrap();
    let (r, _) = ask(&mut od, seg(true, false, b"89")).unwrap();
    assert_eq!(abort_of(r), (0x2000, 0, AbortCode::LengthTooHigh));
    assert!(!od.transfer_in_progress());
    // less than indicated
    ask(&mut od, init_down(Some(9))).unwrap();
    let (r, _) = ask(&mut od, seg(false, true, b"1234567")).unwrap();
    assert_eq!(abort_of(r), (0x2000, 0, AbortCode::LengthTooLow));
    // download toggle not alternated: the abort names the object, the transfer ends
    ask(&mut od, init_down(None)).unwrap();
    ask(&mut od, seg(false, false, b"1234567")).unwrap();
    let (r, _) = ask(&mut od, seg(false, true, b"8")).unwrap();
    assert_eq!(abort_of(r), (0x2000, 0, AbortCode::ToggleBit));
    assert!(!od.transfer_in_progress());
    // first download segment with toggle 1
    ask(&mut od, init_down(None)).unwrap();
    let (r, _) = ask(&mut od, seg(true, true, b"x")).unwrap();
    assert_eq!(abort_of(r), (0x2000, 0, AbortCode::ToggleBit));
    // upload toggle not alternated
    ask(&mut od, upload_1008).unwrap();
    let (r, _) = ask(&mut od, SdoRequest::UploadSegment { toggle: true }).unwrap();
    assert_eq!(abort_of(r), (0x1008, 0, AbortCode::ToggleBit));
    assert!(!od.transfer_in_progress());
    // segments with no transfer in progress
    let (r, _) = ask(&mut od, SdoRequest::UploadSegment { toggle: false }).unwrap();
    assert_eq!(abort_of(r), (0, 0, AbortCode::InvalidCommand));
    let (r, _) = ask(&mut od, seg(false, true, b"x")).unwrap();
    assert_eq!(abort_of(r), (0, 0, AbortCode::InvalidCommand));
    // an upload segment in the middle of a download, and the reverse
    ask(&mut od, init_down(None)).unwrap();
    let (r, _) = ask(&mut od, SdoRequest::UploadSegment { toggle: false }).unwrap();
    assert_eq!(abort_of(r), (0x2000, 0, AbortCode::InvalidCommand));
    ask(&mut od, upload_1008).unwrap();
    let (r, _) = ask(&mut od, seg(false, true, b"x")).unwrap();
    assert_eq!(abort_of(r), (0x1008, 0, AbortCode::InvalidCommand));
    // a client abort ends the transfer without a reply
    ask(&mut od, init_down(None)).unwrap();
    assert!(od.transfer_in_progress());
    assert!(
        ask(
            &mut od,
            SdoRequest::Abort {
                index: 0x2000,
                subindex: 0,
                code: AbortCode::Timeout
            }
        )
        .is_none()
    );
    assert!(!od.transfer_in_progress());
    // a new initiate replaces a transfer the client gave up on
    ask(&mut od, init_down(None)).unwrap();
    assert_eq!(
        upload(&mut od, 0x1008, 0).unwrap(),
        b"ratebench virtual drive"
    );
    assert_eq!(od.get(0x2000, 0), Some(Value::VisibleString("name".into())));
}

#[test]
fn block_transfers_are_refused() {
    let mut od = strings_od();
    // block download initiate (ccs 6), block upload initiate (ccs 5, cs 0)
    for cmd in [0xC0, 0xC2, 0xC6, 0xA0, 0xA4] {
        let reply = od
            .serve(node(5), &frame(0x605, &[cmd, 0x08, 0x10, 0, 0x7F, 0, 0, 0]))
            .unwrap()
            .unwrap()
            .reply;
        assert_eq!(
            abort_of(SdoResponse::decode(&reply).unwrap().1),
            (0x1008, 0, AbortCode::InvalidCommand),
            "{cmd:#04x}"
        );
    }
    assert_eq!(AbortCode::InvalidCommand.code(), 0x0504_0001);
    assert_eq!(
        AbortCode::InvalidCommand.description(),
        "client/server command specifier not valid or unknown"
    );
    // and a block request in the middle of a segmented upload ends it
    ask(
        &mut od,
        SdoRequest::Upload {
            index: 0x1008,
            subindex: 0,
        },
    )
    .unwrap();
    od.serve(
        node(5),
        &frame(0x605, &[0xA0, 0x08, 0x10, 0, 0x7F, 0, 0, 0]),
    );
    assert!(!od.transfer_in_progress());
}

#[test]
fn octet_string_keeps_its_length() {
    let mut od = strings_od();
    assert!(od.set(0x2001, 0, Value::OctetString(vec![9; 6])).is_ok());
    assert!(od.set(0x2001, 0, Value::OctetString(vec![9; 5])).is_err());
    assert!(
        od.set(0x2000, 0, Value::VisibleString("any length at all".into()))
            .is_ok()
    );
    assert_eq!(Value::VisibleString("abcde".into()).to_expedited(), None);
    assert_eq!(
        Value::VisibleString("abcd".into())
            .to_expedited()
            .unwrap()
            .as_bytes(),
        b"abcd"
    );
    assert_eq!(Value::Domain(vec![]).to_expedited(), None);
    assert_eq!(Value::VisibleString("x".into()).as_i64(), None);
    assert_eq!(Value::I16(-3).as_i64(), Some(-3));
}

#[test]
fn every_cia_301_abort_code_has_a_name() {
    let all = AbortCode::ALL;
    assert_eq!(all.len(), 31, "CiA 301 table 22 lists 31 codes");
    let mut codes: Vec<u32> = all.iter().map(|c| c.code()).collect();
    codes.sort_unstable();
    codes.dedup();
    assert_eq!(codes.len(), all.len(), "codes are distinct");
    for &c in all {
        assert_eq!(AbortCode::from_code(c.code()), c);
        assert_ne!(c.description(), "unknown abort code");
        assert!(!matches!(c, AbortCode::Other(_)));
    }
    for (code, text) in [
        (0x0504_0002, "invalid block size (block mode only)"),
        (
            0x0604_0047,
            "general internal incompatibility in the device",
        ),
        (0x0609_0036, "maximum value is less than minimum value"),
        (0x060A_0023, "resource not available: SDO connection"),
        (0x0604_0041, "object cannot be mapped to the PDO"),
    ] {
        assert_eq!(AbortCode::from_code(code).description(), text);
    }
    assert_eq!(
        AbortCode::from_code(0x0609_0012).description(),
        "unknown abort code"
    );
}
