"""Tasks (a start, a goal and the seed of the reset noise) as the Gymnasium envs draw them on
`reset`, following OGBench's `reset(options=...)` conventions, and the task lists of
`qphil eval`.

- `options={"task_id": k}`: OGBench's evaluation task k (1..5) on mazes that have them
  (medium, large, giant): start and goal at the task's cells plus U(-1, 1) m per axis. On the
  other built-in mazes task 1 is the D4RL pair (start at the `r` cell's centre, goal with
  noise) and any other id is refused.
- `options={"task_info": {...}}`: a custom pair, with `init_xy` / `goal_xy` (used as given) or
  `init_ij` / `goal_ij` (cells, noise added as for task ids); optionally `seed`, the reset
  noise's seed, and `task_id`. The dicts of `sample_tasks` (the tasks of `qphil eval`) are
  task_infos, so an episode from Python replays the same episode of `qphil eval`.
- No options: a task id drawn uniformly (OGBench), or a random pair of distinct free cells on
  a maze without benchmark tasks.

Unlike OGBench, every draw comes from the env's own `np_random`, so `reset(seed=s)` fixes
the task as well as the reset noise.
"""

from __future__ import annotations

import numpy as np

from . import _qphil


def sample_tasks(env_id: str, set: str = "random", count: int = 1000, seed: int = 0, maze_file=None) -> list[dict]:
    """The tasks `qphil eval --env ENV` runs: `set="random"` for `--pairs count`, `"ogbench"`
    or `"d4rl"` for `--tasks ... --episodes count`, with `--seed seed`. Each is a task_info."""
    return _qphil.sample_tasks(_rust_id(env_id), set, count, seed, None if maze_file is None else str(maze_file))


def _rust_id(env_id: str) -> str:
    """`qphil/antmaze-medium-v0` or `antmaze-medium` -> `antmaze-medium`."""
    name = env_id.removeprefix("qphil/")
    if name.endswith("-v0"):
        name = name[: -len("-v0")]
    return name


class TaskDrawer:
    """Draws the tasks of one env id from a generator, per the module's rules."""

    def __init__(self, spec: dict):
        self.spec = spec
        self.cell_size = spec["cell_size"]
        self.noise = spec["position_noise"]
        self.free = {tuple(c) for c in spec["free_cells"]}
        self.ogbench = [tuple(map(tuple, t)) for t in spec["ogbench_tasks"]]
        d4rl = spec["d4rl_cells"]
        self.d4rl = None if d4rl is None else tuple(map(tuple, d4rl))
        if self.ogbench:
            pairs = self.ogbench
        elif self.d4rl is not None:
            pairs = [self.d4rl]
        else:
            pairs = []
        self.task_infos = [
            {
                "task_name": f"task{k + 1}",
                "init_ij": list(s),
                "init_xy": self.center(s).tolist(),
                "goal_ij": list(g),
                "goal_xy": self.center(g).tolist(),
            }
            for k, (s, g) in enumerate(pairs)
        ]

    def center(self, ij) -> np.ndarray:
        i, j = ij
        return np.array([self.cell_size * j - self.cell_size, self.cell_size * i - self.cell_size], dtype=np.float64)

    def cell_of(self, xy) -> tuple[int, int]:
        x, y = xy
        return (int(np.floor((y + 1.5 * self.cell_size) / self.cell_size)), int(np.floor((x + 1.5 * self.cell_size) / self.cell_size)))

    def noisy(self, ij, rng: np.random.Generator) -> np.ndarray:
        return self.center(ij) + rng.uniform(-self.noise, self.noise, size=2)

    def check_free(self, what: str, xy) -> None:
        cell = self.cell_of(xy)
        if cell not in self.free:
            raise ValueError(f"{what} {list(xy)} lies in cell {cell}, which is not a free cell of maze `{self.spec['maze']}`")

    def draw(self, rng: np.random.Generator, options: dict | None) -> dict:
        """A task: `task_id`, `seed`, `init_xy`, `goal_xy`, `group` (the OGBench task or 0)."""
        options = {} if options is None else dict(options)
        unknown = set(options) - {"task_id", "task_info", "render_goal"}
        if unknown:
            raise ValueError(f"unknown reset options {sorted(unknown)}: qphil envs take task_id or task_info")
        if "task_id" in options and "task_info" in options:
            raise ValueError("reset options: give task_id or task_info, not both")
        if "task_info" in options:
            return self._custom(rng, options["task_info"])
        if "task_id" in options:
            k = int(options["task_id"])
        elif self.task_infos:
            k = int(rng.integers(1, len(self.task_infos) + 1))
        else:
            return self._random_pair(rng)
        if not self.task_infos:
            raise ValueError(f"maze `{self.spec['maze']}` has no benchmark tasks: reset with options={{'task_info': ...}}")
        if not 1 <= k <= len(self.task_infos):
            which = "OGBench's tasks" if self.ogbench else "the D4RL pair (task 1) only"
            raise ValueError(f"task_id {k}: maze `{self.spec['maze']}` has {which}, ids 1..{len(self.task_infos)}")
        s, g = (self.ogbench or [self.d4rl])[k - 1]
        init = self.noisy(s, rng) if self.ogbench else self.center(s)
        goal = self.noisy(g, rng)
        group = k if self.ogbench else 0
        return {"task_id": 0, "seed": int(rng.integers(0, 2**63)), "init_xy": init, "goal_xy": goal, "group": group}

    def _custom(self, rng: np.random.Generator, info: dict) -> dict:
        def point(xy_key, ij_key):
            if xy_key in info:
                xy = np.asarray(info[xy_key], dtype=np.float64)
                if xy.shape != (2,) or not np.all(np.isfinite(xy)):
                    raise ValueError(f"task_info[{xy_key!r}] = {info[xy_key]!r}: expected two finite numbers")
                return xy
            if ij_key in info:
                ij = tuple(int(v) for v in info[ij_key])
                if ij not in self.free:
                    raise ValueError(f"task_info[{ij_key!r}] = {list(ij)} is not a free cell of maze `{self.spec['maze']}`")
                return self.noisy(ij, rng)
            raise ValueError(f"task_info needs {xy_key!r} or {ij_key!r}")

        init = point("init_xy", "init_ij")
        goal = point("goal_xy", "goal_ij")
        self.check_free("init_xy", init)
        self.check_free("goal_xy", goal)
        seed = int(info["seed"]) if "seed" in info else int(rng.integers(0, 2**63))
        return {
            "task_id": int(info.get("task_id", 0)),
            "seed": seed,
            "init_xy": init,
            "goal_xy": goal,
            "group": int(info.get("group", 0)),
        }

    def _random_pair(self, rng: np.random.Generator) -> dict:
        free = sorted(self.free)
        if len(free) < 2:
            raise ValueError(f"maze `{self.spec['maze']}` has {len(free)} free cell(s); random pairs need two")
        s = free[int(rng.integers(len(free)))]
        while True:
            g = free[int(rng.integers(len(free)))]
            if g != s:
                break
        return {
            "task_id": 0,
            "seed": int(rng.integers(0, 2**63)),
            "init_xy": self.noisy(s, rng),
            "goal_xy": self.noisy(g, rng),
            "group": 0,
        }
