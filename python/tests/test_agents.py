"""Episodes from Python against `qphil eval`: the scripted expert and trained agents (QPHIL and
a baseline) give the same episode, task for task, as the Rust evaluation."""

import gymnasium
import numpy as np
import pytest

import qphil
from conftest import BASELINE_CONFIGS, eval_results, train


def _episodes(env_id, policy, tasks, plans=False):
    """Each task run through a MazeEnv by `policy` (an Expert or Agent of one row)."""
    env = gymnasium.make(f"qphil/{env_id}-v0").unwrapped
    out = []
    for t in tasks:
        obs, info = env.reset(options={"task_info": t})
        policy.reset(info["goal_xy"], task_ids=[t["task_id"]])
        while True:
            obs, r, terminated, truncated, info = env.step(policy.act(obs))
            if terminated or truncated:
                break
        row = {"success": bool(info["success"]), "steps": info["steps"], "final_position": obs[:2].tolist()}
        if plans:
            row["plan"] = policy.finish(0, obs[:2])
        out.append(row)
    return out


def _compare(python, results, plans=False):
    assert len(python) == len(results["episodes"])
    for p, r in zip(python, results["episodes"]):
        assert p["success"] == r["success"] and p["steps"] == r["steps"], (p, r)
        assert np.array_equal(np.float32(p["final_position"]), np.float32(r["final_position"])), (p, r)
        if plans:
            assert p["plan"] == r["plan"], (p["plan"], r["plan"])


def test_expert_from_python_equals_qphil_eval(run, workdir):
    tasks = qphil.sample_tasks("antmaze-medium", "random", 20, seed=5)
    results = eval_results(run, workdir, "expert", "--policy", "expert", "--env", "antmaze-medium", "--pairs", 20, "--seed", 5)
    python = _episodes("antmaze-medium", qphil.Expert("antmaze-medium"), tasks)
    _compare(python, results)
    assert sum(p["success"] for p in python) >= 18


def test_qphil_agent_from_python_equals_qphil_eval(run, workdir, qphil_run):
    tasks = qphil.sample_tasks("pointmaze-umaze", "random", 20, seed=2)
    results = eval_results(run, workdir, "qphil-eval", "--checkpoint", qphil_run, "--env", "pointmaze-umaze", "--pairs", 20, "--seed", 2)
    agent = qphil.Agent.load(qphil_run, num_envs=1, seed=2)
    assert agent.describe() == results["policy"]
    _compare(_episodes("pointmaze-umaze", agent, tasks, plans=True), results, plans=True)


@pytest.mark.parametrize("kind", sorted(BASELINE_CONFIGS))
def test_baseline_agents_from_python_equal_qphil_eval(run, workdir, umaze_dataset, kind):
    ckpt = train(run, workdir, kind, umaze_dataset, BASELINE_CONFIGS[kind])
    tasks = qphil.sample_tasks("pointmaze-umaze", "random", 20, seed=4)
    results = eval_results(run, workdir, f"{kind}-eval", "--checkpoint", ckpt, "--env", "pointmaze-umaze", "--pairs", 20, "--seed", 4)
    agent = qphil.Agent.load(ckpt, num_envs=1)
    assert agent.describe() == results["policy"] and kind in agent.describe()
    _compare(_episodes("pointmaze-umaze", agent, tasks), results)


def test_agents_act_on_batches(gcbc_run):
    agent = qphil.Agent.load(gcbc_run, num_envs=4)
    agent.reset(np.array([[8.0, 8.0]] * 4))
    obs = np.zeros((4, 4), np.float32)
    a = agent.act(obs)
    assert a.shape == (4, 2) and a.dtype == np.float32 and np.all(np.abs(a) <= 1)
    assert np.array_equal(a[0], a[3])
    with pytest.raises(ValueError, match="observations of shape"):
        agent.act(np.zeros((3, 4), np.float32))


def test_a_missing_checkpoint_is_named(tmp_path):
    with pytest.raises(ValueError, match="nothing"):
        qphil.Agent.load(tmp_path / "nothing")
