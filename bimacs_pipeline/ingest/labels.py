"""Ground truth: per-hand action segments -> per-frame labels.

Two formats (``../shared/docs/bimacs-formats.md``): KIT's ``[key, action|null, key, ...]`` and the
recorded variants' ``[key, [action, object, instance], key, ...]``. Segment k spans
``[key_k, key_{k+1})``. The last element is the end frame, which the KIT manual calls the frame
count and the recorded variants write as the last index; both are accepted:

* ``end == T`` or ``end == T - 1``: every frame is labelled;
* ``end < T - 1`` (ground truth shorter than the frames): frames from ``end`` on are unlabelled,
  reading ``end`` the manual's way (exclusive);
* ``end > T`` (longer): the segments are cut at the last frame.

Both cases are reported. A ``null`` segment leaves its frames unlabelled (action -1). Key frames
that decrease (an annotation slip in one real OptiTrack file) are repaired to their running
maximum, which empties the segment in between, and reported.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from bimacs_pipeline import input_rules as rules
from bimacs_pipeline.errors import IngestError
from bimacs_pipeline.vocab import ACTIONS, GT_HAND_KEYS, HANDS, OBJECTS

NO_LABEL = -1


@dataclass
class Segments:
    """One hand's segments as parsed from a ground-truth file."""

    keys: np.ndarray  # (S + 1,) key frames, the last one the end frame
    action: np.ndarray  # (S,) int, -1 for null
    object_id: np.ndarray  # (S,) int, -1 when the file names none
    target: list[str | None]  # (S,) instance names (canonical), None when none


@dataclass
class GroundTruth:
    hands: dict[str, Segments]
    has_objects: bool
    where: str
    notes: list[str] = field(default_factory=list)


def parse_ground_truth(
    doc: object, where: str, instance_canon: Callable[[str], str]
) -> GroundTruth:
    """Validate and parse one ground-truth document (``instance_canon``: instance names)."""
    if not isinstance(doc, dict):
        raise IngestError(where, f"ground truth must be a JSON object, got {type(doc).__name__}")
    hands: dict[str, Segments] = {}
    has_objects = False
    notes: list[str] = []
    for hand, key in zip(HANDS, GT_HAND_KEYS):
        seq = doc.get(key)
        if seq is None:
            raise IngestError(where, f"ground truth has no {key!r} list (keys: {sorted(doc)})")
        if not isinstance(seq, list) or len(seq) < 3 or len(seq) % 2 == 0:
            raise IngestError(where, f"{key}: expected an odd-length list [key, label, ..., end]")
        if len(seq) > 2 * rules.MAX_SEGMENTS + 1:
            raise IngestError(where, f"{key}: more than {rules.MAX_SEGMENTS} segments")
        keys = seq[0::2]
        if not all(type(k) is int for k in keys):
            raise IngestError(where, f"{key}: key frames (even positions) must be integers")
        bad = [x for x in keys if x < 0 or x > rules.MAX_FRAMES]
        if bad:
            raise IngestError(
                where, f"{key}: key frame {bad[0]} breaks {rules.KEY_FRAME.describe()}"
            )
        k = np.array(keys, dtype=np.int64)
        if np.any(np.diff(k) < 0):  # an annotation slip (seen in the OptiTrack files): repair
            bad = np.flatnonzero(np.diff(k) < 0)
            k = np.maximum.accumulate(k)
            notes.append(
                f"{key}: key frames decrease at {len(bad)} place(s) (first: "
                f"{keys[bad[0]]} then {keys[bad[0] + 1]}); repaired to their running "
                "maximum, so the segment in between is empty"
            )
        actions, objects, targets = [], [], []
        for i, lab in enumerate(seq[1::2]):
            if lab is None:
                a, o, inst = NO_LABEL, NO_LABEL, None
            elif type(lab) is int:
                a, o, inst = lab, NO_LABEL, None
            elif isinstance(lab, list) and len(lab) == 3:
                has_objects = True
                a = NO_LABEL if lab[0] is None else lab[0]
                o = NO_LABEL if lab[1] is None else lab[1]
                if lab[2] is not None and (
                    type(lab[2]) is not str or not 0 < len(lab[2]) <= rules.MAX_NAME_CHARS
                ):
                    raise IngestError(
                        where,
                        f"{key}: segment {i}: instance {lab[2]!r} is not a name of 1 to "
                        f"{rules.MAX_NAME_CHARS} characters",
                    )
                inst = None if lab[2] is None else instance_canon(lab[2])
            else:
                raise IngestError(
                    where,
                    f"{key}: segment {i} label {lab!r} is neither an action id,"
                    " null nor [action, object, instance]",
                )
            if type(a) is not int or not (a == NO_LABEL or 0 <= a < len(ACTIONS)):
                raise IngestError(where, f"{key}: segment {i}: action id {a!r} out of range")
            if type(o) is not int or not (o == NO_LABEL or 0 <= o < len(OBJECTS)):
                raise IngestError(where, f"{key}: segment {i}: object id {o!r} out of range")
            actions.append(a)
            objects.append(o)
            targets.append(inst)
        hands[hand] = Segments(k, np.array(actions), np.array(objects), targets)
    return GroundTruth(hands, has_objects, where, notes)


