"""Agreement of qphil's agents with OGBench's own JAX implementation (impls/agents/*.py, unmodified).

Reads a trace written by `qphil bench trace KIND --out FILE` (qphil's initial weights, the
batches, the first update's metrics and gradients, the weights after the last update), loads
the initial weights into the JAX agent's parameter tree, feeds it the same batches and
compares:

- every loss and metric of the first batch (difference relative to max(|JAX value|, 1));
- every gradient of the first batch (per tensor: max |difference| / max |JAX gradient|);
- every weight after the last update, target networks included (max |difference|), and each
  tensor's whole update (L2 of the difference of the updates over L2 of JAX's update);
- with `init = "flax"` in the trace's settings (HIQL's default), the starts themselves: per
  tensor the spread of qphil's initial draws over that of the JAX agent's own init, and the
  biases and LayerNorm parameters equal (zeros, ones).

Prints one JSON object; exits 1 when a comparison is over its tolerance.

usage: python ogbench_agreement.py --trace FILE [--impls DIR]
       (run with the OGBench venv of ../shared/peers/README.md: jax flax optax distrax ml_collections)
"""
import argparse, json, os, sys

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")
os.environ.setdefault("JAX_PLATFORMS", "cpu")
here = os.path.dirname(os.path.abspath(__file__))
ap = argparse.ArgumentParser()
ap.add_argument("--trace", required=True)
ap.add_argument("--impls", default=os.path.join(here, "..", "..", "shared", "peers", "ogbench_impls"))
# Tolerances: float32 on both sides; qphil's GELU uses a fast tanh and its LayerNorm eps is
# 1e-5 (flax: 1e-6), so agreement is to rounding, not to the bit.
ap.add_argument("--metric-tol", type=float, default=2e-4)
ap.add_argument("--grad-tol", type=float, default=1e-3)
ap.add_argument("--weight-tol", type=float, default=1e-3)
ap.add_argument("--update-tol", type=float, default=5e-2)
ap.add_argument("--init-tol", type=float, default=0.15, help="per tensor |std ratio - 1| of the starts (init = flax)")
a = ap.parse_args()
sys.path.insert(0, os.path.abspath(a.impls))

import numpy as np  # noqa: E402
import jax  # noqa: E402
import flax  # noqa: E402

sys.path.insert(0, here)
from qphil_flax_params import qphil_into_tree as into_tree, read_safetensors  # noqa: E402

t, meta = read_safetensors(a.trace)
kind = meta["kind"]
if kind not in ("hiql", "gcivl"):
    sys.exit(f"{a.trace}: agent {kind}: OGBench has hiql and gcivl to compare with")
from agents import agents as AGENTS  # noqa: E402
import importlib  # noqa: E402

mod = importlib.import_module("agents." + kind)
cfg = mod.get_config()
hidden = tuple(meta["config"]["value_hidden"] if kind == "hiql" else meta["config"]["iql"]["hidden"])
cfg.batch_size = meta["batch"]
cfg.actor_hidden_dims = hidden
cfg.value_hidden_dims = hidden
O, A = meta["obs_dim"], meta["act_dim"]
agent = AGENTS[kind].create(0, np.zeros((1, O), np.float32), np.zeros((1, A), np.float32), cfg)


def qphil_into_tree(src, params):
    return into_tree(src, params, kind)


def stripped(prefix):
    return {k[len(prefix):]: v for k, v in t.items() if k.startswith(prefix)}


def batch(k):
    b = stripped(f"batch.{k}.")
    for key in ("rewards", "masks"):
        b[key] = b[key].reshape(-1)
    return {k2: np.asarray(v) for k2, v in b.items()}


init = qphil_into_tree(stripped("init."), agent.network.params)
# The two starts: with `init = "flax"` qphil's initial weights should be drawn as flax's are,
# so per tensor (target included) the spread of qphil's draws over that of JAX's own init,
# and zeros where JAX's are zero (the biases).
init_flax = meta["config"].get("init", "torch") == "flax" or meta["config"].get("iql", {}).get("init") == "flax"
init_ratio = {}
init_o = flax.traverse_util.flatten_dict(init, sep="/")
for k, vj in flax.traverse_util.flatten_dict(flax.core.unfreeze(agent.network.params), sep="/").items():
    vj, vo = np.asarray(vj), init_o[k]
    if k.endswith("/bias") or k.endswith("/scale"):
        init_ratio[k] = float(np.abs(vo - vj).max())  # both constant: 0 when they agree
    else:
        init_ratio[k] = float(vo.std() / vj.std()) - 1.0
