"""The joint (theta, ln sigma) erf-law ML fit by scipy's Nelder-Mead, for the `joint_vs_scipy`
bench: reads windows (one a line: d, then the samples), fits each from the sample mean and
eq. 32's sigma, and prints the mean time a window (s) and the estimates.

Usage: python3 scipy_joint.py WINDOWS_FILE OUT_FILE
"""

import sys
import time

import numpy as np
from scipy.optimize import minimize
from scipy.special import log_ndtr, ndtr


def neg_ll(p, y, d):
    theta, ln_s = p
    s = np.exp(ln_s)
    e = np.abs(y - theta)
    lo = (e - d) / s
    hi = (e + d) / s
    # ln(Q(lo) - Q(hi)) = ln Q(lo) + ln(1 - Q(hi)/Q(lo)), Q(x) = ndtr(-x).
    lql = log_ndtr(-lo)
    lqu = log_ndtr(-hi)
    return -np.sum(lql + np.log1p(-np.exp(lqu - lql)) - np.log(2 * d))


def main():
    lines = open(sys.argv[1]).read().split("\n")
    windows = []
    for line in lines:
        if line.strip():
            v = np.array([float(x) for x in line.split(",")])
            windows.append((v[0], v[1:]))
    out = []
    t0 = time.perf_counter()
    for d, y in windows:
        m = y.mean()
        var = y.var()
        s0 = np.sqrt(max(var - d * d / 3.0, 0.01 * var))
        r = minimize(neg_ll, [m, np.log(s0)], args=(y, d), method="Nelder-Mead")
        out.append((float(r.x[0]), float(np.exp(r.x[1]))))
    dt = float((time.perf_counter() - t0) / len(windows))
    ndtr(0.0)
    with open(sys.argv[2], "w") as f:
        f.write(f"{dt!r}\n")
        for theta, s in out:
            f.write(f"{theta!r},{s!r}\n")


main()
