#!/usr/bin/env bash
# Makes the virtual environment of independent Python peers that the interoperability tests
# drive (pyigtl for OpenIGTLink, mcap for recordings), from deploy/python-peers.txt.
# Idempotent: a venv whose stamp matches the requirements is kept. Prints the venv's python.
# Tests find it through SURGNAV_PEERS_PYTHON (deploy/test.sh exports it).
# Benchmarks name another requirements file and venv: `SURGNAV_PEERS_REQUIREMENTS=deploy/bench-peers.txt
# SURGNAV_PEERS_VENV=target/bench-peers bash deploy/python-peers.sh` (OpenCV 5.1, the tracking baseline).
set -euo pipefail
cd "$(dirname "$0")/.."
venv="${SURGNAV_PEERS_VENV:-target/python-peers}"
requirements="${SURGNAV_PEERS_REQUIREMENTS:-deploy/python-peers.txt}"
stamp="$venv/requirements.sha256"
mkdir -p "$(dirname "$venv")"
# Tests run in parallel processes: one makes the venv, the others wait for it.
exec 9>"$venv.lock"
flock 9
want=$(sha256sum "$requirements" | cut -d' ' -f1)
if [ ! -x "$venv/bin/python" ] || [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
  rm -rf "$venv"
  python3 -m venv "$venv" >&2
  "$venv/bin/pip" install --quiet --disable-pip-version-check -r "$requirements" >&2
  echo "$want" >"$stamp"
fi
echo "$(cd "$venv" && pwd)/bin/python"
