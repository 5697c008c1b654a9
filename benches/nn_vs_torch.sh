#!/usr/bin/env bash
# qphil's network core (`qphil bench nn`) beside PyTorch CPU (../shared/peers/torch_nn.py),
# one thread, pinned to core 0, interleaved over ROUNDS rounds (the first also times the
# larger GPT). Usage: benches/nn_vs_torch.sh [ROUNDS]   (VENV_PEERS: a venv with torch)
set -euo pipefail
cd "$(dirname "$0")/.."
rounds=${1:-3}
venv=${VENV_PEERS:-../.venv-peers}
cargo build --release --quiet
for r in $(seq "$rounds"); do
  large=""; [ "$r" = 1 ] && large="--large-gpt"
  echo "round $r qphil: $(taskset -c 0 target/release/qphil bench nn --json $large | tr -d '\n ')"
  echo "round $r torch: $(THREADS=1 taskset -c 0 "$venv/bin/python" ../shared/peers/torch_nn.py | tr -d '\n ')"
done
