#![no_main]
//! EMCY decoder: never panics; whatever decodes re-encodes to the same frame.

use embedded_can::Frame;
use libfuzzer_sys::fuzz_target;
use ratebench_canopen::emcy::Emcy;
use ratebench_canopen_fuzz::{FuzzFrame, frames};

fuzz_target!(|data: &[u8]| {
    for f in frames(data, 0x080) {
        if let Ok(e) = Emcy::decode(&f) {
            let back: FuzzFrame = e.encode().expect("a decoded EMCY encodes");
            assert_eq!(back.data(), f.data());
            assert_eq!(back.id(), f.id());
            let _ = e.description();
        }
    }
});
