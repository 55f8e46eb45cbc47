#!/usr/bin/env bash
# Installs flatd as a systemd service: binary, default config, models, unit, user and state dir.
# Usage: sudo deploy/install.sh [--no-build]
set -euo pipefail
cd "$(dirname "$0")/.."
if [ "${1:-}" != "--no-build" ]; then
  cargo build --release --locked
fi
install -d /etc/flatd /etc/flatd/tracks /usr/local/share/flatd/models /usr/local/share/doc/flatd
install -m 0755 target/release/flatd /usr/local/bin/flatd
# Keep an operator's edited config; install the example only where none exists.
if [ ! -f /etc/flatd/site.toml ]; then
  sed -e 's|^journal_dir = .*|journal_dir = "/var/lib/flatd/journal"|' \
      -e 's|"\.\./models/|"/usr/local/share/flatd/models/|g' \
      config/site-example.toml > /etc/flatd/site.toml
fi
install -m 0644 config/tracks/*.toml /etc/flatd/tracks/
[ -f config/flatd-accel.dbc ] && install -m 0644 config/flatd-accel.dbc /etc/flatd/
cp -r models/. /usr/local/share/flatd/models/ 2>/dev/null || true
install -m 0644 deploy/README.md /usr/local/share/doc/flatd/README.md
getent group flatd >/dev/null || groupadd --system flatd
getent passwd flatd >/dev/null || useradd --system --gid flatd --home-dir /var/lib/flatd \
  --shell /usr/sbin/nologin flatd
install -m 0644 deploy/flatd.service /etc/systemd/system/flatd.service
if command -v systemctl >/dev/null && [ -d /run/systemd/system ]; then
  systemctl daemon-reload
  echo "installed; start with: systemctl enable --now flatd"
else
  echo "installed; systemd is not running here, so the unit was not loaded"
fi
flatd config check /etc/flatd/site.toml
