"""python canopen as the master of the virtual bench's CANopen nodes (an independent
implementation of the master side), over python-can's slcan interface on the bench's pty.

    python3 canopen_master.py nodes SLCAN_PATH EDS_DIR   # identity, segmented upload, PDO
                                                         # read/remap/save, aborts, EDS vs node
    python3 canopen_master.py drive SLCAN_PATH EDS_DIR   # CiA 402 with BaseNode402

Prints one line per check ("ok: ..."), and exits non-zero with the first failed check.
"""

import sys
import threading
import time

import can
import canopen
from canopen.sdo import SdoAbortedError

MODE, PATH, EDS = sys.argv[1], sys.argv[2], sys.argv[3]
ENCODER, ACCEL, DRIVE = 5, 6, 1


def ok(what):
    print(f"ok: {what}", flush=True)


def check(cond, what):
    if not cond:
        print(f"FAILED: {what}", flush=True)
        raise SystemExit(1)
    ok(what)


class Recorder(can.Listener):
    """Every frame heard, with its time."""

    def __init__(self):
        self.frames = []
        self.lock = threading.Lock()

    def on_message_received(self, msg):
        with self.lock:
            self.frames.append((time.monotonic(), msg.arbitration_id, bytes(msg.data)))

    def since(self, t0, cob):
        with self.lock:
            return [(t, d) for (t, i, d) in self.frames if t >= t0 and i == cob]


def expect_abort(what, code, fn):
    try:
        fn()
    except SdoAbortedError as e:
        check(e.code == code, f"{what}: abort {e.code:#010x}, expected {code:#010x}")
        return
    check(False, f"{what}: no abort, expected {code:#010x}")


net = canopen.Network()
net.connect(interface="slcan", channel=PATH, bitrate=500000, sleep_after_open=0)
rec = Recorder()
net.notifier.add_listener(rec)


def size_of(var):
    return {0x1: 1, 0x2: 1, 0x3: 2, 0x4: 4, 0x5: 1, 0x6: 2, 0x7: 4, 0x8: 4}.get(var.data_type)


def variables(od):
    for obj in od.values():
        if isinstance(obj, canopen.objectdictionary.ODVariable):
            yield obj
        else:
            for sub in obj.values():
                yield sub


def eds_against_node(node, name):
    """Every object of the EDS answers with its type and access; every object the node
    answers is in the EDS."""
    od = node.object_dictionary
    valid_maps = set()
    for base in (0x1600, 0x1A00):
        for k in range(4):
            cob = node.sdo.upload(base - 0x200 + k, 1)
            if int.from_bytes(cob, "little") & 0x80000000 == 0:
                valid_maps.add(base + k)
    n = 0
    for var in variables(od):
        idx, sub = var.index, var.subindex
        if idx < 0x1000:
            continue  # the dummy entries of [DummyUsage] (data types), not objects
        try:
            data = node.sdo.upload(idx, sub)
        except SdoAbortedError as e:
            check(False, f"{name} {idx:#06x}:{sub} (in the EDS) read: {e.code:#010x}")
        want = size_of(var)
        if want is not None and len(data) != want:
            check(False, f"{name} {idx:#06x}:{sub}: {len(data)} bytes, EDS type {var.data_type:#x} has {want}")
        if var.data_type == 0x9 and data.decode() != var.default:
            check(False, f"{name} {idx:#06x}: {data!r}, EDS default {var.default!r}")
        if "w" in var.access_type:
            if idx in valid_maps:
                expect_abort(f"{name} {idx:#06x}:{sub} rw, refused while the PDO is valid",
                             0x06010000, lambda: node.sdo.download(idx, sub, data))
            else:
                node.sdo.download(idx, sub, data)
        else:
            try:
                node.sdo.download(idx, sub, data)
                check(False, f"{name} {idx:#06x}:{sub} is {var.access_type} in the EDS but took a write")
            except SdoAbortedError as e:
                if e.code != 0x06010002:
                    check(False, f"{name} {idx:#06x}:{sub} ({var.access_type}) write: {e.code:#010x}")
        n += 1
    ok(f"{name}: all {n} EDS entries answer with their size and access")
    ranges = [range(0x1000, 0x1030), range(0x1200, 0x1210), range(0x1400, 0x1410),
              range(0x1600, 0x1610), range(0x1800, 0x1810), range(0x1A00, 0x1A10),
              range(0x2000, 0x2020), range(0x6000, 0x6100), range(0x6200, 0x6210),
              range(0x6500, 0x6520)]
    found = 0
    for r in ranges:
        for idx in r:
            try:
                node.sdo.upload(idx, 0)
            except SdoAbortedError as e:
                if e.code == 0x06020000:
                    continue
                if e.code != 0x06090011:
                    check(False, f"{name} {idx:#06x}:0 read: {e.code:#010x}")
            for sub in range(0, 0x11):
                try:
                    node.sdo.upload(idx, sub)
                except SdoAbortedError as e:
                    if e.code in (0x06090011,):
                        continue
                    check(False, f"{name} {idx:#06x}:{sub} read: {e.code:#010x}")
                found += 1
                inside = idx in od and (isinstance(od[idx], canopen.objectdictionary.ODVariable)
                                        and sub == 0 or sub in od[idx].subindices
                                        if not isinstance(od[idx], canopen.objectdictionary.ODVariable)
                                        else sub == 0)
                if not inside:
                    check(False, f"{name} answers {idx:#06x}:{sub}, which its EDS does not list")
    ok(f"{name}: every one of the {found} objects it answers (scanned) is in its EDS")


