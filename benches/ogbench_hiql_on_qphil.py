"""OGBench's own HIQL (JAX, `impls/agents/hiql.py` unmodified) trained on a qphil dataset and
evaluated in qphil's simulator through the Gymnasium package: the control for qphil's HIQL on
the ant. Same data, same budget, same evaluation tasks as `qphil train hiql` + `qphil eval`, so
a gap between the two is qphil's HIQL, not the data or the simulator.

Run it in a venv with OGBench's agents' requirements (jax, flax, optax, ml_collections,
ogbench) and the qphil package importable (`python/test.sh` installs it into its own venv;
`--qphil-site` adds that venv's site-packages to the path). One CPU core:

    python benches/ogbench_hiql_on_qphil.py --dataset antmaze-medium-navigate.npz --env antmaze-medium \
        --steps 60000 --small --tasks ogbench --episodes 50 --seed 0 --out hiql-jax-medium.json

`--from-qphil FILE` starts from a qphil HIQL's weights instead of flax's init: a trained
checkpoint with `--steps 0` evaluates qphil's trained networks with OGBench's `sample_actions`
(is the gap in training or in acting?); the initial weights of a `qphil bench trace hiql` file
train OGBench's code from qphil's start (is it the init?).

`--small`: 256x2 networks, batch 256 (qphil's shared budget; OGBench's defaults are 512x3,
batch 1024). Evaluation: deterministic actions (temperature 0) clipped to [-1, 1], the goal
being `info["goal"]` (the ant standing at the goal), as in OGBench. Prints a progress line and
writes one JSON object: the settings, seconds to train, success per task and overall.
"""
import argparse
import json
import os
import sys
import time

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")
os.environ.setdefault("JAX_PLATFORMS", "cpu")

here = os.path.dirname(os.path.abspath(__file__))
ap = argparse.ArgumentParser()
ap.add_argument("--impls", default=os.path.join(here, "..", "..", "shared", "peers", "ogbench_impls"))
ap.add_argument("--qphil-site", default=None, help="a site-packages folder holding the qphil package")
ap.add_argument("--dataset", required=True)
ap.add_argument("--env", required=True, help="antmaze-MAZE")
ap.add_argument("--steps", type=int, default=60000)
ap.add_argument("--small", action="store_true")
ap.add_argument("--lr", type=float, default=None)
ap.add_argument("--tasks", default="ogbench", help="ogbench (5 x --episodes) or random (--episodes pairs)")
ap.add_argument("--episodes", type=int, default=50)
ap.add_argument("--eval-seed", type=int, default=0)
ap.add_argument("--seed", type=int, default=0)
ap.add_argument("--envs", type=int, default=50, help="episodes run side by side")
ap.add_argument("--from-qphil", default=None, metavar="FILE",
                help="start from a qphil HIQL's weights: a checkpoint (RUN/policy.safetensors) or a "
                     "`qphil bench trace hiql` file (its initial weights); with --steps 0 they are "
                     "evaluated as they are")
ap.add_argument("--out", required=True)
a = ap.parse_args()
sys.path.insert(0, a.impls)
if a.qphil_site:
    sys.path.append(a.qphil_site)

import numpy as np  # noqa: E402
import jax  # noqa: E402
import ogbench.utils  # noqa: E402
import qphil  # noqa: E402
from agents import agents as AGENTS  # noqa: E402
from agents.hiql import get_config  # noqa: E402
from utils.datasets import Dataset, HGCDataset  # noqa: E402

cfg = get_config()
if a.small:
    cfg.batch_size = 256
    cfg.actor_hidden_dims = (256, 256)
    cfg.value_hidden_dims = (256, 256)
if a.lr is not None:
    cfg.lr = a.lr

