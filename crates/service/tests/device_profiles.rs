//! The real-bench templates under `devices/profiles/` are valid service configurations: a user
//! who copies one starts from a file the service accepts.

use std::path::Path;

use ratebench_core::{BenchConfig, Channel};
use ratebench_service::config::Settings;

fn load(name: &str) -> Settings {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../devices/profiles")
        .join(name);
    let bench = BenchConfig::load(&path).unwrap_or_else(|e| panic!("{e}"));
    Settings::from_bench(bench).unwrap_or_else(|e| panic!("{e}"))
}

#[test]
fn real_bench_templates_are_accepted_with_their_links() {
    for (name, transport) in [
        ("real-bench-can0.toml", "socketcan can0"),
        ("real-bench-slcan.toml", "slcan /dev/ttyACM0"),
    ] {
        let s = load(name);
        assert!(s.listen.ip().is_loopback(), "{name}");
        assert_eq!(s.drive_node.get(), 1, "{name}");
        assert_eq!(s.service.serial.len(), 1, "{name}");
        assert_eq!(s.service.serial[0].path, "/dev/ttyUSB0", "{name}");
        assert_eq!(s.service.serial[0].baud, 921_600, "{name}");
        let can = s.service.can.as_ref().expect("a CAN bus");
        let link = can.link.as_ref().expect("a CAN link");
        assert!(
            link.describe().starts_with(transport),
            "{name}: {}",
            link.describe()
        );
        for c in Channel::ALL {
            assert!(s.bench.channels.has(c), "{name}: {c}");
        }
        // The boot-up: the master's heartbeat, the drive configured (its PDOs as the service
        // uses them, watching the master within 3 periods), the ADC node only verified.
        let master = can.master.expect("a master heartbeat");
        assert_eq!(
            (master.node_id.get(), master.period_ms),
            (127, 100),
            "{name}"
        );
        let ids: Vec<u8> = can.node.iter().map(|n| n.node_id.get()).collect();
        assert_eq!(ids, [1, 5, 32], "{name}");
        let drive = &can.node[0];
        assert!(drive.configure, "{name}");
        assert_eq!(drive.identity.device_type, Some(0x0002_0192), "{name}");
        assert_eq!(drive.heartbeat_consumer_ms, Some(300), "{name}");
        assert_eq!(drive.rpdo.len(), 2, "{name}");
        assert_eq!(drive.tpdo.len(), 2, "{name}");
        assert!(!can.node[2].configure, "{name}");
    }
}
