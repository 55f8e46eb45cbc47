#!/usr/bin/env bash
# The test suite: installs the Python packages the tests use as peers and readers, then runs every
# Rust test with optimisation (simulation-heavy tests are far too slow unoptimised) and checks
# that the benches build.
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m pip install --quiet --disable-pip-version-check --root-user-action=ignore \
  -r scripts/requirements-test.txt
cargo test --release --workspace --locked --no-fail-fast "$@"
cargo bench --locked --no-run
