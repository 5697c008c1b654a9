#!/usr/bin/env bash
# Throughput of `qphil finetune` (BENCHMARKS.md): the same fine-tuning three ways in one run,
#   1. evaluation only: `qphil eval` of the checkpoint through W workers of M envs (env steps/s),
#   2. `--sync`: rollouts and updates one after the other, each timed alone,
#   3. the default: the training thread updating while the workers step,
# and the ratios: (3)'s env steps/s over (1)'s, (3)'s updates/s over (2)'s update phase
# (over the run's wall time, which the update-to-data ratio caps, and over the training
# thread's busy time: its speed while the workers step). A UTD near (2)'s updates/s over
# (1)'s env steps/s keeps both sides busy.
# Usage: CHECKPOINT=DIR DATASET=FILE.npz ENV=ENV [STEPS=100000] [UTD=0.02] [W="1 2"] [M=16]
#        [PAIRS=200] [QPHIL_BIN=...] benches/finetune_throughput.sh
set -euo pipefail
cd "$(dirname "$0")/.."
[ -n "${QPHIL_BIN:-}" ] || cargo build --release --quiet
q=${QPHIL_BIN:-target/release/qphil}
steps=${STEPS:-100000}; utd=${UTD:-0.02}; m=${M:-16}; pairs=${PAIRS:-200}
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT
# One evaluation at the start and one at the end (eval_every past the run), no checkpoint
# on the way: the timed phases are rollouts and updates.
printf 'updates_per_step = %s\neval_every = %s\ncheckpoint_every = %s\neval_pairs = 50\n' "$utd" "$((steps * 10))" "$((steps * 10))" > "$out/ft.toml"
for w in ${W:-1 2}; do
  $q eval --checkpoint "$CHECKPOINT" --env "$ENV" --pairs "$pairs" --workers "$w" --envs-per-worker "$m" --out "$out/eval.json" > /dev/null 2>&1
  for mode in sync default; do
    flag=(); [ "$mode" = sync ] && flag=(--sync)
    $q finetune --checkpoint "$CHECKPOINT" --dataset "$DATASET" --env "$ENV" --out "$out/$mode-$w" --config "$out/ft.toml" \
      --online-steps "$steps" --workers "$w" --envs-per-worker "$m" "${flag[@]}" > "$out/$mode-$w.log" 2>&1
  done
  python3 - "$out" "$w" "$ENV" "$utd" "$m" <<'PY'
import json, re, sys
out, w, env, utd, m = sys.argv[1:6]
e = json.load(open(f"{out}/eval.json"))
eval_rate = e["env_steps"] / e["wall_seconds"]
def run(mode):
    text = open(f"{out}/{mode}-{w}.log").read()
    log = json.load(open(f"{out}/{mode}-{w}/finetune_log.json"))
    steps = int(re.search(r"(\d+) env steps \(", text).group(1))
    updates = int(re.search(r"(\d+) updates \(", text).group(1))
    return steps, updates, log
s_steps, s_updates, s = run("sync")
d_steps, d_updates, d = run("default")
# The default run's wall time less its evaluations: the overlapped rollouts and updates.
d_wall = d["wall_s"] - d["eval_s"]
row = {
    "env": env, "workers": int(w), "envs_per_worker": int(m), "updates_per_step": float(utd),
    "eval_only_env_steps_per_s": round(eval_rate),
    "sync_rollout_env_steps_per_s": round(s_steps / s["rollout_s"]),
    "sync_updates_per_s": round(s_updates / s["update_s"], 1),
    "sync_wall_s": round(s["wall_s"] - s["eval_s"], 1),
    "default_env_steps_per_s": round(d_steps / d_wall),
    "default_updates_per_s": round(d_updates / d_wall, 1),
    "default_updates_per_busy_s": round(d_updates / d["update_s"], 1),
    "default_wall_s": round(d_wall, 1),
    "env_ratio_vs_eval_only": round(d_steps / d_wall / eval_rate, 3),
    "update_ratio_vs_updates_alone": round(d_updates / d_wall / (s_updates / s["update_s"]), 3),
    "busy_update_ratio_vs_updates_alone": round(d_updates / d["update_s"] / (s_updates / s["update_s"]), 3),
}
print(json.dumps(row), flush=True)
PY
done
