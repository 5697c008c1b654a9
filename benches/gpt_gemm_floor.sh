#!/usr/bin/env bash
# The floor under the GPT train step: its matrix products alone, in faer (what qphil's
# network core is written on) and in PyTorch, beside both full steps, one thread, pinned to
# core 0, over ROUNDS rounds. Usage: benches/gpt_gemm_floor.sh [ROUNDS]  (VENV_PEERS: torch)
set -euo pipefail
cd "$(dirname "$0")/.."
rounds=${1:-2}
venv=${VENV_PEERS:-../.venv-peers}
cargo bench --quiet -p learner --bench gpt_gemms --no-run
cargo build --release --quiet
for r in $(seq "$rounds"); do
  echo "round $r: $(taskset -c 0 cargo bench -q -p learner --bench gpt_gemms --)"
  echo "round $r: $(taskset -c 0 "$venv/bin/python" benches/gpt_gemms_torch.py)"
  echo "round $r qphil step: $(taskset -c 0 target/release/qphil bench nn --json | grep gpt_2l)"
  echo "round $r torch step: $(THREADS=1 taskset -c 0 "$venv/bin/python" ../shared/peers/torch_nn.py 2>/dev/null | grep gpt_2l_d128_b64)"
done
