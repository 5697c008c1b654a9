#!/usr/bin/env bash
# Side-by-side simulator speed on one core: qphil's envs (`qphil bench sim`) and the MuJoCo
# peers of ../shared/peers (Gymnasium-Robotics AntMaze and its raw C loop, OGBench AntMaze),
# interleaved in rounds so that the machine's drift hits both alike.
# Usage: benches/sim_vs_mujoco.sh [OUT.jsonl] [ROUNDS]; then benches/summarize_sim.py OUT.jsonl
# The peers need the venvs of ../shared/peers/README.md (paths in VENV_PEERS, VENV_OGBENCH).
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-target/bench-sim.jsonl}
rounds=${2:-3}
peers=${PEERS:-../shared/peers}
venv_peers=${VENV_PEERS:-../.venv-peers}
venv_ogbench=${VENV_OGBENCH:-../.venv-ogbench}
cargo build --release --quiet
q=${CARGO_TARGET_DIR:-target}/release/qphil
: > "$out"
run() { taskset -c 0 "$@" 2>/dev/null | tr -d '\n' >> "$out"; echo >> "$out"; }
for _ in $(seq "$rounds"); do
  for maze in medium large; do
    run $q bench sim antmaze-$maze --envs 1 --steps 2000 --json
    run $q bench sim antmaze-$maze --envs 1 --steps 2000 --solver-iterations 3 --json
    run $q bench sim antmaze-$maze --physics gymnasium --envs 1 --steps 2000 --json
    run $q bench sim antmaze-$maze --envs 64 --steps 40 --json
    run $q bench sim antmaze-$maze --envs 1 --steps 2000 --no-merge-walls --json
    run $q bench sim pointmaze-$maze --envs 1 --steps 200000 --json
    run $q bench sim pointmaze-$maze --envs 64 --steps 4000 --json
  done
  STEPS=2000 run "$venv_peers/bin/python" "$peers/mujoco_antmaze.py"
  STEPS=2000 run "$venv_ogbench/bin/python" "$peers/ogbench_antmaze.py"
done
echo "wrote $out"
