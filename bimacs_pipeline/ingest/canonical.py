"""From raw detections to the canonical tables: instances, dense grid, canonical frame.

Objects are identified by class *name* (through the profile's aliases), never by
``class_index``. Instances are keyed by their canonical name ``<object>_<n>`` (so ``bottel_1``
and the ground truth's ``bottle_1`` are one track), sorted by object id then number. Every
instance gets a row at every frame; frames where it is not listed are dropouts (``missing``).
Where a frame lists an instance more than once (the OptiTrack files), one entry is kept by the
``duplicates`` policy: ``last`` (default; in those files the later entry is the newer sample and
its past box is the earlier entry's box), ``first``, or ``mean``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Literal

import numpy as np
import pyarrow as pa

from bimacs_pipeline.errors import IngestError
from bimacs_pipeline.ingest import arrow
from bimacs_pipeline.ingest.parse import RawDetections, RawRelations
from bimacs_pipeline.ingest.profiles import SourceProfile
from bimacs_pipeline.runs import runs
from bimacs_pipeline.schema import (
    DETECTIONS,
    MISSING_NON_FINITE,
    MISSING_NONE,
    MISSING_NOT_DETECTED,
    OBJECTS,
    RELATIONS,
)
from bimacs_pipeline.vocab import OBJECT_ID, canonical_object

DuplicatePolicy = Literal["last", "first", "mean"]
_INSTANCE = re.compile(r"^(?P<cls>.*?)[_ ]?(?P<n>\d+)$")


def class_of(name: str, profile: SourceProfile) -> str | None:
    """Canonical object name of a raw class name under ``profile``'s aliases."""
    alias = profile.class_aliases.get(name.strip().lower())
    return alias if alias is not None else canonical_object(name)


def instance_of(raw: str, profile: SourceProfile) -> str | None:
    """``right hand_1`` -> ``right_hand_1``, ``RightHand_4`` -> ``right_hand_4``, ``bottel_1`` ->
    ``bottle_1``; ``None`` when the prefix is no known class."""
    m = _INSTANCE.match(raw.strip())
    if m is None:
        return None
    cls = class_of(m["cls"], profile)
    return None if cls is None else f"{cls}_{int(m['n'])}"


def _factorize(values: list[str]) -> tuple[np.ndarray, list[str]]:
    """Codes and distinct values in order of first appearance (as ``pandas.factorize``,
    without importing pandas)."""
    uniques = list(dict.fromkeys(values))
    index = {u: i for i, u in enumerate(uniques)}
    return np.fromiter(map(index.__getitem__, values), np.intp, count=len(values)), uniques


def _dict_array(codes: np.ndarray, names: list[str]) -> pa.DictionaryArray:
    return arrow.dictionary(codes, names)


_BOX_NAMES = ("x0", "x1", "y0", "y1", "z0", "z1")


def _table(cols: dict[str, np.ndarray | pa.Array], schema: pa.Schema) -> pa.Table:
    """numpy columns (cast to the schema's types) and ready Arrow columns -> a table."""
    return arrow.table(
        {
            f.name: c if isinstance(c := cols[f.name], pa.Array) else arrow.array(c, f.type)
            for f in schema
        },
        schema,
    )


@dataclass
class CanonicalTake:
    instances: list[str]  # (N,) canonical names, the instance index order
    instance_object: np.ndarray  # (N,) object id of each instance (its name's class)
    objects: pa.Table
    detections: pa.Table
    det_instance: np.ndarray  # (E,) instance index of each raw entry
    stats: dict[str, object]


def refuse_empty(raw: RawDetections, where: str) -> None:
    """A take none of whose frames lists an object has nothing to build a graph of."""
    if not len(raw.frame):
        raise IngestError(where.format(frame=0), f"no object in any of the take's "
                          f"{raw.n_frames} frames (every frame file is an empty list)")  # fmt: skip


