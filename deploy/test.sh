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
# One feature set for the whole workspace, optional backends on (OpenXR), shared by
# deploy/run.sh's build, the lints, the tests and the doctests: every unit compiles once.
features=(--features surgnav-render/openxr)
phase "clippy" cargo clippy --workspace --all-targets --locked "${features[@]}" -- -D warnings
# The thin headset client as shipped (default features: no simulator, no OpenCV).
phase "clippy (surgnav-hmd, default features)" cargo clippy -p surgnav-hmd --locked -- -D warnings
phase "invariants" bash deploy/check-invariants.sh
phase "python peers" bash deploy/python-peers.sh >/dev/null
# The console's browser tests: playwright-core as pinned by its lockfile (it drives Debian's
# chromium; no browser is downloaded).
phase "console test client" npm ci --prefix tests/console --no-audit --no-fund
SURGNAV_PEERS_PYTHON="$(bash deploy/python-peers.sh)"
export SURGNAV_PEERS_PYTHON
phase "test build" cargo nextest run --workspace --locked "${features[@]}" --no-run
phase "tests" cargo nextest run --workspace --locked "${features[@]}" --no-fail-fast
phase "doctests" cargo test --workspace --locked "${features[@]}" --doc
echo "== test.sh: all phases took $((SECONDS - suite_started)) s" >&2
