#!/usr/bin/env python3
"""Peer for the `vs_python_can` bench: reads a candump log with python-can's
CanutilsLogReader and prints `<messages> <seconds>` (the iteration only, not the
interpreter's start-up). Exit code 3 when python-can is not installed."""
import sys
import time

try:
    from can.io.canutils import CanutilsLogReader
except ImportError:
    print("python-can is not installed (pip install python-can)", file=sys.stderr)
    sys.exit(3)


def main() -> None:
    path = sys.argv[1]
    t0 = time.perf_counter()
    n = 0
    for _msg in CanutilsLogReader(path):
        n += 1
    dt = time.perf_counter() - t0
    print(n, dt)


if __name__ == "__main__":
    main()
