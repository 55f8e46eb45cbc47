#!/usr/bin/env python3
"""Would other bands of the rail acceleration tell the load ratio better? (docs/model.md)

Reads the twin bogies cached by the `axle_yield` harness (seeds 1 and 2, items 0..100, both
wheels of one axle flat) and their per-strike truth from `strike_truth_dump`:

    FLATD_YIELD_SEED=1 cargo test --release -p flatd-offline --lib axle_yield -- --ignored
    FLATD_YIELD_SEED=2 cargo test --release -p flatd-offline --lib axle_yield -- --ignored
    FLATD_YIELD_SEED=1 cargo test --release -p flatd-offline --lib strike_truth_dump -- --ignored
    FLATD_YIELD_SEED=2 cargo test --release -p flatd-offline --lib strike_truth_dump -- --ignored
    python3 scripts/band_information.py [/tmp/flatd-items]

For each flat wheel it takes the strike with the largest acceleration on its rail's sensors,
labels it with that strike's peak contact force over the static load, and computes on each of
the three sensors, over the DSP's window (2 ms before to 25 ms after, zero-phase order-2
Butterworth bands with 12 ms padding): the four product features (peak, RMS, RMS around the
two pinned-pinned frequencies, 1050 and 2800 Hz +-15 %) and candidates: RMS in 100-500 Hz,
500-900 Hz, 3.3-5 kHz, 5-8 kHz, and the width of the envelope over half its maximum. The
features are averaged over the sensors that did not clip (all three when every one did).
A GP (scikit-learn, ARD Matern 5/2 + white noise) on the logs, the true speed, and the true
impact position (x and its phase in the 0.6 m bay: the DSP measures it to about 5 cm) is
trained on one seed and tested on the other, both ways; the mean of the two RMSEs is printed.
"""
import json
import sys
import warnings

import numpy as np
from scipy.signal import butter, sosfiltfilt
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import ConstantKernel, Matern, WhiteKernel

FS = 25600.0
RANGE = 4903.0  # the example site's +-500 g
BAY_M = 0.6
BANDS = {
    "pp1": (1050 * 0.85, 1050 * 1.15),
    "pp2": (2800 * 0.85, 2800 * 1.15),
    "lo": (100, 500),
    "mid": (500, 900),
    "hi1": (3300, 5000),
    "hi2": (5000, 8000),
}
SOS = {k: butter(2, v, btype="band", fs=FS, output="sos") for k, v in BANDS.items()}
PAD = int(0.012 * FS)


def features(seg):
    core = seg[PAD : len(seg) - PAD]
    f = {"peak": np.abs(core).max(), "rms": np.sqrt((core**2).mean())}
    for k, s in SOS.items():
        y = sosfiltfilt(s, seg)[PAD : len(seg) - PAD]
        f[k] = np.sqrt((y**2).mean())
    env = np.abs(core)
    idx = np.where(env >= 0.5 * env.max())[0]
    f["width"] = (idx[-1] - idx[0] + 1) / FS
    return f


def rows_of(cache):
    rows = []
    for seed in (1, 2):
        for item in range(100):
            base = f"{cache}/s{seed}-{item}"
            try:
                v, wheels = json.load(open(base + ".json"))
                truth = json.load(open(base + ".strikes.json"))
                raw = np.fromfile(base + ".f32", dtype="<f4")
            except FileNotFoundError:
                continue
            n = len(raw) // 6
            ch = raw.reshape(6, n).astype(float)
            for wi, (_axle, left, flat, _ratio, strikes) in enumerate(wheels):
                if not flat or not strikes:
                    continue
                cs = (0, 1, 2) if left else (3, 4, 5)
                best = None
                for t in strikes:
                    i = int(round(t * 1e-9 * FS))
                    a, b = i - int(0.001 * FS), i + int(0.005 * FS)
                    if a < 0 or b > n:
                        continue
                    m = max(np.abs(ch[c][a:b]).max() for c in cs)
                    if best is None or m > best[0]:
                        best = (m, i, t)
                if best is None:
                    continue
                _, i, t = best
                j0, j1 = i - int(0.002 * FS) - PAD, i + int(0.025 * FS) + PAD
                if j0 < 0 or j1 > n:
                    continue
                load, flat_spec, impacts = truth[wi]
                imp = min(impacts, key=lambda q: abs(q[0] - t))
                per = [(features(ch[c][j0:j1]), bool(np.abs(ch[c][j0:j1]).max() >= RANGE * 0.999)) for c in cs]
                rows.append(
                    dict(seed=seed, v=v, ratio=imp[2] / load, x=imp[1], shape=flat_spec[0], length=flat_spec[1], per=per)
                )
    return rows


