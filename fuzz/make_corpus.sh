#!/usr/bin/env bash
# Writes the seed corpus fuzz/corpus/TARGET/ from real files: built-in mazes, NumPy-written
# arrays and archives (np.save, np.savez, np.savez_compressed: zip64 extra fields, deflate),
# a small qphil dataset, checkpoints of every agent kind trained for 2 steps at tiny sizes,
# every kind's printed settings and a results.json; `tests/fuzz.rs` (write_seed_corpus)
# adds the built-in mazes, shared-memory messages and worker command lines.
#
# Usage: fuzz/make_corpus.sh [PYTHON]   (PYTHON with numpy; default python3)
# Needs the release binary: cargo build --release.
set -euo pipefail
cd "$(dirname "$0")/.."
py=${1:-python3}
bin=${CARGO_TARGET_DIR:-target}/release/qphil
c=fuzz/corpus
rm -rf "$c"
mkdir -p $c/{maze,npy,npz,checkpoint,config,results,messages,worker_args}
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT

# Mazes, shared-memory messages and worker command lines, made by qphil's own types.
cargo test --release --test fuzz -- --ignored --exact write_seed_corpus >/dev/null
cargo test --release --test fuzz -- --ignored --exact write_host_seed_corpus >/dev/null

"$bin" collect pointmaze-umaze --style diverse --episodes 2 --steps 12 --seed 1 --out $tmp/d.npz >/dev/null
cp $tmp/d.npz $c/npz/qphil_dataset.npz
cp tests/fixtures/numpy_small.npz tests/fixtures/numpy_small_compressed.npz $c/npz/

"$py" - "$c" <<'PY'
import io, json, struct, sys, zipfile
import numpy as np
c = sys.argv[1]
arrays = {
    "f4": np.arange(6, dtype="<f4").reshape(2, 3),
    "f8": np.array([0.5, -1.0], dtype="<f8"),
    "i4": np.array([[1], [2]], dtype="<i4"),
    "i8": np.array([3], dtype="<i8"),
    "u1": np.array([1, 2, 3], dtype="|u1"),
    "b1": np.array([True, False]),
    "str": np.array(json.dumps({"env": "pointmaze-umaze"})),
    "scalar": np.float32(1.5),
    "empty": np.zeros((0, 4), dtype="<f4"),
}
for k, a in arrays.items():
    b = io.BytesIO(); np.save(b, a); open(f"{c}/npy/{k}.npy", "wb").write(b.getvalue())
np.savez(f"{c}/npz/mixed.npz", **arrays)
np.savez_compressed(f"{c}/npz/mixed_compressed.npz", **arrays)

PY

tiny="$tmp/tiny"
mkdir -p "$tiny"
printf 'hidden = [4]\nbatch = 4\nsteps = 2\n' > $tiny/gcbc.toml
cp $tiny/gcbc.toml $tiny/gciql.toml
printf '[iql]\nhidden = [4]\nbatch = 4\nsteps = 2\n' > $tiny/gcivl.toml
printf 'value_hidden = [4]\nactor_hidden = [4]\nrep_dim = 2\nbatch = 4\nsteps = 2\n' > $tiny/hiql.toml
cat > $tiny/qphil.toml <<'TOML'
[tokenizer.vq]
codes = 4
latent = 2
hidden = [4]
steps = 2
batch = 8
[planner]
layers = 1
dim = 8
heads = 1
context = 8
steps = 2
batch = 2
[landmark_policy]
hidden = [4]
batch = 4
steps = 2
[goal_policy.iql]
hidden = [4]
batch = 4
steps = 2
TOML
for k in gcbc gcivl gciql hiql qphil; do
  "$bin" train $k --dataset $tmp/d.npz --config $tiny/$k.toml --out $tmp/run-$k >/dev/null
  for f in $tmp/run-$k/*.safetensors; do cp "$f" $c/checkpoint/$k-$(basename "$f" .safetensors).safetensors; done
  "$bin" train $k --print-config > $c/config/$k-defaults.toml
  cp $tiny/$k.toml $c/config/$k-tiny.toml
done
cp tests/fixtures/qphil-finetune.toml $c/config/finetune.toml

"$bin" eval --policy expert --env pointmaze-umaze --pairs 8 --seed 0 --jobs 1 --out $tmp/r.json >/dev/null
cp $tmp/r.json $c/results/complete.json
"$py" -c "import json,sys; r=json.load(open('$tmp/r.json')); r['complete']=False; r['episodes']=r['episodes'][:3]; json.dump(r, open('$c/results/partial.json','w'))"
ls -R $c | head -60
du -sh $c
