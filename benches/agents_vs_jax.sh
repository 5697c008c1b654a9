#!/usr/bin/env bash
# Per-update speed of the baseline agents against OGBench's own JAX agents, side by side on
# one core (BENCHMARKS.md): ROUNDS paired rounds, each `qphil bench agents` then
# ../shared/peers/ogbench_agent_step.py on the same shapes, alternating; prints each round
# and the median of the per-round ratios (JAX ms / qphil ms) per agent.
# Usage: benches/agents_vs_jax.sh [--small]   (ROUNDS=5, AGENTS=hiql,gciql,gcivl,gcbc,
#        VENV=the OGBench venv of ../shared/peers/README.md, default ../.venv-ogbench,
#        QPHIL_BIN=a copy of the binary, else this checkout's release build)
set -euo pipefail
cd "$(dirname "$0")/.."
small=${1:-}
rounds=${ROUNDS:-5}
venv=${VENV:-../.venv-ogbench}
peer=../shared/peers/ogbench_agent_step.py
[ -x "$venv/bin/python" ] || { echo "no OGBench venv at $venv (see ../shared/peers/README.md)" >&2; exit 1; }
agents=${AGENTS:-hiql,gciql,gcivl,gcbc}
[ -n "${QPHIL_BIN:-}" ] || cargo build --release --quiet
q=${QPHIL_BIN:-target/release/qphil}
out=$(mktemp -d)
for r in $(seq "$rounds"); do
  taskset -c 0 "$q" bench agents --agents "$agents" $small --json > "$out/qphil-$r.json"
  taskset -c 0 "$venv/bin/python" "$peer" --agents "$agents" $small > "$out/jax-$r.json"
done
python3 - "$out" "$rounds" <<'PY'
import json, statistics, sys
out, rounds = sys.argv[1], int(sys.argv[2])
rows = {}
for r in range(1, rounds + 1):
    q = json.load(open(f"{out}/qphil-{r}.json"))
    j = json.load(open(f"{out}/jax-{r}.json"))
    for a in q["agents"]:
        jm = j["ms_per_update"][a["agent"]]["median"]
        rows.setdefault(a["agent"], []).append((a["ms_per_update"], jm, a["floor_ms"], a["gflop_per_update"]))
spec = q["spec"]
print(f"batch {spec['batch']}, hidden {spec['hidden']}, {rounds} paired rounds, one core")
print("| agent | qphil ms | JAX ms | JAX / qphil (median of rounds) | GFLOP per update | qphil GFLOP/s | products alone ms | floor share |")
print("|---|---|---|---|---|---|---|---|")
for name, v in rows.items():
    q_ms = statistics.median(x[0] for x in v)
    j_ms = statistics.median(x[1] for x in v)
    ratio = statistics.median(x[1] / x[0] for x in v)
    floor = statistics.median(x[2] for x in v)
    share = statistics.median(x[2] / x[0] for x in v)
    print(f"| {name} | {q_ms:.2f} | {j_ms:.2f} | {ratio:.2f}x | {v[0][3]:.3f} | {v[0][3] / q_ms * 1e3:.1f} | {floor:.2f} | {100 * share:.0f}% |")
PY
