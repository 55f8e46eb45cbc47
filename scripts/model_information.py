#!/usr/bin/env python3
"""How much the load ratio can be learned from what: the information check of docs/model.md.

Fits scikit-learn's GaussianProcessRegressor (ARD Matern 5/2 times a constant, plus white noise:
the kernel of `flatd train`) on the impact rows of a training data set and reports the held-out
RMSE for several input sets:

- the model's inputs (logs of the corrected features, the DSP's speed and load), and the raw
  features instead of the corrected ones;
- the model's inputs plus the true flat (shape, depth, length), which the site cannot measure:
  how much of the error is the features not resolving the flat;
- the truth alone (flat shape, depth, length, true speed, true load, and the impact's place in
  its sleeper bay): the floor that strike-to-strike variation (roughness, bay position) leaves
  for any estimate made from the flat and its operating conditions;
- a learning curve (random subsets of the training rows) for the model's inputs and for the
  truth, to tell a data limit from an information limit.

Usage (data sets from the README commands):

    python3 scripts/model_information.py target/datasets/train-s1.jsonl target/datasets/heldout-s2.jsonl

Needs numpy and scikit-learn (scripts/requirements-test.txt). Prints one line per input set.
Not part of the test suite: it is an analysis, about a minute on two cores.
"""
import json
import random
import sys
import warnings

import numpy as np
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import ConstantKernel, Matern, WhiteKernel

FEATURES = ("peak_mps2", "rms_mps2", "rms_pp1_mps2", "rms_pp2_mps2")
BAY_M = 0.6  # the example site's sleeper spacing


def impact_rows(path):
    with open(path) as f:
        rows = [json.loads(line) for line in f][1:]
    return [r for r in rows if r.get("impact_detected") and r["flat"] is not None]


def inputs(r, parts):
    v = []
    for p in parts:
        if p in ("corrected", "raw"):
            f = r["corrected_features"] if p == "corrected" else r["features"]
            v += [np.log(max(f[k], 1e-3)) for k in FEATURES]
            v += [r.get("speed_est_mps", r["speed_mps"]), r.get("static_load_est_n", r["static_load_n"])]
        elif p == "flat":
            shape = r["flat"]["shape"]
            v += [float(shape == "new"), float(shape == "rounded"), r["flat_depth_m"], r["flat"]["length_m"]]
        elif p == "conditions":
            v += [r["speed_mps"], r["static_load_n"]]
        elif p == "bay":
            ph = 2 * np.pi * r["impact_position_m"] / BAY_M
            v += [np.cos(ph), np.sin(ph)]
        else:
            raise ValueError(p)
    return v


def heldout_rmse(train, test, parts, seed=0):
    xtr = np.array([inputs(r, parts) for r in train], float)
    xte = np.array([inputs(r, parts) for r in test], float)
    ytr = np.array([r["load_ratio"] for r in train])
    yte = np.array([r["load_ratio"] for r in test])
    mu, sd = xtr.mean(0), xtr.std(0) + 1e-12
    xtr, xte = (xtr - mu) / sd, (xte - mu) / sd
    ym, ys = ytr.mean(), ytr.std()
    kernel = ConstantKernel(1.0) * Matern(
        length_scale=np.ones(xtr.shape[1]), nu=2.5, length_scale_bounds=(1e-2, 1e3)
    ) + WhiteKernel(0.1, (1e-7, 1.0))
    gp = GaussianProcessRegressor(kernel, n_restarts_optimizer=1, random_state=seed)
    gp.fit(xtr, (ytr - ym) / ys)
    err = gp.predict(xte) * ys + ym - yte
    return float(np.sqrt((err**2).mean()))


def main():
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    warnings.filterwarnings("ignore")  # scikit-learn's bound warnings
    train, test = impact_rows(sys.argv[1]), impact_rows(sys.argv[2])
    print(f"impact rows: {len(train)} training, {len(test)} held-out; held-out label std "
          f"{np.std([r['load_ratio'] for r in test]):.3f}")
    sets = [
        ("model inputs (corrected features, DSP speed and load)", ["corrected"]),
        ("raw features instead of corrected", ["raw"]),
        ("model inputs + true flat (shape, depth, length)", ["corrected", "flat"]),
        ("truth: flat + true speed and load", ["flat", "conditions"]),
        ("truth + impact place in its bay", ["flat", "conditions", "bay"]),
    ]
    for name, parts in sets:
        print(f"{heldout_rmse(train, test, parts):.3f}  {name}", flush=True)
    for name, parts in [("model inputs", ["corrected"]), ("truth + bay", ["flat", "conditions", "bay"])]:
        curve = []
        for n in (100, 200, len(train)):
            random.seed(1)
            sub = random.sample(train, n) if n < len(train) else train
            curve.append(f"{n}: {heldout_rmse(sub, test, parts):.3f}")
        print(f"learning curve, {name}: " + ", ".join(curve), flush=True)


if __name__ == "__main__":
    main()
