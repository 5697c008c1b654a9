#!/usr/bin/env bash
# The baselines on point-maze diverse datasets (RESULTS.md, "QPHIL against the baselines"):
# per maze one dataset (collection seed 100, as benches/qphil_results.sh); per agent and
# seed, train with the kind's defaults (or its settings file below), then evaluate over
# 1,000 random pairs with eval seed = the training seed, so every method meets the same
# pairs. Prints one JSON line per run; finished runs are kept (train --resume, and a run
# whose results.json exists is not evaluated again). One core: training is one thread and
# the evaluation runs with --jobs 1, so two copies can share a 2-core machine.
# Usage: benches/baselines_table.sh   (MAZES="medium large", SEEDS="0 1 2",
#        AGENTS="hiql hiql-norep gcivl gciql gcbc", OUT=folder)
set -euo pipefail
cd "$(dirname "$0")/.."
mazes=${MAZES:-"medium large ultra extreme"}
seeds=${SEEDS:-"0 1 2"}
agents=${AGENTS:-"hiql hiql-norep gcivl gciql gcbc"}
out=${OUT:-target/qphil-results}
mkdir -p "$out"
# QPHIL_BIN: a copy of the binary, so that a rebuild during a long run changes nothing.
[ -n "${QPHIL_BIN:-}" ] || cargo build --release --quiet
q=${QPHIL_BIN:-target/release/qphil}
printf 'use_rep = false\n' > "$out/hiql-norep.toml"
for m in $mazes; do
  data="$out/pointmaze-$m-diverse.npz"
  [ -f "$data" ] || $q collect "pointmaze-$m" --style diverse --seed 100 --out "$data" >&2
  for a in $agents; do
    for s in $seeds; do
      dir="$out/pointmaze-$m-$a-seed-$s"
      kind=${a%-norep}; cfg=(); [ "$a" = hiql-norep ] && cfg=(--config "$out/hiql-norep.toml")
      t0=$(date +%s.%N)
      $q train "$kind" --dataset "$data" --out "$dir" --seed "$s" "${cfg[@]}" --resume > "$dir.train.log" 2>&1
      t1=$(date +%s.%N)
      [ -f "$dir/results.json" ] || $q eval --checkpoint "$dir" --env "pointmaze-$m" --pairs 1000 --seed "$s" --jobs 1 \
        --out "$dir/results.json" > "$dir.eval.log" 2>&1
      t2=$(date +%s.%N)
      python3 - "$dir/results.json" "$m" "$a" "$s" "$t0" "$t1" "$t2" <<'PY'
import json, sys
r = json.load(open(sys.argv[1]))
m, a, s, t0, t1, t2 = sys.argv[2], sys.argv[3], int(sys.argv[4]), *map(float, sys.argv[5:8])
print(json.dumps({"maze": m, "agent": a, "seed": s, "success": r["success_rate"], "ci95": r["success_ci95"],
                  "train_s": round(t1 - t0, 1), "eval_s": round(t2 - t1, 1)}), flush=True)
PY
    done
  done
done
