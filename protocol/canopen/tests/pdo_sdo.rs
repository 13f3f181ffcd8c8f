//! PDO mappings and expedited SDO: round trips, mapping errors, config files, client
//! transactions against the object-dictionary server, and every abort path.

use embedded_can::{Frame, StandardId};
use proptest::prelude::*;
use ratebench_canopen::Error;
use ratebench_canopen::pdo::{
    MappingEntry, PdoId, PdoKind, PdoMapping, TransmissionType, sign_extend, signed_raw,
};
use ratebench_canopen::sdo::{
    AbortCode, Access, ExpeditedData, ObjectDictionary, SdoOutcome, SdoRequest, SdoResponse,
    SdoTransaction, Value,
};
use socketcan::CanFrame;
use std::time::Duration;

mod common;
use common::{frame, node};

fn config() -> ProptestConfig {
    common::proptest_config(0x0030_15D0)
}

/// A mapping of 1..=8 entries whose bit lengths add up to at most 64, with values that fit.
fn arb_mapping_and_values() -> impl Strategy<Value = (PdoMapping, Vec<u64>)> {
    proptest::collection::vec((any::<u16>(), any::<u8>(), 1u8..=32), 1..=8)
        .prop_filter("fits in 64 bits", |v| {
            v.iter().map(|e| u32::from(e.2)).sum::<u32>() <= 64
        })
        .prop_flat_map(|entries| {
            let values: Vec<_> = entries
                .iter()
                .map(|&(_, _, bits)| 0u64..=((1u64 << bits) - 1))
                .collect();
            let mapping = PdoMapping::new(
                entries
                    .iter()
                    .map(|&(i, s, b)| MappingEntry::new(i, s, b).unwrap())
                    .collect(),
            )
            .unwrap();
            (Just(mapping), values)
        })
}

fn arb_data() -> impl Strategy<Value = ExpeditedData> {
    proptest::collection::vec(any::<u8>(), 1..=4).prop_map(|d| ExpeditedData::new(&d).unwrap())
}

fn arb_abort() -> impl Strategy<Value = AbortCode> {
    any::<u32>().prop_map(AbortCode::from_code)
}

fn arb_request() -> impl Strategy<Value = SdoRequest> {
    prop_oneof![
        (any::<u16>(), any::<u8>())
            .prop_map(|(index, subindex)| SdoRequest::Upload { index, subindex }),
        (any::<u16>(), any::<u8>(), arb_data()).prop_map(|(index, subindex, data)| {
            SdoRequest::Download {
                index,
                subindex,
                data,
            }
        }),
        (any::<u16>(), any::<u8>(), arb_abort()).prop_map(|(index, subindex, code)| {
            SdoRequest::Abort {
                index,
                subindex,
                code,
            }
        }),
    ]
}

fn arb_response() -> impl Strategy<Value = SdoResponse> {
    prop_oneof![
        (any::<u16>(), any::<u8>(), arb_data()).prop_map(|(index, subindex, data)| {
            SdoResponse::Upload {
                index,
                subindex,
                data,
            }
        }),
        (any::<u16>(), any::<u8>())
            .prop_map(|(index, subindex)| SdoResponse::Download { index, subindex }),
        (any::<u16>(), any::<u8>(), arb_abort()).prop_map(|(index, subindex, code)| {
            SdoResponse::Abort {
                index,
                subindex,
                code,
            }
        }),
    ]
}

