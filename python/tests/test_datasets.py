"""Datasets: qphil.load_dataset returns what OGBench's loader returns, and bad files are named."""

import numpy as np
import pytest

import qphil


def test_load_dataset_matches_the_ogbench_conventions(umaze_dataset):
    plain = qphil.load_dataset(umaze_dataset)
    raw = np.load(umaze_dataset)
    n, episodes = len(raw["terminals"]), int(raw["terminals"].sum())
    assert plain["observations"].shape == (n - episodes, 4)
    assert plain["next_observations"].shape == plain["observations"].shape
    # next_observations[t] is the row after observations[t] in the file.
    np.testing.assert_array_equal(plain["next_observations"][0], raw["observations"][1])
    compact = qphil.load_dataset(umaze_dataset, compact_dataset=True)
    assert compact["observations"].shape == (n, 4) and compact["valids"].sum() == n - episodes


def test_ogbench_reads_a_collected_file(umaze_dataset, ant_dataset):
    ogbench = pytest.importorskip("ogbench", reason="ogbench is installed in CI's venv")
    for path in [umaze_dataset, ant_dataset]:
        for compact in [False, True]:
            ours = qphil.load_dataset(path, compact_dataset=compact, add_info=True)
            theirs = ogbench.utils.load_dataset(str(path), compact_dataset=compact, add_info=True)
            assert ours.keys() == theirs.keys()
            for k in ours:
                np.testing.assert_array_equal(ours[k], theirs[k], err_msg=k)
    assert "qpos" in qphil.load_dataset(ant_dataset, add_info=True)


def test_a_bad_dataset_is_named(tmp_path):
    bad = tmp_path / "bad.npz"
    np.savez(bad, observations=np.zeros((4, 29), np.float32), actions=np.zeros((3, 8), np.float32))
    with pytest.raises(ValueError, match="key `actions`: 3 rows, but observations has 4|terminals`: missing"):
        qphil.load_dataset(bad)


def test_check_dataset_says_whether_qphil_train_takes_a_file(umaze_dataset, tmp_path):
    qphil.check_dataset(umaze_dataset)
    ogbench_style = tmp_path / "ogbench.npz"
    np.savez(ogbench_style, observations=np.zeros((4, 4), np.float32), actions=np.zeros((4, 2), np.float32),
             terminals=np.array([0, 1, 0, 1], np.float32))
    assert qphil.load_dataset(ogbench_style)["observations"].shape == (2, 4)
    with pytest.raises(ValueError, match="goals"):
        qphil.check_dataset(ogbench_style)
