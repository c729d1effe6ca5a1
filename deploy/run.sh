#!/usr/bin/env bash
# The main job on an embedded default: the whole system on this machine, with
# no hardware. The edge server (ventricular catheter application), two
# simulated headsets and a scripted operator run through the real QUIC and
# gRPC paths: pivot calibration, calibrator calibration, landmark capture and
# registration, guided insertions; the report (measured in this run) is
# printed and written to demo-out/. Extra arguments go to `surgnav-demo`
# (e.g. --trajectories 2). To run only the server: `bash deploy/serve.sh`.
set -euo pipefail
cd "$(dirname "$0")/.."

bash deploy/install-deps.sh
# The dev profile (optimised, see Cargo.toml): the tests reuse every compiled
# dependency, so run.sh then test.sh compiles OpenCV's bindings once.
cargo build --locked -p surgnav-demo
exec target/debug/surgnav-demo --config config/examples/ventricular_catheter.toml "$@"
