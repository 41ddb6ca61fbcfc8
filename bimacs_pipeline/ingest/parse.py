"""Parsing one take's raw files into flat numpy arrays (no canonicalisation yet).

The fast path decodes with msgspec straight into typed structs that hold just the fields ingest
reads (``_Entry``, the relation struct of :func:`_relation_decoder`): msgspec checks every type
in C (a bool or a string where a number belongs, a colour that is not three integers, an unknown
relation name) and refuses the file; the fields are then read off the structs into numpy. A file
it refuses, or one with an optional field absent, goes the orjson way, and only when that fails
too does a slow validator walk the frames again to name the file and the exact problem. The fast
path returns only where the orjson path would give the same columns (msgspec accepts a subset of
what orjson does, reads the same numbers, and keeps the last of duplicated keys, as orjson does).

Files with ``NaN`` or ``Infinity`` literals (which Python's json writes for non-finite boxes) are
decoded once (:func:`_loads_nonfinite`): the literals become ``null`` / ``true`` / ``false``
bytes, which orjson reads, and are put back as floats. That is exactly what the standard
library decoder gives when the file held none of those three literals before, every
replacement is found again as a value (none fell inside a string) and no number has 19 digits
or more (where orjson reads floats and the standard library integers); otherwise the file goes
the old way, orjson then the standard library decoder, which accepts the literals.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from itertools import chain
from operator import attrgetter, itemgetter
from typing import Literal

import msgspec
import numpy as np
import orjson
from msgspec.structs import astuple

from bimacs_pipeline import input_rules as rules
from bimacs_pipeline.errors import IngestError
from bimacs_pipeline.input_rules import NumberRule

_BOX = itemgetter("x0", "x1", "y0", "y1", "z0", "z1")
_BOX_KEYS = ("x0", "x1", "y0", "y1", "z0", "z1")


_NONFINITE = ((b"-Infinity", b"false"), (b"Infinity", b"true"), (b"NaN", b"null"))
_STAND_INS = (b"null", b"true", b"false")
_FLOAT_OF = {None: math.nan, True: math.inf, False: -math.inf}
_NO_DOC = object()
_LONG_DIGITS = re.compile(rb"[0-9]{19}")


def _put_back(doc: object, expected: int) -> bool:
    """Replace every ``None`` / ``True`` / ``False`` in ``doc`` by NaN / inf / -inf, in place;
    whether exactly ``expected`` were found."""
    found = 0
    stack = [doc]
    while stack:
        node = stack.pop()
        items = node.items() if type(node) is dict else enumerate(node)  # type: ignore[arg-type]
        for k, v in items:
            tv = type(v)
            if tv is dict or tv is list:
                stack.append(v)
            elif v is None or tv is bool:
                node[k] = _FLOAT_OF[v]  # type: ignore[index]
                found += 1
    return found == expected


def _loads_nonfinite(data: bytes) -> object:
    """One orjson pass over a file with ``NaN`` / ``Infinity`` literals (module docstring), or
    ``_NO_DOC`` when that cannot be proven equal to the standard library's reading."""
    if any(lit in data for lit in _STAND_INS):
        return _NO_DOC  # a null, true or false of its own: the stand-ins would be ambiguous
    if _LONG_DIGITS.search(data):
        return _NO_DOC  # integers past 64 bits: orjson reads floats, the standard library ints
    n = 0
    for lit, stand_in in _NONFINITE:
        c = data.count(lit)
        if c:
            data, n = data.replace(lit, stand_in), n + c
    try:
        doc = orjson.loads(data)
    except orjson.JSONDecodeError:
        return _NO_DOC
    if type(doc) is dict or type(doc) is list:
        return doc if _put_back(doc, n) else _NO_DOC
    return _FLOAT_OF[doc] if n == 1 and (doc is None or type(doc) is bool) else _NO_DOC


def _has_nonfinite(data: bytes) -> bool:
    # a one-byte search (memchr) first: the two capitals are rare in these files
    return (b"N" in data and b"NaN" in data) or (b"I" in data and b"Infinity" in data)


