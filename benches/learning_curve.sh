#!/usr/bin/env bash
# Success against training steps for HIQL and QPHIL on one maze (RESULTS.md, "Is the budget
# enough?"): one run per agent of STEPS updates per low-level learner with `--save-every
# EVERY` (each `steps-N/` folder is the checkpoint a run of N steps trains), every snapshot
# and the final checkpoint evaluated over 1,000 random pairs with eval seed = training seed,
# on the collection-seed-100 dataset of the tables. One JSON line per point.
# Usage: benches/learning_curve.sh   (MAZE=large SEED=0 STEPS=64000 EVERY=8000
#        AGENTS="hiql qphil" OUT=folder QPHIL_BIN=...)
set -euo pipefail
cd "$(dirname "$0")/.."
maze=${MAZE:-large}; seed=${SEED:-0}; steps=${STEPS:-64000}; every=${EVERY:-8000}
out=${OUT:-target/qphil-curve}
mkdir -p "$out"
[ -n "${QPHIL_BIN:-}" ] || cargo build --release --quiet
q=${QPHIL_BIN:-target/release/qphil}
data="$out/pointmaze-$maze-diverse.npz"
[ -f "$data" ] || $q collect "pointmaze-$maze" --style diverse --seed 100 --out "$data" >&2
printf 'steps = %s\n' "$steps" > "$out/hiql.toml"
printf '[landmark_policy]\nsteps = %s\n[goal_policy.iql]\nsteps = %s\n' "$steps" "$steps" > "$out/qphil.toml"
for a in ${AGENTS:-hiql qphil}; do
  dir="$out/pointmaze-$maze-$a-seed-$seed"
  t0=$(date +%s)
  $q train "$a" --dataset "$data" --out "$dir" --seed "$seed" --config "$out/$a.toml" --save-every "$every" --resume > "$dir.train.log" 2>&1
  echo "{\"agent\": \"$a\", \"train_s\": $(( $(date +%s) - t0 ))}" >&2
  for n in $(seq "$every" "$every" "$steps"); do
    ck="$dir/steps-$n"; [ "$n" = "$steps" ] && ck="$dir"
    [ -f "$ck/results.json" ] || $q eval --checkpoint "$ck" --env "pointmaze-$maze" --pairs 1000 --seed "$seed" --jobs 1 \
      --out "$ck/results.json" > /dev/null 2>&1
    python3 -c "import json,sys; r=json.load(open('$ck/results.json')); print(json.dumps({'maze':'$maze','agent':'$a','seed':$seed,'steps':$n,'success':r['success_rate'],'ci95':r['success_ci95']}))"
  done
done