def nodes():
    enc = canopen.RemoteNode(ENCODER, f"{EDS}/encoder.eds")
    acc = canopen.RemoteNode(ACCEL, f"{EDS}/accelerometer.eds")
    drv = canopen.RemoteNode(DRIVE, f"{EDS}/drive.eds")
    for n in (enc, acc, drv):
        net.add_node(n)
    net.nmt.state = "PRE-OPERATIONAL"
    time.sleep(0.2)

    # Identity: vendor-ID not 0, distinct nodes.
    ids = []
    for n, name in ((enc, "encoder"), (acc, "accelerometer"), (drv, "drive")):
        vendor = n.sdo[0x1018][1].raw
        ids.append((n.sdo[0x1018][2].raw, n.sdo[0x1018][4].raw))
        check(vendor != 0, f"{name}: 0x1018:01 vendor-ID {vendor:#x}")
    check(len(set(ids)) == 3, f"three distinct (product, serial): {ids}")

    # Segmented upload of 0x1008: the reply is a segmented initiate (bit e clear), segments follow.
    t0 = time.monotonic()
    name = enc.sdo.upload(0x1008, 0).decode()
    replies = rec.since(t0, 0x580 + ENCODER)
    check(name == "ratebench virtual encoder", f"0x1008 reads {name!r}")
    check(len(replies) >= 1 + (len(name) + 6) // 7 and replies[0][1][0] & 0x02 == 0,
          f"0x1008 came segmented: initiate {replies[0][1][0]:#04x}, {len(replies) - 1} segments")

    # pdo.read() on every node.
    for n, name in ((enc, "encoder"), (acc, "accelerometer"), (drv, "drive")):
        n.pdo.read()
        ok(f"{name}: pdo.read()")
    check(enc.tpdo[1].enabled and enc.tpdo[1].cob_id == 0x185 and enc.tpdo[1].trans_type == 1
          and [v.index for v in enc.tpdo[1].map] == [0x6004],
          "encoder TPDO1: 0x185, every SYNC, position value")
    check(drv.rpdo[1].enabled and [v.index for v in drv.rpdo[1].map] == [0x6040, 0x6071, 0x6060],
          "drive RPDO1: controlword, target torque, mode")
    check([v.index for v in drv.tpdo[2].map] == [0x6064, 0x606C], "drive TPDO2: position, velocity")
    check(not enc.tpdo[2].enabled, "encoder TPDO2 not valid")

    # Aborts.
    expect_abort("read 0x1234", 0x06020000, lambda: enc.sdo.upload(0x1234, 0))
    expect_abort("read 0x1018:09", 0x06090011, lambda: enc.sdo.upload(0x1018, 9))
    expect_abort("write 0x1000 (const)", 0x06010002, lambda: enc.sdo.download(0x1000, 0, b"\0\0\0\0"))
    expect_abort("write 0x1008 (const string)", 0x06010002, lambda: enc.sdo.download(0x1008, 0, b"x"))
    expect_abort("write 0x1006 with 2 bytes", 0x06070013, lambda: enc.sdo.download(0x1006, 0, b"\0\0"))
    expect_abort("write 0x1017 with 4 bytes", 0x06070012, lambda: enc.sdo.download(0x1017, 0, b"\0\0\0\0"))
    u32 = lambda v: v.to_bytes(4, "little")
    expect_abort("0x1A00:01 while TPDO1 is valid", 0x06010000, lambda: enc.sdo.download(0x1A00, 1, u32(0x60040020)))
    expect_abort("0x1A00:00 while TPDO1 is valid", 0x06010000, lambda: enc.sdo.download(0x1A00, 0, b"\0"))
    expect_abort("TPDO1 COB-ID changed while valid", 0x06090030, lambda: enc.sdo.download(0x1800, 1, u32(0x40000186)))
    expect_abort("TPDO1 COB-ID with 29-bit flag", 0x06090030, lambda: enc.sdo.download(0x1800, 1, u32(0xE0000185)))
    expect_abort("TPDO1 COB-ID on an SDO id", 0x06090030, lambda: enc.sdo.download(0x1801, 1, u32(0x00000605)))
    expect_abort("TPDO1 transmission type 245", 0x06090030, lambda: enc.sdo.download(0x1800, 2, b"\xf5"))
    expect_abort("RPDO1 transmission type 252", 0x06090030, lambda: enc.sdo.download(0x1400, 2, b"\xfc"))
    enc.sdo.download(0x1800, 1, u32(0xC0000185))  # disable TPDO1
    expect_abort("0x1A00:01 while 0x1A00:00 is not 0", 0x06010000, lambda: enc.sdo.download(0x1A00, 1, u32(0x60040020)))
    enc.sdo.download(0x1A00, 0, b"\0")
    expect_abort("map 0x7777 (no such object)", 0x06020000, lambda: enc.sdo.download(0x1A00, 1, u32(0x77770020)))
    expect_abort("map 0x6001 (not mappable)", 0x06040041, lambda: enc.sdo.download(0x1A00, 1, u32(0x60010020)))
    expect_abort("map 0x6004 with 16 bits", 0x06040041, lambda: enc.sdo.download(0x1A00, 1, u32(0x60040010)))
    enc.sdo.download(0x1A00, 1, u32(0x60040020))
    enc.sdo.download(0x1A00, 2, u32(0x60040020))
    enc.sdo.download(0x1A00, 3, u32(0x60300110))
    expect_abort("3 entries, 80 bits", 0x06040042, lambda: enc.sdo.download(0x1A00, 0, b"\x03"))
    expect_abort("9 entries", 0x06040042, lambda: enc.sdo.download(0x1A00, 0, b"\x09"))
    expect_abort("count over an empty entry", 0x06040041, lambda: (enc.sdo.download(0x1A00, 3, u32(0)), enc.sdo.download(0x1A00, 4, u32(0)), enc.sdo.download(0x1A00, 0, b"\x04")))
    expect_abort("drive mode 3 (not supported)", 0x06090030, lambda: drv.sdo.download(0x6060, 0, b"\x03"))
    expect_abort("drive 0x6007 = 5", 0x06090030, lambda: drv.sdo.download(0x6007, 0, b"\x05\x00"))
    drv.sdo.download(0x1016, 1, u32(0x007F012C))
    expect_abort("0x1016: a second entry for node 127", 0x06040043, lambda: drv.sdo.download(0x1016, 2, u32(0x007F0190)))
    drv.sdo.download(0x1016, 1, u32(0))
    try:
        s = enc.sdo.open(0x1008, 0, "rb", block_transfer=True)
        s.read()
        check(False, "block upload of 0x1008: no abort")
    except SdoAbortedError as e:
        check(e.code == 0x05040001, f"block upload refused: abort {e.code:#010x}, expected 0x05040001")

    # EDS against each node (TPDO1 of the encoder is disabled now: its mapping is writable).
    enc.sdo.download(0x1A00, 1, u32(0x60040020))
    enc.sdo.download(0x1A00, 0, b"\x01")
    enc.sdo.download(0x1800, 1, u32(0x40000185))
    for n, name in ((enc, "encoder"), (acc, "accelerometer"), (drv, "drive")):
        eds_against_node(n, name)

    # Remap + save: encoder TPDO1 = speed then position; accelerometer TPDO1 = centripetal only.
    enc.tpdo.read()
    t1 = enc.tpdo[1]
    t1.clear()
    t1.add_variable(0x6030, 1)
    t1.add_variable(0x6004)
    t1.trans_type = 1
    t1.enabled = True
    t1.save()
    acc.tpdo.read()
    a1 = acc.tpdo[1]
    a1.clear()
    a1.add_variable(0x2000, 2)
    a1.trans_type = 2
    a1.enabled = True
    a1.save()
    check(enc.sdo.upload(0x1A00, 0) == b"\x02" and enc.sdo.upload(0x1A00, 1) == u32(0x60300110),
          "encoder 0x1A00 reads the new mapping")
    net.nmt.state = "OPERATIONAL"
    t0 = time.monotonic()
    net.sync.start(0.01)
    time.sleep(1.0)
    net.sync.stop()
    time.sleep(0.1)
    e = rec.since(t0, 0x185)
    a = rec.since(t0, 0x186)
    check(len(e) >= 50 and all(len(d) == 6 for _, d in e), f"encoder TPDO1: {len(e)} frames of 6 bytes")
    check(t1.timestamp is not None and t1.timestamp > 0, "python received the remapped TPDO1")
    pos = int.from_bytes(e[-1][1][2:6], "little")
    check(pos == t1[1].raw, f"position from bytes 2..6 = {pos} = canopen's {t1[1].raw}")
    check(20 <= len(a) <= len(e) // 2 + 2 and all(len(d) == 4 for _, d in a),
          f"accelerometer TPDO1: {len(a)} frames of 4 bytes, every 2nd SYNC")
    g = a1[0].raw
    import struct
    last = struct.unpack("<f", a[-1][1])[0]
    check(abs(g) < 0.05 and abs(last) < 0.05,
          f"centripetal reading {g} g (REAL32; the table is at rest), last frame {last} g")
    net.nmt.state = "RESET COMMUNICATION"
    time.sleep(0.3)
    net.nmt.state = "PRE-OPERATIONAL"
    check(enc.sdo.upload(0x1A00, 0) == b"\x01", "a reset communication restores the default mapping")