data = ogbench.utils.load_dataset(a.dataset)
train = HGCDataset(Dataset.create(**data), cfg)
np.random.seed(a.seed)  # OGBench's samplers draw from NumPy's global stream
example = train.sample(1)
agent = AGENTS["hiql"].create(a.seed, example["observations"], example["actions"], cfg)
if a.from_qphil:
    sys.path.insert(0, here)
    from qphil_flax_params import qphil_into_tree, read_safetensors

    tensors, meta = read_safetensors(a.from_qphil)
    prefix = "init." if any(k.startswith("init.") for k in tensors) else ""
    src = {k[len(prefix):]: v for k, v in tensors.items() if k.startswith(prefix)}
    settings = meta.get("hiql") or meta.get("config")
    norm = meta.get("norm")
    if meta.get("kind") != "hiql" or settings is None:
        sys.exit(f"{a.from_qphil}: not a qphil HIQL checkpoint or trace")
    if norm is not None and (any(m != 0 for m in norm["mean"]) or any(s != 1 for s in norm["std"])):
        sys.exit(f"{a.from_qphil}: trained on standardised inputs (standardize = true); OGBench's agent feeds raw ones")
    if tuple(settings["value_hidden"]) != tuple(cfg.value_hidden_dims) or tuple(settings["actor_hidden"]) != tuple(cfg.actor_hidden_dims):
        sys.exit(f"{a.from_qphil}: networks {settings['value_hidden']} / {settings['actor_hidden']}, the JAX agent's "
                 f"{cfg.value_hidden_dims} / {cfg.actor_hidden_dims} (--small: 256 x 2)")
    params = qphil_into_tree(src, agent.network.params, "hiql")
    if not any(k.startswith("policy.target_value.") for k in src):
        params["modules_target_value"] = jax.tree_util.tree_map(np.array, params["modules_value"])
    agent = agent.replace(network=agent.network.replace(params=params))
    print(f"  weights from {a.from_qphil} ({'initial, of a trace' if prefix else 'a checkpoint'})", flush=True)
t0 = time.perf_counter()
every = max(a.steps // 20, 1)
for step in range(1, a.steps + 1):
    agent, info = agent.update(train.sample(cfg.batch_size))
    if step % every == 0 or step == a.steps:
        info = {k: float(v) for k, v in info.items()}
        print(
            f"  step {step}/{a.steps}  value loss {info['value/value_loss']:.4f}  "
            f"low {info['low_actor/actor_loss']:.3f}  high {info['high_actor/actor_loss']:.3f}  "
            f"V {info['value/v_mean']:.1f}  elapsed {time.perf_counter() - t0:.0f}s",
            flush=True,
        )
train_s = time.perf_counter() - t0

tasks = qphil.sample_tasks(a.env, a.tasks, a.episodes, a.eval_seed)
act = jax.jit(lambda o, g: agent.sample_actions(observations=o, goals=g, temperature=0.0, seed=jax.random.PRNGKey(0)))
results = []
t1 = time.perf_counter()
for first in range(0, len(tasks), a.envs):
    chunk = tasks[first : first + a.envs]
    envs = [qphil.MazeEnv(a.env) for _ in chunk]
    obs, goals = [], []
    for e, t in zip(envs, chunk):
        o, info = e.reset(options={"task_info": t})
        obs.append(o)
        goals.append(info["goal"])
    obs, goals = np.stack(obs), np.stack(goals)
    live = np.ones(len(chunk), bool)
    success = np.zeros(len(chunk), bool)
    while live.any():
        actions = np.clip(np.asarray(act(obs, goals)), -1, 1)
        for i in np.flatnonzero(live):
            o, _, term, trunc, info = envs[i].step(actions[i])
            obs[i] = o
            if term or trunc:
                live[i] = False
                success[i] = bool(info["success"])
    for e in envs:
        e.close()
    results += [{"task": f"task{t['group']}", "success": bool(s)} for t, s in zip(chunk, success)]
    done = len(results)
    print(f"  episodes {done}/{len(tasks)}  success {np.mean([r['success'] for r in results]):.3f}", flush=True)
per_task = {}
for r in results:
    per_task.setdefault(r["task"], []).append(r["success"])
out = {
    "peer": f"OGBench impls hiql (JAX {jax.__version__}, CPU)",
    "dataset": a.dataset,
    "env": a.env,
    "steps": a.steps,
    "batch": cfg.batch_size,
    "hidden": list(cfg.value_hidden_dims),
    "lr": cfg.lr,
    "seed": a.seed,
    "from_qphil": a.from_qphil,
    "train_seconds": train_s,
    "eval_seconds": time.perf_counter() - t1,
    "success_rate": float(np.mean([r["success"] for r in results])),
    "per_task": {k: float(np.mean(v)) for k, v in sorted(per_task.items())},
    "episodes": len(results),
}
tmp = a.out + ".tmp"
with open(tmp, "w") as f:
    json.dump(out, f, indent=1)
os.replace(tmp, a.out)
print(json.dumps(out))
