"""MuJoCo's own joint-limit overshoot and torso-height band under random actions, on OGBench's
AntMaze env (the D4RL ant that qphil's default `d4rl` physics rebuilds), from random starts.

It measures what `qphil bench sim antmaze-MAZE --envs E --steps S --seed K --json` reports as
`max_limit_overshoot_deg`, `torso_z_band` and `flipped_steps` (and `qphil bench stability
--policy random` its episode counts: flipped, launched above 1 m), with the same rules: uniform
random actions in [-1, 1], episodes of the maze's limit from a uniformly random free cell
plus U(-1, 1) m per axis as qphil's random pairs, on top of OGBench's own reset noise, figures over the steps after each episode's first 20.
Run with the venv of ../shared/peers (`.venv-ogbench`):

    .venv-ogbench/bin/python benches/mujoco_limit_overshoot.py [MAZE] [EPISODES] [STEPS] [SEED]

Prints one JSON object.
"""
import json
import os
import sys

os.environ.setdefault("MUJOCO_GL", "egl")
import numpy as np
import ogbench

maze = sys.argv[1] if len(sys.argv) > 1 else "large"
episodes = int(sys.argv[2]) if len(sys.argv) > 2 else 16
steps = int(sys.argv[3]) if len(sys.argv) > 3 else 2500
seed = int(sys.argv[4]) if len(sys.argv) > 4 else 0

env = ogbench.make_env_and_datasets(f"antmaze-{maze}-navigate-v0", env_only=True)
u = env.unwrapped
model = u.model
hinges = [j for j in range(model.njnt) if model.jnt_limited[j]]
ranges = model.jnt_range[hinges]
adr = model.jnt_qposadr[hinges]
rng = np.random.default_rng(seed)
free = [(i, j) for i in range(u.maze_map.shape[0]) for j in range(u.maze_map.shape[1]) if u.maze_map[i, j] == 0]

overshoot = 0.0
per_step = []
z_lo, z_hi, flipped, n = np.inf, -np.inf, 0, 0
flipped_eps, launched_eps, speed_sum, z_sum = 0, 0, 0.0, 0.0
for ep in range(episodes):
    ep_flipped, ep_launched = False, False
    env.reset(seed=seed * 1000 + ep)
    i, j = free[rng.integers(len(free))]
    u.set_xy(np.array(u.ij_to_xy((i, j))) + rng.uniform(-1.0, 1.0, 2))
    for t in range(steps):
        env.step(rng.uniform(-1, 1, 8).astype(np.float32))
        if t < 20:
            continue
        q = u.data.qpos
        h = q[adr]
        over = np.max(np.maximum(ranges[:, 0] - h, h - ranges[:, 1]))
        overshoot = max(overshoot, over)
        per_step.append(max(over, 0.0))
        z_lo, z_hi = min(z_lo, q[2]), max(z_hi, q[2])
        w, x, y = q[3], q[4], q[5]
        flip = 1 - 2 * (x * x + y * y) < 0
        flipped += flip
        ep_flipped |= flip
        ep_launched |= q[2] > 1.0
        speed_sum += float(np.hypot(u.data.qvel[0], u.data.qvel[1]))
        z_sum += float(q[2])
        n += 1
    flipped_eps += ep_flipped
    launched_eps += ep_launched

per_step = np.degrees(np.array(per_step))
print(json.dumps({
    "env": f"antmaze-{maze}-navigate-v0 (OGBench, MuJoCo)",
    "timestep": float(model.opt.timestep), "frame_skip": u.frame_skip,
    "jnt_solref": model.jnt_solref[hinges[0]].tolist(), "jnt_solimp": model.jnt_solimp[hinges[0]].tolist(),
    "episodes": episodes, "steps_per_episode": steps, "seed": seed, "steps_measured": n,
    "max_limit_overshoot_deg": float(np.degrees(overshoot)),
    "overshoot_p99_deg": float(np.percentile(per_step, 99)),
    "overshoot_p999_deg": float(np.percentile(per_step, 99.9)),
    "steps_over_5_deg": int((per_step > 5).sum()),
    "torso_z_band": [float(z_lo), float(z_hi)], "flipped_steps": int(flipped),
    "flipped_episodes": int(flipped_eps), "launched_episodes": int(launched_eps),
    "mean_planar_speed": speed_sum / max(n, 1), "mean_torso_z": z_sum / max(n, 1),
}, indent=2))