@dataclass
class FrameLabels:
    """Per-frame labels of both hands, arrays of shape (2, T) in :data:`vocab.HANDS` order."""

    action: np.ndarray
    object_id: np.ndarray
    target: np.ndarray  # (2, T) index into target_names, -1 for none
    target_names: list[str]
    segment: np.ndarray
    segment_start: np.ndarray
    segment_end: np.ndarray
    notes: list[str]


def frame_labels(gt: GroundTruth, n_frames: int) -> FrameLabels:
    """Spread segments over frames 0..T-1 (see the module docstring for the end-frame rule)."""
    T = n_frames
    out = {k: np.full((2, T), NO_LABEL, dtype=np.int64) for k in ("a", "o", "s", "b", "e")}
    names = sorted({t for seg in gt.hands.values() for t in seg.target if t is not None})
    code = {t: i for i, t in enumerate(names)}
    target = np.full((2, T), NO_LABEL, dtype=np.int64)
    notes: list[str] = []
    for h, hand in enumerate(HANDS):
        seg = gt.hands[hand]
        end = int(seg.keys[-1])
        if end in (T, T - 1):
            stop = T
        elif end < T - 1:
            stop = end
            notes.append(
                f"{hand}: ground truth ends at frame {end}, {T - end} of {T} frames unlabelled"
            )
        else:
            stop = T
            notes.append(f"{hand}: ground truth runs to frame {end}, past the {T} frames; cut")
        if seg.keys[0] > 0:
            notes.append(
                f"{hand}: first key frame is {int(seg.keys[0])}; earlier frames unlabelled"
            )
        frames = np.arange(T)
        # segment index of each frame: the last key_k <= t among keys[:-1]
        idx = np.searchsorted(seg.keys[:-1], frames, side="right") - 1
        inside = (idx >= 0) & (frames < stop)
        idx_c = np.clip(idx, 0, len(seg.action) - 1)
        out["a"][h] = np.where(inside, seg.action[idx_c], NO_LABEL)
        out["o"][h] = np.where(inside, seg.object_id[idx_c], NO_LABEL)
        out["s"][h] = np.where(inside, idx_c, NO_LABEL)
        out["b"][h] = np.where(inside, seg.keys[idx_c], NO_LABEL)
        out["e"][h] = np.where(inside, np.minimum(seg.keys[idx_c + 1], stop), NO_LABEL)
        seg_code = np.array([code.get(t, NO_LABEL) for t in seg.target], dtype=np.int64)  # (S,)
        target[h] = np.where(inside, seg_code[idx_c], NO_LABEL)
        n_null = int(np.sum(seg.action == NO_LABEL))
        if n_null:
            notes.append(f"{hand}: {n_null} null segment(s)")
    return FrameLabels(out["a"], out["o"], target, names, out["s"], out["b"], out["e"], notes)
