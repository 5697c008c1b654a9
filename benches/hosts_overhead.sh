#!/usr/bin/env bash
# The zenoh layer's overhead: the same expert evaluation through `qphil eval --hosts` with one
# local `qphil host --workers W` against `qphil eval --workers W`, alternating in one run;
# wall time of each command, and the coordinator's per-chunk transfer times.
# Usage: benches/hosts_overhead.sh [ENV] [PAIRS] [CHUNK] [REPEATS] [W]
# QPHIL_HOST_BIN runs the host from another build (to compare two builds of the host).
set -euo pipefail
cd "$(dirname "$0")/.."
env_id="${1:-antmaze-medium}"; pairs="${2:-256}"; chunk="${3:-64}"; reps="${4:-3}"; workers="${5:-1}"
bin="${QPHIL_BIN:-target/release/qphil}"
host_bin="${QPHIL_HOST_BIN:-$bin}"
[ -x "$bin" ] || cargo build --release
dir=$(mktemp -d /tmp/qphil-hosts-bench.XXXXXX)
port=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
QPHIL_IPC_DOMAIN=benchhost "$host_bin" host --listen "tcp/127.0.0.1:$port" --workers "$workers" --cache "$dir/cache" 2>"$dir/host.log" &
host=$!
trap 'kill $host 2>/dev/null; wait $host 2>/dev/null; rm -rf "$dir"' EXIT
until grep -q "qphil host" "$dir/host.log"; do sleep 0.1; done
wall() { local t0 t1; t0=$(date +%s.%N); "$@" >/dev/null 2>"$dir/last.log"; t1=$(date +%s.%N); echo "$t1 - $t0" | bc; }
echo "$env_id, $pairs expert pairs, chunks of $chunk, $workers workers, $(nproc) cores"
printf "%-8s %12s %12s %8s\n" run "workers $workers s" "1 host s" ratio
for r in $(seq "$reps"); do
  a=$(wall env QPHIL_IPC_DOMAIN=benchlocal "$bin" eval --policy expert --env "$env_id" --pairs "$pairs" --workers "$workers" --out "$dir/local.json")
  b=$(wall "$bin" eval --policy expert --env "$env_id" --pairs "$pairs" --hosts "tcp/127.0.0.1:$port" --chunk "$chunk" --out "$dir/hosts.json")
  grep "per chunk" "$dir/last.log" | sed 's/^/  /'
  cmp -s <(python3 -c "import json,sys; print(json.load(open(sys.argv[1]))['episodes'])" "$dir/local.json") \
         <(python3 -c "import json,sys; print(json.load(open(sys.argv[1]))['episodes'])" "$dir/hosts.json") \
    || { echo "error: the results differ" >&2; exit 1; }
  printf "%-8s %12.2f %12.2f %8.3f\n" "$r" "$a" "$b" "$(echo "$b / $a" | bc -l)"
done
