"""The Gymnasium envs: the env checker, reset options, bad input, the vector env against
single envs, and the runtime-backed vector env against the in-process one."""

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import qphil


@pytest.mark.parametrize("env_id", ["qphil/antmaze-medium-v0", "qphil/pointmaze-large-v0"])
def test_env_checker_passes(env_id):
    env = gymnasium.make(env_id)
    check_env(env.unwrapped, skip_render_check=True)
    assert env.observation_space.shape == ((29,) if "ant" in env_id else (4,))


def test_every_builtin_maze_is_registered():
    for maze in ["umaze", "medium", "large", "ultra", "giant", "extreme"]:
        for emb in ["antmaze", "pointmaze"]:
            assert f"qphil/{emb}-{maze}-v0" in gymnasium.registry


def test_task_ids_follow_ogbench_and_d4rl():
    env = gymnasium.make("qphil/antmaze-large-v0").unwrapped
    assert len(env.task_infos) == 5
    obs, info = env.reset(seed=3, options={"task_id": 2})
    # OGBench's task 2 on large: start cell (5, 4), goal cell (7, 1), noise within 1 m.
    assert np.all(np.abs(obs[:2] - [12.0, 16.0]) <= 1.1), obs[:2]
    assert np.all(np.abs(info["goal_xy"] - [0.0, 24.0]) <= 1.0), info["goal_xy"]
    assert info["goal"].shape == (29,) and np.allclose(info["goal"][:2], info["goal_xy"])
    ultra = gymnasium.make("qphil/antmaze-ultra-v0").unwrapped
    assert len(ultra.task_infos) == 1
    ultra.reset(seed=0, options={"task_id": 1})
    with pytest.raises(ValueError, match="D4RL pair"):
        ultra.reset(seed=0, options={"task_id": 2})
    with pytest.raises(ValueError, match="unknown reset options"):
        env.reset(options={"goal": (0, 0)})


def test_custom_pairs_and_their_errors():
    env = gymnasium.make("qphil/pointmaze-medium-v0").unwrapped
    obs, info = env.reset(seed=0, options={"task_info": {"init_xy": [0.0, 0.0], "goal_xy": [20.0, 20.0]}})
    assert np.allclose(info["goal_xy"], [20.0, 20.0])
    assert np.all(np.abs(obs[:2]) < 0.5)
    with pytest.raises(ValueError, match="not a free cell"):
        env.reset(options={"task_info": {"init_xy": [-4.0, -4.0], "goal_xy": [20.0, 20.0]}})
    with pytest.raises(ValueError, match="init_ij"):
        env.reset(options={"task_info": {"goal_xy": [20.0, 20.0]}})


def test_success_ends_the_episode_with_reward_one():
    env = gymnasium.make("qphil/pointmaze-umaze-v0").unwrapped
    expert = qphil.Expert("pointmaze-umaze")
    obs, info = env.reset(seed=1, options={"task_id": 1})
    expert.reset(info["goal"])
    rewards = []
    for _ in range(env.max_episode_steps):
        obs, r, terminated, truncated, info = env.step(expert.act(obs))
        rewards.append(r)
        if terminated or truncated:
            break
    assert terminated and not truncated and info["success"] == 1.0
    assert rewards[-1] == 1.0 and sum(rewards) == 1.0
    assert info["goal_distance"] <= 0.5
    with pytest.raises(RuntimeError, match="call reset"):
        env.step(np.zeros(2, np.float32))


def test_bad_actions_are_refused():
    env = gymnasium.make("qphil/antmaze-umaze-v0").unwrapped
    env.reset(seed=0)
    with pytest.raises(ValueError, match="NaN or inf"):
        env.step(np.full(8, np.nan, np.float32))
    with pytest.raises(ValueError, match="action shape"):
        env.step(np.zeros(3, np.float32))


def test_unknown_envs_and_missing_maze_files_are_named():
    with pytest.raises(ValueError, match="unknown maze `nowhere`"):
        qphil.MazeEnv("antmaze-nowhere")
    with pytest.raises(ValueError, match="needs --maze-file"):
        gymnasium.make("qphil/antmaze-custom-v0")


def test_custom_maze_file(tmp_path):
    maze = tmp_path / "corridor.txt"
    maze.write_text("#####\n#r.g#\n#####\n")
    env = gymnasium.make("qphil/pointmaze-custom-v0", maze_file=maze).unwrapped
    obs, info = env.reset(seed=0, options={"task_id": 1})
    assert obs.shape == (4,)


def _drive_single(env_id, seed, steps, policy_seed):
    """One MazeEnv stepped `steps` times with seeded random actions, reset after each end."""
    env = gymnasium.make(env_id).unwrapped
    rng = np.random.default_rng(policy_seed)
    obs, _ = env.reset(seed=seed)
    out = [obs]
    resetting = False
    for _ in range(steps):
        a = rng.uniform(-1, 1, env.action_space.shape).astype(np.float32)
        if resetting:
            obs, _ = env.reset()
            resetting = False
        else:
            obs, r, te, tr, _ = env.step(a)
            resetting = te or tr
        out.append(obs)
    return np.array(out)


def _drive_vector(env_id, n, seed, steps, workers=0):
    envs = gymnasium.make_vec(env_id, num_envs=n, vectorization_mode="vector_entry_point", workers=workers)
    rngs = [np.random.default_rng(100 + i) for i in range(n)]
    obs, _ = envs.reset(seed=seed)
    out = [obs]
    ends = 0
    for _ in range(steps):
        a = np.stack([r.uniform(-1, 1, envs.single_action_space.shape).astype(np.float32) for r in rngs])
        obs, r, te, tr, info = envs.step(a)
        ends += int(np.sum(te | tr))
        out.append(obs)
    envs.close()
    return np.array(out), ends


def test_vector_env_equals_single_envs():
    # The point mass in umaze: random actions end episodes by success now and then, and the
    # episode limit (700) truncates every env once, so autoreset is exercised.
    n, steps = 3, 900
    vec, ends = _drive_vector("qphil/pointmaze-umaze-v0", n, 7, steps)
    assert ends >= n
    for i in range(n):
        single = _drive_single("qphil/pointmaze-umaze-v0", 7 + i, steps, 100 + i)
        np.testing.assert_array_equal(vec[:, i], single)


def test_runtime_backed_vector_env_equals_in_process():
    local, _ = _drive_vector("qphil/antmaze-umaze-v0", 4, 11, 120)
    remote, _ = _drive_vector("qphil/antmaze-umaze-v0", 4, 11, 120, workers=2)
    np.testing.assert_array_equal(local, remote)


def test_runtime_backed_vector_env_names_a_dead_worker():
    import os
    import signal

    envs = gymnasium.make_vec("qphil/pointmaze-umaze-v0", num_envs=2, vectorization_mode="vector_entry_point", workers=2)
    envs.reset(seed=0)
    pids = envs.unwrapped.worker_pids() if hasattr(envs, "unwrapped") else envs.worker_pids()
    assert len(pids) == 2
    os.kill(pids[1], signal.SIGKILL)
    with pytest.raises(RuntimeError, match="worker 1 .* died"):
        for _ in range(50):
            envs.step(np.zeros((2, 2), np.float32))
    envs.close()


def test_a_closed_env_refuses_to_step():
    env = gymnasium.make("qphil/pointmaze-umaze-v0").unwrapped
    env.reset(seed=0)
    env.close()
    with pytest.raises(RuntimeError, match="closed"):
        env.step(np.zeros(2, np.float32))
