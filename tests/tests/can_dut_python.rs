//! The virtual CAN DUT's TPDO, decoded by an independent CANopen implementation: python
//! `canopen` imports the node's EDS (`VirtualCanDut`'s `CanDutLink::eds`, CiA 306) and decodes
//! a TPDO the node sent, on a memory bus, answering a SYNC, through the PDO mapping the EDS
//! gives (dummy entries over the other bytes). The value python finds, times the EDS's scale
//! plus its offset, must be the DUT model's output for the true rate (to the field's
//! resolution), and the COB-ID and transmission type python reads must be the link's.
//!
//! Needs python3 with `canopen`: without it the test prints `SKIPPED:` and passes, unless
//! `RATEBENCH_REQUIRE_TOOLS=1`.

use std::process::Command;
use std::time::Duration;

use embedded_can::Frame as _;
use ratebench_canopen::accel::{ByteOrder, FieldLayout, FieldType};
use ratebench_devices::dut::{CanDutLink, VirtualCanDut};
use ratebench_devices::{DutConfig, DutFormat};
use ratebench_link::{CanEvent, CanFrame, MemoryBus};
use ratebench_system_tests::python_with;

const SCRIPT: &str = r#"
import json, sys
import canopen
eds, node_id, cob_id, data = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), bytes.fromhex(sys.argv[4])
od = canopen.import_od(eds, node_id=node_id)
net = canopen.Network()  # not connected: only the PDO decoding
node = net.add_node(node_id, od)
node.tpdo.read(from_od=True)
maps = [m for m in node.tpdo.map.values() if m.cob_id == cob_id]
assert len(maps) == 1, [hex(m.cob_id) for m in node.tpdo.map.values()]
m = maps[0]
m.on_message(cob_id, bytearray(data), 0.0)
out = [v for v in m.map if v.index == 0x2000]
print(json.dumps({
    "raw": out[0].raw,
    "trans_type": m.trans_type,
    "length": sum(v.length for v in m.map) // 8,
    "scale": od[0x2001][1].default,
    "offset": od[0x2001][2].default,
    "heartbeat_ms": od[0x1017].default,
}))
"#;

/// The first frame of `id` on `rx`.
async fn frame_of(rx: &mut ratebench_link::CanRx, id: u16) -> CanFrame {
    loop {
        let ev = tokio::time::timeout(Duration::from_secs(5), rx.recv())
            .await
            .expect("a frame in time")
            .expect("the bus is open");
        if let CanEvent::Frame { frame, .. } = ev
            && ratebench_canopen::standard_data_id(&frame) == Some(id)
        {
            return frame;
        }
    }
}

#[tokio::test]
async fn python_canopen_decodes_the_virtual_duts_tpdo_from_its_eds() {
    const TEST: &str = "python_canopen_decodes_the_virtual_duts_tpdo_from_its_eds";
    let Some(py) = python_with(TEST, "canopen", "pip install canopen") else {
        return;
    };
    let omega: f64 = 0.5; // rad/s
    let config = DutConfig {
        white_noise: 0.0,
        bias_instability: 0.0,
        format: DutFormat::Canopen,
        ..DutConfig::default()
    };
    let want = config.output(omega.to_degrees());
    let field = |byte_offset, kind, scale, offset| FieldLayout {
        byte_offset,
        kind,
        byte_order: ByteOrder::Little,
        scale,
        offset,
    };
    // (link, resolution): an i32 in the middle of 8 bytes on TPDO 1; an f32 alone on a
    // configured COB-ID; an i16 with an offset at byte 1 of 3 on TPDO 3.
    let cases = [
        (
            CanDutLink {
                node: 0x30,
                cob_id: 0x1B0,
                length: Some(8),
                layout: field(2, FieldType::I32, 1e-6, 0.0),
            },
            1e-6,
        ),
        (
            CanDutLink {
                node: 0x31,
                cob_id: 0x2F0,
                length: None,
                layout: field(0, FieldType::F32, 1.0, 0.0),
            },
            1e-5,
        ),
        (
            CanDutLink {
                node: 0x32,
                cob_id: 0x3B2,
                length: Some(3),
                layout: field(1, FieldType::I16, 0.01, 1.0),
            },
            0.01,
        ),
    ];
    let dir = tempfile::tempdir().unwrap();
    for (link, resolution) in cases {
        let bus = MemoryBus::new("dut-python", 256);
        let mut mon = bus.monitor();
        let dut =
            VirtualCanDut::start_with(config.clone(), link, &bus, move |_| Some(omega)).unwrap();
        let (master, _rx) = bus.open();
        master
            .send(ratebench_canopen::build_frame(0x080, &[]).unwrap())
            .await
            .unwrap();
        let f = frame_of(&mut mon, link.cob_id).await;
        dut.shutdown();
        let eds = dir.path().join(format!("dut{}.eds", link.node));
        std::fs::write(&eds, link.eds().unwrap()).unwrap();
        let hex: String = f.data().iter().map(|b| format!("{b:02x}")).collect();
        let out = Command::new(&py)
            .args(["-c", SCRIPT])
            .arg(&eds)
            .arg(link.node.to_string())
            .arg(link.cob_id.to_string())
            .arg(&hex)
            .output()
            .expect("running python3");
        assert!(
            out.status.success(),
            "{link:?}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        let raw = v["raw"].as_f64().unwrap();
        let (scale, offset) = (v["scale"].as_f64().unwrap(), v["offset"].as_f64().unwrap());
        let got = raw * scale + offset;
        println!("{link:?}: python canopen: {v}; output {got} (model {want})");
        assert!(
            (got - want).abs() <= resolution,
            "{link:?}: python decodes {got}, the model says {want}"
        );
        assert_eq!(v["trans_type"], 1, "{v}");
        assert_eq!(
            v["length"].as_u64().unwrap() as usize,
            f.data().len(),
            "{v}"
        );
        assert_eq!(v["heartbeat_ms"], 1000, "{v}");
    }
    // A big-endian field has no EDS mapping: refused, naming the key.
    let big = CanDutLink {
        node: 0x30,
        cob_id: 0x1B0,
        length: None,
        layout: FieldLayout {
            byte_order: ByteOrder::Big,
            ..field(0, FieldType::I32, 1.0, 0.0)
        },
    };
    assert!(big.eds().unwrap_err().to_string().contains("byte_order"));
}
