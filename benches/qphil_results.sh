#!/usr/bin/env bash
# QPHIL on point-maze diverse datasets (RESULTS.md): per maze, one dataset (the style's
# default size, collection seed 100); per seed, with and without stitching augmentation:
# train with the default settings, then evaluate over 1,000 random pairs (eval seed = the
# training seed). Prints one JSON line per run; finished runs are kept (train --resume).
# Usage: benches/qphil_results.sh   (MAZES="medium large", SEEDS="0 1 2", OUT=folder)
set -euo pipefail
cd "$(dirname "$0")/.."
mazes=${MAZES:-"medium large ultra extreme"}
seeds=${SEEDS:-"0 1 2"}
out=${OUT:-target/qphil-results}
augs=${AUGS:-"on off"}
mkdir -p "$out"
cargo build --release --quiet
q=target/release/qphil
printf '[augmentation]\nenabled = false\n' > "$out/no-aug.toml"
for m in $mazes; do
  data="$out/pointmaze-$m-diverse.npz"
  [ -f "$data" ] || $q collect "pointmaze-$m" --style diverse --seed 100 --out "$data" >&2
  for aug in $augs; do
    for s in $seeds; do
      dir="$out/pointmaze-$m-aug-$aug-seed-$s"
      cfg=(); [ "$aug" = off ] && cfg=(--config "$out/no-aug.toml")
      t0=$(date +%s.%N)
      $q train qphil --dataset "$data" --out "$dir" --seed "$s" "${cfg[@]}" --resume > "$dir.train.log" 2>&1
      t1=$(date +%s.%N)
      $q eval --checkpoint "$dir" --env "pointmaze-$m" --pairs 1000 --seed "$s" --out "$dir/results.json" > "$dir.eval.log" 2>&1
      t2=$(date +%s.%N)
      $q eval --checkpoint "$dir" --env "pointmaze-$m" --pairs 1000 --seed "$s" --constrain-plans --out "$dir/results-constrained.json" >> "$dir.eval.log" 2>&1
      python3 - "$dir/results.json" "$m" "$aug" "$s" "$t0" "$t1" "$t2" "$dir/results-constrained.json" <<'PY'
import json, sys
r = json.load(open(sys.argv[1]))
c = json.load(open(sys.argv[8]))
m, aug, s, t0, t1, t2 = sys.argv[2], sys.argv[3], int(sys.argv[4]), *map(float, sys.argv[5:8])
print(json.dumps({"maze": m, "augmentation": aug, "seed": s, "success": r["success_rate"], "ci95": r["success_ci95"],
                  "success_constrained": c["success_rate"], "train_s": round(t1 - t0, 1), "eval_s": round(t2 - t1, 1),
                  "diagnostics": r["diagnostics"]}), flush=True)
PY
    done
  done
done
