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

from bimacs_pipeline.runs import runs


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
    start, end, seg_of_frame = runs(np.stack([action, object_, target], 1))  # (S,), (S,), (T,)
    table = Segments(start, end, action[start], object_[start], target[start])
    return table, seg_of_frame


def future_pairs(table: Segments) -> tuple[np.ndarray, np.ndarray]:
    """Per segment, the (action, object) of the next segment with a different pair: (S,), (S,).

    Consecutive segments may share a pair (same action and object on another instance), so the
    segments are grouped into runs of equal pairs and each segment points at the next run.
    """
    S = len(table.start)
    run_first, _, run_id = runs(np.stack([table.action, table.object_], 1))  # (R,), _, (S,)
    nxt = np.where(
        run_id + 1 < len(run_first),
        run_first[np.minimum(run_id + 1, len(run_first) - 1)],
        np.arange(S),
    )
    return table.action[nxt], table.object_[nxt]
