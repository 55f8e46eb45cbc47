#!/usr/bin/env python3
"""How much of issue 5's detection bar the twin allows (docs/wheel-report.md, last section).

Healthy wheels' peak load ratios from roughness alone, per 20 km/h speed band, from the data
sets' healthy rows; then, from the `axle_yield` harness output of flat sets, the flats detected
among all flats and among those whose true ratio exceeds the largest healthy ratio of their
speed band (the flats a force-based detector can tell from a healthy wheel).

    FLATD_YIELD_SEED=1 cargo test --release -p flatd-offline --lib axle_yield -- --ignored --nocapture > /tmp/y1.log
    FLATD_YIELD_SEED=2 cargo test --release -p flatd-offline --lib axle_yield -- --ignored --nocapture > /tmp/y2.log
    python3 scripts/detection_bar.py target/datasets/train-s1.jsonl target/datasets/heldout-s2.jsonl -- /tmp/y1.log /tmp/y2.log
"""
import json
import re
import sys

import numpy as np

BANDS = [(20, 40), (40, 60), (60, 80), (80, 100), (100, 121)]


def band_of(kmh):
    return next((b for b in BANDS if b[0] <= kmh < b[1]), None)


def main():
    if "--" not in sys.argv:
        sys.exit(__doc__)
    k = sys.argv.index("--")
    datasets, logs = sys.argv[1:k], sys.argv[k + 1 :]
    healthy = []
    for p in datasets:
        with open(p) as f:
            rows = [json.loads(line) for line in f][1:]
        healthy += [(r["speed_mps"] * 3.6, r["load_ratio"]) for r in rows if r["flat"] is None]
    largest = {}
    print("healthy wheels' peak load ratio (roughness alone)")
    for b in BANDS:
        s = np.array([x for v, x in healthy if b[0] <= v < b[1]])
        if len(s) == 0:
            continue
        largest[b] = s.max()
        print(f"  {b[0]}-{min(b[1], 120)} km/h: n {len(s)}, 99th percentile {np.percentile(s, 99):.3f}, largest {s.max():.3f}")
    wheel = re.compile(r"a\d[LR] ratio\s+([\d.]+) strikes \d+ (hit|MISS)")
    for p in logs:
        n_all = hit_all = n_dist = hit_dist = 0
        missed = []
        with open(p) as f:
            for line in f:
                if not re.match(r"^(X |  )item", line):
                    continue
                item = re.search(r"item\s+(\d+)", line).group(1)
                kmh = float(re.search(r"v\s+([\d.]+) km/h", line).group(1))
                b = band_of(kmh)
                for m in wheel.finditer(line):
                    ratio, hit = float(m.group(1)), m.group(2) == "hit"
                    n_all += 1
                    hit_all += hit
                    if b in largest and ratio > largest[b]:
                        n_dist += 1
                        hit_dist += hit
                        if not hit:
                            missed.append(f"item {item} ({kmh:.0f} km/h, ratio {ratio:.2f})")
        print(f"{p}: all flats {hit_all}/{n_all}; above the healthy largest at their speed "
              f"{hit_dist}/{n_dist}; missed among those: {', '.join(missed) or 'none'}")


if __name__ == "__main__":
    main()