def canonicalise(
    raw: RawDetections,
    profile: SourceProfile,
    where: str,
    duplicates: DuplicatePolicy = "last",
) -> CanonicalTake:
    """Build the ``objects`` (dense, canonical) and ``detections`` (raw) tables of one take."""
    T, E = raw.n_frames, len(raw.frame)
    refuse_empty(raw, where)
    # classes and instances, resolved per distinct raw spelling (few), not per entry
    cls_codes, cls_names = _factorize(raw.class_name)
    cls_canon = [class_of(c, profile) for c in cls_names]
    for c, canon in zip(cls_names, cls_canon):
        if canon is None:
            frame = int(raw.frame[np.flatnonzero(cls_codes == cls_names.index(c))[0]])
            raise IngestError(where.format(frame=frame), f"unknown class name {c!r}")
    inst_codes, raw_inst = _factorize(raw.instance)
    inst_canon = [instance_of(r, profile) for r in raw_inst]
    for r, canon in zip(raw_inst, inst_canon):
        if canon is None:
            frame = int(raw.frame[np.flatnonzero(inst_codes == raw_inst.index(r))[0]])
            raise IngestError(
                where.format(frame=frame), f"instance name {r!r} is not <known class>_<number>"
            )
    instances = sorted(
        set(inst_canon), key=lambda s: (OBJECT_ID[s.rsplit("_", 1)[0]], int(s.rsplit("_", 1)[1]))
    )
    index = {s: i for i, s in enumerate(instances)}
    N = len(instances)
    det_inst = np.array([index[c] for c in inst_canon], dtype=np.int64)[inst_codes]  # (E,)
    det_obj = np.array([OBJECT_ID[c] for c in cls_canon], dtype=np.int8)[cls_codes]  # (E,)
    inst_obj = np.array([OBJECT_ID[s.rsplit("_", 1)[0]] for s in instances], dtype=np.int8)

    # dense (T, N) grid; the kept entry of each (frame, instance) by the duplicate policy
    cell = raw.frame.astype(np.int64) * N + det_inst  # (E,)
    entries = np.bincount(cell, minlength=T * N)  # (T*N,)
    order = np.argsort(cell, kind="stable")  # file order within a cell
    first, end, _ = runs(cell[order])  # the entries of each used cell, in file order
    pick = order[end - 1 if duplicates in ("last", "mean") else first]  # one entry per used cell
    used = cell[pick]
    box = np.full((T * N, 6), np.nan)
    past = np.full((T * N, 6), np.nan)
    cert = np.full(T * N, np.nan, dtype=np.float32)
    obj = np.tile(inst_obj, T).astype(np.int8)
    pos = np.full(T * N, -1, dtype=np.int16)
    cbox = profile.boxes_to_canonical(raw.box)  # (E, 6)
    cpast = profile.boxes_to_canonical(raw.past)
    if duplicates == "mean":
        cnt = entries[used][:, None]
        for src, dst in ((cbox, box), (cpast, past)):
            acc = np.zeros((T * N, 6))
            np.add.at(acc, cell, src)
            dst[used] = acc[used] / cnt
    else:
        box[used], past[used] = cbox[pick], cpast[pick]
    cert[used] = raw.certainty[pick]
    obj[used] = det_obj[pick]
    pos[used] = raw.pos[pick]
    finite = np.isfinite(box).all(axis=1)
    reason = np.where(
        entries == 0, MISSING_NOT_DETECTED, np.where(finite, MISSING_NONE, MISSING_NON_FINITE)
    ).astype(np.int8)
    frames = np.repeat(np.arange(T, dtype=np.int32), N)
    inst_col = np.tile(np.arange(N), T)
    cols = {
        "frame": frames,
        "instance": _dict_array(inst_col, instances),
        "object_id": obj,
        "certainty": cert,
        **{n: box[:, i] for i, n in enumerate(_BOX_NAMES)},
        **{f"past_{n}": past[:, i] for i, n in enumerate(_BOX_NAMES)},
        "missing": reason != MISSING_NONE,
        "missing_reason": reason,
        "past_missing": ~np.isfinite(past).all(axis=1),
        "entries": np.minimum(entries, 127).astype(np.int8),
        "pos": pos,
    }
    objects = _table(cols, OBJECTS)

    det = {
        "frame": raw.frame,
        "pos": raw.pos,
        "instance_name": _dict_array(inst_codes, [str(x) for x in raw_inst]),
        "class_name": _dict_array(cls_codes, [str(x) for x in cls_names]),
        "instance": _dict_array(det_inst, instances),
        "object_id": det_obj,
        "class_index": raw.class_index,
        "certainty": raw.certainty,
        "colour_r": raw.colour[:, 0],
        "colour_g": raw.colour[:, 1],
        "colour_b": raw.colour[:, 2],
        **{f"raw_{n}": raw.box[:, i] for i, n in enumerate(_BOX_NAMES)},
        **{f"raw_past_{n}": raw.past[:, i] for i, n in enumerate(_BOX_NAMES)},
    }
    detections = _table(det, DETECTIONS)

    # quirk statistics (reported, never hidden)
    grid_entries = entries.reshape(T, N)
    detected = grid_entries > 0
    present_any = detected.any(axis=0)
    # instance order per frame: first-occurrence sequence of instance indices
    pos_grid = pos.reshape(T, N).astype(np.int64)
    rank = np.where(pos_grid >= 0, pos_grid, np.iinfo(np.int64).max)
    order_seq = np.argsort(rank, axis=1, kind="stable")  # (T, N) instances by list position
    seq = np.where(np.take_along_axis(detected, order_seq, axis=1), order_seq, -1)
    order_changes = (
        int(
            np.sum(
                np.any(seq[1:] != seq[:-1], axis=1) & np.all(detected[1:] == detected[:-1], axis=1)
            )
        )
        if T > 1
        else 0
    )
    seen = np.zeros((N, 256), dtype=bool)  # (instance, object id) pairs that occur
    seen[det_inst, det_obj.astype(np.int64)] = True
    class_changes = {
        instances[i]: np.flatnonzero(seen[i]).tolist() for i in np.flatnonzero(seen.sum(axis=1) > 1)
    }
    stats: dict[str, object] = {
        "frames": T,
        "entries": E,
        "instances": N,
        "order_changes": order_changes,
        "duplicate_frames": int(np.sum((grid_entries > 1).any(axis=1))),
        "duplicate_entries": int(np.sum(np.maximum(grid_entries - 1, 0))),
        "dropouts": {instances[i]: int(n) for i, n in enumerate((~detected).sum(axis=0)) if n},
        "never_detected": [instances[i] for i in range(N) if not present_any[i]],
        "non_finite_boxes": int(np.sum(reason == MISSING_NON_FINITE)),
        "non_finite_past_boxes": int(np.sum(detected.ravel() & ~np.isfinite(past).all(axis=1))),
        "class_changes": class_changes,
        "duplicate_policy": duplicates,
    }
    return CanonicalTake(instances, inst_obj, objects, detections, det_inst, stats)


def relations_table(
    rel: RawRelations,
    raw: RawDetections,
    det_inst: np.ndarray,
    instances: list[str],
    profile: SourceProfile,
) -> tuple[pa.Table, dict[str, int]]:
    """The ``relations`` table: list positions resolved to instances, ids mapped to canonical."""
    starts = np.cumsum(raw.counts) - raw.counts  # (T,) first entry of each frame
    s_inst = det_inst[starts[rel.frame] + rel.subject_pos]
    o_inst = det_inst[starts[rel.frame] + rel.object_pos]
    canon = profile.relation_map()[rel.relation].astype(np.int8)
    table = _table(
        {
            "frame": rel.frame,
            "subject": _dict_array(s_inst, instances),
            "object": _dict_array(o_inst, instances),
            "relation": canon,
            "relation_file": rel.relation,
            "subject_pos": rel.subject_pos,
            "object_pos": rel.object_pos,
        },
        RELATIONS,
    )
    return table, {
        "relations": len(rel.frame),
        "self_pair_relations": int(np.sum(s_inst == o_inst)),
    }
