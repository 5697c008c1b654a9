"""Agreement of qphil's agents with OGBench's own JAX implementation (impls/agents/*.py, unmodified).

Reads a trace written by `qphil bench trace KIND --out FILE` (qphil's initial weights, the
batches, the first update's metrics and gradients, the weights after the last update), loads
the initial weights into the JAX agent's parameter tree, feeds it the same batches and
compares:

- every loss and metric of the first batch (difference relative to max(|JAX value|, 1));
- every gradient of the first batch (per tensor: max |difference| / max |JAX gradient|);
- every weight after the last update, target networks included (max |difference|), and each
  tensor's whole update (L2 of the difference of the updates over L2 of JAX's update).

Prints one JSON object; exits 1 when a comparison is over its tolerance.

usage: python ogbench_agreement.py --trace FILE [--impls DIR]
       (run with the OGBench venv of ../shared/peers/README.md: jax flax optax distrax ml_collections)
"""
import argparse, json, os, struct, sys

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
a = ap.parse_args()
sys.path.insert(0, os.path.abspath(a.impls))

import numpy as np  # noqa: E402
import jax  # noqa: E402
import flax  # noqa: E402


def read_safetensors(path):
    with open(path, "rb") as f:
        raw = f.read()
    (n,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8:8 + n])
    meta = json.loads(header.pop("__metadata__")["config"])
    body = raw[8 + n:]
    tensors = {}
    for name, h in header.items():
        assert h["dtype"] == "F32", name
        s, e = h["data_offsets"]
        tensors[name] = np.frombuffer(body[s:e], dtype="<f4").reshape(h["shape"])
    return tensors, meta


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


def mlp_into(tree, prefix, src, names, ensemble=None, final=None):
    """Writes qphil's MLP `prefix` (layers.K.weight [out, in], norms.K.weight/bias) into a
    flax MLP subtree: Dense_K kernel [in, out], LayerNorm_K scale/bias; `final` names the
    last Dense when it lives outside the MLP (the actors' mean_net)."""
    layers = sorted({int(k.split(".")[-2]) for k in src if k.startswith(prefix + ".layers.")})
    for k in layers:
        w, b = src[f"{prefix}.layers.{k}.weight"].T, src[f"{prefix}.layers.{k}.bias"]
        if final is not None and k == layers[-1]:
            dst = final
        else:
            dst = tree[f"Dense_{k}"]
        put(dst, "kernel", w, ensemble)
        put(dst, "bias", b, ensemble)
        names.append(f"{prefix}.layers.{k}")
        if f"{prefix}.norms.{k}.weight" in src:
            put(tree[f"LayerNorm_{k}"], "scale", src[f"{prefix}.norms.{k}.weight"], ensemble)
            put(tree[f"LayerNorm_{k}"], "bias", src[f"{prefix}.norms.{k}.bias"], ensemble)


def put(d, key, value, ensemble):
    v = np.array(d[key])
    if ensemble is None:
        assert v.shape == value.shape, (key, v.shape, value.shape)
        v[...] = value
    else:
        assert v[ensemble].shape == value.shape, (key, v.shape, value.shape)
        v[ensemble] = value
    d[key] = v


def qphil_into_tree(src, params):
    """qphil's tensors (prefix stripped) into a copy of the JAX parameter tree."""
    p = jax.tree_util.tree_map(np.array, flax.core.unfreeze(params))
    names = []
    for k in range(2):
        mlp_into(p["modules_value"]["value_net"], f"policy.value.{k}", src, names, ensemble=k)
        if f"policy.target_value.{k}.layers.0.weight" in src:
            mlp_into(p["modules_target_value"]["value_net"], f"policy.target_value.{k}", src, names, ensemble=k)
    actors = [("modules_actor", "policy.actor")] if kind == "gcivl" else [
        ("modules_low_actor", "policy.low_actor"), ("modules_high_actor", "policy.high_actor")]
    for m, prefix in actors:
        mlp_into(p[m]["actor_net"], prefix, src, names, final=p[m]["mean_net"])
    if kind == "hiql":
        mlp_into(p["modules_goal_rep"]["layers_0"], "policy.goal_rep", src, names)
    return p


def stripped(prefix):
    return {k[len(prefix):]: v for k, v in t.items() if k.startswith(prefix)}


def batch(k):
    b = stripped(f"batch.{k}.")
    for key in ("rewards", "masks"):
        b[key] = b[key].reshape(-1)
    return {k2: np.asarray(v) for k2, v in b.items()}


init = qphil_into_tree(stripped("init."), agent.network.params)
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
ok = (worst["metric_rel"] <= a.metric_tol and worst["grad_rel"] <= a.grad_tol and worst["weight_abs"] <= a.weight_tol
      and worst["update_rel"] <= a.update_tol)
print(json.dumps({
    "agent": kind, "use_rep": meta["config"].get("use_rep"), "jax": jax.__version__, "batch": meta["batch"],
    "hidden": list(hidden), "updates": meta["updates"],
    "tolerances": {"metric_rel": a.metric_tol, "grad_rel": a.grad_tol, "weight_abs": a.weight_tol,
                   "update_rel": a.update_tol},
    "worst": worst, "max_weight_movement": moved, "pass": ok,
    "metrics": metrics, "grad_rel": grad_err, "weight_abs": weight_err, "update_rel": update_err,
}, indent=1))
sys.exit(0 if ok else 1)
