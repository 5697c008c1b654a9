"""Gymnasium envs on qphil's Rust simulator: `MazeEnv` (one env) and `MazeVectorEnv` (N envs
stepped in one call, in this process or in W simulator worker processes through the
iceoryx2 runtime), registered as `qphil/antmaze-MAZE-v0` and `qphil/pointmaze-MAZE-v0` for
every built-in maze, and `qphil/antmaze-custom-v0` / `qphil/pointmaze-custom-v0` with
`maze_file=`.

Episode rules are qphil's (and OGBench's): success within 0.5 m of the goal ends the episode
(`terminated`, reward 1.0, `info["success"] = 1.0`; reward 0.0 on every other step); the
maze's published limit truncates it. `info["goal"]` is the observation of the agent standing
still at the goal. Differences from OGBench: the goal observation is the noise-free reset pose
at the goal (OGBench takes 5 random steps first), every random draw comes from the env's own
`np_random`, and a physics blow-up ends the episode with `truncated` and
`info["physics_error"] = True`. An action with a NaN or an infinity raises ValueError.
"""

from __future__ import annotations

import sys

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from . import _qphil
from .tasks import TaskDrawer, _rust_id

# EnvStatus flags (ipc_schemas::status).
ACTIVE, SUCCESS, TRUNCATED, PHYSICS_ERROR, ACTION_ERROR = 1, 2, 4, 8, 16
STEP, START, IDLE = 0, 1, 2


def env_ids() -> list[str]:
    """Every registered id: the built-in mazes for both embodiments, then the custom ones."""
    ids = [f"qphil/{e}-{m}-v0" for e in ("antmaze", "pointmaze") for m in _qphil.builtin_mazes()]
    return ids + ["qphil/antmaze-custom-v0", "qphil/pointmaze-custom-v0"]


def register_envs() -> None:
    """Registers `env_ids()` with Gymnasium (done on `import qphil`)."""
    for env_id in env_ids():
        if env_id in gymnasium.registry:
            continue
        gymnasium.register(
            id=env_id,
            entry_point="qphil.envs:MazeEnv",
            vector_entry_point="qphil.envs:MazeVectorEnv",
            kwargs={"env_name": _rust_id(env_id)},
            disable_env_checker=False,
        )


def _worker_command() -> list[str]:
    return [sys.executable, "-m", "qphil._worker"]


class _Batch:
    """The command buffers of one `Sim` of N envs, and the task each env runs."""

    def __init__(self, sim, spec: dict):
        n = sim.num_envs
        self.sim = sim
        self.kinds = np.full(n, IDLE, dtype=np.uint32)
        self.ids = np.zeros(n, dtype=np.uint64)
        self.seeds = np.zeros(n, dtype=np.uint64)
        self.starts = np.zeros((n, 2), dtype=np.float64)
        self.goals = np.zeros((n, 2), dtype=np.float64)
        self.groups = np.zeros(n, dtype=np.uint32)
        self.goal_obs = np.zeros((n, spec["obs_dim"]), dtype=np.float32)
        self.no_actions = np.zeros((n, spec["act_dim"]), dtype=np.float32)

    def set_task(self, i: int, task: dict) -> None:
        self.kinds[i] = START
        self.ids[i] = task["task_id"]
        self.seeds[i] = task["seed"]
        self.starts[i] = task["init_xy"]
        self.goals[i] = task["goal_xy"]
        self.groups[i] = task["group"]
        self.goal_obs[i] = self.sim.goal_observation(tuple(float(v) for v in task["goal_xy"]))

    def apply(self, actions: np.ndarray | None):
        out = self.sim.apply(
            self.kinds, self.ids, self.seeds, self.starts, self.goals, self.groups,
            self.no_actions if actions is None else actions,
        )
        self.kinds[:] = STEP
        return out


def _check_actions(actions, shape: tuple[int, ...], stepping: np.ndarray | None = None) -> np.ndarray:
    a = np.asarray(actions, dtype=np.float32)
    if a.shape != shape:
        raise ValueError(f"action shape {a.shape}, expected {shape}")
    rows = a.reshape(-1, shape[-1])
    bad = ~np.isfinite(rows).all(axis=1)
    if stepping is not None:
        bad &= stepping
    if bad.any():
        raise ValueError(f"action holds NaN or inf (env {int(np.flatnonzero(bad)[0])}): {rows[bad][0].tolist()}")
    return np.ascontiguousarray(rows)


