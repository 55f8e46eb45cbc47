#!/usr/bin/env python3
"""Side-by-side peer of benches/dsp.rs: the same DSP pipeline written with numpy/scipy.

Generates a synthetic passage like flatd_dsp::synth (two cars, 8 axles, 20 m/s, six channels at
25.6 kHz, 9 s, two flat impacts), then times the pipeline of flatd_dsp::Analyzer:

  ingest      third-order CIC decimation to 800 Hz, first-difference energy envelope per block
  axles       zero-phase Butterworth low-pass of the decimated means (sosfiltfilt), speed and
              direction by cross-correlation of the outer sensors, peak picking, clustering
  impacts     burst statistic against a local background, attribution by the energy pattern
  features    peak, RMS, and RMS after zero-phase pinned-pinned band-passes per sensor and wheel

and prints the time per stage, the real-time factor, and the ratio to the Rust bench when its
criterion estimate is found (CARGO_TARGET_DIR/criterion/dsp/whole_recording_push_finish).

Usage: python3 benches/dsp_peer.py [--target-dir /work/target-dsp]
"""
import argparse
import json
import os
import time

import numpy as np
from scipy import signal

FS = 25600.0
D = 32
FSD = FS / D
SENSOR_X = np.array([2.1, 2.7, 3.3, 2.1, 2.7, 3.3])
RAILS = [[0, 1, 2], [3, 4, 5]]
PP = (1050.0, 2780.0)


def synth(seed=1, v=20.0, dur=9.0):
    rng = np.random.default_rng(seed)
    n = int(dur * FS)
    t = np.arange(n) / FS
    offs = np.array([0, 2.5, 14.5, 17.0, 23.0, 25.5, 37.5, 40.0])
    beta, k = 1.215, 5.56e7
    amp = v * v * 65e3 * beta ** 3 / k
    x_axle = v * (t[None, :] - 2.0) - offs[:, None]
    ch = np.zeros((6, n))
    b_hp, a_hp = signal.butter(2, 300.0, "high", fs=FS)
    b_lp, a_lp = signal.butter(1, 3000.0, fs=FS)
    for c in range(6):
        xi = x_axle - SENSOR_X[c]
        u = beta * np.abs(xi)
        qs = -(np.exp(-u) * (np.cos(u) - np.sin(u))).sum(0) * amp
        roll = (1.5 * v / 20.0 * np.exp(-0.6 * np.abs(xi))).sum(0)
        noise = signal.lfilter(b_hp, a_hp, signal.lfilter(b_lp, a_lp, rng.standard_normal(n)))
        ch[c] = qs + roll * noise * 2.0 + 0.02 * rng.standard_normal(n)
    for axle, rail, x_imp, pk in [(2, 0, 2.5, 80.0), (5, 1, 1.9, 60.0)]:
        t_imp = 2.0 + (x_imp + offs[axle]) / v
        for c in RAILS[rail]:
            d = abs(x_imp - SENSOR_X[c])
            i0 = int(np.ceil((t_imp + d / 900.0) * FS))
            tt = np.arange(int(0.06 * FS)) / FS
            e = np.exp(-tt / 0.006)
            ch[c, i0:i0 + tt.size] += pk * np.exp(-0.6 * d) * (
                0.5 * e * np.sin(2 * np.pi * PP[0] * tt) + 0.3 * e * np.sin(2 * np.pi * PP[1] * tt)
                + 0.6 * np.exp(-tt / 0.0008) * np.sin(2 * np.pi * 4000 * tt))
    return ch.astype(np.float32)


def ingest(ch):
    kern = np.ones(D)
    kern = np.convolve(np.convolve(kern, kern), kern)
    kern /= kern.sum()
    nb = ch.shape[1] // D
    # Polyphase FIR decimation (the idiomatic scipy way); output k ends at sample k * D + D - 1.
    dmean = signal.upfirdn(kern, ch.astype(np.float64), up=1, down=D, axis=1)[:, 1:nb + 1]
    dx = np.diff(ch.astype(np.float64), axis=1, prepend=ch[:, :1])
    env = (dx[:, :nb * D] ** 2).reshape(6, nb, D).sum(2)
    return dmean, env


