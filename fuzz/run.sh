#!/usr/bin/env bash
# Runs every fuzz target, or the TARGETs named, for SECONDS (default 600) each, JOBS at a time
# (default 2), from the test suite's valid seeds; one line per target in fuzz-results.txt (a run
# of every target starts the file afresh, a run of named targets adds to it). See README.md.
# Usage: bash run.sh [SECONDS [TARGET...]]
set -euo pipefail
cd "$(dirname "$0")"
seconds=${1:-600}
shift || true
jobs=${JOBS:-2}
seeds=$(mktemp -d)
trap 'rm -rf "$seeds"' EXIT
# The seeds, written by the suite's own test of the same targets (stable toolchain).
(cd .. && SURGNAV_UNTRUSTED_SEEDS="$seeds" cargo nextest run -p surgnav-tests \
    -p surgnav-render --features surgnav-render/openxr \
    -E 'test(every_decoder_of_outside_bytes)' >/dev/null)
# The fuzz build keeps its own target folder (nightly, sanitizers): never the project's.
unset CARGO_TARGET_DIR
cargo +nightly fuzz build -O
if (($# == 0)); then
    : > fuzz-results.txt
fi
run_one() {
    local target=$1
    mkdir -p "corpus/$target" "artifacts/$target"
    cp -n "$seeds/$target"/* "corpus/$target/" 2>/dev/null || true
    local log="artifacts/$target/fuzz.log"
    local status=ok
    # The binary itself (built above), so that parallel runs wait on no cargo lock.
    "target/x86_64-unknown-linux-gnu/release/$target" "corpus/$target" \
        -artifact_prefix="artifacts/$target/" \
        -max_total_time="$seconds" -rss_limit_mb=2048 -timeout=10 -max_len=65536 \
        -print_final_stats=1 >"$log" 2>&1 || status="FAILED (see $log)"
    local runs cov
    runs=$(grep -o 'stat::number_of_executed_units: *[0-9]*' "$log" | grep -o '[0-9]*$' || echo 0)
    cov=$(grep -o 'cov: [0-9]*' "$log" | tail -1 | grep -o '[0-9]*' || echo ?)
    echo "$target: ${seconds} s, $runs runs, coverage $cov, $status" >> fuzz-results.txt
}
export -f run_one
export seconds seeds
if (($# == 0)); then
    cargo +nightly fuzz list
else
    printf '%s\n' "$@"
fi | xargs -P "$jobs" -I{} bash -c 'run_one {}'
sort -o fuzz-results.txt fuzz-results.txt
cat fuzz-results.txt
