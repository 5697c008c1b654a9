"""How the failed episodes of a `qphil eval` of an ant agent ended: replays them through the
Python package (the same tasks, so the same episodes as `qphil eval`; checked against each
episode's final position) and reports whether the ants flipped, whether they were still
moving, and how close to a wall they stopped, beside the same distance for the successes.

    python benches/ant_failures.py --checkpoint RUN --results r.json [--limit 200]

Needs the qphil Python package (python/test.sh installs it into ~/.cache/qphil-py-venv).
RESULTS.md (2026-12-23, later) quotes its output for antmaze-extreme.
"""

import argparse
import json

import numpy as np
import qphil
from qphil import _qphil
from qphil.tasks import TaskDrawer


def nearest_wall(points, maze: TaskDrawer):
    """Per point: the distance to the nearest wall cell's square (the maze's non-free cells and
    its border), and whether the nearest point of it is one of the square's corners."""
    half = maze.cell_size / 2
    rows = max(i for i, _ in maze.free) + 2
    cols = max(j for _, j in maze.free) + 2
    walls = np.array([maze.center((i, j)) for i in range(-1, rows) for j in range(-1, cols) if (i, j) not in maze.free])
    p = np.asarray(points, float).reshape(-1, 1, 2)
    q = np.clip(p, walls[None] - half, walls[None] + half)
    d = np.hypot(*(p - q).transpose(2, 0, 1))
    k = d.argmin(1)
    n = np.arange(len(k))
    corner = (np.abs(np.abs(q[n, k] - walls[k]) - half) < 1e-6).all(1)
    return d[n, k], corner


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--results", required=True)
    ap.add_argument("--limit", type=int, default=0, help="replay at most this many failures (0: all)")
    a = ap.parse_args()
    r = json.load(open(a.results))
    env_id, seed = r["env"], r["seed"]
    if not env_id.startswith("antmaze-"):
        raise SystemExit(f"{a.results}: {env_id} is not an ant env")
    tasks = {t["task_id"]: t for t in qphil.sample_tasks(env_id, "random", len(r["episodes"]), seed)}
    failed = [e for e in r["episodes"] if not e["success"] and not e["physics_error"]]
    if a.limit:
        failed = failed[: a.limit]
    n = len(failed)
    envs = [qphil.MazeEnv(env_id) for _ in range(n)]
    obs = np.stack([env.reset(options={"task_info": tasks[e["task_id"]]})[0] for env, e in zip(envs, failed)])
    agent = qphil.Agent.load(a.checkpoint, num_envs=n, seed=seed)
    agent.reset(np.array([tasks[e["task_id"]]["goal_xy"] for e in failed]), task_ids=[e["task_id"] for e in failed])
    limit = envs[0].max_episode_steps
    xy = np.zeros((limit, n, 2))
    up = np.ones(n)
    ever_flipped = np.zeros(n, bool)
    running = np.ones(n, bool)
    for k in range(limit):
        act = agent.act(obs)
        for i in np.flatnonzero(running):
            o, _, term, trunc, _ = envs[i].step(act[i])
            obs[i] = o
            running[i] = not (term or trunc)
        xy[k] = obs[:, :2]
        q = obs[:, 3:7]  # the torso's quaternion, w x y z
        up = 1 - 2 * (q[:, 1] ** 2 + q[:, 2] ** 2)  # the z of the torso's up axis
        ever_flipped |= up < 0
        if not running.any():
            break
    mismatch = max(float(np.hypot(*(xy[-1, i] - e["final_position"]))) for i, e in enumerate(failed))
    maze = TaskDrawer(_qphil.env_spec(env_id, None, None))
    walls = nearest_wall(xy[-1], maze)[0]
    ok = [np.array(e["final_position"]) for e in r["episodes"] if e["success"]]
    walls_ok = nearest_wall(ok, maze)[0] if ok else np.array([])
    last = min(1000, limit - 1)
    shift = np.hypot(*(xy[-1] - xy[-1 - last]).T)
    path = np.hypot(*np.diff(xy[-1 - last:], axis=0).transpose(2, 0, 1)).sum(axis=0)
    print(f"{env_id}: {n} failed episodes replayed; largest distance to qphil eval's final position {mismatch:.2g} m")
    print(f"  upside down at the end: {(up < 0).sum()}, ever upside down: {ever_flipped.sum()}, tilted past 60 degrees at the end: {(up < 0.5).sum()}")
    print(f"  over the last {last} steps: displacement median {np.median(shift):.2f} m, torso path median {np.median(path):.1f} m")
    print(f"  torso to the nearest wall at the end: median {np.median(walls):.2f} m, within 1 m: {100 * (walls < 1).mean():.0f}%")
    if len(ok):
        print(f"  the {len(ok)} successes at the end: median {np.median(walls_ok):.2f} m, within 1 m: {100 * (walls_ok < 1).mean():.0f}%")


if __name__ == "__main__":
    main()
