//! Helpers shared by the integration tests.
// Each test binary uses its own subset of these.
#![allow(dead_code)]

use embedded_can::{Frame, StandardId};
use proptest::prelude::ProptestConfig;
use ratebench_canopen::NodeId;
use ratebench_canopen::sdo::{Access, ObjectDictionary, Value};
use socketcan::CanFrame;

/// A standard data frame.
pub fn frame(id: u16, data: &[u8]) -> CanFrame {
    CanFrame::new(StandardId::new(id).expect("test id"), data).expect("test frame")
}

/// A node-ID the test knows to be valid.
pub fn node(n: u8) -> NodeId {
    NodeId::new(n).expect("test node")
}

/// A deterministic proptest configuration with a fixed seed.
pub fn proptest_config(seed: u64) -> ProptestConfig {
    ProptestConfig {
        rng_seed: proptest::test_runner::RngSeed::Fixed(seed),
        failure_persistence: None,
        ..ProptestConfig::default()
    }
}

/// The string objects an SDO server test reads and writes: the CiA 301 device name 0x1008
/// (`device_name`), hardware version 0x1009 ("1.0") and an empty software version 0x100A,
/// all constant; a read-write string 0x2000 (`name`) and a read-write U32 0x2003 (`number`).
pub fn string_objects(device_name: &str, name: &str, number: u32) -> ObjectDictionary {
    let mut od = ObjectDictionary::new();
    od.insert(
        0x1008,
        0,
        Value::VisibleString(device_name.into()),
        Access::Const,
    )
    .insert(0x1009, 0, Value::VisibleString("1.0".into()), Access::Const)
    .insert(
        0x100A,
        0,
        Value::VisibleString(String::new()),
        Access::Const,
    )
    .insert(
        0x2000,
        0,
        Value::VisibleString(name.into()),
        Access::ReadWrite,
    )
    .insert(0x2003, 0, Value::U32(number), Access::ReadWrite);
    od
}
