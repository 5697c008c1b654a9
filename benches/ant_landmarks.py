"""Where a QPHIL agent's failures on the way stopped, landmark by landmark: from a checkpoint's
landmarks and a `qphil eval` results.json, without replaying anything.

    python benches/ant_landmarks.py --checkpoint RUN --results r.json [--dataset D.npz]

For every failure with a good plan (valid, reaching the goal's landmark) that never got
into the goal's landmark it finds the plan landmark the agent was heading for when the
episode ended (the one after the last landmark it reached, as the agent advances along its
plan) and reports:

- whether the landmarks' centroids (the landmark policy's goals) lie in free cells, far
  from walls, and inside their own landmark (the checkpoint's VQ-VAE encoder and codebook
  evaluated here in numpy; checked against every episode's `final_landmark`);
- where the failed agents ended: in the landmark they last reached, in a later or earlier
  landmark of their plan, or in none of its landmarks; within 4 m of the target's
  centroid or farther; with a wall on the straight line to it or not;
- the targets that hold the most failures;
- how many failures (and successes) ended with the torso against a wall (within 0.35 m),
  and how many of those at a convex corner of a wall block rather than along a face; with
  `--dataset`, the share of the dataset's rows that close to a wall, for comparison.

Needs numpy and the qphil Python package (python/test.sh installs it into
~/.cache/qphil-py-venv) for the maze's free cells. RESULTS.md (2026-12-23, third section)
quotes its output for antmaze-extreme.
"""

import argparse
import collections
import json
import struct

import numpy as np
from qphil import _qphil
from qphil.tasks import TaskDrawer

from ant_failures import nearest_wall


def read_safetensors(path):
    """The tensors (as float64 arrays) and the metadata of a safetensors file."""
    b = open(path, "rb").read()
    n = struct.unpack("<Q", b[:8])[0]
    header = json.loads(b[8 : 8 + n])
    meta = json.loads(header.pop("__metadata__", {}).get("config", "{}"))
    out = {}
    for k, v in header.items():
        if v["dtype"] != "F32":
            raise SystemExit(f"{path}: tensor {k} is {v['dtype']}, expected F32")
        s, e = v["data_offsets"]
        out[k] = np.frombuffer(b[8 + n + s : 8 + n + e], dtype=np.float32).reshape(v["shape"]).astype(np.float64)
    return out, meta


def gelu(x):
    return 0.5 * x * (1 + np.tanh(np.sqrt(2 / np.pi) * (x + 0.044715 * x**3)))


def layer_norm(x, w, b):
    mu = x.mean(-1, keepdims=True)
    var = ((x - mu) ** 2).mean(-1, keepdims=True)
    return (x - mu) / np.sqrt(var + 1e-5) * w + b


