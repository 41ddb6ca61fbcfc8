"""Per-hand segment tables and the per-frame labels derived from them.

A *segment* is a maximal run of frames in which one hand's action-object pair (action, target
instance) stays the same. From the segments every frame gets, per hand:

* ``segment``: the index of its segment in the take's segment table of that hand;
* ``future_action`` / ``future_object`` (a_F, o_F): the pair of the first later segment whose
  pair differs from the current one, "the next high-level action that will execute after the
  current action terminates". At the end of a take (no later different segment) the current
  pair is repeated: the demonstration simply ends in it (typically idle).

Unlabelled frames (action -1) form segments too; they are masked in the losses.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Segments:
    """One hand's segment table: arrays of shape (S,)."""

    start: np.ndarray  # first frame
    end: np.ndarray  # one past the last frame
    action: np.ndarray
    object_: np.ndarray
    target: np.ndarray


def segments(
    action: np.ndarray, object_: np.ndarray, target: np.ndarray
) -> tuple[Segments, np.ndarray]:
    """Segments of one hand from per-frame (T,) labels -> (table, per-frame segment index (T,))."""
    T = len(action)
    change = np.r_[
        True,
        (action[1:] != action[:-1]) | (target[1:] != target[:-1]) | (object_[1:] != object_[:-1]),
    ]
    start = np.flatnonzero(change)
    end = np.r_[start[1:], T]
    seg_of_frame = np.cumsum(change) - 1
    table = Segments(start, end, action[start], object_[start], target[start])
    return table, seg_of_frame


def future_pairs(table: Segments) -> tuple[np.ndarray, np.ndarray]:
    """Per segment, the (action, object) of the next segment with a different pair: (S,), (S,).

    Consecutive segments may share a pair (same action and object on another instance), so the
    segments are grouped into runs of equal pairs and each segment points at the next run.
    """
    S = len(table.start)
    pair = table.action * 1000 + table.object_  # (S,) one code per (action, object)
    new_run = np.r_[True, pair[1:] != pair[:-1]]  # (S,)
    run_id = np.cumsum(new_run) - 1  # (S,)
    run_first = np.flatnonzero(new_run)  # (R,) first segment of each run
    nxt = np.where(
        run_id + 1 < len(run_first),
        run_first[np.minimum(run_id + 1, len(run_first) - 1)],
        np.arange(S),
    )
    return table.action[nxt], table.object_[nxt]
