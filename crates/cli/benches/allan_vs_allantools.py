#!/usr/bin/env python3
"""`ratebench allan` against `allantools.oadev` with pandas loading, whole process against whole
process, on the same samples CSV, in one run, with the ratio.

Usage: python3 crates/cli/benches/allan_vs_allantools.py [--rows N] [--bin PATH]

It writes a seeded samples CSV of N rows (10**6 by default) at 1 kHz with every column of the
format (t, gyro, accel_tangential, accel_centripetal, encoder, omega_true; a still table,
values in Python's shortest round-trip form, as ratebench's writer does) to a temporary
folder, then runs, best of three each:
- `ratebench allan --input FILE --channel gyro` (build it first: `cargo build --release -p
  ratebench`; the default binary is target/release/ratebench);
- `python3 -c "import pandas, allantools; ...read_csv...; oadev(gyro, rate, 'freq', 'octave')"`.
It prints the wall time, the CPU time (user + system, all threads) and the peak resident memory
of each process (wait4's ru_utime, ru_stime, ru_maxrss), the ratio, and the load average. On a
loaded machine the wall times swing (ratebench's two reading threads then share cores with
others); the CPU times vary less. Without pandas or allantools it prints `SKIPPED:` for the peer.
Nothing here is run by CI.
"""

import argparse
import os
import random
import subprocess
import sys
import tempfile
import time

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "..", ".."))

PEER = """
import sys
import numpy as np
import pandas as pd
import allantools
df = pd.read_csv(sys.argv[1])
t = df["t"].to_numpy()
y = df["gyro"].to_numpy()
tau0 = (t[-1] - t[0]) / (len(t) - 1)
taus, adev, err, n = allantools.oadev(y, rate=1.0 / tau0, data_type="freq", taus="octave")
print(len(taus), adev[0])
"""


def write_file(path, rows):
    rng = random.Random(15)
    with open(path, "w") as f:
        f.write("t,gyro,accel_tangential,accel_centripetal,encoder,omega_true\n")
        lines = []
        for i in range(rows):
            t = i * 1e-3
            lines.append(
                f"{t!r},{3.6 + 0.02 * rng.gauss(0, 1)!r},{1e-4 * rng.gauss(0, 1)!r},"
                f"{5e-5 * rng.gauss(0, 1)!r},{1.25 + 2e-6 * rng.gauss(0, 1)!r},0.0\n"
            )
            if len(lines) == 10000:
                f.write("".join(lines))
                lines = []
        f.write("".join(lines))


def run(cmd):
    """(wall s, peak RSS MiB, stdout, CPU s) of one process."""
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    out = p.stdout.read()
    err = p.stderr.read()
    _, status, usage = os.wait4(p.pid, 0)
    dt = time.perf_counter() - t0
    p.returncode = os.waitstatus_to_exitcode(status)
    if p.returncode != 0:
        raise RuntimeError(f"{cmd[0]} exited with {p.returncode}: {err.decode()[-400:]}")
    return dt, usage.ru_maxrss / 1024.0, out.decode(), usage.ru_utime + usage.ru_stime


def best(cmd, runs=3):
    """(best wall s, largest peak RSS MiB, stdout, least CPU s) of `runs` runs."""
    results = [run(cmd) for _ in range(runs)]
    return (min(r[0] for r in results), max(r[1] for r in results), results[0][2],
            min(r[3] for r in results))


def load():
    try:
        return " ".join(open("/proc/loadavg").read().split()[:3])
    except OSError:
        return "unknown"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--rows", type=int, default=10**6)
    ap.add_argument("--bin", default=os.path.join(ROOT, "target", "release", "ratebench"))
    args = ap.parse_args()
    if not os.path.exists(args.bin):
        print(f"no binary at {args.bin}: run `cargo build --release -p ratebench` first")
        sys.exit(2)
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "samples.csv")
        write_file(path, args.rows)
        size = os.path.getsize(path) / 2**20
        print(f"samples CSV: {args.rows} rows, {size:.1f} MiB (load {load()})")
        ours, ours_rss, out, ours_cpu = best(
            [args.bin, "allan", "--input", path, "--channel", "gyro"])
        print(f"ratebench allan: {ours * 1e3:.0f} ms, CPU {ours_cpu * 1e3:.0f} ms, peak RSS "
              f"{ours_rss:.1f} MiB")
        try:
            import allantools  # noqa: F401
            import pandas  # noqa: F401
        except ImportError as e:
            print(f"SKIPPED: allantools.oadev with pandas ({e})")
            return
        theirs, theirs_rss, _, theirs_cpu = best([sys.executable, "-c", PEER, path])
        print(f"pandas.read_csv + allantools.oadev: {theirs * 1e3:.0f} ms, CPU "
              f"{theirs_cpu * 1e3:.0f} ms, peak RSS {theirs_rss:.1f} MiB")
        print(f"ratio: ratebench allan is {theirs / ours:.1f}x faster, whole process against "
              f"whole process ({theirs_cpu / ours_cpu:.1f}x less CPU) (load {load()})")


main()
