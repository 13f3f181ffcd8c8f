//! The EDS files in `devices/eds/` are what the nodes of `devices/virtual-bench.toml` are: each
//! is regenerated from the node's own dictionary and must equal the file
//! (`RATEBENCH_WRITE_EDS=1 cargo test -p ratebench-devices --test eds` rewrites them).

use std::path::Path;

use ratebench_devices::VirtualBenchConfig;
use ratebench_devices::eds::{describe, eds};

#[test]
fn the_eds_files_are_the_nodes_dictionaries() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR"));
    let config = VirtualBenchConfig::load(&dir.join("virtual-bench.toml")).unwrap();
    let nodes = describe(&config).unwrap();
    assert_eq!(
        nodes.iter().map(|n| n.device).collect::<Vec<_>>(),
        ["encoder", "accelerometer", "drive"]
    );
    let write = std::env::var("RATEBENCH_WRITE_EDS").is_ok_and(|v| v == "1");
    for n in &nodes {
        let text = eds(n);
        let path = dir.join("eds").join(format!("{}.eds", n.device));
        if write {
            std::fs::write(&path, &text).unwrap();
        }
        let file =
            std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        assert!(
            file == text,
            "{} differs from the {} node's dictionary: regenerate with RATEBENCH_WRITE_EDS=1 \
             cargo test -p ratebench-devices --test eds",
            path.display(),
            n.device
        );
        // Every object of the dictionary has its section, and nothing else has one.
        let sections: Vec<&str> = file
            .lines()
            .filter_map(|l| l.strip_prefix('[')?.strip_suffix(']'))
            .filter(|s| {
                s.len() >= 4
                    && s[..4].chars().all(|c| c.is_ascii_hexdigit())
                    && (s.len() == 4 || s[4..].starts_with("sub"))
            })
            .collect();
        let mut expected = Vec::new();
        let objects: Vec<(u16, u8)> = n.dictionary.objects().map(|(i, s, _, _)| (i, s)).collect();
        for (i, s) in &objects {
            let subs = objects.iter().filter(|(j, _)| j == i).count();
            let single = subs == 1 && *s == 0;
            if *s == 0 || !objects.iter().any(|(j, t)| j == i && *t == 0) {
                expected.push(format!("{i:04X}"));
            }
            if !single {
                expected.push(format!("{i:04X}sub{s:X}"));
            }
        }
        expected.dedup();
        let mut have: Vec<String> = sections.iter().map(|s| s.to_string()).collect();
        have.sort();
        expected.sort();
        assert_eq!(have, expected, "{}", n.device);
        // Identity: vendor-ID not 0, distinct serial numbers.
        assert_ne!(n.identity.vendor_id, 0);
    }
    let serials: std::collections::BTreeSet<u32> =
        nodes.iter().map(|n| n.identity.serial).collect();
    assert_eq!(serials.len(), 3);
}
