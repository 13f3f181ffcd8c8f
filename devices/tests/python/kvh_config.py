"""A pyserial session on the virtual KVH 1775's pty, as a terminal user would have it: binary
output in normal mode, configuration mode (=CONFIG,1: the binary output stops), ?BIT, ?DR,
?TEMP, ?BAUD/=BAUD, an unknown command, a new data rate, and back to normal mode (=CONFIG,0:
the output resumes at the new rate).

    python3 kvh_config.py PATH

Prints one line per check ("ok: ..."); exits non-zero with the first failed check.
"""

import sys
import time

import serial

PATH = sys.argv[1]
HEADER_A = bytes([0xFE, 0x81, 0xFF, 0x55])
BIT_HEADER = bytes([0xFE, 0x81, 0x00, 0xAA])


def check(cond, what):
    if not cond:
        print(f"FAILED: {what}", flush=True)
        raise SystemExit(1)
    print(f"ok: {what}", flush=True)


def crc32_mpeg2(data):
    crc = 0xFFFFFFFF
    for b in data:
        crc ^= b << 24
        for _ in range(8):
            crc = ((crc << 1) ^ 0x04C11DB7) if crc & 0x80000000 else (crc << 1)
            crc &= 0xFFFFFFFF
    return crc


def frames_in(data):
    """Format A frames with a good CRC."""
    n, i = 0, 0
    while True:
        i = data.find(HEADER_A, i)
        if i < 0 or i + 36 > len(data):
            return n
        f = data[i:i + 36]
        if crc32_mpeg2(f[:32]) == int.from_bytes(f[32:], "big"):
            n += 1
            i += 36
        else:
            i += 1


def read_for(port, seconds):
    end = time.monotonic() + seconds
    out = bytearray()
    while time.monotonic() < end:
        out += port.read(4096)
    return bytes(out)


port = serial.Serial(PATH, 921600, timeout=0.05)
data = read_for(port, 1.0)
n = frames_in(data)
check(n >= 500, f"normal mode: {n} frames in 1 s (1000 Hz)")

# ?BIT in normal mode: the BIT message follows the next frame.
port.write(b"?bit\r\n")
data = read_for(port, 0.3)
i = data.find(BIT_HEADER)
check(i >= 0 and i + 11 <= len(data), "normal mode ?BIT: a BIT message in the output")
m = data[i:i + 11]
check(sum(m[:10]) % 256 == m[10] and m[4:10] == b"\x7f" * 6, f"BIT {m.hex(' ')}: all passed, checksum good")

# Configuration mode.
port.write(b"=config,1\r\n")
end = time.monotonic() + 2
buf = b""
while b"CONFIG,1\r\n" not in buf and time.monotonic() < end:
    buf += port.read(4096)
check(b"CONFIG,1\r\n" in buf, "=CONFIG,1 answered CONFIG,1")
time.sleep(0.1)
port.reset_input_buffer()
data = read_for(port, 0.5)
check(HEADER_A not in data and len(data) == 0, f"configuration mode: binary output stopped ({len(data)} bytes in 0.5 s)")

port.write(b"?bit\r\n")
m = b""
end = time.monotonic() + 2
while len(m) < 11 and time.monotonic() < end:
    m += port.read(11 - len(m))
check(m[:4] == BIT_HEADER and sum(m[:10]) % 256 == m[10] and m[4:10] == b"\x7f" * 6,
      f"?BIT: {m.hex(' ')} (header FE 81 00 AA, all passed, checksum)")


def reply(line):
    port.write(line.encode() + b"\r\n")
    end = time.monotonic() + 2
    buf = b""
    while b"\r\n" not in buf and time.monotonic() < end:
        buf += port.read(256)
    return buf.split(b"\r\n")[0].decode()


for line, want in [("?dr", "DR,1000"), ("?temp", "TEMP,25.00"), ("?baud", "BAUD,921600"),
                   ("=baud,115200", "BAUD,115200"), ("?BAUD", "BAUD,115200"),
                   ("?config", "CONFIG,1"), ("?foo", "INVALID,?foo"), ("=dr,400", "INVALID,=dr,400"),
                   ("=DR,100", "DR,100"), ("?dr", "DR,100")]:
    got = reply(line)
    check(got == want, f"{line} -> {got!r} (expected {want!r})")

got = reply("=config,0")
check(got == "CONFIG,0", f"=config,0 -> {got!r}")
time.sleep(0.2)
port.reset_input_buffer()
t0 = time.monotonic()
data = read_for(port, 2.0)
dt = time.monotonic() - t0
n = frames_in(data)
check(150 <= n <= 230, f"normal mode again at the new rate: {n} frames in {dt:.2f} s (100 Hz)")
port.close()
print("done", flush=True)
