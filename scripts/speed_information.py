#!/usr/bin/env python3
"""How much speed information a lone bogie's quasi-static peaks carry, from their own scatter.

For every healthy yield bogie cached by the `axle_yield` harness (FLATD_YIELD_HEALTHY=1; the
channels in FLATD_YIELD_CACHE, default /tmp/flatd-items), this re-does the DSP's speed estimate
in numpy at the *true* speed's scale: decimate to 800 Hz, low-pass (4-pole Butterworth,
zero phase) at 0.6 v / bay, find the two axles in the train-frame stack, take each sensor's
peak time by a parabola through the top three samples, and fit one slowness with a time origin
per axle to the 12 peak times (the DSP's pooled peak-time speed). Per speed band it prints the
RMS speed error against the truth, and the error that the peak times' own scatter about the
fit predicts (sigma_t / sqrt(sum (u - u_axle)^2) / slowness): when the two agree, the speed is
as good as the peaks allow, and only more axles, a longer sensor span or less noise can improve
it. The sensor positions are the example site's (2.1, 2.7, 3.3 m on each rail).

    FLATD_YIELD_SEED=1 FLATD_YIELD_HEALTHY=1 cargo test --release -p flatd-offline --lib \\
        axle_yield -- --ignored --nocapture      # simulates and caches the 100 bogies (~7 min)
    python3 scripts/speed_information.py 1      # numpy and scipy; a few seconds
"""

import json
import os
import sys

import numpy as np
from scipy import signal

FS = 25600.0
D = 32
FSD = FS / D
X = np.array([2.1, 2.7, 3.3, 2.1, 2.7, 3.3])
BAY = 0.6
BANDS = [(20, 40), (40, 60), (60, 80), (80, 100), (100, 121)]


def load(cache, seed, item):
    base = os.path.join(cache, f"s{seed}-h1-{item}")
    with open(base + ".json", encoding="utf-8") as f:
        v, _wheels = json.load(f)
    a = np.fromfile(base + ".f32", dtype="<f4").reshape(6, -1).astype(float)
    return v, a


def quasi_static(a, v):
    n = a.shape[1] // D * D
    aa = signal.sosfiltfilt(signal.butter(8, 200 / (FS / 2), output="sos"), a[:, :n], axis=1)[:, ::D]
    aa -= np.median(aa, axis=1, keepdims=True)
    sos = signal.butter(4, 0.6 * v / BAY / (FSD / 2), output="sos")
    return -signal.sosfiltfilt(sos, aa, axis=1)  # the signature's polarity on this site


def axle_peaks(y, v):
    t = np.arange(y.shape[1]) / FSD
    st = np.mean([np.interp(t + (X[c] - 2.7) / v, t, y[c]) for c in range(6)], axis=0)
    m = int(1.2 / v * FSD) + 5
    st[:m] = -np.inf
    st[-m:] = -np.inf
    pk, _ = signal.find_peaks(st, distance=int(1.0 / v * FSD))
    return sorted(pk[np.argsort(st[pk])[-2:]])


def main() -> int:
    seed = int(sys.argv[1]) if len(sys.argv) > 1 else 1
    cache = os.environ.get("FLATD_YIELD_CACHE", "/tmp/flatd-items")
    rows = []
    for item in range(100):
        try:
            v, a = load(cache, seed, item)
        except FileNotFoundError:
            continue
        y = quasi_static(a, v)
        pk = axle_peaks(y, v)
        u, t, g = [], [], []
        for axle, k in enumerate(pk):
            for c in range(6):
                kc = k + (X[c] - 2.7) / v * FSD
                w = int(0.2 / v * FSD)
                lo, hi = int(kc - w), int(kc + w)
                j = lo + int(np.argmax(y[c, lo:hi + 1]))
                if j in (lo, hi):
                    continue
                p, q, r = y[c, j - 1:j + 2]
                den = p - 2 * q + r
                dk = 0.5 * (p - r) / den if den < 0 else 0.0
                u.append(X[c])
                t.append((j + dk) / FSD)
                g.append(axle)
        u, t, g = np.array(u), np.array(t), np.array(g)
        uc, tc = u.copy(), t.copy()
        for axle in set(g):
            m = g == axle
            uc[m] -= u[m].mean()
            tc[m] -= t[m].mean()
        s = np.sum(uc * tc) / np.sum(uc * uc)
        res = tc - s * uc
        sig_t = np.sqrt(np.sum(res * res) / (len(t) - len(set(g)) - 1))
        rows.append((v * 3.6, 100 * (1 / s / v - 1), 100 * sig_t / np.sqrt(np.sum(uc * uc)) / s, 1e3 * sig_t))
    if not rows:
        print(f"no cached healthy bogies of seed {seed} in {cache}", file=sys.stderr)
        return 1
    r = np.array(rows)
    print(f"seed {seed}: {len(r)} healthy bogies")
    print("speed band | bogies | speed error RMS | predicted by the peaks' scatter | peak-time scatter (median)")
    for lo, hi in BANDS:
        m = (r[:, 0] >= lo) & (r[:, 0] < hi)
        if m.any():
            print(f"{lo}-{hi} km/h | {int(m.sum())} | {np.sqrt(np.mean(r[m, 1] ** 2)):.2f} % | "
                  f"{np.sqrt(np.mean(r[m, 2] ** 2)):.2f} % | {np.median(r[m, 3]):.1f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