def loads(data: bytes, where: str | Callable[[], str], orjson_failed: bool = False) -> object:
    """Decode JSON; name the file on failure (truncated, empty, not JSON). ``where`` may be a
    callable, evaluated only on failure; ``orjson_failed``: orjson already refused ``data``."""
    if _has_nonfinite(data):
        doc = _loads_nonfinite(data)
        if doc is not _NO_DOC:
            return doc
    if not orjson_failed:
        try:
            return orjson.loads(data)
        except orjson.JSONDecodeError:
            pass
    try:
        return json.loads(data)  # accepts NaN / Infinity literals
    except RecursionError:  # orjson stops at 1024 levels; the standard library recurses
        what = "JSON nested too deeply (a frame file is a list of flat objects)"
        raise IngestError(where if isinstance(where, str) else where(), what) from None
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


def _loads_objects(data: bytes, where: Callable[[int], str], t: int) -> object:
    """A 3d_objects file: the non-finite literals are looked for first (one parse)."""
    return loads(data, lambda: where(t))


def _loads_relations(data: bytes, where: Callable[[int], str], t: int) -> object:
    """A spatial_relations file (integers and names: a literal there is an error, found by
    the fallback)."""
    try:
        return orjson.loads(data)
    except orjson.JSONDecodeError:
        return loads(data, lambda: where(t), orjson_failed=True)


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


def _is_number(v: object) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _validate_entry(o: object, i: int, where: str, box: NumberRule) -> None:
    """Every rule of one 3d_objects entry (input_rules), in the order a reader would check."""
    if not isinstance(o, dict):
        raise IngestError(where, f"entry {i}: expected an object, got {type(o).__name__}")
    for key in ("instance_name", "class_name", "bounding_box"):
        if key not in o:
            raise IngestError(where, f"entry {i}: missing field {key!r}")
    for key in ("instance_name", "class_name"):
        if not isinstance(o[key], str):
            raise IngestError(where, f"entry {i}: {key} is not a string")
        if not o[key].strip() or len(o[key]) > rules.MAX_NAME_CHARS:
            raise IngestError(
                where, f"entry {i}: {key} must have 1 to {rules.MAX_NAME_CHARS} characters"
            )
    for key in ("bounding_box", "past_bounding_box"):
        b = o.get(key)
        if key == "past_bounding_box" and b is None:
            continue
        if not isinstance(b, dict) or any(k not in b for k in _BOX_KEYS):
            raise IngestError(where, f"entry {i}: {key} lacks one of {', '.join(_BOX_KEYS)}")
        for k in _BOX_KEYS:
            box.check_scalar(b[k], where, f"entry {i}: {key}.{k}")
        if all(math.isfinite(b[k]) for k in _BOX_KEYS):
            for lo, hi in zip(_BOX_KEYS[0::2], _BOX_KEYS[1::2]):
                if b[lo] > b[hi]:
                    raise IngestError(
                        where, f"entry {i}: {key}.{lo} = {b[lo]!r} breaks min <= max ({lo} <= {hi})"
                    )
    for key, rule in (("certainty", rules.CERTAINTY), ("class_index", rules.CLASS_INDEX)):
        if o.get(key) is not None:
            rule.check_scalar(o[key], where, f"entry {i}: {key}")
    colour = o.get("colour")
    if colour is not None:
        if not isinstance(colour, list) or len(colour) != 3:
            raise IngestError(where, f"entry {i}: colour must be a list of 3 integers")
        for c in colour:
            rules.COLOUR.check_scalar(c, where, f"entry {i}: colour")


def _validate_objects(doc: object, where: str, box: NumberRule) -> None:
    """Slow path: say exactly what is wrong with one decoded 3d_objects file."""
    if not isinstance(doc, list):
        raise IngestError(where, f"expected a JSON list of objects, got {type(doc).__name__}")
    if len(doc) > rules.MAX_ENTRIES_PER_FRAME:
        raise IngestError(
            where, f"{len(doc)} entries, more than {rules.MAX_ENTRIES_PER_FRAME} per frame"
        )
    for i, o in enumerate(doc):
        _validate_entry(o, i, where, box)


_INST, _CLS = itemgetter("instance_name"), itemgetter("class_name")
_BB, _PB = itemgetter("bounding_box"), itemgetter("past_bounding_box")
_CERT, _CIDX, _COL = itemgetter("certainty"), itemgetter("class_index"), itemgetter("colour")
_NUMBER = {int, float}


