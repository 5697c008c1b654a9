#!/usr/bin/env bash
# Runs every coverage-guided fuzz target (cargo fuzz, libFuzzer, overflow checks on) for
# SECONDS each, or until RUNS inputs, growing a working corpus outside the repo from the
# seeds of fuzz/corpus/TARGET and the crashes of fuzz/regressions/TARGET, and prints one line
# per target: inputs run, inputs/s, coverage. A crash stops its target and is left in
# fuzz/artifacts/TARGET/ (copy it to fuzz/regressions/TARGET/ once fixed).
#
# Usage: fuzz/run_all.sh [SECONDS] [RUNS] [TARGET...]    (defaults: 60, unlimited, all)
set -uo pipefail
cd "$(dirname "$0")"
seconds=${1:-60}
runs=${2:--1}
shift $(( $# > 2 ? 2 : $# ))
targets=${*:-maze npy npz checkpoint config results messages worker_args host_messages}
work=${FUZZ_WORK:-/tmp/qphil-fuzz-corpus}
flags=(-O -a -s none)
cargo fuzz build "${flags[@]}" >/dev/null 2>&1 || cargo fuzz build "${flags[@]}"
status=0
for t in $targets; do
  mkdir -p "$work/$t" regressions/$t
  log="$work/$t.log"
  cargo fuzz run "${flags[@]}" "$t" "$work/$t" corpus/$t regressions/$t -- \
    -max_total_time="$seconds" -runs="$runs" -malloc_limit_mb=512 -rss_limit_mb=2048 -timeout=10 \
    -print_final_stats=1 >"$log" 2>&1
  rc=$?
  execs=$(grep -o 'stat::number_of_executed_units: *[0-9]*' "$log" | grep -o '[0-9]*$')
  time_s=$(grep -o 'Done [0-9]* runs in [0-9]* second' "$log" | grep -o 'in [0-9]*' | grep -o '[0-9]*')
  cov=$(grep -o 'cov: [0-9]* ft: [0-9]*' "$log" | tail -1)
  corp=$(grep -o 'corp: [0-9]*' "$log" | tail -1)
  if [ $rc -ne 0 ]; then
    status=1
    echo "$t: FAILED (rc $rc) after ${execs:-?} inputs; see $log and artifacts/$t/"
    grep -m3 -E 'panicked|ERROR|SUMMARY' "$log"
  else
    echo "$t: ${execs:-?} inputs in ${time_s:-?} s ($(( ${execs:-0} / (${time_s:-1} > 0 ? ${time_s:-1} : 1) )) /s), $cov, $corp"
  fi
done
exit $status
