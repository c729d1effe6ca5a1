#!/usr/bin/env bash
# Checks the architecture's dependency invariants (ARCHITECTURE.md):
#  - surgnav-core, surgnav-vision and surgnav-engine do no IO: no async
#    runtime, network or RPC crate in their dependency trees; the evaluation
#    drives the engine without the server;
#  - only surgnav-proto knows protobuf: neither surgnav-core nor
#    surgnav-config depends on prost or tonic;
#  - the thin headset client, built with its default features, links no
#    OpenCV and no simulator (the synthetic camera is its feature `sim`);
#  - the frame-sequence format knows no simulator, no vision and no network;
#  - the OpenIGTLink codec (surgnav-igtl) does no IO;
#  - protobuf (`surgnav_proto::v1`) is used only in surgnav-proto and the named
#    adapters that convert wire <-> domain at a transport (list below), and in
#    the tests of the wire protocol;
#  - no two modules of a crate depend on each other (deploy/module-cycles.py).
set -euo pipefail
cd "$(dirname "$0")/.."

status=0
check() {
  local crate=$1 pattern=$2 why=$3
  local tree found
  tree=$(cargo tree --locked -p "$crate" -e normal --prefix none --format '{p}')
  found=$(awk '{print $1}' <<<"$tree" | sort -u | grep -E "^($pattern)\$" || true)
  if [ -n "$found" ]; then
    echo "invariant broken: $crate depends on $(echo "$found" | tr '\n' ' ')($why)" >&2
    status=1
  fi
}

io_crates='tokio|mio|quinn|quinn-proto|tonic|hyper|h2|socket2|async-std|smol|reqwest'
check surgnav-core "$io_crates|prost" "the navigation core does no IO and knows no wire format"
check surgnav-config "$io_crates|prost" "configuration knows no network and no wire format"
check surgnav-vision "$io_crates|prost" "detection and pose do no IO and know no wire format"
check surgnav-engine "$io_crates|prost|prost-types|surgnav-proto" "the navigation engine does no IO and knows no wire format"
check surgnav-eval "$io_crates|prost|surgnav-server" "the evaluation drives the engine, not the server"
check surgnav-hmd "opencv|opencv-sys|apriltag|surgnav-sim|surgnav-vision" "the headset client is thin: detection runs on the server, the simulator is its feature sim"
check surgnav-sequence "$io_crates|prost|opencv|surgnav-sim|surgnav-vision" "a file format: no simulator, vision or network"
check surgnav-igtl "$io_crates|prost|surgnav-proto" "the OpenIGTLink codec is IO-free: bytes in, messages out"
check surgnav-recording "$io_crates|surgnav-proto|opencv|surgnav-vision" "a file format: no IO runtime, no vision; the wire protocol's messages come encoded from the caller"

# Protobuf only in surgnav-proto, the tests that act as peers over the wire, and the adapters
# at a transport: the operator's gRPC
# service and the session adapter it shares with the headset commands, the QUIC stream
# server, the headset's stream client and frame encoder, and the operator's gRPC client;
# and the server's recorder, which writes (and reads back for replay) the wire protocol's
# TrackingUpdate and HeadPose as recorded messages, with the protocol's own schema.
wire_adapters='^(proto/|tests/|server/tests/|server/src/control\.rs|server/src/session/wire\.rs|server/src/stream/|server/src/recording\.rs|client-hmd/src/(client|encode|runner)\.rs|server/operator/src/client(\.rs|/))'
wire_users=$(git ls-files '*.rs' | grep -vE "$wire_adapters" | xargs grep -lE 'v1::|surgnav_proto::v1' || true)
if [ -n "$wire_users" ]; then
  echo "invariant broken: protobuf used outside surgnav-proto and the named adapters: $(echo "$wire_users" | tr '\n' ' ')(convert at the adapter with surgnav-proto's TryFrom/From)" >&2
  status=1
fi

# Module cycles, in every crate of the workspace.
crate_sources=$(cargo metadata --locked --no-deps --format-version 1 |
  python3 -c 'import json, sys, os
for p in json.load(sys.stdin)["packages"]:
    src = os.path.join(os.path.dirname(p["manifest_path"]), "src")
    if os.path.isdir(src):
        print(src)')
# shellcheck disable=SC2086 # one argument per crate
if ! python3 deploy/module-cycles.py $crate_sources; then
  echo "invariant broken: module cycles (above)" >&2
  status=1
fi

if [ $status -eq 0 ]; then
  echo "invariants hold: surgnav-core, surgnav-config, surgnav-vision, surgnav-engine, surgnav-eval, surgnav-sequence and surgnav-igtl are free of IO runtimes and protobuf, surgnav-recording of IO runtimes; protobuf only in surgnav-proto and the named adapters; surgnav-hmd links no OpenCV; no module cycles"
fi
exit $status
