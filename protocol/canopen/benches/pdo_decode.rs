//! PDO decode throughput in frames per second: the generic mapping unpack, the CiA 406 encoder
//! TPDO1 and the accelerometer PDO, over a buffer of seeded random frames.

use criterion::{Criterion, Throughput, criterion_main};
use embedded_can::StandardId;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use ratebench_canopen::NodeId;
use ratebench_canopen::accel::AccelConfig;
use ratebench_canopen::cia402;
use ratebench_canopen::cia406::{Encoder, EncoderConfig};
use ratebench_canopen::pdo::PdoMapping;
use socketcan::{CanFrame, EmbeddedFrame};
use std::hint::black_box;

const N: usize = 4096;

fn frames(id: u16, len: usize) -> Vec<CanFrame> {
    let mut rng = ChaCha8Rng::seed_from_u64(0x0180);
    let sid = StandardId::new(id).expect("bench id");
    (0..N)
        .map(|_| {
            let mut d = [0u8; 8];
            rng.fill(&mut d);
            CanFrame::new(sid, &d[..len]).expect("bench frame")
        })
        .collect()
}

fn bench(c: &mut Criterion) {
    let mut g = c.benchmark_group("pdo_decode");
    g.throughput(Throughput::Elements(N as u64));

    let m = PdoMapping::from_raw(&cia402::DEFAULT_TPDO1).expect("mapping");
    let fs = frames(0x181, m.byte_len());
    g.bench_function("mapping_unpack_into_3_entries", |b| {
        let mut out = [0u64; 3];
        b.iter(|| {
            let mut acc = 0u64;
            for f in &fs {
                let id = ratebench_canopen::standard_data_id(f).unwrap_or(0);
                if m.unpack_into(id, f.data(), &mut out).is_ok() {
                    acc = acc.wrapping_add(out[0] ^ out[1] ^ out[2]);
                }
            }
            black_box(acc)
        })
    });
    g.bench_function("mapping_unpack_vec_3_entries", |b| {
        b.iter(|| {
            let mut acc = 0u64;
            for f in &fs {
                if let Ok(v) = m.unpack(f) {
                    acc = acc.wrapping_add(v[0].raw);
                }
            }
            black_box(acc)
        })
    });

    let node = NodeId::new(1).expect("node");
    let mut ec = EncoderConfig::new(node);
    ec.speed = true;
    let enc = Encoder::new(ec).expect("encoder");
    let fs = frames(0x181, 6);
    g.bench_function("cia406_tpdo1_position_speed", |b| {
        b.iter(|| {
            let mut acc = 0i64;
            for f in &fs {
                if let Ok(Some(r)) = enc.decode(f) {
                    acc = acc.wrapping_add(r.position);
                }
            }
            black_box(acc)
        })
    });

    let accel: AccelConfig = toml::from_str(
        "node = 1\ntangential = { byte_offset = 0, type = \"i32\", scale = 1e-6 }\ncentripetal = { byte_offset = 4, type = \"i32\", byte_order = \"big\", scale = 1e-6 }\n",
    )
    .expect("accel config");
    let fs = frames(0x181, 8);
    g.bench_function("accel_two_i32_fields", |b| {
        b.iter(|| {
            let mut acc = 0.0;
            for f in &fs {
                if let Ok(Some(r)) = accel.decode(f) {
                    acc += r.tangential + r.centripetal;
                }
            }
            black_box(acc)
        })
    });
    g.finish();
}

/// Criterion's generated entry point (its macro writes an undocumented public function).
#[allow(missing_docs)]
mod entry {
    criterion::criterion_group!(benches, super::bench);
}
criterion_main!(entry::benches);
