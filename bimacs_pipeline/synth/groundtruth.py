"""Ground-truth files of a synthetic take, in KIT's int/null format and the object-labelled one.

Both are ``{"right_hand": [...], "left_hand": [...]}`` (right hand first, as in the recorded
files), odd length: even positions key frames, odd positions the label of the segment
[key_k, key_{k+1}), the last element the end frame.

* KIT format: labels are action ids, or ``null`` for an unlabelled segment.
* object-labelled format: labels are ``[action_id, object_id, instance_name]`` (documented object
  id, the instance name exactly as in the ``3d_objects`` files), ``[0, null, null]`` for idle.

Modelling choices, drawn per take: the end frame is the frame count (the manual's convention) or
the last frame index (the recorded files' convention); occasionally one idle segment at the start
or end of one hand is left unlabelled (``null``) in the KIT file, as in a few KIT takes; the
object-labelled file, annotated separately, labels it ``[0, null, null]``. The target of ``place``
is the object being placed (like ``[4, 4, "whisk_1"]`` in the recorded files), of ``stir`` and
``pour`` the bowl, of ``hold`` the held object, of ``retreat`` the object just released.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Literal

import numpy as np

from bimacs_pipeline.synth.scene import LEFT, RIGHT
from bimacs_pipeline.synth.script import Plan

EndConvention = Literal["count", "last"]

#: Hand key -> hand index; the key order is the order written.
_KEYS: tuple[tuple[str, int], ...] = (("right_hand", RIGHT), ("left_hand", LEFT))


@dataclass(frozen=True)
class GroundTruthChoice:
    """Per-take annotation quirks."""

    end: EndConvention
    null_segment: tuple[int, int] | None  # (hand index, segment index) left unlabelled


def draw_choice(rng: np.random.Generator, plan: Plan, null_rate: float = 0.15) -> GroundTruthChoice:
    """End-frame convention 50/50; an unlabelled idle segment with probability ``null_rate``."""
    end: EndConvention = "count" if rng.random() < 0.5 else "last"
    null = None
    if rng.random() < null_rate:
        h = int(rng.integers(2))
        segs = plan.hands[h]
        k = 0 if rng.random() < 0.5 else len(segs) - 1
        if segs[k].action == "idle":
            null = (h, k)
    return GroundTruthChoice(end, null)


def end_frame(plan: Plan, choice: GroundTruthChoice) -> int:
    return plan.n_frames if choice.end == "count" else plan.n_frames - 1


def kit_json(plan: Plan, choice: GroundTruthChoice) -> bytes:
    """The KIT int/null ground truth."""
    out: dict[str, list[int | None]] = {}
    for key, h in _KEYS:
        seq: list[int | None] = []
        for k, seg in enumerate(plan.hands[h]):
            seq += [seg.start, None if choice.null_segment == (h, k) else seg.action_id]
        out[key] = [*seq, end_frame(plan, choice)]
    return (json.dumps(out) + "\n").encode()


def objects_json(plan: Plan, choice: GroundTruthChoice) -> bytes:
    """The object-labelled ground truth (recorded-variant format)."""
    scene = plan.scene
    out: dict[str, list[object]] = {}
    for key, h in _KEYS:
        seq: list[object] = []
        for seg in plan.hands[h]:
            if seg.target is None:
                label: list[object] = [0, None, None]
            else:
                label = [
                    seg.action_id,
                    scene.kinds[seg.target].object_id,
                    scene.instance_names[seg.target],
                ]
            seq += [seg.start, label]
        out[key] = [*seq, end_frame(plan, choice)]
    return (json.dumps(out) + "\n").encode()
