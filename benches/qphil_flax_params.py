"""qphil's agent tensors in OGBench's flax parameter trees: shared by `ogbench_agreement.py`
(qphil's initial weights into the JAX agent) and `ogbench_hiql_on_qphil.py` (a qphil
checkpoint's weights into the JAX agent, to train on from them or to evaluate them).

qphil's MLP `prefix` is `prefix.layers.K.weight` [out, in] / `.bias` and `prefix.norms.K.weight`
/ `.bias`; flax's is `Dense_K` kernel [in, out] / bias and `LayerNorm_K` scale / bias, the
actors' last Dense being `mean_net`, the value ensemble's members a leading axis.
"""
import json
import struct

import flax
import jax
import numpy as np


def read_safetensors(path):
    """A qphil safetensors file (checkpoint or trace): its float32 tensors by name and the
    JSON of its metadata's `config`."""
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


def put(d, key, value, ensemble):
    v = np.array(d[key])
    if ensemble is None:
        assert v.shape == value.shape, (key, v.shape, value.shape)
        v[...] = value
    else:
        assert v[ensemble].shape == value.shape, (key, v.shape, value.shape)
        v[ensemble] = value
    d[key] = v


def mlp_into(tree, prefix, src, ensemble=None, final=None):
    """Writes qphil's MLP `prefix` into a flax MLP subtree; `final` names the last Dense when
    it lives outside the MLP (the actors' mean_net)."""
    layers = sorted({int(k.split(".")[-2]) for k in src if k.startswith(prefix + ".layers.")})
    assert layers, f"no tensors named {prefix}.layers.*"
    for k in layers:
        w, b = src[f"{prefix}.layers.{k}.weight"].T, src[f"{prefix}.layers.{k}.bias"]
        dst = final if final is not None and k == layers[-1] else tree[f"Dense_{k}"]
        put(dst, "kernel", w, ensemble)
        put(dst, "bias", b, ensemble)
        if f"{prefix}.norms.{k}.weight" in src:
            put(tree[f"LayerNorm_{k}"], "scale", src[f"{prefix}.norms.{k}.weight"], ensemble)
            put(tree[f"LayerNorm_{k}"], "bias", src[f"{prefix}.norms.{k}.bias"], ensemble)


def qphil_into_tree(src, params, kind):
    """qphil's tensors of agent `kind` (hiql or gcivl; names with `policy.` first) into a copy
    of the JAX agent's parameter tree."""
    p = jax.tree_util.tree_map(np.array, flax.core.unfreeze(params))
    for k in range(2):
        mlp_into(p["modules_value"]["value_net"], f"policy.value.{k}", src, ensemble=k)
        if f"policy.target_value.{k}.layers.0.weight" in src:
            mlp_into(p["modules_target_value"]["value_net"], f"policy.target_value.{k}", src, ensemble=k)
    actors = [("modules_actor", "policy.actor")] if kind == "gcivl" else [
        ("modules_low_actor", "policy.low_actor"), ("modules_high_actor", "policy.high_actor")]
    for m, prefix in actors:
        mlp_into(p[m]["actor_net"], prefix, src, final=p[m]["mean_net"])
    if kind == "hiql":
        mlp_into(p["modules_goal_rep"]["layers_0"], "policy.goal_rep", src)
    return p
