"""FLOPs of one update of OGBench's JAX agents as XLA counts them (`cost_analysis()` of the
compiled `update`: matrix products and element-wise operations), beside which
`qphil bench agents` prints the products alone of qphil's update (BENCHMARKS.md). The shapes
and random batch of ../shared/peers/ogbench_agent_step.py: 29-d states and goals, 8-d
actions, OGBench's batch 1024 and 512 x 3 unless --small (batch 256, 256 x 2).
usage: python benches/xla_flops.py [--small] [--impls DIR]   (the OGBench venv with JAX)"""
import argparse, importlib, os, sys

os.environ.setdefault("JAX_PLATFORMS", "cpu")
ap = argparse.ArgumentParser()
here = os.path.dirname(os.path.abspath(__file__))
ap.add_argument("--impls", default=os.path.join(here, "..", "..", "shared", "peers", "ogbench_impls"))
ap.add_argument("--small", action="store_true")
a = ap.parse_args()
sys.path.insert(0, a.impls)
import numpy as np  # noqa: E402
from agents import agents as AGENTS  # noqa: E402

rng = np.random.default_rng(0)
for name in ["hiql", "gciql", "gcivl", "gcbc"]:
    cfg = importlib.import_module("agents." + name).get_config()
    if a.small:
        cfg.batch_size = 256
        for k in ("actor_hidden_dims", "value_hidden_dims"):
            if k in cfg:
                cfg[k] = (256, 256)
    B, O, A = cfg.batch_size, 29, 8
    f = lambda *s: rng.standard_normal(s).astype(np.float32)
    batch = dict(observations=f(B, O), next_observations=f(B, O), actions=np.clip(f(B, A), -1, 1),
                 rewards=-np.ones(B, np.float32), masks=np.ones(B, np.float32),
                 value_goals=f(B, O), actor_goals=f(B, O), low_actor_goals=f(B, O),
                 high_actor_goals=f(B, O), high_actor_targets=f(B, O))
    agent = AGENTS[name].create(0, batch["observations"][:1], batch["actions"][:1], cfg)
    cost = AGENTS[name].update.lower(agent, batch).compile().cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    print(f"{name}: {cost['flops'] / 1e9:.3f} GFLOP per update (XLA's count), batch {B}")
