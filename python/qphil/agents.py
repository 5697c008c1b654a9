"""Trained agents and the scripted expert from Python, batched and stateful: `reset` starts
episodes (a QPHIL agent plans there, on its first `act`), `act` maps observations to actions.

    agent = qphil.Agent.load("runs/qphil-medium", num_envs=16)
    agent.reset(goals)                 # goals [16, 2] positions or [16, obs_dim] observations
    actions = agent.act(obs)           # obs [16, obs_dim] -> actions [16, act_dim]
"""

from __future__ import annotations

import json

import numpy as np

from . import _qphil
from .tasks import _rust_id


def _goal_positions(goals, n: int) -> np.ndarray:
    g = np.asarray(goals, dtype=np.float64)
    if g.ndim == 1:
        g = g[None, :]
    if g.ndim != 2 or g.shape[1] < 2:
        raise ValueError(f"goals of shape {np.shape(goals)}: expected [N, 2] positions or [N, obs_dim] observations")
    if g.shape[0] != n:
        raise ValueError(f"{g.shape[0]} goals for {n} indices")
    return g[:, :2]


class _Batched:
    """What the expert and the agents share: N rows, goals per row, batched `act`."""

    def __init__(self, inner, num_envs: int, obs_dim: int, act_dim: int):
        self._inner = inner
        self.num_envs = num_envs
        self.obs_dim = obs_dim
        self.act_dim = act_dim

    def reset(self, goals, task_ids=None, indices=None) -> None:
        """Rows `indices` (default: all) start episodes toward `goals`; `task_ids` are the
        tasks' ids (a planning agent's sampling seed derives from them, as in `qphil eval`)."""
        idx = np.arange(self.num_envs) if indices is None else np.atleast_1d(np.asarray(indices, dtype=np.int64))
        g = _goal_positions(goals, len(idx))
        ids = np.zeros(len(idx), dtype=np.uint64) if task_ids is None else np.atleast_1d(np.asarray(task_ids, dtype=np.uint64))
        if len(ids) != len(idx):
            raise ValueError(f"{len(ids)} task ids for {len(idx)} indices")
        for i, goal, tid in zip(idx, g, ids):
            self._start(int(i), (float(goal[0]), float(goal[1])), int(tid))

    def act(self, obs) -> np.ndarray:
        """Actions `[N, act_dim]` for observations `[N, obs_dim]` (or one row in, one out)."""
        o = np.ascontiguousarray(np.asarray(obs, dtype=np.float32))
        single = o.ndim == 1
        if single:
            o = o[None, :]
        if o.shape != (self.num_envs, self.obs_dim):
            raise ValueError(f"observations of shape {np.shape(obs)}, expected {(self.num_envs, self.obs_dim)}")
        a = self._inner.act(o)
        return a[0] if single else a


class Expert(_Batched):
    """The scripted expert of `qphil eval --policy expert` and `qphil collect`."""

    def __init__(self, env_id: str, num_envs: int = 1, maze_file=None, physics: str | None = None):
        spec = _qphil.env_spec(_rust_id(env_id), None if maze_file is None else str(maze_file), physics)
        inner = _qphil.Expert(_rust_id(env_id), num_envs, None if maze_file is None else str(maze_file), physics)
        super().__init__(inner, num_envs, spec["obs_dim"], spec["act_dim"])

    def _start(self, i: int, goal, task_id: int) -> None:
        self._inner.reset(i, goal)


class Agent(_Batched):
    """A trained agent of any kind (qphil, hiql, gcbc, gcivl, gciql), from its run folder."""

    @classmethod
    def load(cls, checkpoint_dir, num_envs: int = 1, seed: int = 0) -> "Agent":
        """`seed` is `qphil eval --seed` (a planning agent's sampling seed)."""
        inner = _qphil.Agent(str(checkpoint_dir), num_envs, seed)
        agent = cls.__new__(cls)
        _Batched.__init__(agent, inner, num_envs, inner.obs_dim, inner.act_dim)
        return agent

    def describe(self) -> str:
        return self._inner.describe()

    def _start(self, i: int, goal, task_id: int) -> None:
        self._inner.reset(i, goal, task_id)

    def finish(self, index: int, final_xy) -> dict | None:
        """Row `index`'s episode ended at `final_xy`: its plan (QPHIL; None for the others)."""
        plan = self._inner.finish(int(index), (float(final_xy[0]), float(final_xy[1])))
        return None if plan is None else json.loads(plan)
