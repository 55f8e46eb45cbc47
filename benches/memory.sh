#!/usr/bin/env bash
# Memory of `flatd run` over a long replay: the daemon replays a twin recording N times
# back-to-back (`--repeat N`, each repeat shifted in time so every passage, alert and wheel
# reading is new), as fast as it can, while this script samples VmRSS from /proc/PID/status and
# counts the passages analysed so far from the daemon's log. It prints first / last / max RSS and
# the RSS slope per passage (least squares over the second half of the run, after warm-up), and
# writes the samples as CSV.
#
#   benches/memory.sh [RECORDING.mcap] [REPEATS]
#
# Defaults: target/test-data/history.mcap (made by `cargo test --release --test daemon`, or
# `flatd simulate --scenario tests/scenarios/history.toml --out target/test-data/history.mcap`;
# two trains with vehicle tags, so the per-wheel history is exercised too), 200 repeats.
# FLATD=path/to/flatd selects the binary (default: $CARGO_TARGET_DIR or target, release).
# OUT=file.csv selects the CSV (default: target/memory.csv).
set -euo pipefail

root="$(cd "$(dirname "$0")/.." && pwd)"
rec="${1:-$root/target/test-data/history.mcap}"
repeats="${2:-200}"
flatd="${FLATD:-${CARGO_TARGET_DIR:-$root/target}/release/flatd}"
out="${OUT:-$root/target/memory.csv}"
[ -x "$flatd" ] || { echo "memory.sh: no flatd binary at $flatd (cargo build --release)" >&2; exit 2; }
[ -f "$rec" ] || { echo "memory.sh: no recording $rec" >&2; exit 2; }

work="$(mktemp -d /tmp/flatd-memory.XXXXXX)"
trap 'rm -rf "$work"' EXIT
mkdir -p "$work/tracks"
cp "$root/config/tracks/"*.toml "$work/tracks/"
id="memory-$$"
# The example site under a unique id (no shared services with another run), with one low alert
# level (load ratio 1.3, as the daemon tests) so that the flats raise alerts and the journal grows.
python3 - "$root/config/site-example.toml" "$work/site.toml" "$id" <<'EOF'
import sys
src, dst, sid = sys.argv[1:]
t = open(src).read().replace('id = "example"', f'id = "{sid}"')
cut = t.index("[[alerts.levels]]")
end = t.index("[acquisition]", cut)
t = t[:cut] + '[[alerts.levels]]\nname = "test"\nload_ratio = 1.3\n\n' + t[end:]
open(dst, "w").write(t)
EOF

"$flatd" run --config "$work/site.toml" --mcap "$rec" --no-realtime --exit-at-end \
    --repeat "$repeats" --journal "$work/journal" 2>"$work/log" >/dev/null &
pid=$!
echo "t_s,rss_kib,passages" >"$out"
start=$(date +%s.%N)
while kill -0 "$pid" 2>/dev/null; do
    rss=$(awk '/^VmRSS:/ {print $2}' "/proc/$pid/status" 2>/dev/null || true)
    [ -n "$rss" ] || break
    n=$(grep -cE "passage (in progress )?analysed" "$work/log" || true)
    now=$(date +%s.%N)
    echo "$(echo "$now - $start" | bc),$rss,$n" >>"$out"
    sleep 0.2
done
wait "$pid" || { echo "memory.sh: flatd run failed:" >&2; tail -20 "$work/log" >&2; exit 1; }
passages=$(grep -cE "passage (in progress )?analysed" "$work/log" || true)
alerts=$(grep -c "ALERT" "$work/log" || true)
history_wheels=$(python3 -c "import json,sys; print(len(json.load(open(sys.argv[1]))['wheels']))" \
    "$work/journal/wheel-history.json" 2>/dev/null || echo 0)

python3 - "$out" "$passages" "$alerts" "$history_wheels" "$repeats" "$rec" <<'EOF'
import csv, sys
path, passages, alerts, wheels, repeats, rec = sys.argv[1:]
rows = [(float(r["t_s"]), int(r["rss_kib"]), int(r["passages"])) for r in csv.DictReader(open(path))]
if len(rows) < 4:
    sys.exit(f"memory.sh: only {len(rows)} samples; use more repeats")
rss = [r[1] for r in rows]
half = rows[len(rows) // 2:]
xs = [r[2] for r in half]
ys = [r[1] for r in half]
mx, my = sum(xs) / len(xs), sum(ys) / len(ys)
sxx = sum((x - mx) ** 2 for x in xs)
slope = sum((x - mx) * (y - my) for x, y in zip(xs, ys)) / sxx if sxx > 0 else float("nan")
print(f"recording {rec} x {repeats}: {passages} passages, {alerts} alerts, "
      f"{wheels} wheels in the history, {rows[-1][0]:.1f} s, {len(rows)} samples")
print(f"VmRSS first {rss[0] / 1024:.1f} MiB, last {rss[-1] / 1024:.1f} MiB, max {max(rss) / 1024:.1f} MiB")
print(f"slope over the second half: {slope:.2f} KiB per passage "
      f"({xs[0]}..{xs[-1]} passages, RSS {min(ys) / 1024:.1f}..{max(ys) / 1024:.1f} MiB)")
q = rows[len(rows) // 4]
growth = (rows[-1][1] - q[1]) / max(rows[-1][2] - q[2], 1)
print(f"growth from 25 % of the run to the end: {rows[-1][1] - q[1]} KiB over "
      f"{rows[-1][2] - q[2]} passages = {growth:.2f} KiB per passage")
print(f"samples: {path}")
EOF
