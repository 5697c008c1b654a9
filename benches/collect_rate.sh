#!/usr/bin/env bash
# `qphil collect` on 1 and 2 cores beside two raw simulator processes, interleaved over
# ROUNDS rounds: the 2-core speed-up of collection against the speed-up the machine gives two
# independent simulator processes (`qphil bench sim`, one per core) in the same round.
# Usage: benches/collect_rate.sh [ROUNDS] [EPISODES]   (ant, diverse style, 1001-step episodes)
set -euo pipefail
cd "$(dirname "$0")/.."
rounds=${1:-3}
eps=${2:-12}
cargo build --release --quiet
q=target/release/qphil
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT
rate() { python3 -c "import json,sys; print(json.load(open(sys.argv[1]))['env_steps_per_s'])" "$1"; }
now() { date +%s.%N; }
for r in $(seq "$rounds"); do
  # Raw simulator: one process on core 0, then two at once on cores 0 and 1.
  taskset -c 0 $q bench sim antmaze-medium --steps 4000 --json > "$out/a.json"
  one=$(rate "$out/a.json")
  taskset -c 0 $q bench sim antmaze-medium --steps 4000 --json > "$out/b.json" &
  taskset -c 1 $q bench sim antmaze-medium --steps 4000 --seed 1 --json > "$out/c.json"
  wait
  two=$(python3 -c "print($(rate "$out/b.json") + $(rate "$out/c.json"))")
  # Collection: --jobs 1 on core 0, then --jobs 2 on cores 0 and 1 (the .npz write included).
  t0=$(now); taskset -c 0 $q collect antmaze-medium --style diverse --episodes "$eps" --steps 1001 --jobs 1 --out "$out/d.npz" >/dev/null 2>&1; t1=$(now)
  t2=$(now); taskset -c 0,1 $q collect antmaze-medium --style diverse --episodes "$eps" --steps 1001 --jobs 2 --out "$out/d.npz" >/dev/null 2>&1; t3=$(now)
  python3 - "$r" "$one" "$two" "$t0" "$t1" "$t2" "$t3" "$eps" <<'EOF'
import sys
r, one, two, t0, t1, t2, t3, eps = sys.argv[1], *map(float, sys.argv[2:8]), int(sys.argv[8])
c1, c2 = eps * 1001 / (t1 - t0), eps * 1001 / (t3 - t2)
raw, col = two / one, c2 / c1
print(f"round {r}: raw sim 1 process {one:.0f}, 2 processes {two:.0f} env steps/s (x{raw:.2f}); "
      f"collect --jobs 1 {c1:.0f}, --jobs 2 {c2:.0f} transitions/s (x{col:.2f}); collect speed-up / raw speed-up {col / raw:.2f}")
EOF
done