def _numbers(values: list, types: set[type] = _NUMBER) -> list:
    """``values`` when every one is of ``types`` (bool is not a number here), else TypeError:
    numpy would quietly convert ``"1.5"`` and ``True``."""
    if not set(map(type, values)) <= types:
        raise TypeError("a field has the wrong type")
    return values


def _columns_fast(flat: list[dict]) -> tuple:
    """All fields present and well-formed (the common case): one C-level pass per field."""
    E = len(flat)
    box = _numbers(list(chain.from_iterable(map(_BOX, map(_BB, flat)))))
    past = _numbers(list(chain.from_iterable(map(_BOX, map(_PB, flat)))))
    colours = list(map(_COL, flat))
    if set(map(type, colours)) != {list} or set(map(len, colours)) != {3}:
        raise TypeError("colour is not a list of three")
    colour = _numbers(list(chain.from_iterable(colours)), {int})
    instance, class_name = list(map(_INST, flat)), list(map(_CLS, flat))
    if E and not (set(map(type, instance)) == set(map(type, class_name)) == {str}):
        raise TypeError("instance or class name is not a string")
    if E and max(map(len, chain(instance, class_name))) > rules.MAX_NAME_CHARS:
        raise ValueError("a name is too long")
    return (
        instance,
        class_name,
        np.array(_numbers(list(map(_CIDX, flat)), {int}), np.int64).reshape(E),
        np.array(_numbers(list(map(_CERT, flat))), np.float64).reshape(E),
        np.array(colour, np.int64).reshape(E, 3),
        np.array(box, np.float64).reshape(E, 6),
        np.array(past, np.float64).reshape(E, 6),
    )


def _columns_general(flat: list[dict]) -> tuple:
    """Optional fields absent somewhere (no past box, colour or certainty); already validated."""
    rows = [_entry(o) for o in flat]
    num = np.array([r[2:] for r in rows], dtype=np.float64).reshape(len(rows), 17)
    return (
        [r[0] for r in rows],
        [r[1] for r in rows],
        num[:, 0].astype(np.int64),
        num[:, 1],
        num[:, 2:5].astype(np.int64),
        num[:, 5:11],
        num[:, 11:17],
    )


def _check_values(cols: tuple, frame: np.ndarray, pos: np.ndarray, where: Callable[[int], str],
                  box: NumberRule) -> None:  # fmt: skip
    """The range rules of input_rules on whole columns (vectorised); the first break is named."""
    _, _, class_index, certainty, colour, bbox, past = cols
    boxes = [f"bounding_box.{k}" for k in _BOX_KEYS]
    # (field names per column, values (E, k), mask of breaks (E, k), the rule)
    checks = [
        (boxes, bbox, box.bad(bbox), box.describe()),
        (["past_" + n for n in boxes], past, box.bad(past), box.describe()),
        (["certainty"], certainty[:, None], rules.CERTAINTY.bad(certainty)[:, None],
         rules.CERTAINTY.describe()),
        (["class_index"], class_index[:, None], rules.CLASS_INDEX.bad(class_index)[:, None],
         rules.CLASS_INDEX.describe()),
        (["colour"] * 3, colour, rules.COLOUR.bad(colour) & (colour != -1),
         rules.COLOUR.describe()),
    ]  # fmt: skip
    for names, b in ((boxes, bbox), (["past_" + n for n in boxes], past)):
        inverted = np.isfinite(b).all(axis=1, keepdims=True) & (b[:, 0::2] > b[:, 1::2])
        checks.append((names[0::2], b[:, 0::2], inverted, "min <= max (x0 <= x1, ...)"))
    # (the messages match those of _validate_entry: one wording per rule)
    for names, values, bad, rule in checks:
        rows = np.flatnonzero(bad.any(axis=1))
        if len(rows):
            e = int(rows[0])
            c = int(np.argmax(bad[e]))
            raise IngestError(
                where(int(frame[e])),
                f"entry {int(pos[e])}: {names[c]} = {values[e, c].item()!r} breaks {rule}",
            )


#: frame files decoded, pulled apart and dropped together, so that their objects are still in
#: the cache when read again; a whole take decoded first is walked cold, then freed cold
_CHUNK = 16


class _IrregularError(Exception):
    """The streamed fast path met what only the whole-take path handles: a file to name in an
    error, or entries without an optional field."""


