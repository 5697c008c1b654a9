"""gymnasium AsyncVectorEnv overhead per vector step at the env counts of `qphil bench ipc`:
the peer script's trivial env (../shared/peers/gym_vecenv.py), N worker processes.
Usage: python benches/gym_vecenv_sizes.py [N ...]   (default 1 8 64)"""
import json, os, sys, time
import numpy as np
import gymnasium as gym

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "..", "shared", "peers"))
from gym_vecenv import Trivial  # noqa: E402

if __name__ == "__main__":
    sizes = [int(a) for a in sys.argv[1:]] or [1, 8, 64]
    out = {"gymnasium": gym.__version__}
    for n in sizes:
        env = gym.vector.AsyncVectorEnv([Trivial for _ in range(n)], shared_memory=True)
        env.reset(seed=0)
        a = np.zeros((n, 8), np.float32)
        for _ in range(100):
            env.step(a)
        steps = max(200, 3000 // n)
        t0 = time.perf_counter()
        for _ in range(steps):
            env.step(a)
        us = (time.perf_counter() - t0) / steps * 1e6
        out[f"async_{n}_envs_us_per_vector_step"] = round(us, 2)
        out[f"async_{n}_envs_us_per_env_step"] = round(us / n, 2)
        env.close()
    print(json.dumps(out, indent=2))
