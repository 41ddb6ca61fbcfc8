"""Runs of equal labels: the maximal stretches of consecutive equal values along axis 0.

The one definition behind every segment table: per-hand action segments (graph labels, the
target heuristic) and runs of equal action-object pairs. A row of a 2-D input is one key (a run
breaks where any of its columns changes), so several per-frame labels that together define a
segment are passed stacked: ``runs(np.stack([action, object_, target], 1))``.
"""

from __future__ import annotations

import numpy as np


def runs(values: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(T,) or (T, K) values -> starts (R,), ends (R,) (exclusive), run index per position (T,)."""
    v = np.asarray(values)
    change = (v[1:] != v[:-1]).any(axis=tuple(range(1, v.ndim)))  # (T-1,)
    first = np.r_[True, change][: len(v)]  # (T,) a run starts here
    starts = np.flatnonzero(first)
    return starts, np.r_[starts[1:], len(v)][: len(starts)], np.cumsum(first) - 1
