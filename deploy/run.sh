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
# Built as the tests build it (the dev profile and feature set of deploy/test.sh, which
# runs the same command), so the test suite afterwards compiles nothing again; the demo's
# binary is one of its products.
cargo test --workspace --locked --features surgnav-render/openxr --no-run
exec target/debug/surgnav-demo --config config/examples/ventricular_catheter.toml "$@"
