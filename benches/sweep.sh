#!/usr/bin/env bash
# The same small sweep for every method (RESULTS.md, "The same small sweep for every
# method"): on one point-maze dataset (collection seed 100, as benches/baselines_table.sh),
# each agent is trained with its defaults and with one knob at a time moved by a factor of
# 3 either way:
#   lr   the learning rate of every network it trains (x 1/3, x 3);
#   ext  its policy-extraction knob (x 1/3, x 3): the AWR inverse temperature of GCIVL
#        (beta), HIQL (low_alpha and high_alpha together) and QPHIL (beta of both
#        policies), where more is greedier; GCIQL's DDPG+BC behaviour-cloning weight alpha,
#        where more is closer to the data. GCBC has none.
# Each run is evaluated over 1,000 validation pairs (eval seed VAL_SEED, not one of the
# table's eval seeds 0-2) to choose, and over the table's pairs (eval seed = SEED) so the
# default's row can be checked against the table. One JSON line per run; finished runs are
# kept. One core per copy: training runs on the threads it has, evaluation with --jobs 1.
# Usage: benches/sweep.sh   (MAZE=large SEED=0 VAL_SEED=1000 OUT=folder
#        AGENTS="qphil hiql hiql-norep gcivl gciql gcbc" VARIANTS="default lr/3 lr*3 ext/3 ext*3";
#        more variants: lr*10, lr*30)
set -euo pipefail
cd "$(dirname "$0")/.."
maze=${MAZE:-large}
seed=${SEED:-0}
val=${VAL_SEED:-1000}
agents=${AGENTS:-"qphil hiql hiql-norep gcivl gciql gcbc"}
variants=${VARIANTS:-"default lr/3 lr*3 ext/3 ext*3"}
out=${OUT:-target/qphil-sweep}
mkdir -p "$out"
[ -n "${QPHIL_BIN:-}" ] || cargo build --release --quiet
q=${QPHIL_BIN:-target/release/qphil}
data="$out/pointmaze-$maze-diverse.npz"
[ -f "$data" ] || $q collect "pointmaze-$maze" --style diverse --seed 100 --out "$data.part.npz" >&2
[ -f "$data" ] || mv "$data.part.npz" "$data"

# settings VARIANT AGENT: the TOML that moves the knob (empty for the default), from the
# agent's own defaults (qphil train KIND --print-config).
settings() {
  local v=$1 a=$2 f
  case $v in default) return ;; lr/3) f=0.333333333 ;; lr\*3) f=3 ;; lr\*10) f=10 ;; lr\*30) f=30 ;; ext/3) f=0.333333333 ;; ext\*3) f=3 ;;
    *) echo "unknown variant $v" >&2; exit 1 ;; esac
  local kind=${a%-norep}
  [ "$a" = hiql-norep ] && echo 'use_rep = false'
  python3 - "$kind" "${v%[/*]*}" "$f" <<'PY'
import sys, tomllib, subprocess, os
kind, knob, f = sys.argv[1], sys.argv[2], float(sys.argv[3])
cfg = tomllib.loads(subprocess.run([os.environ["Q"], "train", kind, "--print-config"], check=True,
                                   capture_output=True, text=True).stdout)
g = lambda v: float(f"{v * f:.4g}")
if kind == "qphil":
    for sec, tab in (("landmark_policy", cfg["landmark_policy"]), ("goal_policy.iql", cfg["goal_policy"]["iql"])):
        key = "lr" if knob == "lr" else "beta"
        print(f"[{sec}]\n{key} = {g(tab[key])}")
elif knob == "lr":
    tab, pre = (cfg["iql"], "[iql]\n") if kind == "gcivl" else (cfg, "")
    print(f"{pre}lr = {g(tab['lr'])}")
elif kind == "gcivl":
    print(f"[iql]\nbeta = {g(cfg['iql']['beta'])}")
elif kind == "hiql":
    print(f"low_alpha = {g(cfg['low_alpha'])}\nhigh_alpha = {g(cfg['high_alpha'])}")
elif kind == "gciql":
    print(f"alpha = {g(cfg['alpha'])}")
else:
    sys.exit(f"{kind} has no extraction knob")
PY
}
export Q=$q

for a in $agents; do
  for v in $variants; do
    [ "$a" = gcbc ] && [ "${v#ext}" != "$v" ] && continue
    case $v in default) name=$a ;; lr/3) name=$a-lr-d3 ;; lr\*3) name=$a-lr-x3 ;; lr\*10) name=$a-lr-x10 ;; lr\*30) name=$a-lr-x30 ;;
      ext/3) name=$a-ext-d3 ;; ext\*3) name=$a-ext-x3 ;; esac
    dir="$out/pointmaze-$maze-$name-seed-$seed"
    cfgfile="$out/$name.toml"
    { [ "$a" = hiql-norep ] && [ "$v" = default ] && echo 'use_rep = false'; settings "$v" "$a"; } > "$cfgfile"
    kind=${a%-norep}
    t0=$(date +%s.%N)
    $q train "$kind" --dataset "$data" --out "$dir" --seed "$seed" --config "$cfgfile" --resume > "$dir.train.log" 2>&1
    t1=$(date +%s.%N)
    for e in "$val" "$seed"; do
      [ -f "$dir/results-$e.json" ] || $q eval --checkpoint "$dir" --env "pointmaze-$maze" --pairs 1000 --seed "$e" \
        --jobs 1 --out "$dir/results-$e.json" > "$dir.eval-$e.log" 2>&1
    done
    python3 - "$dir" "$maze" "$a" "$v" "$seed" "$val" "$cfgfile" "$t0" "$t1" <<'PY'
import json, sys
d, m, a, v, s, e, cfg = sys.argv[1:8]
t0, t1 = map(float, sys.argv[8:10])
r = {k: json.load(open(f"{d}/results-{k}.json")) for k in (e, s)}
print(json.dumps({"maze": m, "agent": a, "variant": v, "seed": int(s), "settings": open(cfg).read().strip(),
                  "val_success": r[e]["success_rate"], "val_ci95": r[e]["success_ci95"],
                  "table_success": r[s]["success_rate"], "train_s": round(t1 - t0, 1)}), flush=True)
PY
  done
done
