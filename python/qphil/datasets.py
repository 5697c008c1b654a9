"""Datasets: the `.npz` files `qphil collect` writes, loaded as OGBench's loader loads them."""

from __future__ import annotations

import numpy as np

from . import _qphil


def load_dataset(path, ob_dtype=np.float32, action_dtype=np.float32, compact_dataset: bool = False, add_info: bool = False) -> dict:
    """The dict of NumPy arrays `ogbench.utils.load_dataset` returns for the same file and
    arguments: `observations`, `actions`, `terminals`, and `next_observations` (the plain form,
    which drops each episode's last row) or `valids` (the compact form, which keeps every row);
    with `add_info`, the ant's `qpos` and `qvel`. The file is first checked as `qphil train`
    reads it: keys present, shapes and row counts agreeing, terminals 0 or 1 and the last row
    an episode end; a malformed file raises ValueError naming the key and what is wrong. OGBench's
    own files load too (`check_dataset` says whether `qphil train` takes a file)."""
    path = str(path)
    try:
        file = np.load(path)
    except Exception as e:
        raise ValueError(f"{path}: not a readable .npz file ({e})") from e
    with file:
        _check(path, file)
        data = {
            "observations": file["observations"][...].astype(ob_dtype, copy=False),
            "actions": file["actions"][...].astype(action_dtype, copy=False),
            "terminals": file["terminals"][...].astype(np.float32, copy=False),
        }
        info_keys = [k for k in ("qpos", "qvel", "button_states") if add_info and k in file]
        for k in info_keys:
            data[k] = file[k][...]
    if compact_dataset:
        data["valids"] = 1.0 - data["terminals"]
        new_terminals = np.concatenate([data["terminals"][1:], [1.0]])
        data["terminals"] = np.minimum(data["terminals"] + new_terminals, 1.0).astype(np.float32)
        return data
    ob_mask = (1.0 - data["terminals"]).astype(bool)
    next_ob_mask = np.concatenate([[False], ob_mask[:-1]])
    data["next_observations"] = data["observations"][next_ob_mask]
    data["observations"] = data["observations"][ob_mask]
    data["actions"] = data["actions"][ob_mask]
    new_terminals = np.concatenate([data["terminals"][1:], [1.0]])
    data["terminals"] = new_terminals[ob_mask].astype(np.float32)
    for k in info_keys:
        data[k] = data[k][ob_mask]
    return data


def check_dataset(path) -> None:
    """Raises ValueError unless `qphil train` reads the file (qphil's schema adds `goals`,
    the goal each row walked toward, and `metadata` to OGBench's keys)."""
    _qphil.check_dataset(str(path))


def _check(path: str, file) -> None:
    def fail(key, what):
        raise ValueError(f"{path}: key `{key}`: {what}")

    for key in ("observations", "actions", "terminals"):
        if key not in file:
            fail(key, f"missing (the file has {sorted(file.keys())})")
    obs, act, term = file["observations"], file["actions"], file["terminals"]
    if obs.ndim != 2 or obs.shape[0] == 0:
        fail("observations", f"expected shape [N, obs_dim] with N > 0, found {list(obs.shape)}")
    if act.ndim != 2:
        fail("actions", f"expected shape [N, act_dim], found {list(act.shape)}")
    if term.ndim != 1:
        fail("terminals", f"expected shape [N], found {list(term.shape)}")
    for key, a in (("observations", obs), ("actions", act), ("terminals", term)):
        if not np.issubdtype(a.dtype, np.floating):
            fail(key, f"expected floats, found {a.dtype}")
    for key, a in (("actions", act), ("terminals", term)):
        if a.shape[0] != obs.shape[0]:
            fail(key, f"{a.shape[0]} rows, but observations has {obs.shape[0]}")
    bad = np.flatnonzero((term != 0) & (term != 1))
    if bad.size:
        fail("terminals", f"value {term[bad[0]]} at row {bad[0]}: terminals are 0 or 1")
    if term[-1] != 1:
        fail("terminals", "the last row does not end an episode (terminals[-1] must be 1)")
