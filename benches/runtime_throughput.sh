#!/usr/bin/env bash
# End-to-end evaluation throughput (env steps per second, the scripted expert as the policy)
# through the runtime with 1 and 2 worker processes, beside the in-process path with 1 and 2
# threads and the raw simulator benchmark, on one maze, in one session.
# Usage: benches/runtime_throughput.sh [ENV] [PAIRS] [ENVS_PER_WORKER]
set -euo pipefail
cd "$(dirname "$0")/.."
env=${1:-antmaze-medium}
pairs=${2:-192}
m=${3:-8}
cargo build --release --quiet
q=target/release/qphil
tmp=$(mktemp -d)
rate() { python3 -c 'import json,sys; r=json.load(open(sys.argv[1])); print("%.0f env steps/s (%d steps, %.1f s, %s)" % (r["env_steps"] / r["wall_seconds"], r["env_steps"], r["wall_seconds"], r["execution"]))' "$1"; }
echo "raw simulator, 1 thread, $m envs: $($q bench sim "$env" --envs "$m" --steps 300 --json | python3 -c 'import json,sys; print("%.0f env steps/s" % json.load(sys.stdin)["env_steps_per_s"])')"
# The machine's own two-core ceiling: two raw simulator processes at once, summed.
two=$( ( $q bench sim "$env" --envs "$m" --steps 300 --json & $q bench sim "$env" --envs "$m" --steps 300 --json; wait ) | python3 -c 'import json,sys; t=sys.stdin.read().replace("}\n{","}@@{").split("@@"); print("%.0f env steps/s" % sum(json.loads(x)["env_steps_per_s"] for x in t))')
echo "raw simulator, 2 processes at once, $m envs each: $two"
for run in "--workers 0 --jobs 1" "--workers 1" "--workers 0 --jobs 2" "--workers 2"; do
  $q eval --policy expert --env "$env" --pairs "$pairs" --envs-per-worker "$m" $run --out "$tmp/r.json" 2>/dev/null >/dev/null
  echo "eval $run: $(rate "$tmp/r.json")"
done
rm -rf "$tmp"