proptest! {
    #![proptest_config(config())]

    #[test]
    fn pdo_pack_unpack_round_trip((mapping, values) in arb_mapping_and_values(), number in 1u8..=4, n in 1u8..=127) {
        let id = PdoId::tpdo(number, node(n)).unwrap().cob_id();
        let f: CanFrame = mapping.pack_frame(id, &values).unwrap();
        prop_assert_eq!(f.data().len(), mapping.byte_len());
        let got = mapping.unpack(&f).unwrap();
        prop_assert_eq!(got.len(), values.len());
        for ((v, e), raw) in got.iter().zip(mapping.entries()).zip(&values) {
            prop_assert_eq!((v.index, v.subindex, v.raw), (e.index, e.subindex, *raw));
        }
    }

    #[test]
    fn pdo_id_round_trip(rpdo: bool, number in 1u8..=4, n in 1u8..=127) {
        let kind = if rpdo { PdoKind::Rpdo } else { PdoKind::Tpdo };
        let p = PdoId::new(kind, number, node(n)).unwrap();
        prop_assert_eq!(PdoId::from_cob_id(p.cob_id()), Some(p));
    }

    #[test]
    fn mapping_entry_raw_round_trip(index: u16, subindex: u8, bits in 1u8..=64) {
        let e = MappingEntry::new(index, subindex, bits).unwrap();
        prop_assert_eq!(MappingEntry::from_raw(e.to_raw()).unwrap(), e);
    }

    #[test]
    fn signed_round_trip(bits in 2u8..=64, v: i64) {
        let e = MappingEntry::new(0x2000, 1, bits).unwrap();
        match signed_raw(e, v) {
            Ok(raw) => prop_assert_eq!(sign_extend(raw, bits), v),
            Err(err) => {
                let is_overflow = matches!(err, Error::PdoValueOverflow { .. });
                prop_assert!(is_overflow);
                prop_assert!(bits < 64);
                prop_assert!(v >= 1i64 << (bits - 1) || v < -(1i64 << (bits - 1)));
            }
        }
    }

    #[test]
    fn sdo_request_round_trip(req in arb_request(), n in 1u8..=127) {
        let f: CanFrame = req.encode(node(n)).unwrap();
        prop_assert_eq!(f.id(), StandardId::new(0x600 + u16::from(n)).unwrap().into());
        prop_assert_eq!(SdoRequest::decode(&f).unwrap(), (node(n), req));
    }

    #[test]
    fn sdo_response_round_trip(resp in arb_response(), n in 1u8..=127) {
        let f: CanFrame = resp.encode(node(n)).unwrap();
        prop_assert_eq!(SdoResponse::decode(&f).unwrap(), (node(n), resp));
    }

    /// The server answers any 8-byte request with a reply or nothing, never panics, and its
    /// reply always decodes.
    #[test]
    fn sdo_server_answers_any_request(data: [u8; 8]) {
        let mut od = sample_od();
        if let Some(action) = od.serve(node(5), &frame(0x605, &data)) {
            let action = action.unwrap();
            prop_assert!(SdoResponse::decode(&action.reply).is_ok());
        }
    }
}

#[test]
fn pdo_default_cob_ids() {
    let n = node(0x10);
    let ids: Vec<u16> = (1..=4)
        .map(|k| PdoId::tpdo(k, n).unwrap().cob_id())
        .collect();
    assert_eq!(ids, vec![0x190, 0x290, 0x390, 0x490]);
    let ids: Vec<u16> = (1..=4)
        .map(|k| PdoId::rpdo(k, n).unwrap().cob_id())
        .collect();
    assert_eq!(ids, vec![0x210, 0x310, 0x410, 0x510]);
    assert_eq!(PdoId::tpdo(5, n), Err(Error::PdoNumber(5)));
    assert_eq!(PdoId::from_cob_id(0x580), None);
    assert_eq!(PdoId::from_cob_id(0x180), None, "node 0 is no node");
}

#[test]
fn pdo_known_layout_little_endian() {
    // 0x6041 16 bits, 0x6077 16 bits, 0x6061 8 bits
    let m = PdoMapping::from_raw(&[0x6041_0010, 0x6077_0010, 0x6061_0008]).unwrap();
    assert_eq!(m.byte_len(), 5);
    let f: CanFrame = m.pack_frame(0x181, &[0x0237, 0xFFF6, 10]).unwrap();
    assert_eq!(f.data(), &[0x37, 0x02, 0xF6, 0xFF, 0x0A]);
    let v = m.unpack(&f).unwrap();
    assert_eq!(sign_extend(v[1].raw, 16), -10);
    // bit-level entries: 1 + 3 + 4 bits in one byte
    let bits = PdoMapping::from_raw(&[0x2000_0101, 0x2000_0203, 0x2000_0304]).unwrap();
    let f: CanFrame = bits.pack_frame(0x182, &[1, 0b101, 0b1100]).unwrap();
    assert_eq!(f.data(), &[0b1100_1011]);
}

