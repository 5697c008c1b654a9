#!/usr/bin/env bash
# Side-by-side simulator speed on one core: qphil's envs (bench sim) and the MuJoCo peers of
# ../shared/peers (Gymnasium-Robotics AntMaze + its raw C loop, OGBench AntMaze), in one run.
# Usage: benches/sim_vs_mujoco.sh [OUT.jsonl]   (peers need ../shared/peers/README.md's venvs)
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-target/bench-sim.jsonl}
peers=${PEERS:-../shared/peers}
venv_peers=${VENV_PEERS:-../.venv-peers}
venv_ogbench=${VENV_OGBENCH:-../.venv-ogbench}
cargo build --release --quiet
q=target/release/qphil
: > "$out"
run() { taskset -c 0 "$@" | tr -d '\n' >> "$out"; echo >> "$out"; }
for round in 1 2; do
  for maze in medium large; do
    for physics in d4rl gymnasium; do
      run $q bench sim antmaze-$maze --physics $physics --envs 1 --steps 2000 --json
      run $q bench sim antmaze-$maze --physics $physics --envs 64 --steps 60 --json
    done
    run $q bench sim antmaze-$maze --envs 1 --steps 2000 --solver-iterations 4 --json
    run $q bench sim antmaze-$maze --envs 1 --steps 2000 --solver-iterations 1 --json
    run $q bench sim antmaze-$maze --envs 1 --steps 2000 --no-merge-walls --json
    run $q bench sim pointmaze-$maze --envs 1 --steps 200000 --json
    run $q bench sim pointmaze-$maze --envs 64 --steps 5000 --json
  done
  if [ -x "$venv_peers/bin/python" ]; then run "$venv_peers/bin/python" "$peers/mujoco_antmaze.py"; fi
  if [ -x "$venv_ogbench/bin/python" ]; then run "$venv_ogbench/bin/python" "$peers/ogbench_antmaze.py"; fi
done
echo "wrote $out"
