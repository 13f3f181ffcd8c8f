"""python canopen as the SDO client of ratebench's ObjectDictionary server
(protocol/canopen/tests/sdo_python.rs): expedited, segmented and block transfers, and the
abort codes the server answers with.

argv: <pty path> <node-ID>. Prints one line per check and `RESULT ok` or `RESULT failed`;
exits 0 only if every check held.
"""

import sys

import canopen
from canopen.sdo.exceptions import SdoAbortedError


def main():
    path, nid = sys.argv[1], int(sys.argv[2])
    network = canopen.Network()
    network.connect(interface="slcan", channel=path, bitrate=500000)
    node = canopen.RemoteNode(nid, canopen.ObjectDictionary())
    network.add_node(node)
    node.sdo.RESPONSE_TIMEOUT = 2.0
    failures = 0

    def check(label, ok, detail):
        nonlocal failures
        print(("ok    " if ok else "FAIL  ") + label + ": " + detail, flush=True)
        if not ok:
            failures += 1

    def aborts(label, code, action):
        try:
            action()
        except SdoAbortedError as e:
            check(label, e.code == code, f"aborted with {e.code:#010x}, expected {code:#010x}")
            return
        check(label, False, f"no abort, expected {code:#010x}")

    name = node.sdo.upload(0x1008, 0)
    check("segmented upload 0x1008", name == b"ratebench virtual drive, long name",
          repr(name))
    check("expedited upload 0x1009", node.sdo.upload(0x1009, 0) == b"1.0", "")
    check("segmented upload of an empty 0x100A", node.sdo.upload(0x100A, 0) == b"", "")
    text = b"written by python canopen, segmented"
    node.sdo.download(0x2000, 0, text)
    back = node.sdo.upload(0x2000, 0)
    check("segmented download 0x2000", back == text, repr(back))
    node.sdo.download(0x2003, 0, (0xDEADBEEF).to_bytes(4, "little"), force_segment=True)
    v = int.from_bytes(node.sdo.upload(0x2003, 0), "little")
    check("segmented download of a UNSIGNED32", v == 0xDEADBEEF, hex(v))
    node.sdo.download(0x2003, 0, (7).to_bytes(4, "little"))
    v = int.from_bytes(node.sdo.upload(0x2003, 0), "little")
    check("expedited download of a UNSIGNED32", v == 7, hex(v))
    aborts("write a const string", 0x06010002,
           lambda: node.sdo.download(0x1008, 0, b"another name, segmented"))
    aborts("read a missing object", 0x06020000, lambda: node.sdo.upload(0x3000, 0))
    aborts("read a missing sub-index", 0x06090011, lambda: node.sdo.upload(0x2003, 9))
    aborts("segmented write too long for a UNSIGNED32", 0x06070012,
           lambda: node.sdo.download(0x2003, 0, b"12345"))
    aborts("write a non-visible string", 0x06090030,
           lambda: node.sdo.download(0x2000, 0, b"tab\there and more"))

    def block_upload():
        with node.sdo.open(0x1008, 0, "rb", block_transfer=True) as f:
            f.read()

    def block_download():
        with node.sdo.open(0x2000, 0, "wb", size=20, block_transfer=True) as f:
            f.write(b"x" * 20)

    aborts("block upload refused", 0x05040001, block_upload)
    aborts("block download refused", 0x05040001, block_download)
    # after the refusals the server still serves
    check("serves after the aborts", node.sdo.upload(0x1009, 0) == b"1.0", "")
    network.disconnect()
    print("RESULT " + ("ok" if failures == 0 else "failed"), flush=True)
    sys.exit(0 if failures == 0 else 1)


if __name__ == "__main__":
    main()
