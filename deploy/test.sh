#!/usr/bin/env bash
# The whole test suite, exactly as CI runs it (.ci/run calls this script).
set -euo pipefail
cd "$(dirname "$0")/.."

bash deploy/install-deps.sh
cargo fmt --all --check
cargo clippy --workspace --all-targets --locked -- -D warnings
# The OpenXR backend is behind a feature: built and linted too.
cargo clippy -p surgnav-render --features openxr --all-targets --locked -- -D warnings
bash deploy/check-invariants.sh
cargo nextest run --workspace --locked --no-fail-fast
cargo nextest run -p surgnav-render --features openxr --locked -E 'binary(openxr)'
cargo test --workspace --locked --doc
