#!/usr/bin/env python3
"""Peer check of flatd's Gaussian process against scikit-learn's GaussianProcessRegressor.

1. `cargo run --release -p flatd-model --example peer_export -- DIR` writes DIR/train.csv,
   DIR/test.csv and DIR/flatd.json (flatd's fitted hyperparameters in raw input units, its
   predictions, RMSE and timings).
2. `python3 benches/gp_peer.py DIR` rebuilds the same kernel in scikit-learn with flatd's
   hyperparameters (optimizer=None), checks that mean and standard deviation agree to 1e-6
   relative, then lets scikit-learn fit its own hyperparameters and reports both RMSEs and times.
   Both fits use flatd's output transform from flatd.json: with `log_offset` the GP models
   z = ln(y - offset) and the prediction is transformed back as flatd does (mean = the median
   offset + exp(m), std = the log-normal's exp(m + s^2/2) sqrt(exp(s^2) - 1)); with
   `log_offset_physics` z = ln(y - offset) - ln(1 + S / L - offset), S and L the columns
   flatd.json names (`physics`), added back before the same back-transform.

Needs: pip install numpy scipy scikit-learn
Exit status 1 if the fixed-hyperparameter predictions disagree beyond 1e-6 relative.
"""
import json
import sys
import time

import numpy as np
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF, ConstantKernel, Matern, WhiteKernel


def load_csv(path):
    data = np.loadtxt(path, delimiter=",", skiprows=1)
    return data[:, :-1], data[:, -1]


def base_kernel(name, length_scales, bounds="fixed"):
    if name == "matern52":
        return Matern(length_scale=length_scales, nu=2.5, length_scale_bounds=bounds)
    if name == "squared_exponential":
        return RBF(length_scale=length_scales, length_scale_bounds=bounds)
    raise SystemExit(f"unknown kernel {name}")


def transform(fl):
    """(forward, back) of flatd's output transform: forward(y, x) gives the GP's label,
    back(m, s, x) maps its mean and std at inputs x to (mean, std) of the load ratio."""
    t = fl.get("output_transform", {"kind": "identity"})
    if t["kind"] == "identity":
        return (lambda y, x: y), (lambda m, s, x: (m, s))
    if t["kind"] in ("log_offset", "log_offset_physics"):
        off = t["offset"]
        if t["kind"] == "log_offset_physics":
            p = fl["physics"]

            def shift(x):
                s = np.exp(x[:, p["strike"]]) if p["strike_is_log"] else np.maximum(x[:, p["strike"]], 0.0)
                return np.log(1.0 + s / x[:, p["load"]] - off)
        else:

            def shift(x):
                return np.zeros(len(x))

        def fwd(y, x):
            if np.any(y <= off):
                raise SystemExit(f"a label is not above the log offset {off}")
            return np.log(y - off) - shift(x)

        def back(m, s, x):
            m = m + shift(x)
            return off + np.exp(m), np.exp(m + 0.5 * s * s) * np.sqrt(np.expm1(s * s))

        return fwd, back
    raise SystemExit(f"unknown output transform {t}")


def main():
    if len(sys.argv) != 2:
        raise SystemExit(__doc__)
    d = sys.argv[1]
    x, y = load_csv(f"{d}/train.csv")
    xt, yt = load_csv(f"{d}/test.csv")
    fl = json.load(open(f"{d}/flatd.json"))
    fwd, back = transform(fl)
    z = fwd(y, x)

    # 1. Same hyperparameters. scikit-learn's normalize_y standardises y with the population
    # std, as flatd does; flatd standardises x, so its length scales are given in raw units.
    kernel = (
        ConstantKernel(fl["signal_variance"], constant_value_bounds="fixed")
        * base_kernel(fl["kernel"], np.array(fl["length_scales_raw"]))
        + WhiteKernel(fl["noise_variance"], noise_level_bounds="fixed")
    )
    gp = GaussianProcessRegressor(kernel=kernel, optimizer=None, normalize_y=True, alpha=0.0)
    gp.fit(x, z)
    mean, std = back(*gp.predict(xt, return_std=True), xt)
    fm, fs = np.array(fl["mean"]), np.array(fl["std"])
    rel_mean = float(np.max(np.abs(mean - fm) / np.abs(mean)))
    rel_std = float(np.max(np.abs(std - fs) / np.abs(std)))
    ok = rel_mean <= 1e-6 and rel_std <= 1e-6

    # 2. scikit-learn fits its own hyperparameters (L-BFGS-B, 5 restarts).
    nd = x.shape[1]
    k2 = (
        ConstantKernel(1.0, (1e-3, 1e2)) * base_kernel(fl["kernel"], np.std(x, axis=0), (1e-2, 1e5))
        + WhiteKernel(1e-2, (1e-7, 1.0))
    )
    gp2 = GaussianProcessRegressor(kernel=k2, normalize_y=True, alpha=0.0, n_restarts_optimizer=5, random_state=0)
    t0 = time.perf_counter()
    gp2.fit(x, z)
    train_s = time.perf_counter() - t0
    t1 = time.perf_counter()
    m2 = np.array([back(*gp2.predict(xt[i : i + 1], return_std=True), xt[i : i + 1])[0][0] for i in range(len(xt))])
    pred_s = (time.perf_counter() - t1) / len(xt)
    rmse2 = float(np.sqrt(np.mean((m2 - yt) ** 2)))

    out = {
        "n_train": int(len(y)),
        "n_test": int(len(yt)),
        "inputs": nd,
        "kernel": fl["kernel"],
        "output_transform": fl.get("output_transform", {"kind": "identity"}),
        "same_hyperparameters": {"max_rel_diff_mean": rel_mean, "max_rel_diff_std": rel_std, "agree_1e-6": ok},
        "flatd": {
            "rmse": fl["rmse"],
            "train_time_s": fl["train_time_s"],
            "predict_time_s_per_row": fl["predict_time_s_per_row"],
            "lml": fl["lml"],
        },
        "sklearn": {
            "rmse": rmse2,
            "train_time_s": train_s,
            "predict_time_s_per_row": pred_s,
            "lml": float(gp2.log_marginal_likelihood_value_),
            "kernel": str(gp2.kernel_),
        },
    }
    print(json.dumps(out, indent=2))
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