class _Box(msgspec.Struct, gc=False):
    """A box of the fast path, in the order of ``_BOX_KEYS`` (``astuple`` reads it so): numbers
    only (msgspec makes integers floats, as numpy does, and refuses bools and strings)."""

    x0: float
    x1: float
    y0: float
    y1: float
    z0: float
    z1: float


class _Entry(msgspec.Struct, gc=False):
    """A 3d_objects entry of the fast path: every field ingest reads, each required (an entry
    without one goes the orjson way, which knows the optional ones); other keys are skipped."""

    instance_name: str
    class_name: str
    class_index: int
    certainty: float
    colour: tuple[int, int, int]
    bounding_box: _Box
    past_bounding_box: _Box


_OBJECTS = msgspec.json.Decoder(list[_Entry])
_E_INST, _E_CLS = attrgetter("instance_name"), attrgetter("class_name")
_E_CIDX, _E_CERT, _E_COL = attrgetter("class_index"), attrgetter("certainty"), attrgetter("colour")
_E_BB, _E_PB = attrgetter("bounding_box"), attrgetter("past_bounding_box")
_MSGSPEC_ERRORS = (msgspec.DecodeError, msgspec.ValidationError)


def _columns_structs(flat: list[_Entry]) -> tuple:
    """The columns of :func:`_columns_fast` from typed entries (the types are checked): one
    C-level pass per field, straight into numpy (``OverflowError`` past int64, as there)."""
    E = len(flat)
    instance, class_name = list(map(_E_INST, flat)), list(map(_E_CLS, flat))
    if max(map(len, chain(instance, class_name))) > rules.MAX_NAME_CHARS:
        raise ValueError("a name is too long")
    boxes = chain.from_iterable(map(astuple, map(_E_BB, flat)))
    pasts = chain.from_iterable(map(astuple, map(_E_PB, flat)))
    return (
        instance,
        class_name,
        np.fromiter(map(_E_CIDX, flat), np.int64, count=E),
        np.fromiter(map(_E_CERT, flat), np.float64, count=E),
        np.fromiter(chain.from_iterable(map(_E_COL, flat)), np.int64, count=3 * E).reshape(E, 3),
        np.fromiter(boxes, np.float64, count=6 * E).reshape(E, 6),
        np.fromiter(pasts, np.float64, count=6 * E).reshape(E, 6),
    )


def _chunk_orjson(blobs: Sequence[bytes]) -> tuple[list, tuple | None]:
    """One chunk the orjson way (files with NaN / Infinity literals, which msgspec refuses):
    the decoded lists and their columns (None when empty)."""
    try:
        docs = [loads(b, "") for b in blobs]
    except IngestError:
        raise _IrregularError from None
    if any(type(d) is not list or len(d) > rules.MAX_ENTRIES_PER_FRAME for d in docs):
        raise _IrregularError
    flat = list(chain.from_iterable(docs))  # type: ignore[arg-type]
    return docs, _columns_fast(flat) if flat else None


def _chunk_msgspec(blobs: Sequence[bytes]) -> tuple[list, tuple | None]:
    """One chunk decoded into :class:`_Entry` structs, and its columns (None when empty)."""
    try:
        docs = [_OBJECTS.decode(b) for b in blobs]
    except _MSGSPEC_ERRORS:
        raise _IrregularError from None
    if any(len(d) > rules.MAX_ENTRIES_PER_FRAME for d in docs):
        raise _IrregularError
    flat = list(chain.from_iterable(docs))
    return docs, _columns_structs(flat) if flat else None


def _objects_streamed(blobs: Sequence[bytes]) -> tuple[tuple, np.ndarray]:
    """Columns and per-frame counts, ``_CHUNK`` files at a time; equal to
    :func:`_objects_whole` wherever it returns (it raises :class:`_IrregularError` instead of
    anything else: every file decodes to a list, every entry has every field, well-typed).
    A chunk with a NaN / Infinity literal goes the orjson way, the others through msgspec."""
    parts = []
    counts = np.empty(len(blobs), dtype=np.int64)
    for start in range(0, len(blobs), _CHUNK):
        chunk = blobs[start : start + _CHUNK]
        try:
            if any(map(_has_nonfinite, chunk)):
                docs, cols = _chunk_orjson(chunk)
            else:
                docs, cols = _chunk_msgspec(chunk)
        except (KeyError, TypeError, AttributeError, ValueError, OverflowError):
            raise _IrregularError from None
        counts[start : start + len(docs)] = [len(d) for d in docs]
        if cols is not None:  # (an empty chunk adds nothing)
            parts.append(cols)
        del docs, cols
    if not parts:
        raise _IrregularError
    instance = list(chain.from_iterable(p[0] for p in parts))
    class_name = list(chain.from_iterable(p[1] for p in parts))
    arrays = [np.concatenate([p[i] for p in parts]) for i in range(2, 7)]
    return (instance, class_name, *arrays), counts