def axles(dmean):
    sos = signal.butter(4, 40.0, fs=FSD, output="sos")
    y = signal.sosfiltfilt(sos, dmean - np.median(dmean, axis=1, keepdims=True), axis=1)
    q = 8
    yq = y[:, : y.shape[1] // q * q].reshape(6, -1, q).sum(2)
    lags = signal.correlation_lags(yq.shape[1], yq.shape[1])
    r = sum(signal.correlate(yq[b], yq[a], "full") for a, b in [(0, 2), (3, 5)])
    sel = np.abs(lags) <= int(1.2 / 1.0 * FSD / q)
    lag = lags[sel][np.argmax(r[sel])] * q / FSD
    v_est = 1.2 / abs(lag) if lag != 0 else 20.0
    direction = 1 if lag > 0 else -1
    taus = []
    for c in range(6):
        z = y[c] * (1 if (y[c] ** 3).sum() >= 0 else -1)
        sigma = z[: int(0.6 * FSD)].std() + 1e-9
        pk, props = signal.find_peaks(z, height=6 * sigma, distance=max(1, int(0.6 / v_est * FSD)))
        if pk.size == 0:
            continue
        keep = props["peak_heights"] >= 0.3 * np.quantile(props["peak_heights"], 0.75)
        for k in pk[keep]:
            t = (k * D - 15.5) / FS
            taus.append((t - direction * SENSOR_X[c] / v_est, t, c))
    taus.sort()
    clusters, cur = [], []
    for p in taus:
        if cur and p[0] - cur[-1][0] > 0.3 / v_est:
            clusters.append(cur)
            cur = []
        cur.append(p)
    if cur:
        clusters.append(cur)
    tracks = []
    for cl in clusters:
        if len({p[2] for p in cl}) < 3:
            continue
        u = np.array([direction * SENSOR_X[p[2]] for p in cl])
        t = np.array([p[1] for p in cl])
        s, tau = np.polyfit(u, t, 1)
        tracks.append((tau, 1.0 / s if s > 0 else v_est))
    return tracks, direction


def impacts(env, tracks, direction):
    wn, wa, wb = 12, 32, 120
    kernel = np.ones(wb - wn)
    out = []
    for rail in RAILS:
        stats = []
        for c in rail:
            e = env[c]
            pre = np.concatenate([[0.0], np.cumsum(e)])
            k = np.arange(e.size)
            lo1, hi1 = np.clip(k - wb, 0, e.size), np.clip(k - wn, 0, e.size)
            lo2, hi2 = np.clip(k + wa, 0, e.size), np.clip(k + wb, 0, e.size)
            bg = (pre[hi1] - pre[lo1] + pre[hi2] - pre[lo2]) / np.maximum(hi1 - lo1 + hi2 - lo2, 1)
            e3 = np.convolve(e, np.ones(3), "same")
            stats.append(e3 / (3 * bg + 1e-30))
        st = np.max(stats, axis=0)
        pk, _ = signal.find_peaks(st, height=6.0, distance=wn)
        for k in pk:
            t = (k * D) / FS
            best = min(tracks, key=lambda tr: abs(direction * tr[1] * (t - tr[0]) - 2.7))
            out.append((rail, t, direction * best[1] * (t - best[0])))
    del kernel
    return out


def features(ch, tracks, hits):
    sos = [signal.butter(2, [f * 0.85, f * 1.15], "bandpass", fs=FS, output="sos") for f in PP]
    pre, post, pad = int(0.002 * FS), int(0.025 * FS), int(0.012 * FS)
    feats = []
    for tau, v in tracks:
        for r, rail in enumerate(RAILS):
            hit = [h for h in hits if h[0] == r and abs(h[1] - tau - 2.7 / v) < 1.5 / v]
            t = hit[0][1] if hit else tau + 2.7 / v
            i = int(t * FS)
            f = np.zeros(4)
            for c in rail:
                w = ch[c, i - pre - pad:i + post + pad].astype(np.float64)
                core = w[pad:-pad]
                bands = [np.sqrt(np.mean(signal.sosfiltfilt(s, w)[pad:-pad] ** 2)) for s in sos]
                f += [np.abs(core).max(), np.sqrt(np.mean(core ** 2)), *bands]
            feats.append(f / 3)
    return feats


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--target-dir", default=os.environ.get("CARGO_TARGET_DIR", "target"))
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    ch = synth()
    dur = ch.shape[1] / FS
    stages = {"ingest": [], "axles": [], "impacts": [], "features": []}
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        dmean, env = ingest(ch)
        t1 = time.perf_counter()
        tracks, direction = axles(dmean)
        t2 = time.perf_counter()
        hits = impacts(env, tracks, direction)
        t3 = time.perf_counter()
        feats = features(ch, tracks, hits)
        t4 = time.perf_counter()
        for k, dt in zip(stages, (t1 - t0, t2 - t1, t3 - t2, t4 - t3)):
            stages[k].append(dt)
    total = sum(min(v) for v in stages.values())
    print(f"numpy/scipy peer: {len(tracks)} axles, {len(hits)} impacts, {len(feats)} wheels, {dur:.1f} s of six channels")
    for k, v in stages.items():
        print(f"  {k:9s} {min(v) * 1e3:8.2f} ms")
    print(f"  total     {total * 1e3:8.2f} ms  = {dur / total:.0f}x real time")
    est = os.path.join(args.target_dir, "criterion", "dsp", "whole_recording_push_finish", "new", "estimates.json")
    if os.path.exists(est):
        with open(est) as f:
            rust_s = json.load(f)["median"]["point_estimate"] * 1e-9
        print(f"rust flatd-dsp (criterion median): {rust_s * 1e3:.2f} ms = {dur / rust_s:.0f}x real time; "
              f"rust is {total / rust_s:.1f}x faster than the peer")
    else:
        print(f"(no criterion estimate at {est}: run `cargo bench --bench dsp` first)")


if __name__ == "__main__":
    main()
