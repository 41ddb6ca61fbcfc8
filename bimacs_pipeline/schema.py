"""The canonical per-take tables, declared once as Arrow schemas.

``schemas/*.json`` are generated from these (``bimacs schemas``, with the graph shard tables of
:mod:`bimacs_pipeline.graphs.format`) and a test keeps them in sync. Coordinates are canonical
metres (see :mod:`bimacs_pipeline.ingest.profiles`) except in ``detections``, which keeps the
file's own unit and axes so that nothing read is lost.
"""

from __future__ import annotations

import json
from pathlib import Path

import pyarrow as pa

#: Version of the ingest output (tables, take.json, manifest.json). Bump on any change.
INGEST_FORMAT_VERSION = 1

NO_LABEL = -1
MISSING_NONE, MISSING_NOT_DETECTED, MISSING_NON_FINITE = 0, 1, 2

_DICT = pa.dictionary(pa.int32(), pa.string())
_BOX = ("x0", "x1", "y0", "y1", "z0", "z1")


def _f(name: str, type_: pa.DataType, doc: str, nullable: bool = False) -> pa.Field:
    return pa.field(name, type_, nullable=nullable, metadata={"doc": doc})


def _box_fields(prefix: str, doc: str) -> list[pa.Field]:
    return [
        _f(prefix + a, pa.float64(), f"{doc}, {a[0]} {'min' if a[1] == '0' else 'max'}")
        for a in _BOX
    ]


OBJECTS = pa.schema(
    [
        _f("frame", pa.int32(), "frame index, 0-based"),
        _f("instance", _DICT, "canonical instance name <object>_<n>, the stable track id"),
        _f("object_id", pa.int8(), "object id (vocab.OBJECTS) of the class detected in this frame"),
        _f("certainty", pa.float32(), "detector certainty; NaN when missing"),
        *_box_fields("", "box in canonical metres"),
        *_box_fields("past_", "past box in canonical metres"),
        _f("missing", pa.bool_(), "true when the box is unusable (missing_reason != 0)"),
        _f(
            "missing_reason", pa.int8(), "0 present, 1 not detected in this frame, 2 non-finite box"
        ),
        _f("past_missing", pa.bool_(), "true when the past box is absent or non-finite"),
        _f(
            "entries",
            pa.int8(),
            "raw entries of this instance in the frame (0 dropout, >1 duplicate)",
        ),
        _f("pos", pa.int16(), "list position of the entry used, -1 when not detected"),
    ],
    metadata={"doc": "one row per frame and instance (dense grid), sorted by frame, instance"},
)

DETECTIONS = pa.schema(
    [
        _f("frame", pa.int32(), "frame index"),
        _f("pos", pa.int16(), "position in the frame's 3d_objects list"),
        _f("instance_name", _DICT, "instance_name as written in the file"),
        _f("class_name", _DICT, "class_name as written in the file"),
        _f("instance", _DICT, "canonical instance name"),
        _f("object_id", pa.int8(), "object id of the canonical class"),
        _f("class_index", pa.int16(), "class_index as written (detector or documented ids)"),
        _f("certainty", pa.float64(), "certainty as written"),
        _f("colour_r", pa.int16(), "colour[0] as written, -1 if absent"),
        _f("colour_g", pa.int16(), "colour[1] as written, -1 if absent"),
        _f("colour_b", pa.int16(), "colour[2] as written, -1 if absent"),
        *_box_fields("raw_", "bounding_box in the file's unit and axes"),
        *_box_fields("raw_past_", "past_bounding_box in the file's unit and axes (NaN if absent)"),
    ],
    metadata={"doc": "every entry of every 3d_objects file, in file order (lossless)"},
)

RELATIONS = pa.schema(
    [
        _f("frame", pa.int32(), "frame index"),
        _f("subject", _DICT, "canonical instance name of the subject"),
        _f("object", _DICT, "canonical instance name of the object"),
        _f("relation", pa.int8(), "relation id (vocab.RELATIONS) in the canonical frame"),
        _f("relation_file", pa.int8(), "relation id as named in the file (the file's frame)"),
        _f("subject_pos", pa.int16(), "subject_index as written"),
        _f("object_pos", pa.int16(), "object_index as written"),
    ],
    metadata={"doc": "relations read from the spatial_relations files, file order"},
)

LABELS = pa.schema(
    [
        _f("frame", pa.int32(), "frame index"),
        _f("hand", _DICT, "left_hand or right_hand"),
        _f("action", pa.int8(), "action id (vocab.ACTIONS), -1 = no label"),
        _f("object_id", pa.int8(), "target object id (vocab.OBJECTS), -1 = none or not annotated"),
        _f("target", _DICT, "target instance (canonical name); null when none", nullable=True),
        _f("segment", pa.int16(), "index of the ground-truth segment, -1 = unlabelled"),
        _f("segment_start", pa.int32(), "first frame of the segment, -1 = unlabelled"),
        _f("segment_end", pa.int32(), "frame after the segment's last, -1 = unlabelled"),
    ],
    metadata={"doc": "per-hand labels, one row per frame and hand, sorted by frame, hand"},
)

TABLES: dict[str, pa.Schema] = {
    "objects": OBJECTS,
    "detections": DETECTIONS,
    "relations": RELATIONS,
    "labels": LABELS,
}


def schema_json(schema: pa.Schema) -> dict:
    """A JSON description of a schema: fields with type, nullability and doc."""
    meta = schema.metadata or {}
    return {
        "format_version": INGEST_FORMAT_VERSION,
        "doc": meta.get(b"doc", b"").decode(),
        "fields": [
            {
                "name": f.name,
                "type": str(f.type),
                "nullable": f.nullable,
                "doc": (f.metadata or {}).get(b"doc", b"").decode(),
            }
            for f in schema
        ],
    }


def write_schema_files(folder: Path) -> list[Path]:
    """``schemas/ingest_<table>.schema.json`` for every ingest table."""
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for name, schema in TABLES.items():
        p = folder / f"ingest_{name}.schema.json"
        p.write_text(json.dumps(schema_json(schema), indent=2) + "\n")
        out.append(p)
    return out
