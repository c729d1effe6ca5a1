#!/usr/bin/env bash
# The edge server alone, with the ventricular catheter placement application:
# QUIC headset endpoint on 127.0.0.1:7200, operator control service (gRPC
# over TLS) on 127.0.0.1:7100, state in surgnav-state/. Extra arguments go
# to `surgnav-server serve`.
set -euo pipefail
cd "$(dirname "$0")/.."

bash deploy/install-deps.sh
cargo build --release --locked -p surgnav-server
exec target/release/surgnav-server serve \
  --config config/examples/ventricular_catheter.toml "$@"