agent = agent.replace(network=agent.network.replace(params=init))
b0 = batch(0)

# First batch: losses, metrics, gradients.
loss, info = agent.total_loss(b0, agent.network.params)
grads = jax.grad(lambda p: agent.total_loss(b0, p)[0])(agent.network.params)
ours = meta["metrics"]


def jax_metric(name):
    group, key = name.split("/")
    key = {"loss": ("value_loss" if group == "value" else "actor_loss")}.get(key, key)
    return float(info[f"{group}/{key}"])


metrics = {}
for name, v in ours.items():
    j = jax_metric(name)
    metrics[name] = {"qphil": v, "jax": j, "rel": abs(v - j) / max(abs(j), 1.0)}

# Gradients: qphil's per network, JAX's of the total loss (each network's own loss reaches it).
g_ours = qphil_into_tree(stripped("grad."), jax.tree_util.tree_map(np.zeros_like, agent.network.params))
grad_err = {}
flat_j = flax.traverse_util.flatten_dict(flax.core.unfreeze(grads), sep="/")
flat_o = flax.traverse_util.flatten_dict(g_ours, sep="/")
for k, gj in flat_j.items():
    if k.startswith("modules_target_value"):
        continue
    gj = np.asarray(gj)
    scale = float(np.abs(gj).max())
    grad_err[k] = float(np.abs(flat_o[k] - gj).max()) / max(scale, 1e-12)

# The updates, then every weight.
for k in range(meta["updates"]):
    agent, _ = agent.update(batch(k))
final_o = flax.traverse_util.flatten_dict(qphil_into_tree(stripped("final."), agent.network.params), sep="/")
final_j = flax.traverse_util.flatten_dict(flax.core.unfreeze(agent.network.params), sep="/")
init_j = flax.traverse_util.flatten_dict(init, sep="/")
weight_err = {k: float(np.abs(final_o[k] - np.asarray(v)).max()) for k, v in final_j.items()}
# Adam moves every weight with a nonzero gradient by about lr per update whatever the
# gradient's size, so a weight whose gradient is within rounding of 0 may move either way in
# the two: the update as a whole is compared too, |d_qphil - d_jax| / |d_jax| (L2 over each
# tensor, d = final - initial weights).
update_err = {k: float(np.linalg.norm(final_o[k] - np.asarray(v)) / max(np.linalg.norm(np.asarray(v) - init_j[k]), 1e-12))
              for k, v in final_j.items()}
moved = max(float(np.abs(np.asarray(v) - init_j[k]).max()) for k, v in final_j.items())

worst = {
    "metric_rel": max(m["rel"] for m in metrics.values()),
    "grad_rel": max(grad_err.values()),
    "weight_abs": max(weight_err.values()),
    # Targets move by tau per update, and qphil's GCIVL takes that step after the Adam step
    # (OGBench: before), so their updates differ by design there; max |difference| covers them.
    "update_rel": max(v for k, v in update_err.items() if not k.startswith("modules_target_value")),
    "target_update_rel": max((v for k, v in update_err.items() if k.startswith("modules_target_value")), default=0.0),
}
# The spread of a tensor of n uniform draws is within a few 1/sqrt(n) of its expectation; the
# smallest kernel of the default trace (the 64 -> 1 value head, 2 x 64 entries) is within 15%.
worst["init"] = max(abs(v) for v in init_ratio.values())
init_ok = not init_flax or worst["init"] <= a.init_tol
ok = init_ok and (worst["metric_rel"] <= a.metric_tol and worst["grad_rel"] <= a.grad_tol and worst["weight_abs"] <= a.weight_tol
      and worst["update_rel"] <= a.update_tol)
print(json.dumps({
    "agent": kind, "use_rep": meta["config"].get("use_rep"), "jax": jax.__version__, "batch": meta["batch"],
    "hidden": list(hidden), "updates": meta["updates"],
    "tolerances": {"metric_rel": a.metric_tol, "grad_rel": a.grad_tol, "weight_abs": a.weight_tol,
                   "update_rel": a.update_tol, "init": a.init_tol},
    "init": "flax" if init_flax else "torch (starts not compared)",
    "worst": worst, "max_weight_movement": moved, "pass": ok,
    "init_rel": init_ratio,
    "metrics": metrics, "grad_rel": grad_err, "weight_abs": weight_err, "update_rel": update_err,
}, indent=1))
sys.exit(0 if ok else 1)
