#!/usr/bin/env python3
"""What each `[alerts] decide_on` rule would do on a held-out data set: per rule, how many
wheels raise each level against the level their true peak force / load ratio reaches.

Input: the per-row predictions of `flatd model eval --predictions FILE` (the rows are the
impacts of a twin data set, so the truth is known), and the site's levels (read from the site
file's `[[alerts.levels]]`). In operation the peak force is the ratio times the static load the
DSP estimated (`static_load_est_n`, else the site's nominal), or for a model on an external load
the external load (`static_load_ext_n`, present in its predictions); the truth is the twin's peak
contact force and ratio. Standard library only.

    flatd dataset --site config/site-example.toml --n 300 --seed 2 --healthy-fraction 0 \\
        --corrections models/corrections.json --out target/datasets/heldout-s2.jsonl
    flatd model eval --model models/load-ratio-gp.json \\
        --dataset target/datasets/heldout-s2.jsonl --predictions target/heldout-s2-pred.jsonl
    python3 scripts/alert_basis.py target/heldout-s2-pred.jsonl config/site-example.toml
"""

import json
import sys
import tomllib


def level(levels, force_n, ratio):
    """Highest level (1-based; 0 = none) whose force or ratio threshold is reached (>=)."""
    best = 0
    for i, lv in enumerate(levels, start=1):
        f = lv.get("peak_force_n")
        r = lv.get("load_ratio")
        if (f is not None and force_n >= f) or (r is not None and ratio >= r):
            best = i
    return best


def main() -> int:
    if len(sys.argv) != 3:
        print(__doc__, file=sys.stderr)
        return 2
    rows = [json.loads(line) for line in open(sys.argv[1], encoding="utf-8") if line.strip()]
    with open(sys.argv[2], "rb") as f:
        site = tomllib.load(f)
    levels = site["alerts"]["levels"]
    nominal = site["vehicle"]["static_load_n"]
    names = ["none"] + [lv["name"] for lv in levels]
    print(f"{len(rows)} held-out impact rows; levels: "
          + ", ".join(f"{lv['name']} ({lv.get('peak_force_n')} N, ratio {lv.get('load_ratio')})" for lv in levels))
    truth = [level(levels, r["peak_contact_force_n"], r["load_ratio"]) for r in rows]
    print("true level counts: " + ", ".join(f"{names[k]} {truth.count(k)}" for k in range(len(names))))
    for basis, key in (("estimate", "mean"), ("lower_95", "lower_95"), ("upper_95", "upper_95")):
        got = []
        for r in rows:
            if r.get("static_load_ext_n") is not None:
                load = r["static_load_ext_n"]
            elif r["static_load_est_n"] is not None:
                load = r["static_load_est_n"]
            else:
                load = nominal
            got.append(level(levels, r[key] * load, r[key]))
        n_alert = sum(1 for g in got if g > 0)
        # Alerts raised on a wheel whose true level is lower (false or too high), and wheels
        # whose true level was not reached (missed or too low).
        over = sum(1 for g, t in zip(got, truth) if g > t)
        under = sum(1 for g, t in zip(got, truth) if g < t)
        false_alerts = sum(1 for g, t in zip(got, truth) if g > 0 and t == 0)
        missed = sum(1 for g, t in zip(got, truth) if g == 0 and t > 0)
        exact = sum(1 for g, t in zip(got, truth) if g == t)
        print(f"{basis:9s}: alerts {n_alert:3d}; level exact {exact}/{len(rows)}, too high {over}, "
              f"too low {under}; false alerts (truly none) {false_alerts}, missed (truly some) {missed}")
        print("           confusion (rows: true level, columns: decided): "
              + "; ".join(f"{names[t]}: " + " ".join(str(sum(1 for g, tt in zip(got, truth) if tt == t and g == k))
                                                   for k in range(len(names)))
                          for t in range(len(names))))
    return 0


if __name__ == "__main__":
    sys.exit(main())
