#!/usr/bin/env bash
# The GPT train step (2 layers, d 128, 4 heads, batch 64 x context 32), qphil beside PyTorch,
# in ROUNDS short paired runs (each the median of 10 steps; one thread, pinned to core 0),
# alternating which goes first. The host's speed drifts by up to 1.5x within minutes, so
# each round's ratio compares two runs a few seconds apart; the summary is the median ratio.
# Usage: benches/gpt_vs_torch.sh [ROUNDS]   (VENV_PEERS: a venv with torch)
set -euo pipefail
cd "$(dirname "$0")/.."
rounds=${1:-10}
venv=${VENV_PEERS:-../.venv-peers}
cargo build --release --quiet
qphil() { taskset -c 0 target/release/qphil bench nn --gpt-only --json | sed -n 's/.*"gpt_2l_d128_b64_ctx32_train_ms": *\([0-9.]*\).*/\1/p'; }
torch() { taskset -c 0 "$venv/bin/python" benches/gpt_step_torch.py 2>/dev/null; }
ratios=()
for r in $(seq "$rounds"); do
  if (( r % 2 )); then q=$(qphil); t=$(torch); else t=$(torch); q=$(qphil); fi
  ratio=$(python3 -c "print(f'{$t / $q:.2f}')")
  ratios+=("$ratio")
  echo "round $r: qphil $q ms, PyTorch $t ms, PyTorch / qphil $ratio"
done
python3 -c "import statistics, sys; r = sorted(map(float, sys.argv[1:])); print(f'median ratio {statistics.median(r):.2f} over {len(r)} rounds (lowest {r[0]:.2f}, highest {r[-1]:.2f})')" "${ratios[@]}"
