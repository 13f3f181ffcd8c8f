#![no_main]
//! PDO mapping (built from fuzz bytes), the CiA 406 encoder and the accelerometer decoders:
//! never panic; whatever unpacks packs back to the same mapped bits.

use embedded_can::Frame;
use libfuzzer_sys::fuzz_target;
use ratebench_canopen::NodeId;
use ratebench_canopen::accel::{AccelConfig, ByteOrder, FieldLayout, FieldType};
use ratebench_canopen::cia406::{Encoder, EncoderConfig, PositionType};
use ratebench_canopen::pdo::{MappingEntry, PdoMapping};
use ratebench_canopen_fuzz::frames;

fuzz_target!(|data: &[u8]| {
    let Some((&n_entries, rest)) = data.split_first() else {
        return;
    };
    let n = usize::from(n_entries % 9);
    if rest.len() < n {
        return;
    }
    let (spec, rest) = rest.split_at(n);
    let entries: Vec<MappingEntry> = spec
        .iter()
        .enumerate()
        .filter_map(|(i, b)| MappingEntry::new(0x2000 + i as u16, 0, *b % 66).ok())
        .collect();
    let Ok(node) = NodeId::new(1) else { return };
    let mut ec = EncoderConfig::new(node);
    ec.speed = n_entries & 0x10 != 0;
    ec.position_type = if n_entries & 0x20 != 0 {
        PositionType::I32
    } else {
        PositionType::U32
    };
    let enc = Encoder::new(ec).ok();
    let field = |off, kind, order| FieldLayout {
        byte_offset: off,
        kind,
        byte_order: order,
        scale: 1e-3,
        offset: 0.0,
    };
    let accel = AccelConfig::new(
        node,
        1,
        field(0, FieldType::F32, ByteOrder::Little),
        field(4, FieldType::I32, ByteOrder::Big),
    )
    .ok();
    let mapping = PdoMapping::new(entries).ok();
    for f in frames(rest, 0x180) {
        if let Some(m) = &mapping {
            let mut out = [0u64; 8];
            if m.unpack_into(0x181, f.data(), &mut out).is_ok() {
                let k = m.entries().len();
                let (bytes, len) = m.pack(&out[..k]).expect("unpacked values pack");
                let bits = m.bits() as usize;
                // the packed bytes equal the frame's mapped bits
                for b in 0..bits {
                    let got = bytes[b / 8] >> (b % 8) & 1;
                    let want = f.data()[b / 8] >> (b % 8) & 1;
                    assert_eq!(got, want, "bit {b}");
                }
                assert_eq!(len, m.byte_len());
            }
            let _ = m.unpack(&f);
        }
        if let Some(e) = &enc {
            let _ = e.decode(&f);
        }
        if let Some(a) = &accel {
            let _ = a.decode(&f);
        }
    }
});
