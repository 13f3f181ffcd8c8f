#![no_main]
//! NMT and SYNC decoders and the node-side NMT state machine: never panic; decoded messages
//! re-encode to the same frame.

use embedded_can::Frame;
use libfuzzer_sys::fuzz_target;
use ratebench_canopen::NodeId;
use ratebench_canopen::nmt::{NmtMessage, NmtNode};
use ratebench_canopen::sync::Sync;
use ratebench_canopen_fuzz::{FuzzFrame, frames};

fuzz_target!(|data: &[u8]| {
    let Ok(id) = NodeId::new(5) else { return };
    let mut node = NmtNode::new(id);
    node.boot();
    for f in frames(data, 0x000) {
        if let Ok(m) = NmtMessage::decode(&f) {
            let back: FuzzFrame = m.encode().expect("a decoded NMT command encodes");
            assert_eq!(back.data(), f.data());
            let _ = node.apply(&m);
            if node.state() == ratebench_canopen::nmt::NmtState::BootUp {
                node.boot();
            }
        }
        if let Ok(s) = Sync::decode(&f) {
            let back: FuzzFrame = s.encode().expect("a decoded SYNC encodes");
            assert_eq!(back.data(), f.data());
        }
    }
});
