#!/usr/bin/env bash
# The test suite: installs the Python packages the tests use as peers and readers, then runs every
# Rust test with optimisation (simulation-heavy tests are far too slow unoptimised), checks that
# the benches build, and ends with one summary line over all test binaries.
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m pip install --quiet --disable-pip-version-check --root-user-action=ignore \
  -r scripts/requirements-test.txt
log=$(mktemp)
trap 'rm -f "$log"' EXIT
status=0
cargo test --release --workspace --locked --no-fail-fast "$@" 2>&1 | tee "$log" || status=$?
cargo bench --locked --no-run
awk '/^test result:/ { p += $4; f += $6; i += $8 } END { printf "summary: %d passed, %d failed, %d skipped\n", p, f, i }' "$log"
exit "$status"