def _objects_whole(
    blobs: Sequence[bytes], where: Callable[[int], str], box: NumberRule
) -> tuple[tuple, np.ndarray]:
    """Columns and per-frame counts from every file at once; names the first bad file."""
    docs = [_loads_objects(b, where, t) for t, b in enumerate(blobs)]
    if any(type(d) is not list or len(d) > rules.MAX_ENTRIES_PER_FRAME for d in docs):
        for t, doc in enumerate(docs):
            _validate_objects(doc, where(t), box)
    flat = [o for doc in docs for o in doc]  # type: ignore[union-attr]
    try:
        cols = _columns_fast(flat)
    except (KeyError, TypeError, AttributeError, ValueError, OverflowError):
        for t, doc in enumerate(docs):  # names the file, field and rule, or passes
            _validate_objects(doc, where(t), box)
        cols = _columns_general(flat)  # valid, with optional fields absent
    counts = np.fromiter(map(len, docs), dtype=np.int64, count=len(docs))  # type: ignore[arg-type]
    return cols, counts


def parse_objects(
    blobs: Sequence[bytes], where: Callable[[int], str], scale_to_m: float = 1.0
) -> RawDetections:
    """Parse the 3d_objects files of frames 0..T-1 (``blobs[t]``); ``where(t)`` names file t.

    Every entry is checked against :mod:`bimacs_pipeline.input_rules` (``scale_to_m``: the file
    unit, for the coordinate bound)."""
    box = rules.box_rule(scale_to_m)
    try:
        cols, counts = _objects_streamed(blobs)
    except _IrregularError:
        cols, counts = _objects_whole(blobs, where, box)
    frame = np.repeat(np.arange(len(counts), dtype=np.int32), counts)
    starts = np.repeat(np.cumsum(counts) - counts, counts)
    pos = (np.arange(len(frame)) - starts).astype(np.int16)
    _check_values(cols, frame, pos, where, box)
    instance, class_name, class_index, certainty, colour, bbox, past = cols
    return RawDetections(
        frame, pos, instance, class_name, class_index.astype(np.int16), certainty,
        colour.astype(np.int16), bbox, past, counts,
    )  # fmt: skip


@dataclass
class RawRelations:
    frame: np.ndarray  # (R,) int32
    subject_pos: np.ndarray  # (R,) int16
    object_pos: np.ndarray  # (R,) int16
    relation: np.ndarray  # (R,) int8, id in the file's frame


_SUBJ = itemgetter("subject_index")
_OBJ = itemgetter("object_index")
_NAME = itemgetter("relation_name")


_RELATION_DECODERS: dict[tuple[str, ...], msgspec.json.Decoder] = {}
_R_SUBJ, _R_OBJ = attrgetter("subject_index"), attrgetter("object_index")
_R_NAME = attrgetter("relation_name")


def _relation_decoder(names: tuple[str, ...]) -> msgspec.json.Decoder:
    """A decoder of spatial_relations files into structs of the three fields, the name one of
    ``names`` (a ``Literal``: msgspec refuses any other, and hands back the literal's own
    string, whose hash is known, for the id lookup)."""
    dec = _RELATION_DECODERS.get(names)
    if dec is None:
        name_type: object = Literal[names] if names else str  # type: ignore[valid-type]
        fields = [("subject_index", int), ("object_index", int), ("relation_name", name_type)]
        struct = msgspec.defstruct("_Relation", fields, gc=False)
        dec = _RELATION_DECODERS[names] = msgspec.json.Decoder(list[struct])  # type: ignore[valid-type]
    return dec