#[test]
fn pdo_mapping_errors() {
    assert_eq!(
        MappingEntry::from_raw(0x6004_0000),
        Err(Error::MappingBits {
            index: 0x6004,
            subindex: 0,
            bits: 0
        })
    );
    assert_eq!(
        MappingEntry::from_raw(0x6004_0041).unwrap_err(),
        Error::MappingBits {
            index: 0x6004,
            subindex: 0,
            bits: 65
        }
    );
    assert_eq!(
        PdoMapping::from_raw(&[0x6064_0020, 0x606C_0020, 0x6041_0010]),
        Err(Error::MappingTooLong { bits: 80 })
    );
    let m = PdoMapping::from_raw(&[0x6064_0020, 0x6041_0010]).unwrap();
    assert_eq!(
        m.pack(&[1]),
        Err(Error::PdoValueCount {
            expected: 2,
            found: 1
        })
    );
    assert_eq!(
        m.pack(&[0, 0x1_0000]),
        Err(Error::PdoValueOverflow {
            index: 0x6041,
            subindex: 0,
            value: 0x1_0000,
            bits: 16
        })
    );
    assert_eq!(
        m.unpack(&frame(0x181, &[1, 2, 3, 4, 5])),
        Err(Error::PdoTooShort {
            id: 0x181,
            len: 5,
            needed: 6
        })
    );
    // a longer frame is accepted, the extra byte ignored
    assert_eq!(
        m.unpack(&frame(0x181, &[1, 0, 0, 0, 2, 0, 9])).unwrap()[1].raw,
        2
    );
    let mut small = [0u64; 1];
    assert!(matches!(
        m.unpack_into(0x181, &[0; 6], &mut small),
        Err(Error::PdoValueCount { .. })
    ));
    assert_eq!(
        signed_raw(MappingEntry::from_raw(0x6071_0010).unwrap(), 40_000).unwrap_err(),
        Error::PdoValueOverflow {
            index: 0x6071,
            subindex: 0,
            value: 40_000,
            bits: 16
        }
    );
}

#[derive(Debug, serde::Deserialize)]
struct PdoFile {
    tpdo1: PdoMapping,
    transmission: TransmissionType,
}

#[test]
fn pdo_mapping_from_config_file() {
    let f: PdoFile = toml::from_str(
        "transmission = 1\ntpdo1 = [0x60040020, { index = 0x6030, subindex = 1, bits = 16 }]\n",
    )
    .unwrap();
    assert_eq!(
        f.tpdo1,
        PdoMapping::from_raw(&[0x6004_0020, 0x6030_0110]).unwrap()
    );
    assert_eq!(f.transmission, TransmissionType::SyncCyclic(1));
    let err = toml::from_str::<PdoFile>(
        "transmission = 1\ntpdo1 = [0x60040020, 0x60640020, 0x606C0020]\n",
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("96 bits"), "{err}");
    let err = toml::from_str::<PdoFile>("transmission = 1\ntpdo1 = [0x60040000]\n")
        .unwrap_err()
        .to_string();
    assert!(err.contains("bit length 0"), "{err}");
    let err = toml::from_str::<PdoFile>(
        "transmission = 1\ntpdo1 = [{ index = 1, bits = 8, size = 3 }]\n",
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("size"), "{err}");
    let err = toml::from_str::<PdoFile>("transmission = 245\ntpdo1 = []\n")
        .unwrap_err()
        .to_string();
    assert!(err.contains("245 is reserved"), "{err}");
    let err = toml::from_str::<PdoFile>("transmission = 1\ntpdo1 = [\"x\"]\n")
        .unwrap_err()
        .to_string();
    assert!(err.contains("0x60040020"), "{err}");
}

#[test]
fn transmission_type_codes() {
    for v in (0u8..=240).chain(252..=255) {
        assert_eq!(TransmissionType::try_from(v).unwrap().code(), v);
    }
    for v in 241u8..=251 {
        assert_eq!(
            TransmissionType::try_from(v),
            Err(Error::TransmissionType(v))
        );
    }
}

