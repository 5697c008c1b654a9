#!/usr/bin/env bash
# Transitions per second of `qphil collect` on 1 core (taskset -c 0, --jobs 1) and on 2 cores
# (--jobs 2), interleaved over ROUNDS rounds. Usage: benches/collect_rate.sh [ROUNDS]
set -euo pipefail
cd "$(dirname "$0")/.."
rounds=${1:-2}
cargo build --release --quiet
q=target/release/qphil
out=$(mktemp -d)
for r in $(seq "$rounds"); do
  for env in antmaze-medium pointmaze-medium; do
    if [ $env = antmaze-medium ]; then eps=12; else eps=999; fi
    for jobs in 1 2; do
      pin=""; [ $jobs = 1 ] && pin="taskset -c 0"
      t0=$(date +%s.%N)
      $pin $q collect $env --style diverse --episodes $eps --steps 1001 --jobs $jobs --out "$out/d.npz" >/dev/null 2>&1
      t1=$(date +%s.%N)
      python3 -c "print('round $r $env jobs $jobs: %.0f transitions/s (%d transitions in %.1f s, file written)' % ($eps*1001/($t1-$t0), $eps*1001, $t1-$t0))"
    done
  done
done
rm -rf "$out"
