//! The PDO objects of a node ([`PdoSet`]): their layout in the dictionary and CiA 301's dynamic
//! mapping procedure, step by step, with each refusal's abort code.

use ratebench_canopen::NodeId;
use ratebench_canopen::pdo::{Mappable, PdoKind, PdoParams, PdoSet};
use ratebench_canopen::sdo::{AbortCode, ObjectDictionary, Value};

fn node() -> NodeId {
    NodeId::new(5).unwrap()
}

/// An encoder-like node: position (32 bits) and speed (16) mappable in TPDOs, a setpoint (16)
/// in RPDOs; TPDO1 valid with the position.
fn set_and_od() -> (PdoSet, ObjectDictionary) {
    let mappable = vec![
        Mappable {
            index: 0x6004,
            subindex: 0,
            bits: 32,
            tpdo: true,
            rpdo: false,
        },
        Mappable {
            index: 0x6030,
            subindex: 1,
            bits: 16,
            tpdo: true,
            rpdo: false,
        },
        Mappable {
            index: 0x6071,
            subindex: 0,
            bits: 16,
            tpdo: false,
            rpdo: true,
        },
    ];
    let mut set = PdoSet::new(node(), mappable);
    set.set(PdoKind::Tpdo, 1, PdoParams::valid(0x185, 1, &[0x6004_0020]))
        .unwrap();
    let mut od = ObjectDictionary::new();
    od.insert(
        0x6004,
        0,
        Value::U32(0),
        ratebench_canopen::sdo::Access::ReadOnly,
    )
    .insert(
        0x6030,
        1,
        Value::I16(0),
        ratebench_canopen::sdo::Access::ReadOnly,
    )
    .insert(
        0x6071,
        0,
        Value::I16(0),
        ratebench_canopen::sdo::Access::ReadWrite,
    )
    .insert(
        0x6001,
        0,
        Value::U32(0),
        ratebench_canopen::sdo::Access::ReadWrite,
    );
    set.insert_into(&mut od);
    (set, od)
}

/// Checks and, if allowed, stores a write as a node does.
fn write(
    set: &mut PdoSet,
    od: &mut ObjectDictionary,
    i: u16,
    s: u8,
    v: Value,
) -> Result<(), AbortCode> {
    set.check_write(od, i, s, &v)?;
    od.set(i, s, v).unwrap();
    set.written(od, i);
    Ok(())
}

#[test]
fn the_objects_hold_the_parameters() {
    let (_, od) = set_and_od();
    assert_eq!(od.get(0x1800, 0), Some(Value::U8(6)));
    assert_eq!(od.get(0x1800, 1), Some(Value::U32(0x4000_0185)));
    assert_eq!(od.get(0x1800, 2), Some(Value::U8(1)));
    assert_eq!(od.get(0x1800, 4), None, "sub 4 is reserved");
    assert_eq!(od.get(0x1A00, 0), Some(Value::U8(1)));
    assert_eq!(od.get(0x1A00, 1), Some(Value::U32(0x6004_0020)));
    assert_eq!(od.get(0x1A00, 8), Some(Value::U32(0)));
    // The other PDOs: not valid, on their predefined COB-ID, nothing mapped.
    assert_eq!(od.get(0x1801, 1), Some(Value::U32(0xC000_0285)));
    assert_eq!(od.get(0x1400, 0), Some(Value::U8(5)));
    assert_eq!(od.get(0x1400, 1), Some(Value::U32(0xC000_0205)));
    assert_eq!(od.get(0x1403, 1), Some(Value::U32(0xC000_0505)));
    assert_eq!(od.get(0x1600, 0), Some(Value::U8(0)));
}