class VqTokens:
    """The landmark of a position under a checkpoint's VQ-VAE: positions scaled to [-1, 1]
    over the training extent, the encoder (Linear, GELU, LayerNorm per hidden layer, then a
    Linear), the nearest codebook entry."""

    def __init__(self, tensors, meta):
        tm = meta["tokenizer"]
        if tm.get("kind") != "vq":
            raise SystemExit(f"tokenizer kind {tm.get('kind')!r}: this script reads VQ-VAE tokenizers only")
        self.t, self.min, self.max = tensors, np.array(tm["min"]), np.array(tm["max"])
        self.hidden = len(tm["vq"]["hidden"])

    def __call__(self, xy):
        t = self.t
        x = 2 * (np.asarray(xy, float) - self.min) / np.maximum(self.max - self.min, 1e-9) - 1
        for k in range(self.hidden):
            x = gelu(x @ t[f"tokenizer.encoder.layers.{k}.weight"].T + t[f"tokenizer.encoder.layers.{k}.bias"])
            x = layer_norm(x, t[f"tokenizer.encoder.norms.{k}.weight"], t[f"tokenizer.encoder.norms.{k}.bias"])
        k = self.hidden
        z = x @ t[f"tokenizer.encoder.layers.{k}.weight"].T + t[f"tokenizer.encoder.layers.{k}.bias"]
        cb = t["tokenizer.codebook"]
        return ((z[:, None, :] - cb[None]) ** 2).sum(-1).argmin(-1)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--results", required=True)
    ap.add_argument("--top", type=int, default=8, help="list this many targets with the most failures")
    ap.add_argument("--dataset", help="an .npz dataset: the share of its rows with the torso near a wall")
    a = ap.parse_args()
    tensors, meta = read_safetensors(f"{a.checkpoint}/tokenizer.safetensors")
    tokens = VqTokens(tensors, meta)
    cent, counts = tensors["landmarks.centroids"], tensors["landmarks.counts"]
    r = json.load(open(a.results))
    maze = TaskDrawer(_qphil.env_spec(r["env"]))

    used = np.where(counts > 0)[0]
    own = tokens(cent[used])
    in_wall = [int(k) for k in used if maze.cell_of(cent[k]) not in maze.free]
    elsewhere = [int(k) for k, o in zip(used, own) if o != k]
    wall = nearest_wall(cent[used], maze)[0]
    episodes = [e for e in r["episodes"] if e.get("plan") and e["plan"].get("final_landmark") is not None]
    if episodes:
        final = tokens(np.array([e["final_position"] for e in episodes]))
        agree = np.mean(final == np.array([e["plan"]["final_landmark"] for e in episodes]))
    print(f"{a.checkpoint}: {len(used)} landmarks with data")
    if episodes:
        print(f"  this script's tokeniser gives each episode's final_landmark for {100 * agree:.1f}% of {len(episodes)} episodes")
    print(f"  centroids in a wall cell: {len(in_wall)} {in_wall}; in another landmark: {len(elsewhere)} {elsewhere}")
    print(f"  centroid to the nearest wall: median {np.median(wall):.2f} m, min {wall.min():.2f} m")

    def blocked(p, q):
        return any(maze.cell_of(p + s * (q - p)) not in maze.free for s in np.linspace(0, 1, 200))

    kinds, targets, n = collections.Counter(), collections.Counter(), 0
    for e in r["episodes"]:
        p = e.get("plan")
        if e["success"] or e["physics_error"] or not p or not (p["valid"] and p["reaches_goal"]):
            continue
        if p["ended_in_goal_landmark"] or p.get("final_landmark") is None:
            continue
        plan, at, left_goal = p["landmarks"], 0, False
        for g in p["landmarks_reached"]:
            if g in plan[at + 1 :]:
                at = plan.index(g, at + 1)
            else:
                left_goal = True  # the goal's landmark, entered and left again
        n += 1
        if left_goal or at + 1 >= len(plan):
            kinds[("entered the goal's landmark and left it",)] += 1
            continue
        target, fl = plan[at + 1], p["final_landmark"]
        where = (
            "in the landmark last reached"
            if fl == plan[at]
            else "in a later plan landmark"
            if fl in plan[at + 1 :]
            else "in an earlier plan landmark"
            if fl in plan[:at]
            else "in none of the plan's landmarks"
        )
        f = np.array(e["final_position"], float)
        near = "within 4 m of the target's centroid" if np.hypot(*(f - cent[target])) < 4 else "farther"
        line = "a wall in between" if blocked(f, cent[target]) else "a clear line"
        kinds[(where, near, line)] += 1
        targets[target] += 1
    print(f"  {n} failures on the way with a good plan; where they ended:")
    for k, v in kinds.most_common():
        print(f"    {v:4d} ({100 * v / max(n, 1):4.1f}%)  {', '.join(k)}")
    top = targets.most_common(a.top)
    share = 100 * sum(v for _, v in top) / max(sum(targets.values()), 1)
    print(f"  {len(targets)} distinct targets; the {len(top)} with most failures hold {share:.0f}% of them:")
    for k, v in top:
        print(f"    landmark {k:3d}: {v:3d} failures, centroid {cent[k].round(2).tolist()}, {wall[list(used).index(k)]:.2f} m from a wall")

    for ok, name in [(False, "failures"), (True, "successes")]:
        ends = [e["final_position"] for e in r["episodes"] if e["success"] == ok and not e["physics_error"]]
        if not ends:
            continue
        d, corner = nearest_wall(ends, maze)
        close = d < 0.35
        at = f", {100 * corner[close].mean():.0f}% of them at a wall block's corner" if close.any() else ""
        print(f"  {name}: {close.sum()} of {len(ends)} ({100 * close.mean():.0f}%) ended with the torso within 0.35 m of a wall{at}")
    if a.dataset:
        obs = np.load(a.dataset)["observations"]
        pick = np.random.default_rng(0).choice(len(obs), min(20000, len(obs)), replace=False)
        d, corner = nearest_wall(np.asarray(obs[np.sort(pick), :2], float), maze)
        print(f"  {a.dataset}, {len(pick)} random rows: torso within 0.35 m of a wall {100 * (d < 0.35).mean():.2f}%, of a corner {100 * ((d < 0.35) & corner).mean():.2f}%; within 1 m of a wall {100 * (d < 1).mean():.1f}%")


if __name__ == "__main__":
    main()
