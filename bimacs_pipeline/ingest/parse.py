"""Parsing one take's raw files into flat numpy arrays (no canonicalisation yet).

The fast path decodes with orjson and pulls fields with ``itemgetter``; only when it fails does a
slow validator walk the frames again to name the file and the exact problem. JSON with ``NaN`` or
``Infinity`` literals (which Python's json writes for non-finite boxes) falls back to the standard
library decoder, which accepts them.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from itertools import chain
from operator import itemgetter

import numpy as np
import orjson

from bimacs_pipeline.errors import IngestError

_BOX = itemgetter("x0", "x1", "y0", "y1", "z0", "z1")
_BOX_KEYS = ("x0", "x1", "y0", "y1", "z0", "z1")


def loads(data: bytes, where: str | Callable[[], str]) -> object:
    """Decode JSON; name the file on failure (truncated, empty, not JSON). ``where`` may be a
    callable, evaluated only on failure."""
    try:
        return orjson.loads(data)
    except orjson.JSONDecodeError:
        pass
    try:
        return json.loads(data)  # accepts NaN / Infinity literals
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        what = "empty file" if not data.strip() else f"invalid or truncated JSON ({e})"
        raise IngestError(where if isinstance(where, str) else where(), what) from None


@dataclass
class RawDetections:
    """Every entry of every 3d_objects file, in file order (file unit and axes)."""

    frame: np.ndarray  # (E,) int32
    pos: np.ndarray  # (E,) int16, position in its frame's list
    instance: list[str]  # (E,)
    class_name: list[str]  # (E,)
    class_index: np.ndarray  # (E,) int16
    certainty: np.ndarray  # (E,) float64
    colour: np.ndarray  # (E, 3) int16, -1 when absent
    box: np.ndarray  # (E, 6) float64 [x0, x1, y0, y1, z0, z1]
    past: np.ndarray  # (E, 6) float64, NaN when absent
    counts: np.ndarray  # (T,) entries per frame

    @property
    def n_frames(self) -> int:
        return len(self.counts)


def _loads_frame(data: bytes, where: Callable[[int], str], t: int) -> object:
    try:
        return orjson.loads(data)
    except orjson.JSONDecodeError:
        return loads(data, lambda: where(t))


def _entry(o: dict) -> tuple:
    past = o.get("past_bounding_box")
    colour = o.get("colour") or (-1, -1, -1)
    return (
        o["instance_name"],
        o["class_name"],
        o.get("class_index", -1),
        o.get("certainty", 1.0),
        *colour[:3],
        *_BOX(o["bounding_box"]),
        *(_BOX(past) if past else (math.nan,) * 6),
    )


def _validate_objects(doc: object, where: str) -> None:
    """Slow path: say exactly what is wrong with one decoded 3d_objects file."""
    if not isinstance(doc, list):
        raise IngestError(where, f"expected a JSON list of objects, got {type(doc).__name__}")
    for i, o in enumerate(doc):
        if not isinstance(o, dict):
            raise IngestError(where, f"entry {i}: expected an object, got {type(o).__name__}")
        for key in ("instance_name", "class_name", "bounding_box"):
            if key not in o:
                raise IngestError(where, f"entry {i}: missing field {key!r}")
        for key in ("bounding_box", "past_bounding_box"):
            box = o.get(key)
            if key == "past_bounding_box" and box is None:
                continue
            if not isinstance(box, dict) or any(k not in box for k in _BOX_KEYS):
                raise IngestError(where, f"entry {i}: {key} lacks one of {', '.join(_BOX_KEYS)}")
            bad = [k for k in _BOX_KEYS if not isinstance(box[k], (int, float))]
            if bad:
                raise IngestError(where, f"entry {i}: {key}.{bad[0]} is not a number")
        for key in ("instance_name", "class_name"):
            if not isinstance(o[key], str):
                raise IngestError(where, f"entry {i}: {key} is not a string")


_INST, _CLS = itemgetter("instance_name"), itemgetter("class_name")
_BB, _PB = itemgetter("bounding_box"), itemgetter("past_bounding_box")
_CERT, _CIDX, _COL = itemgetter("certainty"), itemgetter("class_index"), itemgetter("colour")


def _columns_fast(flat: list[dict]) -> tuple:
    """All fields present and well-formed (the common case): one C-level pass per field."""
    E = len(flat)
    box = np.fromiter(chain.from_iterable(map(_BOX, map(_BB, flat))), np.float64, 6 * E)
    past = np.fromiter(chain.from_iterable(map(_BOX, map(_PB, flat))), np.float64, 6 * E)
    colour = np.fromiter(chain.from_iterable(map(_COL, flat)), np.int16, 3 * E)
    return (
        list(map(_INST, flat)),
        list(map(_CLS, flat)),
        np.fromiter(map(_CIDX, flat), np.int16, E),
        np.fromiter(map(_CERT, flat), np.float64, E),
        colour.reshape(E, 3),
        box.reshape(E, 6),
        past.reshape(E, 6),
    )


def _columns_general(flat: list[dict]) -> tuple:
    """Optional fields absent somewhere (no past box, colour or certainty)."""
    rows = [_entry(o) for o in flat]
    num = np.array([r[2:] for r in rows], dtype=np.float64).reshape(len(rows), 17)
    return (
        [r[0] for r in rows],
        [r[1] for r in rows],
        num[:, 0].astype(np.int16),
        num[:, 1],
        num[:, 2:5].astype(np.int16),
        num[:, 5:11],
        num[:, 11:17],
    )


def parse_objects(blobs: Sequence[bytes], where: Callable[[int], str]) -> RawDetections:
    """Parse the 3d_objects files of frames 0..T-1 (``blobs[t]``); ``where(t)`` names file t."""
    docs = [_loads_frame(b, where, t) for t, b in enumerate(blobs)]
    try:
        flat = [o for doc in docs for o in doc]  # type: ignore[union-attr]
        try:
            cols = _columns_fast(flat)
        except (KeyError, TypeError, ValueError):
            cols = _columns_general(flat)
        if not set(map(type, chain(cols[0], cols[1]))) <= {str}:
            raise TypeError("instance or class name is not a string")
    except (KeyError, TypeError, AttributeError, ValueError):
        for t, doc in enumerate(docs):
            _validate_objects(doc, where(t))
        raise
    counts = np.fromiter(map(len, docs), dtype=np.int64, count=len(docs))  # type: ignore[arg-type]
    frame = np.repeat(np.arange(len(docs), dtype=np.int32), counts)
    starts = np.repeat(np.cumsum(counts) - counts, counts)
    pos = (np.arange(len(frame)) - starts).astype(np.int16)
    instance, class_name, class_index, certainty, colour, box, past = cols
    return RawDetections(
        frame, pos, instance, class_name, class_index, certainty, colour, box, past, counts
    )


@dataclass
class RawRelations:
    frame: np.ndarray  # (R,) int32
    subject_pos: np.ndarray  # (R,) int16
    object_pos: np.ndarray  # (R,) int16
    relation: np.ndarray  # (R,) int8, id in the file's frame


_SUBJ = itemgetter("subject_index")
_OBJ = itemgetter("object_index")
_NAME = itemgetter("relation_name")


def parse_relations(
    blobs: dict[int, bytes],
    counts: np.ndarray,
    relation_ids: dict[str, int],
    where: Callable[[int], str],
) -> RawRelations:
    """Parse spatial_relations files (``blobs[frame]``), checking names and index ranges."""
    frames = sorted(blobs)
    docs = [_loads_frame(blobs[t], where, t) for t in frames]
    try:
        flat = [r for doc in docs for r in doc]  # type: ignore[union-attr]
        lens = np.fromiter(map(len, docs), dtype=np.int64, count=len(docs))  # type: ignore[arg-type]
        R = len(flat)
        # one C-level pass per field; no per-relation tuples (they would wake the GC)
        sp = np.fromiter(map(_SUBJ, flat), dtype=np.int64, count=R)
        op = np.fromiter(map(_OBJ, flat), dtype=np.int64, count=R)
        names = list(map(_NAME, flat))
    except (KeyError, TypeError, ValueError):
        for t, doc in zip(frames, docs):
            if not isinstance(doc, list) or any(
                not isinstance(r, dict) or any(k not in r for k in _REL_KEYS) for r in doc
            ):
                raise IngestError(
                    where(t), f"expected a list of {{{', '.join(_REL_KEYS)}}}"
                ) from None
            if any(not isinstance(r[k], int) for r in doc for k in _REL_KEYS[:2]):
                raise IngestError(where(t), "subject_index/object_index must be integers") from None
        raise
    frame = np.repeat(np.array(frames, dtype=np.int32), lens)
    try:
        rel = np.fromiter(map(relation_ids.__getitem__, names), dtype=np.int8, count=R)
    except (KeyError, TypeError):
        j = next(i for i, n in enumerate(names) if n not in relation_ids)
        raise IngestError(where(int(frame[j])), f"unknown relation name {names[j]!r}") from None
    n = counts[frame] if len(frame) else np.zeros(0, dtype=np.int64)
    bad = np.flatnonzero((sp < 0) | (sp >= n) | (op < 0) | (op >= n))
    if len(bad):
        j = bad[0]
        raise IngestError(
            where(int(frame[j])),
            f"relation index out of range: subject_index {sp[j]}, object_index {op[j]} but the "
            f"frame's 3d_objects list has {n[j]} entries ({len(bad)} such relations in the take)",
        )
    return RawRelations(frame, sp.astype(np.int16), op.astype(np.int16), rel)


_REL_KEYS = ("subject_index", "object_index", "relation_name")