#[test]
fn sdo_known_frames() {
    // download 0x6060:00 = 10 (1 byte): command 0x2F
    let req = SdoRequest::Download {
        index: 0x6060,
        subindex: 0,
        data: ExpeditedData::new(&[10]).unwrap(),
    };
    let f: CanFrame = req.encode(node(1)).unwrap();
    assert_eq!(f.data(), &[0x2F, 0x60, 0x60, 0x00, 0x0A, 0, 0, 0]);
    // upload response 0x6041 = 0x0237, 2 bytes: command 0x4B
    let (_, resp) =
        SdoResponse::decode(&frame(0x581, &[0x4B, 0x41, 0x60, 0, 0x37, 0x02, 0, 0])).unwrap();
    assert_eq!(
        resp,
        SdoResponse::Upload {
            index: 0x6041,
            subindex: 0,
            data: ExpeditedData::new(&[0x37, 0x02]).unwrap()
        }
    );
    // abort 0x06020000
    let (_, resp) = SdoResponse::decode(&frame(
        0x581,
        &[0x80, 0x00, 0x20, 0x01, 0x00, 0x00, 0x02, 0x06],
    ))
    .unwrap();
    assert_eq!(
        resp,
        SdoResponse::Abort {
            index: 0x2000,
            subindex: 1,
            code: AbortCode::ObjectDoesNotExist
        }
    );
    // size not indicated: 4 bytes, flag kept
    let (_, resp) = SdoResponse::decode(&frame(0x581, &[0x42, 0x04, 0x60, 0, 1, 2, 3, 4])).unwrap();
    let SdoResponse::Upload { data, .. } = resp else {
        panic!("expected upload, got {resp:?}")
    };
    assert!(!data.size_indicated());
    assert_eq!(data.to_u32(), 0x0403_0201);
    // a segmented upload response with the size indicated
    assert_eq!(
        SdoResponse::decode(&frame(0x581, &[0x41, 0x08, 0x10, 0, 20, 0, 0, 0])),
        Ok((
            node(1),
            SdoResponse::InitiateUpload {
                index: 0x1008,
                subindex: 0,
                size: Some(20)
            }
        ))
    );
    // a block upload request is refused with a clear error
    assert_eq!(
        SdoRequest::decode(&frame(0x601, &[0xA0, 0x08, 0x10, 0, 20, 0, 0, 0])),
        Err(Error::SdoCommand {
            direction: "request",
            command: 0xA0,
            index: 0x1008,
            subindex: 0
        })
    );
    assert!(matches!(
        SdoRequest::decode(&frame(0x601, &[0x40, 0, 0])),
        Err(Error::Length { len: 3, .. })
    ));
    assert_eq!(ExpeditedData::new(&[0; 5]), Err(Error::SdoDataLength(5)));
    assert_eq!(ExpeditedData::new(&[]), Err(Error::SdoDataLength(0)));
}

/// A segment decoded from the command byte `cmd` and the frame data `d`: command specifier 0,
/// the toggle and last bits as `cmd` has them, the data the bytes that bits 1..3 do not mark
/// empty.
fn segment_is_as_sent(cmd: u8, d: &[u8; 8], (toggle, last): (bool, bool), data: &[u8]) {
    assert_eq!(cmd >> 5, 0, "{cmd:#04x}");
    assert_eq!((toggle, last), (cmd & 0x10 != 0, cmd & 1 != 0));
    let n = usize::from((cmd >> 1) & 7);
    assert_eq!(data, &d[1..8 - n]);
}

/// An abort decoded from the command byte `cmd`: it is 0x80, with the code in bytes 4..8.
fn abort_is_as_sent(cmd: u8, code: u32) {
    assert_eq!(cmd, 0x80);
    assert_eq!(code, 0x0403_0201);
}

