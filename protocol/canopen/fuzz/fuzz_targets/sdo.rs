#![no_main]
//! SDO decoders, the client transaction and the object-dictionary server: never panic; decoded
//! requests and replies re-encode to frames that decode to the same message; every server
//! reply decodes.

use libfuzzer_sys::fuzz_target;
use ratebench_canopen::NodeId;
use ratebench_canopen::sdo::{
    Access, ObjectDictionary, SdoRequest, SdoResponse, SdoTransaction, Value,
};
use ratebench_canopen_fuzz::{FuzzFrame, frames};
use std::time::Duration;

fuzz_target!(|data: &[u8]| {
    let Ok(me) = NodeId::new(5) else { return };
    let mut od = ObjectDictionary::new();
    od.insert(0x6040, 0, Value::U16(0), Access::ReadWrite)
        .insert(0x6041, 0, Value::U16(0), Access::ReadOnly)
        .insert(0x6060, 0, Value::I8(0), Access::ReadWrite)
        .insert(0x6071, 0, Value::I16(0), Access::ReadWrite)
        .insert(0x2000, 1, Value::U32(0), Access::WriteOnly);
    let _ = od.set_range(0x6071, 0, -1000, 1000);
    let _ = od.set_allowed(0x6060, 0, &[9, 10]);
    let t = SdoTransaction::upload(me, 0x6041, 0, Duration::ZERO, Duration::from_millis(10));
    for f in frames(data, 0x580) {
        if let Ok((n, r)) = SdoRequest::decode(&f) {
            let back: FuzzFrame = r.encode(n).expect("a decoded request encodes");
            assert_eq!(SdoRequest::decode(&back).ok(), Some((n, r)));
        }
        if let Ok((n, r)) = SdoResponse::decode(&f) {
            let back: FuzzFrame = r.encode(n).expect("a decoded response encodes");
            assert_eq!(SdoResponse::decode(&back).ok(), Some((n, r)));
        }
        let _ = t.on_frame(&f);
        if let Some(Ok(action)) = od.serve::<FuzzFrame>(me, &f) {
            assert!(SdoResponse::decode(&action.reply).is_ok());
        }
    }
});
