#!/usr/bin/env bash
# One step-level round trip through iceoryx2's zenoh link (iceoryx2 0.10, a prototype) on
# localhost, against the same round trip in shared memory: two iceoryx2 domains stand in for
# two hosts, one `iox2-tunnel-zenoh` per domain bridges them over zenoh TCP.
# Installs the tunnel CLI (crates.io, iceoryx2-integrations-zenoh-link-tunnel-cli 0.10.0)
# under ~/.cache/qphil-iox2-link the first time (about 10 minutes on 2 cores).
# Usage: benches/link_round_trip.sh [N] [POLL_MS] [REACTIVE: yes, or "" for polling only]
set -euo pipefail
cd "$(dirname "$0")/.."
n="${1:-1000}"; poll="${2:-1}"; reactive="${3-yes}"
root="$HOME/.cache/qphil-iox2-link"
tunnel=$(ls "$root"/bin/* 2>/dev/null | head -1 || true)
if [ -z "$tunnel" ]; then
  cargo install --quiet --root "$root" iceoryx2-integrations-zenoh-link-tunnel-cli --version 0.10.0
  tunnel=$(ls "$root"/bin/* | head -1)
fi
cargo bench --bench link_round_trip --no-run 2>/dev/null
bench=$(ls -t "${CARGO_TARGET_DIR:-target}"/release/deps/link_round_trip-* | grep -v '\.d$' | head -1)
dir=$(mktemp -d /tmp/qphil-link.XXXXXX)
pids=()
trap 'kill "${pids[@]}" 2>/dev/null; wait 2>/dev/null; rm -rf "$dir"' EXIT
port=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
for side in a b; do
  mkdir -p "$dir/$side/config"
  "$bench" config "iox2_link${side}_" > "$dir/$side/config/iceoryx2.toml"
done
cat > "$dir/a/zenoh.json5" <<Z
{ mode: "peer", listen: { endpoints: ["tcp/127.0.0.1:$port"] }, scouting: { multicast: { enabled: false } } }
Z
cat > "$dir/b/zenoh.json5" <<Z
{ mode: "peer", connect: { endpoints: ["tcp/127.0.0.1:$port"] }, scouting: { multicast: { enabled: false } } }
Z
echo "local shared memory (one domain):"
"$bench" pong iox2_linkl_ & pids+=($!)
"$bench" ping iox2_linkl_ "$n"
for side in a b; do
  (cd "$dir/$side" && exec "$tunnel" --zenoh-config zenoh.json5 --poll "$poll" ${reactive:+--reactive} -a 'qphil/link/*' >"$dir/$side.log" 2>&1) & pids+=($!)
done
"$bench" pong iox2_linkb_ & pids+=($!)
echo "through the zenoh link (two domains, tunnels polling every $poll ms${reactive:+, reactive}):"
"$bench" ping iox2_linka_ "$n"