def inputs(r, keys, truth_flat):
    used = [f for f, sat in r["per"] if not sat] or [f for f, _ in r["per"]]
    v = []
    for k in keys:
        m = np.mean([f[k] for f in used])
        v.append(m * 1e3 if k == "width" else np.log(max(m, 1e-3)))
    ph = 2 * np.pi * r["x"] / BAY_M
    v += [r["v"], r["x"], np.cos(ph), np.sin(ph)]
    if truth_flat:
        v += [float(r["shape"] == "New"), float(r["shape"] == "Rounded"), r["length"]]
    return v


def cross_rmse(rows, keys, truth_flat=False):
    out = []
    for a, b in ((1, 2), (2, 1)):
        tr = [r for r in rows if r["seed"] == a]
        te = [r for r in rows if r["seed"] == b]
        xtr = np.array([inputs(r, keys, truth_flat) for r in tr])
        xte = np.array([inputs(r, keys, truth_flat) for r in te])
        ytr = np.array([r["ratio"] for r in tr])
        yte = np.array([r["ratio"] for r in te])
        mu, sd = xtr.mean(0), xtr.std(0) + 1e-12
        xtr, xte = (xtr - mu) / sd, (xte - mu) / sd
        ym, ys = ytr.mean(), ytr.std()
        kernel = ConstantKernel(1.0) * Matern(
            length_scale=np.ones(xtr.shape[1]), nu=2.5, length_scale_bounds=(1e-2, 1e3)
        ) + WhiteKernel(0.1, (1e-7, 1.0))
        gp = GaussianProcessRegressor(kernel, random_state=0).fit(xtr, (ytr - ym) / ys)
        err = gp.predict(xte) * ys + ym - yte
        out.append(np.sqrt((err**2).mean()))
    return float(np.mean(out))


def main():
    warnings.filterwarnings("ignore")
    cache = sys.argv[1] if len(sys.argv) > 1 else "/tmp/flatd-items"
    rows = rows_of(cache)
    if not rows:
        sys.exit(__doc__)
    nsat = np.bincount([sum(s for _, s in r["per"]) for r in rows], minlength=4)
    print(f"{len(rows)} flat wheels; clipped sensors per wheel 0/1/2/3: {[int(k) for k in nsat]}; "
          f"label std {np.std([r['ratio'] for r in rows]):.3f}")
    base = ["peak", "rms", "pp1", "pp2"]
    for name, keys in [
        ("product features", base),
        ("+ 100-500 Hz", base + ["lo"]),
        ("+ 500-900 Hz", base + ["mid"]),
        ("+ 3.3-5 kHz", base + ["hi1"]),
        ("+ 5-8 kHz", base + ["hi2"]),
        ("+ envelope width", base + ["width"]),
        ("+ all of these", base + ["lo", "mid", "hi1", "hi2", "width"]),
    ]:
        print(f"{cross_rmse(rows, keys):.3f}  {name}", flush=True)
    print(f"{cross_rmse(rows, base, truth_flat=True):.3f}  product features + true flat shape and length")


if __name__ == "__main__":
    main()
