#!/usr/bin/env bash
# N headsets through the shipped binaries, as a user runs them: `surgnav-server serve` with
# config/examples/minimal.toml (2 bodies) and N `surgnav-hmd --replay FOLDER --loop --fps 30`
# (1280x720, JPEG, the example's head-motion sequence from `surgnav-server sim`), every process
# on this machine's CPUs. After SECONDS it reads `surgnav devices --json` (the server's counters
# and latencies per headset), then stops the headsets, which print their own capture → update
# latencies, and the server. The server's resident memory is sampled every 5 s; each process's
# CPU time is read before it is stopped.
#
#   bash deploy/headsets-bench.sh BIN_DIR N [SECONDS]      e.g. target/release 8 30
#
# Prints a Markdown summary (one row per headset, then the server's memory); the raw outputs stay
# in the work folder it names.
set -euo pipefail
cd "$(dirname "$0")/.."
bin=${1:?usage: headsets-bench.sh BIN_DIR N [SECONDS]}
n=${2:?usage: headsets-bench.sh BIN_DIR N [SECONDS]}
seconds=${3:-30}
work=$(mktemp -d /tmp/surgnav-headsets.XXXXXX)
config=config/examples/minimal.toml
pids=()
cleanup() {
  for pid in "${pids[@]}"; do kill "$pid" 2>/dev/null || true; done
}
trap cleanup EXIT

"$bin/surgnav-server" sim head-motion --config "$config" --out "$work/seq" >"$work/sim.log" 2>&1
# Ports of this run only, so that runs beside other servers on the machine do not collide.
base=$((20000 + RANDOM % 20000))
"$bin/surgnav-server" serve --config "$config" --state-dir "$work/state" \
  --control-listen "127.0.0.1:$base" --quic-listen "127.0.0.1:$((base + 1))" \
  --console-listen 127.0.0.1:0 --max-headsets "$((n + 1))" >"$work/server.out" 2>"$work/server.err" &
server=$!
pids+=("$server")
for _ in $(seq 100); do
  grep -q '^pairing:' "$work/server.out" 2>/dev/null && break
  sleep 0.1
done
pairing=$(sed -n 's/^pairing: //p' "$work/server.out")
[ -n "$pairing" ] || { cat "$work/server.err" >&2; echo "the server did not start" >&2; exit 1; }

load_start=$(cut -d' ' -f1-3 /proc/loadavg)
hmds=()
for i in $(seq "$n"); do
  "$bin/surgnav-hmd" --pair "$pairing" --token-file "$work/state/device.token" \
    --device-id "hmd-$i" --replay "$work/seq" --loop --fps 30 \
    >"$work/hmd-$i.out" 2>"$work/hmd-$i.err" &
  hmds+=("$!")
  pids+=("$!")
done

rss=()
for ((t = 0; t < seconds; t += 5)); do
  sleep 5
  rss+=("$(awk '/^VmRSS/ {printf "%.1f", $2 / 1024}' "/proc/$server/status")")
done
"$bin/surgnav" --server "127.0.0.1:$base" --token-file "$work/state/operator.token" \
  devices --json >"$work/devices.json"
load_end=$(cut -d' ' -f1-3 /proc/loadavg)
# CPU seconds (user + system) of each process so far: fields 14 and 15 of /proc/PID/stat, in
# clock ticks.
ticks=$(getconf CLK_TCK)
cpu() { awk -v t="$ticks" '{printf "%.1f", ($14 + $15) / t}' "/proc/$1/stat"; }
server_cpu=$(cpu "$server")
for i in "${!hmds[@]}"; do cpu "${hmds[$i]}" >"$work/hmd-$((i + 1)).cpu"; done
for pid in "${hmds[@]}"; do kill -INT "$pid" 2>/dev/null || true; done
for pid in "${hmds[@]}"; do wait "$pid" 2>/dev/null || true; done
kill -INT "$server" 2>/dev/null || true
wait "$server" 2>/dev/null || true

echo "# $n headsets, ${seconds} s, load average $load_start at start, $load_end at the end; work folder $work"
echo
python3 - "$work" "$n" <<'EOF'
import json, re, sys
work, n = sys.argv[1], int(sys.argv[2])
devices = {d["device_id"]: d for d in json.load(open(f"{work}/devices.json"))["devices"]}
print("| headset | frames received / processed / dropped by the server | server p50 / p99 ms | pipeline p50 / p99 ms | capture → update p50 / p99 ms (headset) | headset CPU s |")
print("|---|---|---|---|---|---|")
for i in range(1, n + 1):
    d = devices.get(f"hmd-{i}")
    out = open(f"{work}/hmd-{i}.out").read()
    m = re.search(r"capture → update received: p50 ([\d.]+) ms, p95 [\d.]+ ms, p99 ([\d.]+) ms", out)
    e2e = f"{m.group(1)} / {m.group(2)}" if m else "no report"
    cpu = open(f"{work}/hmd-{i}.cpu").read().strip()
    if d is None:
        print(f"| hmd-{i} | not connected | | | {e2e} | {cpu} |")
        continue
    lat = {l["stage"]: l for l in d["latencies"]}
    ms = lambda s: f"{lat[s]['p50_us'] / 1e3:.1f} / {lat[s]['p99_us'] / 1e3:.1f}" if s in lat else "-"
    print(f"| hmd-{i} | {d['frames_received']} / {d['frames_processed']} / {d['frames_dropped']} | {ms('server')} | {ms('pipeline')} | {e2e} | {cpu} |")
EOF
echo
echo "server RSS every 5 s, MiB: ${rss[*]}; server CPU ${server_cpu} s in ${seconds} s"
