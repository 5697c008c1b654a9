"""Python-side env steps/s of qphil's Gymnasium vector env against `qphil bench sim` and against
OGBench's AntMaze under gymnasium's SyncVectorEnv / AsyncVectorEnv, in one run.

    QPHIL_BIN=target/release/qphil ~/.cache/qphil-py-venv/bin/python benches/python_vecenv.py [--rounds 2]

Run with the venv `python/test.sh` makes (qphil installed; ogbench for the peer rows).
Every row steps antmaze-medium with uniform random actions (seeded) and autoreset; the
figure is env steps per second of wall time over the timed steps, after a warm-up. Rows are
measured round-robin, `--rounds` times; each ratio is taken within a round and its median
and range over the rounds are printed, with every row's per-round values.
"""

import argparse
import json
import os
import statistics
import subprocess
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium
import numpy as np

import qphil

ENV = "antmaze-medium"
SIM64 = "qphil bench sim, 64 envs (Rust, one thread)"
IN64, W64 = "qphil vector env, in process, 64 envs", "qphil vector env, 2 workers, 64 envs"
IN16, W16 = "qphil vector env, in process, 16 envs", "qphil vector env, 2 workers, 16 envs"
IN1 = "qphil vector env, in process, 1 env"


def rate_vector(make, n, env_steps):
    envs = make(n)
    rng = np.random.default_rng(0)
    steps = max(env_steps // n, 20)
    actions = rng.uniform(-1, 1, (steps + 10, n, 8)).astype(np.float32)
    envs.reset(seed=0)
    for a in actions[:10]:
        envs.step(a)
    t0 = time.perf_counter()
    for a in actions[10:]:
        envs.step(a)
    dt = time.perf_counter() - t0
    envs.close()
    return steps * n / dt


def qphil_vec(workers):
    return lambda n: gymnasium.make_vec(
        f"qphil/{ENV}-v0", num_envs=n, vectorization_mode="vector_entry_point", workers=workers
    )


def ogbench_vec(kind):
    import ogbench  # noqa: F401  (registers OGBench's envs)

    def make(n):
        fns = [lambda: ogbench.make_env_and_datasets(f"{ENV}-navigate-v0", env_only=True) for _ in range(n)]
        return gymnasium.vector.SyncVectorEnv(fns) if kind == "sync" else gymnasium.vector.AsyncVectorEnv(fns)

    return make


def bench_sim(n, env_steps):
    binary = os.environ.get("QPHIL_BIN", "target/release/qphil")
    steps = max(env_steps // n, 20)
    out = subprocess.run(
        [binary, "bench", "sim", ENV, "--envs", str(n), "--steps", str(steps), "--json"],
        capture_output=True, text=True, check=True,
    )
    return json.loads(out.stdout)["env_steps_per_s"]


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--env-steps", type=int, default=16000, help="timed env steps per qphil row")
    p.add_argument("--no-ogbench", action="store_true")
    args = p.parse_args()
    e = args.env_steps
    rows = {
        SIM64: lambda: bench_sim(64, e),
        IN64: lambda: rate_vector(qphil_vec(0), 64, e),
        W64: lambda: rate_vector(qphil_vec(2), 64, e),
        IN16: lambda: rate_vector(qphil_vec(0), 16, e),
        W16: lambda: rate_vector(qphil_vec(2), 16, e),
        IN1: lambda: rate_vector(qphil_vec(0), 1, e // 4),
        "qphil vector env, 1 worker, 1 env": lambda: rate_vector(qphil_vec(1), 1, e // 4),
    }
    if not args.no_ogbench:
        rows |= {
            "OGBench SyncVectorEnv, 64 envs": lambda: rate_vector(ogbench_vec("sync"), 64, e // 2),
            "OGBench SyncVectorEnv, 16 envs": lambda: rate_vector(ogbench_vec("sync"), 16, e // 2),
            "OGBench SyncVectorEnv, 1 env": lambda: rate_vector(ogbench_vec("sync"), 1, e // 4),
            "OGBench AsyncVectorEnv, 2 envs": lambda: rate_vector(ogbench_vec("async"), 2, e // 2),
            "OGBench AsyncVectorEnv, 16 envs": lambda: rate_vector(ogbench_vec("async"), 16, e // 2),
            "OGBench AsyncVectorEnv, 64 envs": lambda: rate_vector(ogbench_vec("async"), 64, e // 2),
        }
    values = {k: [] for k in rows}
    for _ in range(args.rounds):
        for k, f in rows.items():
            values[k].append(f())
    report = {"env": ENV, "rounds": args.rounds, "cpus": os.cpu_count(), "env_steps_per_s": {}}
    for k, v in values.items():
        report["env_steps_per_s"][k] = {"median": round(statistics.median(v), 1), "rounds": [round(x, 1) for x in v]}
    pairs = {
        "in process 64 / bench sim 64 (goal >= 0.90)": (IN64, SIM64),
        "2 workers 64 / in process 64 (goal >= 1.5)": (W64, IN64),
        "2 workers 16 / in process 16": (W16, IN16),
    }
    if not args.no_ogbench:
        pairs |= {
            "in process 64 / OGBench Sync 64": (IN64, "OGBench SyncVectorEnv, 64 envs"),
            "in process 1 / OGBench Sync 1": (IN1, "OGBench SyncVectorEnv, 1 env"),
            "2 workers 64 / OGBench Async 64": (W64, "OGBench AsyncVectorEnv, 64 envs"),
            "2 workers 16 / OGBench Async 16": (W16, "OGBench AsyncVectorEnv, 16 envs"),
        }
    # Each ratio within a round (its two rows measured minutes apart at most), then the
    # median and range over the rounds.
    report["ratios"] = {}
    for name, (a, b) in pairs.items():
        r = [x / y for x, y in zip(values[a], values[b])]
        report["ratios"][name] = {"median": round(statistics.median(r), 3), "range": [round(min(r), 3), round(max(r), 3)]}
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