class MazeEnv(gymnasium.Env):
    """One goal-reaching env (see the module doc for the episode rules and reset options)."""

    metadata = {"render_modes": []}

    def __init__(self, env_name: str, maze_file=None, physics: str | None = None, render_mode=None):
        if render_mode is not None:
            raise ValueError("qphil envs do not render through Gymnasium; use `qphil render` for pictures")
        maze_file = None if maze_file is None else str(maze_file)
        self.env_name = env_name
        self.spec_info = _qphil.env_spec(env_name, maze_file, physics)
        self._tasks = TaskDrawer(self.spec_info)
        self.task_infos = self._tasks.task_infos
        self._batch = _Batch(_qphil.Sim(env_name, 1, maze_file, physics), self.spec_info)
        od, ad = self.spec_info["obs_dim"], self.spec_info["act_dim"]
        self.observation_space = spaces.Box(-np.inf, np.inf, (od,), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (ad,), np.float32)
        self.max_episode_steps = self.spec_info["episode_limit"]
        self.cur_task = None
        self._running = False

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        task = self._tasks.draw(self.np_random, options)
        self._batch.set_task(0, task)
        obs, _, _, _ = self._batch.apply(None)
        self.cur_task = task
        self._running = True
        info = {"goal": self._batch.goal_obs[0].copy(), "goal_xy": np.asarray(task["goal_xy"], dtype=np.float64).copy(),
                "success": 0.0, "task_seed": task["seed"]}
        return obs[0], info

    def step(self, action):
        if not self._running:
            raise RuntimeError("the episode has ended (or never started): call reset()")
        a = _check_actions(action, self.action_space.shape)
        obs, flags, steps, dist = self._batch.apply(a)
        f = int(flags[0])
        success = bool(f & SUCCESS)
        terminated = success
        truncated = bool(f & (TRUNCATED | PHYSICS_ERROR))
        self._running = not (terminated or truncated)
        info = {
            "success": float(success),
            "goal": self._batch.goal_obs[0].copy(),
            "goal_distance": float(dist[0]),
            "physics_error": bool(f & PHYSICS_ERROR),
            "steps": int(steps[0]),
        }
        return obs[0], float(success), terminated, truncated, info

    def close(self):
        self._batch.sim.close()
        super().close()


class MazeVectorEnv(VectorEnv):
    """`num_envs` envs of one id stepped in one Rust call (the GIL released), with Gymnasium's
    next-step autoreset: the step after an env's episode ends starts its next episode (that
    env's action is ignored; reward 0, not terminated, not truncated). Env i equals a
    `MazeEnv` reset with seed `seed + i` and then reset without options after each episode.

    `workers=W` runs the envs in W simulator worker processes (`num_envs / W` each) through
    the iceoryx2 runtime, this process being the learner side; the observations are the same
    as in process, row for row.
    """

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(
        self,
        env_name: str,
        num_envs: int = 1,
        maze_file=None,
        physics: str | None = None,
        workers: int = 0,
        reply_timeout: float = 30.0,
        render_mode=None,
        **kwargs,
    ):
        if render_mode is not None:
            raise ValueError("qphil envs do not render through Gymnasium; use `qphil render` for pictures")
        if kwargs:
            raise ValueError(f"unknown arguments {sorted(kwargs)}")
        maze_file = None if maze_file is None else str(maze_file)
        self.env_name = env_name
        self.num_envs = int(num_envs)
        self.workers = int(workers)
        self.spec_info = _qphil.env_spec(env_name, maze_file, physics)
        self._tasks = TaskDrawer(self.spec_info)
        self.task_infos = self._tasks.task_infos
        command = _worker_command() if workers > 0 else None
        sim = _qphil.Sim(env_name, self.num_envs, maze_file, physics, self.workers, command, reply_timeout)
        self._batch = _Batch(sim, self.spec_info)
        od, ad = self.spec_info["obs_dim"], self.spec_info["act_dim"]
        self.single_observation_space = spaces.Box(-np.inf, np.inf, (od,), np.float32)
        self.single_action_space = spaces.Box(-1.0, 1.0, (ad,), np.float32)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.max_episode_steps = self.spec_info["episode_limit"]
        self._rngs = [np.random.default_rng() for _ in range(self.num_envs)]
        self._needs_reset = np.zeros(self.num_envs, dtype=bool)
        self._started = False

    def reset(self, *, seed=None, options: dict | None = None):
        if seed is None:
            seeds = [None] * self.num_envs
        elif isinstance(seed, int):
            seeds = [seed + i for i in range(self.num_envs)]
        else:
            seeds = list(seed)
            if len(seeds) != self.num_envs:
                raise ValueError(f"{len(seeds)} seeds for {self.num_envs} envs")
        for i, s in enumerate(seeds):
            if s is not None or not self._started:
                self._rngs[i], _ = gymnasium.utils.seeding.np_random(s)
            self._batch.set_task(i, self._tasks.draw(self._rngs[i], options))
        obs, _, _, _ = self._batch.apply(None)
        self._needs_reset[:] = False
        self._started = True
        info = {"goal": self._batch.goal_obs.copy(), "goal_xy": self._batch.goals.copy(), "success": np.zeros(self.num_envs)}
        return obs, info

    def step(self, actions):
        if not self._started:
            raise RuntimeError("call reset() before step()")
        resetting = self._needs_reset.copy()
        a = _check_actions(actions, self.action_space.shape, stepping=~resetting)
        for i in np.flatnonzero(resetting):
            self._batch.set_task(int(i), self._tasks.draw(self._rngs[i], None))
        obs, flags, steps, dist = self._batch.apply(a)
        flags = flags.astype(np.int64)
        success = (flags & SUCCESS) != 0
        terminated = success
        truncated = (flags & (TRUNCATED | PHYSICS_ERROR)) != 0
        self._needs_reset = terminated | truncated
        info = {
            "success": success.astype(np.float64),
            "goal": self._batch.goal_obs.copy(),
            "goal_distance": dist.astype(np.float64),
            "physics_error": (flags & PHYSICS_ERROR) != 0,
            "steps": steps.astype(np.int64),
        }
        return obs, success.astype(np.float64), terminated, truncated, info

    def worker_pids(self) -> list[int]:
        """The simulator worker processes' ids (empty in process)."""
        return list(self._batch.sim.worker_pids())

    def close_extras(self, **kwargs):
        self._batch.sim.close()