def _relations_streamed(
    blobs: dict[int, bytes], frames: list[int], relation_ids: dict[str, int]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(subject_pos, object_pos, relation id, relations per file), ``_CHUNK`` files at a time,
    decoded by :func:`_relation_decoder`; equal to the whole-take path wherever it returns
    (else :class:`_IrregularError`: a file msgspec refuses goes the orjson way)."""
    decode = _relation_decoder(tuple(relation_ids)).decode
    sps, ops, rels, lens = [], [], [], []
    for start in range(0, len(frames), _CHUNK):
        try:
            docs = [decode(blobs[t]) for t in frames[start : start + _CHUNK]]
        except _MSGSPEC_ERRORS:
            raise _IrregularError from None
        if any(len(d) > rules.MAX_RELATIONS_PER_FRAME for d in docs):
            raise _IrregularError
        lens.append(np.fromiter(map(len, docs), dtype=np.int64, count=len(docs)))
        flat = list(chain.from_iterable(docs))
        R = len(flat)
        try:
            sps.append(np.fromiter(map(_R_SUBJ, flat), np.int64, count=R))
            ops.append(np.fromiter(map(_R_OBJ, flat), np.int64, count=R))
            names = map(_R_NAME, flat)
            rels.append(np.fromiter(map(relation_ids.__getitem__, names), np.int8, count=R))
        except (KeyError, TypeError, ValueError, OverflowError):
            raise _IrregularError from None
        del docs, flat
    if not frames:
        raise _IrregularError
    return tuple(np.concatenate(x) for x in (sps, ops, rels, lens))  # type: ignore[return-value]


def parse_relations(
    blobs: dict[int, bytes],
    counts: np.ndarray,
    relation_ids: dict[str, int],
    where: Callable[[int], str],
) -> RawRelations:
    """Parse spatial_relations files (``blobs[frame]``), checking names and index ranges."""
    frames = sorted(blobs)
    try:
        sp, op, rel, lens = _relations_streamed(blobs, frames, relation_ids)
    except _IrregularError:
        sp, op, rel, lens = _relations_whole(blobs, frames, relation_ids, where)
    frame = np.repeat(np.array(frames, dtype=np.int32), lens)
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


def _relations_whole(
    blobs: dict[int, bytes],
    frames: list[int],
    relation_ids: dict[str, int],
    where: Callable[[int], str],
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Every file at once; names the first bad file, field or relation name."""
    docs = [_loads_relations(blobs[t], where, t) for t in frames]
    try:
        if any(type(d) is not list or len(d) > rules.MAX_RELATIONS_PER_FRAME for d in docs):
            raise TypeError("not a list, or too long")
        flat = [r for doc in docs for r in doc]  # type: ignore[union-attr]
        lens = np.fromiter(map(len, docs), dtype=np.int64, count=len(docs))  # type: ignore[arg-type]
        R = len(flat)
        # one C-level pass per field; no per-relation tuples (they would wake the GC)
        sp = np.array(_numbers(list(map(_SUBJ, flat)), {int}), dtype=np.int64).reshape(R)
        op = np.array(_numbers(list(map(_OBJ, flat)), {int}), dtype=np.int64).reshape(R)
        names = list(map(_NAME, flat))
    except (KeyError, TypeError, ValueError, OverflowError):
        for t, doc in zip(frames, docs):
            if not isinstance(doc, list) or any(
                not isinstance(r, dict) or any(k not in r for k in _REL_KEYS) for r in doc
            ):
                raise IngestError(
                    where(t), f"expected a list of {{{', '.join(_REL_KEYS)}}}"
                ) from None
            if len(doc) > rules.MAX_RELATIONS_PER_FRAME:
                raise IngestError(
                    where(t), f"{len(doc)} relations, more than {rules.MAX_RELATIONS_PER_FRAME}"
                ) from None
            if any(type(r[k]) is not int or abs(r[k]) > 2**62 for r in doc for k in _REL_KEYS[:2]):
                raise IngestError(where(t), "subject_index/object_index must be integers") from None
        raise
    frame = np.repeat(np.array(frames, dtype=np.int32), lens)
    try:
        rel = np.fromiter(map(relation_ids.__getitem__, names), dtype=np.int8, count=R)
    except (KeyError, TypeError):
        j = next(i for i, n in enumerate(names) if type(n) is not str or n not in relation_ids)
        raise IngestError(where(int(frame[j])), f"unknown relation name {names[j]!r}") from None
    return sp, op, rel, lens


_REL_KEYS = ("subject_index", "object_index", "relation_name")
