"""Third-party CANopen nodes for ratebench's boot-up test (protocol/canopen/tests/boot_python.rs).

python canopen LocalNodes, built from an EDS file, on python-can's slcan interface over the
pty the Rust test offers. Each node sends its boot-up message; then the script waits for a
line on stdin (the Rust master is done) and checks, in the nodes' own object dictionaries,
what the master was expected to have configured. It prints one line per check and
`RESULT ok` or `RESULT failed`, and exits 0 only if every check held.

argv: <pty path> <eds path> <json spec>; the spec is
  {"nodes": {"5": {"expect": {"0x1600:1": 1614807056, ...}, "state": "OPERATIONAL"}, ...},
   "master_heartbeat": {"cob_id": 1919, "period_ms": 100}}
"""

import json
import sys
import threading
import time

import canopen


def main():
    path, eds, spec = sys.argv[1], sys.argv[2], json.loads(sys.argv[3])
    network = canopen.Network()
    network.connect(interface="slcan", channel=path, bitrate=500000)
    beats = []
    lock = threading.Lock()
    mhb = spec.get("master_heartbeat")
    if mhb:
        def on_beat(can_id, data, timestamp):
            with lock:
                beats.append((time.monotonic(), bytes(data)))
        network.subscribe(mhb["cob_id"], on_beat)
    nodes = {}
    for nid in spec["nodes"]:
        node = canopen.LocalNode(int(nid), eds)
        network.add_node(node)
        nodes[nid] = node
    for node in nodes.values():
        node.nmt.send_command(0x81)  # initialising: sends the boot-up message
        node.nmt.send_command(0x80)  # pre-operational
    print("READY", flush=True)
    sys.stdin.readline()  # the master is done
    failures = 0

    def check(label, ok, detail):
        nonlocal failures
        print(("ok    " if ok else "FAIL  ") + label + ": " + detail, flush=True)
        if not ok:
            failures += 1

    for nid, want in spec["nodes"].items():
        node = nodes[nid]
        for key, expected in want.get("expect", {}).items():
            index, sub = key.split(":")
            index, sub = int(index, 16), int(sub)
            if isinstance(node.object_dictionary[index], canopen.objectdictionary.ODVariable):
                var = node.sdo[index]
            else:
                var = node.sdo[index][sub]
            actual = var.raw
            check(f"node {nid} {index:#06x} sub {sub}", actual == expected,
                  f"holds {actual!r}, expected {expected!r}")
        if "state" in want:
            check(f"node {nid} NMT state", node.nmt.state == want["state"],
                  f"{node.nmt.state}, expected {want['state']}")
    if mhb:
        with lock:
            got = list(beats)
        check("master heartbeat seen", len(got) >= 5, f"{len(got)} heartbeats")
        if len(got) >= 5:
            gaps = [b[0] - a[0] for a, b in zip(got, got[1:])]
            mean_ms = 1000 * sum(gaps) / len(gaps)
            p = mhb["period_ms"]
            check("master heartbeat period", 0.7 * p <= mean_ms <= 1.3 * p,
                  f"mean {mean_ms:.1f} ms over {len(gaps)} gaps, configured {p} ms")
            check("master heartbeat state", all(d == b"\x05" for _, d in got),
                  "operational (0x05) in every one")
    network.disconnect()
    print("RESULT " + ("ok" if failures == 0 else "failed"), flush=True)
    sys.exit(0 if failures == 0 else 1)


if __name__ == "__main__":
    main()
