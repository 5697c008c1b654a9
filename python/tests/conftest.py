"""Shared fixtures: the `qphil` binary (QPHIL_BIN, else the workspace's release build), and a
small collected dataset and trained agents, made once per test session."""

import json
import os
import pathlib
import subprocess

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]


def _binary():
    env = os.environ.get("QPHIL_BIN")
    if env:
        return pathlib.Path(env)
    target = pathlib.Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target"))
    return target / "release" / "qphil"


@pytest.fixture(scope="session")
def qphil_bin():
    b = _binary()
    if not b.exists():
        pytest.fail(f"the qphil binary {b} does not exist: build it (`cargo build --release`) or set QPHIL_BIN")
    return b


@pytest.fixture(scope="session")
def run(qphil_bin):
    def run(*args):
        out = subprocess.run([str(qphil_bin), *map(str, args)], capture_output=True, text=True)
        assert out.returncode == 0, f"qphil {' '.join(map(str, args))}\n{out.stdout}\n{out.stderr}"
        return out.stdout

    return run


@pytest.fixture(scope="session")
def workdir(tmp_path_factory):
    return tmp_path_factory.mktemp("qphil")


@pytest.fixture(scope="session")
def umaze_dataset(run, workdir):
    path = workdir / "pointmaze-umaze.npz"
    run("collect", "pointmaze-umaze", "--style", "diverse", "--episodes", "40", "--seed", "0", "--out", path)
    return path


@pytest.fixture(scope="session")
def ant_dataset(run, workdir):
    path = workdir / "antmaze-umaze.npz"
    run("collect", "antmaze-umaze", "--style", "diverse", "--episodes", "3", "--seed", "0", "--out", path)
    return path


def train(run, workdir, kind, dataset, config):
    """`qphil train KIND` with `config` into `workdir/KIND-run` (once per session)."""
    out = workdir / f"{kind}-run"
    if (out / "agent.json").exists():
        return out
    cfg = workdir / f"{kind}.toml"
    cfg.write_text(config)
    run("train", kind, "--dataset", dataset, "--out", out, "--config", cfg, "--seed", "0")
    return out


@pytest.fixture(scope="session")
def qphil_run(run, workdir, umaze_dataset):
    config = "[tokenizer.vq]\nsteps = 300\n[planner]\nsteps = 200\n[landmark_policy]\nsteps = 400\n[goal_policy.iql]\nsteps = 300\n"
    return train(run, workdir, "qphil", umaze_dataset, config)


# Tiny settings per baseline kind (position goals, small nets, a few hundred updates).
BASELINE_CONFIGS = {
    "gcbc": "steps = 300\nhidden = [32, 32]\n",
    "gcivl": "[iql]\nsteps = 200\nhidden = [32, 32]\n",
    "gciql": "steps = 200\nhidden = [32, 32]\n",
    "hiql": "steps = 200\nvalue_hidden = [32]\nactor_hidden = [32]\n",
}


@pytest.fixture(scope="session")
def gcbc_run(run, workdir, umaze_dataset):
    return train(run, workdir, "gcbc", umaze_dataset, BASELINE_CONFIGS["gcbc"])


def eval_results(run, workdir, name, *args):
    out = workdir / f"{name}.json"
    run("eval", *args, "--out", out)
    return json.loads(out.read_text())
