"""`qphil train` writes TensorBoard event files with the tags and values of metrics.csv."""

import csv

import numpy as np
import pytest


def _csv_scalars(path):
    out = {}
    with open(path) as f:
        for row in csv.DictReader(f):
            out.setdefault(f"{row['stage']}/{row['metric']}", []).append((int(row["step"]), float(row["value"])))
    return out


@pytest.mark.parametrize("run_fixture", ["gcbc_run", "qphil_run"])
def test_tensorboard_reads_the_training_metrics(run_fixture, request):
    event_accumulator = pytest.importorskip("tensorboard.backend.event_processing.event_accumulator")
    run = request.getfixturevalue(run_fixture)
    assert (run / "events.out.tfevents.qphil").exists()
    acc = event_accumulator.EventAccumulator(str(run), size_guidance={event_accumulator.SCALARS: 0})
    acc.Reload()
    expected = _csv_scalars(run / "metrics.csv")
    assert sorted(acc.Tags()["scalars"]) == sorted(expected)
    for tag, rows in expected.items():
        events = acc.Scalars(tag)
        assert [e.step for e in events] == [s for s, _ in rows], tag
        np.testing.assert_array_equal(np.float32([e.value for e in events]), np.float32([v for _, v in rows]), err_msg=tag)