#[test]
fn every_sdo_command_byte_is_classified_as_cia_301_says() {
    for cmd in 0..=255u8 {
        let d = [cmd, 0x41, 0x60, 0x00, 1, 2, 3, 4];
        let expedited = cmd & 0b10 != 0 && cmd & 0b1_0000 == 0;
        let segmented = cmd & 0b1_0010 == 0;
        let toggle = cmd & 0x10 != 0;
        let req = SdoRequest::decode(&frame(0x605, &d));
        match req {
            Ok((_, SdoRequest::Download { index, .. })) => {
                assert!(cmd >> 5 == 1 && expedited, "{cmd:#04x}");
                assert_eq!(index, 0x6041);
            }
            Ok((_, SdoRequest::InitiateDownload { index, size, .. })) => {
                assert!(cmd >> 5 == 1 && segmented, "{cmd:#04x}");
                assert_eq!(index, 0x6041);
                assert_eq!(size, (cmd & 1 != 0).then_some(0x0403_0201));
            }
            Ok((
                _,
                SdoRequest::DownloadSegment {
                    toggle: t,
                    last,
                    data,
                },
            )) => segment_is_as_sent(cmd, &d, (t, last), data.as_bytes()),
            Ok((_, SdoRequest::UploadSegment { toggle: t })) => {
                assert_eq!(cmd & 0xEF, 0x60, "{cmd:#04x}");
                assert_eq!(t, toggle);
            }
            Ok((_, SdoRequest::Upload { .. })) => assert_eq!(cmd, 0x40),
            Ok((_, SdoRequest::Abort { code, .. })) => abort_is_as_sent(cmd, code.code()),
            Err(Error::SdoCommand {
                direction,
                command,
                index,
                subindex,
            }) => {
                assert!(
                    !(cmd >> 5 == 1 && (expedited || segmented))
                        && cmd >> 5 != 0
                        && cmd & 0xEF != 0x60
                        && cmd != 0x40
                        && cmd != 0x80,
                    "{cmd:#04x}"
                );
                assert_eq!(
                    (direction, command, index, subindex),
                    ("request", cmd, 0x6041, 0)
                );
            }
            other => panic!("{cmd:#04x}: {other:?}"),
        }
        match SdoResponse::decode(&frame(0x585, &d)) {
            Ok((_, SdoResponse::Upload { .. })) => {
                assert!(cmd >> 5 == 2 && expedited, "{cmd:#04x}")
            }
            Ok((_, SdoResponse::InitiateUpload { size, .. })) => {
                assert!(cmd >> 5 == 2 && segmented, "{cmd:#04x}");
                assert_eq!(size, (cmd & 1 != 0).then_some(0x0403_0201));
            }
            Ok((
                _,
                SdoResponse::UploadSegment {
                    toggle: t,
                    last,
                    data,
                },
            )) => segment_is_as_sent(cmd, &d, (t, last), data.as_bytes()),
            Ok((_, SdoResponse::DownloadSegment { toggle: t })) => {
                assert_eq!(cmd & 0xEF, 0x20, "{cmd:#04x}");
                assert_eq!(t, toggle);
            }
            Ok((_, SdoResponse::Download { .. })) => assert_eq!(cmd, 0x60),
            Ok((_, SdoResponse::Abort { code, .. })) => abort_is_as_sent(cmd, code.code()),
            Err(Error::SdoCommand {
                direction, command, ..
            }) => {
                assert!(
                    !(cmd >> 5 == 2 && (expedited || segmented))
                        && cmd >> 5 != 0
                        && cmd & 0xEF != 0x20
                        && cmd != 0x60
                        && cmd != 0x80,
                    "{cmd:#04x}"
                );
                assert_eq!((direction, command), ("response", cmd));
            }
            other => panic!("{cmd:#04x}: {other:?}"),
        }
    }
}

#[test]
fn abort_code_table() {
    let codes = [
        (AbortCode::ObjectDoesNotExist, 0x0602_0000),
        (AbortCode::SubindexDoesNotExist, 0x0609_0011),
        (AbortCode::WriteReadOnly, 0x0601_0002),
        (AbortCode::ReadWriteOnly, 0x0601_0001),
        (AbortCode::LengthMismatch, 0x0607_0010),
        (AbortCode::ValueRangeExceeded, 0x0609_0030),
        (AbortCode::GeneralError, 0x0800_0000),
        (AbortCode::ToggleBit, 0x0503_0000),
        (AbortCode::Timeout, 0x0504_0000),
        (AbortCode::InvalidCommand, 0x0504_0001),
    ];
    for (c, v) in codes {
        assert_eq!(c.code(), v);
        assert_eq!(AbortCode::from_code(v), c);
    }
    assert_eq!(
        AbortCode::from_code(0x1234_5678),
        AbortCode::Other(0x1234_5678)
    );
    assert_eq!(
        AbortCode::WriteReadOnly.to_string(),
        "0x06010002 (attempt to write a read only object)"
    );
}

