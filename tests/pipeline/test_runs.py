"""Runs of equal labels (bimacs_pipeline.runs)."""

from __future__ import annotations

import numpy as np
import pytest

from bimacs_pipeline.runs import runs


@pytest.mark.parametrize("shape", [(0,), (0, 3)])
def test_empty_input_has_no_runs(shape):
    starts, ends, index = runs(np.zeros(shape, dtype=np.int64))
    assert starts.size == ends.size == index.size == 0


def test_one_run():
    starts, ends, index = runs(np.full(4, 7))
    assert (starts.tolist(), ends.tolist(), index.tolist()) == ([0], [4], [0, 0, 0, 0])


def test_many_runs_and_a_value_that_returns():
    starts, ends, index = runs(np.array([1, 1, 2, 2, 2, 1, -1]))
    assert starts.tolist() == [0, 2, 5, 6]
    assert ends.tolist() == [2, 5, 6, 7]
    assert index.tolist() == [0, 0, 1, 1, 1, 2, 3]


def test_rows_are_keys():
    """A 2-D input's rows are one key each: a run breaks where any column changes."""
    action = np.array([3, 3, 3, 3, 5])
    target = np.array([0, 0, 1, 1, 1])
    starts, ends, index = runs(np.stack([action, target], 1))
    assert (starts.tolist(), ends.tolist()) == ([0, 2, 4], [2, 4, 5])
    assert index.tolist() == [0, 0, 1, 1, 2]


def test_matches_a_plain_loop():
    rng = np.random.default_rng(0)
    v = rng.integers(0, 3, size=(200, 2))
    starts, ends, index = runs(v)
    loop = [0] + [t for t in range(1, len(v)) if (v[t] != v[t - 1]).any()]
    assert starts.tolist() == loop and ends.tolist() == [*loop[1:], len(v)]
    assert (starts[index] <= np.arange(len(v))).all() and (np.arange(len(v)) < ends[index]).all()
