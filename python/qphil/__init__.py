"""qphil from Python: Gymnasium envs on qphil's Rust AntMaze simulator (in this process or in
simulator worker processes over iceoryx2 shared memory), OGBench-style datasets, and the
trained agents and scripted expert of the `qphil` program.

    import gymnasium, qphil
    env = gymnasium.make("qphil/antmaze-medium-v0")
    obs, info = env.reset(seed=0, options={"task_id": 1})
    envs = gymnasium.make_vec("qphil/antmaze-medium-v0", num_envs=64, vectorization_mode="vector_entry_point")
    data = qphil.load_dataset("antmaze-medium-diverse.npz")
    agent = qphil.Agent.load("runs/qphil-medium", num_envs=64)
"""

from . import _qphil
from .agents import Agent, Expert
from .datasets import check_dataset, load_dataset
from .envs import MazeEnv, MazeVectorEnv, env_ids, register_envs
from .tasks import sample_tasks

__version__ = _qphil.__version__

__all__ = [
    "Agent",
    "Expert",
    "MazeEnv",
    "MazeVectorEnv",
    "env_ids",
    "check_dataset",
    "load_dataset",
    "register_envs",
    "sample_tasks",
]

register_envs()
