#!/usr/bin/env bash
# The whole test suite, exactly as CI runs it (.ci/run calls this script).
# Each phase prints how long it took, so a slow phase is easy to find.
set -euo pipefail
cd "$(dirname "$0")/.."

# Property tests draw their cases from this seed here, so a CI run is reproducible; run
# `cargo nextest run` yourself (or set another seed) to explore other cases.
export PROPTEST_RNG_SEED="${PROPTEST_RNG_SEED:-20261217}"

suite_started=$SECONDS
phase() {
  local name=$1
  shift
  local started=$SECONDS
  echo "== test.sh: $name" >&2
  "$@"
  echo "== test.sh: $name took $((SECONDS - started)) s" >&2
}

phase "install-deps" bash deploy/install-deps.sh
phase "fmt" cargo fmt --all --check
phase "clippy" cargo clippy --workspace --all-targets --locked -- -D warnings
# The OpenXR backend is behind a feature: built and linted too.
phase "clippy (openxr)" cargo clippy -p surgnav-render --features openxr --all-targets --locked -- -D warnings
phase "invariants" bash deploy/check-invariants.sh
phase "test build" cargo nextest run --workspace --locked --no-run
phase "tests" cargo nextest run --workspace --locked --no-fail-fast
phase "tests (openxr)" cargo nextest run -p surgnav-render --features openxr --locked -E 'binary(openxr)'
phase "doctests" cargo test --workspace --locked --doc
echo "== test.sh: all phases took $((SECONDS - suite_started)) s" >&2
