#!/usr/bin/env bash
# Learner <-> worker round trips (`qphil bench ipc`: iceoryx2 and a Unix socket, trivial env
# step) beside gymnasium's AsyncVectorEnv with the peer's trivial env, interleaved over ROUNDS
# rounds on an unpinned 2-core machine. Usage: benches/ipc_vs_gym.sh [ROUNDS]
# (VENV_PEERS: a venv with gymnasium and numpy)
set -euo pipefail
cd "$(dirname "$0")/.."
rounds=${1:-3}
venv=${VENV_PEERS:-../.venv-peers}
cargo build --release --quiet
for r in $(seq "$rounds"); do
  echo "round $r qphil: $(target/release/qphil bench ipc --json | tr -d '\n ')"
  echo "round $r gym: $("$venv/bin/python" benches/gym_vecenv_sizes.py 1 8 64 | tr -d '\n ')"
done
