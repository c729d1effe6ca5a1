#!/usr/bin/env bash
# The main job on an embedded default: the edge server with the ventricular
# catheter placement application, control service on loopback.
# Extra arguments go to `surgnav-server serve`.
set -euo pipefail
cd "$(dirname "$0")/.."

bash deploy/install-deps.sh
cargo build --release --locked -p surgnav-server
exec target/release/surgnav-server serve \
  --config config/examples/ventricular_catheter.toml "$@"