#[test]
fn the_mapping_procedure_and_its_aborts() {
    let (mut set, mut od) = set_and_od();
    let u32v = Value::U32;
    // While TPDO1 is valid its mapping is locked.
    assert_eq!(
        write(&mut set, &mut od, 0x1A00, 0, Value::U8(0)),
        Err(AbortCode::UnsupportedAccess)
    );
    assert_eq!(
        write(&mut set, &mut od, 0x1800, 1, u32v(0x4000_0186)),
        Err(AbortCode::ValueRangeExceeded),
        "the CAN-ID of a valid PDO"
    );
    // 1. disable
    write(&mut set, &mut od, 0x1800, 1, u32v(0xC000_0185)).unwrap();
    assert!(!set.get(PdoKind::Tpdo, 1).unwrap().is_valid());
    assert_eq!(
        write(&mut set, &mut od, 0x1A00, 1, u32v(0x6030_0110)),
        Err(AbortCode::UnsupportedAccess),
        "entries only once sub 0 is 0"
    );
    // 2. count 0
    write(&mut set, &mut od, 0x1A00, 0, Value::U8(0)).unwrap();
    // 3. entries
    assert_eq!(
        write(&mut set, &mut od, 0x1A00, 1, u32v(0x7000_0020)),
        Err(AbortCode::ObjectDoesNotExist)
    );
    assert_eq!(
        write(&mut set, &mut od, 0x1A00, 1, u32v(0x6001_0020)),
        Err(AbortCode::CannotMap),
        "exists, not mappable"
    );
    assert_eq!(
        write(&mut set, &mut od, 0x1A00, 1, u32v(0x6071_0010)),
        Err(AbortCode::CannotMap),
        "RPDO-only object in a TPDO"
    );
    assert_eq!(
        write(&mut set, &mut od, 0x1A00, 1, u32v(0x6004_0010)),
        Err(AbortCode::CannotMap),
        "wrong length"
    );
    write(&mut set, &mut od, 0x1A00, 1, u32v(0x6030_0110)).unwrap();
    write(&mut set, &mut od, 0x1A00, 2, u32v(0x6004_0020)).unwrap();
    write(&mut set, &mut od, 0x1A00, 3, u32v(0x6004_0020)).unwrap();
    // 4. count
    assert_eq!(
        write(&mut set, &mut od, 0x1A00, 0, Value::U8(3)),
        Err(AbortCode::PdoLengthExceeded),
        "80 bits"
    );
    assert_eq!(
        write(&mut set, &mut od, 0x1A00, 0, Value::U8(9)),
        Err(AbortCode::PdoLengthExceeded)
    );
    assert_eq!(
        write(&mut set, &mut od, 0x1A00, 0, Value::U8(4)),
        Err(AbortCode::CannotMap),
        "over an empty entry"
    );
    write(&mut set, &mut od, 0x1A00, 0, Value::U8(2)).unwrap();
    // 5. enable, on another CAN-ID (allowed while it is not valid), every 2nd SYNC
    assert_eq!(
        write(&mut set, &mut od, 0x1800, 2, Value::U8(245)),
        Err(AbortCode::ValueRangeExceeded)
    );
    write(&mut set, &mut od, 0x1800, 2, Value::U8(2)).unwrap();
    assert_eq!(
        write(&mut set, &mut od, 0x1800, 1, u32v(0x4000_0605)),
        Err(AbortCode::ValueRangeExceeded),
        "an SDO CAN-ID"
    );
    assert_eq!(
        write(&mut set, &mut od, 0x1800, 1, u32v(0x6000_0195)),
        Err(AbortCode::ValueRangeExceeded),
        "29-bit"
    );
    write(&mut set, &mut od, 0x1800, 1, u32v(0x4000_0195)).unwrap();
    let p = set.get(PdoKind::Tpdo, 1).unwrap();
    assert!(p.is_valid());
    assert_eq!((p.can_id(), p.transmission), (0x195, 2));
    assert_eq!(p.mapping, [0x6030_0110, 0x6004_0020]);
    assert_eq!(p.pdo_mapping().unwrap().byte_len(), 6);
    // RPDOs: 252/253 are TPDO-only.
    assert_eq!(
        write(&mut set, &mut od, 0x1400, 2, Value::U8(252)),
        Err(AbortCode::ValueRangeExceeded)
    );
    write(&mut set, &mut od, 0x1600, 1, u32v(0x6071_0010)).unwrap();
    write(&mut set, &mut od, 0x1600, 0, Value::U8(1)).unwrap();
    write(&mut set, &mut od, 0x1400, 1, u32v(0x0000_0205)).unwrap();
    let r = set.get(PdoKind::Rpdo, 1).unwrap();
    assert!(
        r.is_valid() && !r.is_synchronous(),
        "type 255 by default: applied on receipt"
    );
    write(&mut set, &mut od, 0x1400, 2, Value::U8(1)).unwrap();
    assert!(set.get(PdoKind::Rpdo, 1).unwrap().is_synchronous());
}