fn sample_od() -> ObjectDictionary {
    let mut od = ObjectDictionary::new();
    od.insert(0x1000, 0, Value::U32(0x0002_0192), Access::Const)
        .insert(0x6040, 0, Value::U16(0), Access::ReadWrite)
        .insert(0x6041, 0, Value::U16(0x0250), Access::ReadOnly)
        .insert(0x6060, 0, Value::I8(0), Access::ReadWrite)
        .insert(0x6071, 0, Value::I16(0), Access::ReadWrite)
        .insert(0x2001, 0, Value::U8(0), Access::WriteOnly)
        .insert(0x6030, 1, Value::I16(-5), Access::ReadOnly);
    od.set_allowed(0x6060, 0, &[9, 10]).unwrap();
    od.set_range(0x6071, 0, -1000, 1000).unwrap();
    od
}

/// Runs one client transaction against the server and returns the client's outcome.
fn transact(
    od: &mut ObjectDictionary,
    t: &SdoTransaction,
) -> ratebench_canopen::Result<SdoOutcome> {
    let req: CanFrame = t.request_frame().unwrap();
    let action = od
        .serve(node(5), &req)
        .expect("addressed to node 5")
        .unwrap();
    t.on_frame(&action.reply).expect("reply from node 5")
}

#[test]
fn sdo_client_against_server() {
    let ms = Duration::from_millis;
    let mut od = sample_od();
    let up = |i, s| SdoTransaction::upload(node(5), i, s, ms(0), ms(100));
    let down = |i, s, v: Value| {
        SdoTransaction::download(node(5), i, s, v.to_expedited().unwrap(), ms(0), ms(100))
    };
    // read
    let SdoOutcome::Uploaded(d) = transact(&mut od, &up(0x6041, 0)).unwrap() else {
        panic!("not an upload")
    };
    assert_eq!(d.as_bytes(), &[0x50, 0x02]);
    let SdoOutcome::Uploaded(d) = transact(&mut od, &up(0x6030, 1)).unwrap() else {
        panic!("not an upload")
    };
    assert_eq!(
        Value::I16(0).same_type_from(d.as_bytes()),
        Some(Value::I16(-5))
    );
    // write, and the server reports what was written
    let t = down(0x6060, 0, Value::I8(10));
    let req: CanFrame = t.request_frame().unwrap();
    let action = od.serve(node(5), &req).unwrap().unwrap();
    assert_eq!(action.written, Some((0x6060, 0)));
    assert_eq!(
        t.on_frame(&action.reply).unwrap(),
        Ok(SdoOutcome::Downloaded)
    );
    assert_eq!(od.get(0x6060, 0), Some(Value::I8(10)));
    // a request to another node is not served, a reply from another node is not matched
    assert!(od.serve(node(6), &req).is_none());
    assert!(
        t.on_frame(&frame(0x586, &[0x60, 0x60, 0x60, 0, 0, 0, 0, 0]))
            .is_none()
    );
}

#[test]
fn sdo_abort_paths() {
    let ms = Duration::from_millis;
    let mut od = sample_od();
    let abort = |r: ratebench_canopen::Result<SdoOutcome>| match r {
        Err(Error::SdoAbort { code, .. }) => code,
        other => panic!("expected an abort, got {other:?}"),
    };
    let up = |i, s| SdoTransaction::upload(node(5), i, s, ms(0), ms(100));
    let down = |i, s, d: &[u8]| {
        SdoTransaction::download(
            node(5),
            i,
            s,
            ExpeditedData::new(d).unwrap(),
            ms(0),
            ms(100),
        )
    };
    assert_eq!(
        abort(transact(&mut od, &up(0x2222, 0))),
        AbortCode::ObjectDoesNotExist
    );
    assert_eq!(
        abort(transact(&mut od, &up(0x6041, 1))),
        AbortCode::SubindexDoesNotExist
    );
    assert_eq!(
        abort(transact(&mut od, &up(0x2001, 0))),
        AbortCode::ReadWriteOnly
    );
    assert_eq!(
        abort(transact(&mut od, &down(0x6041, 0, &[0, 0]))),
        AbortCode::WriteReadOnly
    );
    assert_eq!(
        abort(transact(&mut od, &down(0x1000, 0, &[0; 4]))),
        AbortCode::WriteReadOnly
    );
    assert_eq!(
        abort(transact(&mut od, &down(0x6040, 0, &[0; 4]))),
        AbortCode::LengthTooHigh
    );
    assert_eq!(
        abort(transact(&mut od, &down(0x6040, 0, &[0]))),
        AbortCode::LengthTooLow
    );
    assert_eq!(
        abort(transact(&mut od, &down(0x6060, 0, &[3]))),
        AbortCode::ValueRangeExceeded
    );
    assert_eq!(
        abort(transact(&mut od, &down(0x6071, 0, &1001i16.to_le_bytes()))),
        AbortCode::ValueTooHigh
    );
    assert_eq!(
        abort(transact(
            &mut od,
            &down(0x6071, 0, &(-1001i16).to_le_bytes())
        )),
        AbortCode::ValueTooLow
    );
    // failed writes changed nothing
    assert_eq!(od.get(0x6071, 0), Some(Value::I16(0)));
    assert_eq!(od.get(0x6060, 0), Some(Value::I8(0)));
    // a block download request is answered with "invalid command"
    let seg = frame(0x605, &[0xC2, 0x40, 0x60, 0, 8, 0, 0, 0]);
    let reply = od.serve(node(5), &seg).unwrap().unwrap().reply;
    assert_eq!(
        SdoResponse::decode(&reply).unwrap().1,
        SdoResponse::Abort {
            index: 0x6040,
            subindex: 0,
            code: AbortCode::InvalidCommand
        }
    );
    // a short request is answered with "general error"
    let reply = od
        .serve(node(5), &frame(0x605, &[0x40]))
        .unwrap()
        .unwrap()
        .reply;
    assert_eq!(
        SdoResponse::decode(&reply).unwrap().1,
        SdoResponse::Abort {
            index: 0,
            subindex: 0,
            code: AbortCode::GeneralError
        }
    );
    // a client abort gets no reply
    let a: CanFrame = SdoRequest::Abort {
        index: 0x6040,
        subindex: 0,
        code: AbortCode::Timeout,
    }
    .encode(node(5))
    .unwrap();
    assert!(od.serve(node(5), &a).is_none());
}