def drive():
    drv = canopen.BaseNode402(DRIVE, f"{EDS}/drive.eds")
    net.add_node(drv)
    drv.nmt.state = "PRE-OPERATIONAL"
    time.sleep(0.2)
    drv.setup_402_state_machine()
    ok("setup_402_state_machine() on its default path (read_pdos=True)")
    for v in drv.rpdo[1].map:
        v.raw = {0x6040: 0, 0x6071: 0, 0x6060: 10}[v.index]
    drv.nmt.state = "OPERATIONAL"
    net.sync.start(0.01)
    drv.rpdo[1].start(0.01)
    time.sleep(0.3)
    check(drv.op_mode == "CYCLIC SYNCHRONOUS TORQUE", f"op_mode reads {drv.op_mode}")
    drv.op_mode = "CYCLIC SYNCHRONOUS VELOCITY"
    check(drv.op_mode == "CYCLIC SYNCHRONOUS VELOCITY", "op_mode set to CSV")
    drv.op_mode = "CYCLIC SYNCHRONOUS TORQUE"
    check(drv.op_mode == "CYCLIC SYNCHRONOUS TORQUE", "op_mode set back to CST")
    try:
        drv.op_mode = "PROFILED POSITION"
        check(False, "op_mode PROFILED POSITION accepted")
    except TypeError:
        ok("op_mode PROFILED POSITION refused (0x6502 says CSV and CST only)")
    drv.state = "OPERATION ENABLED"
    check(drv.state == "OPERATION ENABLED", "operation enabled")
    drv.rpdo[1][0x6071].raw = 100
    time.sleep(1.0)
    sw = drv.statusword
    vel = drv.tpdo_values[0x606C]
    check(sw & (1 << 12) != 0, f"following a torque target in CST: statusword {sw:#06x} has bit 12")
    check(90 <= drv.tpdo_values[0x6077] <= 110, f"torque actual {drv.tpdo_values[0x6077]} per mille")
    check(vel > 50, f"the table turns: {vel} mrad/s")
    drv.state = "QUICK STOP ACTIVE"
    check(drv.state == "QUICK STOP ACTIVE", "quick stop active")
    check(drv.statusword & (1 << 12) == 0, "bit 12 clear in quick stop")
    deadline = time.monotonic() + 5
    while abs(drv.tpdo_values[0x606C]) > 5 and time.monotonic() < deadline:
        drv.check_statusword()
    check(abs(drv.tpdo_values[0x606C]) <= 5, f"stopped: {drv.tpdo_values[0x606C]} mrad/s")
    drv.rpdo[1][0x6071].raw = 0
    drv.state = "SWITCH ON DISABLED"
    print("ready-for-fault", flush=True)
    check(drv.emcy.wait(0x2310, timeout=30) is not None, "EMCY 0x2310 from the scheduled fault")
    drv.check_statusword()
    time.sleep(0.1)
    check(drv.state == "FAULT", f"state {drv.state}")
    check(len(drv.emcy.active) == 1, f"emcy.active {drv.emcy.active}")
    check(drv.sdo[0x1001].raw == 0x03 and drv.sdo[0x603F].raw == 0x2310,
          "0x1001 = 0x03 (generic, current) and 0x603F = 0x2310 in fault")
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        try:
            drv.reset_from_fault()
            if drv.state == "OPERATION ENABLED":
                break
        except RuntimeError:
            pass
        time.sleep(0.2)
    check(drv.state == "OPERATION ENABLED", f"fault reset once cleared, then {drv.state}")
    check(drv.emcy.active == [], "emcy.active empty after the reset")
    check(any(e.code == 0 for e in drv.emcy.log), "EMCY 0x0000 sent at the reset")
    check(drv.sdo[0x1001].raw == 0 and drv.sdo[0x603F].raw == 0, "0x1001 and 0x603F are 0")
    drv.state = "SWITCH ON DISABLED"
    drv.rpdo[1].stop()
    net.sync.stop()


try:
    {"nodes": nodes, "drive": drive}[MODE]()
    print("done", flush=True)
finally:
    net.disconnect()