#[test]
fn sdo_client_rejects_mismatched_reply_and_times_out() {
    let ms = Duration::from_millis;
    let t = SdoTransaction::upload(node(5), 0x6041, 0, ms(1000), ms(100));
    let wrong_obj: CanFrame = SdoResponse::Upload {
        index: 0x6064,
        subindex: 0,
        data: ExpeditedData::new(&[1]).unwrap(),
    }
    .encode(node(5))
    .unwrap();
    assert!(matches!(
        t.on_frame(&wrong_obj),
        Some(Err(Error::SdoMismatch {
            found_index: 0x6064,
            ..
        }))
    ));
    let wrong_kind: CanFrame = SdoResponse::Download {
        index: 0x6041,
        subindex: 0,
    }
    .encode(node(5))
    .unwrap();
    assert!(matches!(
        t.on_frame(&wrong_kind),
        Some(Err(Error::SdoMismatch {
            found_kind: "download",
            ..
        }))
    ));
    assert!(matches!(
        t.on_frame(&frame(0x585, &[0x4F])),
        Some(Err(Error::Length { .. }))
    ));
    assert!(t.poll_timeout::<CanFrame>(ms(1100)).is_none());
    let (err, abort) = t.poll_timeout::<CanFrame>(ms(1101)).unwrap();
    assert_eq!(
        err,
        Error::SdoTimeout {
            index: 0x6041,
            subindex: 0,
            waited_ms: 101
        }
    );
    let (n, req) = SdoRequest::decode(&abort.unwrap()).unwrap();
    assert_eq!(
        (n, req),
        (
            node(5),
            SdoRequest::Abort {
                index: 0x6041,
                subindex: 0,
                code: AbortCode::Timeout
            }
        )
    );
}

#[test]
fn object_dictionary_local_access() {
    let mut od = sample_od();
    od.set(0x6041, 0, Value::U16(0x0237)).unwrap();
    assert_eq!(od.get(0x6041, 0), Some(Value::U16(0x0237)));
    assert_eq!(
        od.set(0x6041, 0, Value::U32(1)),
        Err(Error::ValueType {
            index: 0x6041,
            subindex: 0,
            expected: "UNSIGNED16",
            found: "UNSIGNED32"
        })
    );
    assert_eq!(
        od.set(0x7000, 0, Value::U8(1)),
        Err(Error::NoObject {
            index: 0x7000,
            subindex: 0
        })
    );
    assert_eq!(
        od.set_range(0x7000, 0, 0, 1),
        Err(Error::NoObject {
            index: 0x7000,
            subindex: 0
        })
    );
}
