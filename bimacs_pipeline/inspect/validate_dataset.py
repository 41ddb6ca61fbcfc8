"""Validation of an ingested dataset folder (``manifest.json`` + per-take tables).

Checked: every ``take.json`` under ``takes/`` is listed in the manifest (or as failed in its
last run); per take of the manifest:

* ``take.json`` exists, has the format version, and agrees with the manifest's record (the
  manifest is rebuilt from the take records, so a difference means one was edited or replaced);
* each table of :data:`bimacs_pipeline.schema.TABLES`: present, sha256 as recorded at ingest
  (``files.<table>.sha256``), readable, the declared schema, the recorded row count;
* across the take's tables: ``objects`` is the dense (frame, instance) grid of ``n_frames`` x
  the take's instances in order; its ``entries`` add up to the ``detections`` of each frame;
  ``detections``, ``relations`` and ``labels`` name only the take's instances and frames below
  ``n_frames``; relation positions index their frame's detections; ids lie in the vocabulary;
  ``labels`` has two rows per frame (or none) with each frame inside its segment.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import orjson
import pyarrow as pa

from bimacs_pipeline.errors import FormatVersionError, InputError
from bimacs_pipeline.ingest.manifest import MANIFEST, read_manifest
from bimacs_pipeline.inspect.problems import (
    Validation,
    check_sha256,
    column,
    out_of_range,
    read_table,
)
from bimacs_pipeline.schema import INGEST_FORMAT_VERSION, TABLES
from bimacs_pipeline.vocab import ACTIONS, DEFAULT_VOCABULARY, HANDS, OBJECTS, RELATIONS

_RECORD_KEYS = ("take_id", "n_frames", "instances", "files")


def _take_json(v: Validation, root: Path, rec: dict) -> None:
    rel = f"{rec['path']}/take.json"
    try:
        own = orjson.loads((root / rel).read_bytes())
    except FileNotFoundError:
        v.add(rel, "missing (the take is incomplete)")
        return
    except orjson.JSONDecodeError as e:
        v.add(rel, f"not valid JSON ({e})")
        return
    if own.get("format_version") != INGEST_FORMAT_VERSION:
        v.add(rel, f"format version {own.get('format_version')}, expected {INGEST_FORMAT_VERSION}")
    for key in _RECORD_KEYS:
        if own.get(key) != rec.get(key):
            v.add(rel, f"{key} differs from the manifest's record of this take")


def _objects(v: Validation, rel: str, t: pa.Table, T: int, instances: list[str]) -> None:
    N = len(instances)
    if t.num_rows != T * N:
        v.add(rel, f"{t.num_rows} rows, expected n_frames x instances = {T} x {N} = {T * N}")
        return
    frame, inst = column(t, "frame"), column(t, "instance")
    if frame is not None and not np.array_equal(frame, np.repeat(np.arange(T), N)):
        v.add(rel, "frame column is not 0..n_frames-1, each once per instance, in order")
    if inst is not None and not np.array_equal(inst.astype(str), np.tile(instances, T)):
        found = sorted(set(inst.astype(str)))
        v.add(rel, f"instances {found} (per frame, in order) differ from take.json's {instances}")
    if (p := out_of_range(column(t, "object_id"), 0, len(OBJECTS))) is not None:
        v.add(rel, f"object_id: {p}")
    reason, missing = column(t, "missing_reason"), column(t, "missing")
    if (p := out_of_range(reason, 0, 3)) is not None:
        v.add(rel, f"missing_reason: {p}")
    elif reason is not None and missing is not None and np.any(missing != (reason != 0)):
        v.add(rel, "missing disagrees with missing_reason != 0")


def _detections(
    v: Validation, rel: str, t: pa.Table, T: int, instances: list[str], objects: pa.Table | None
) -> np.ndarray | None:
    """Checks; returns the number of detections per frame (T,) for the relation check."""
    frame = column(t, "frame")
    if (p := out_of_range(frame, 0, T)) is not None:
        v.add(rel, f"frame: {p}")
        return None
    unknown = set(column(t, "instance").astype(str)) - set(instances)
    if unknown:
        v.add(rel, f"instance(s) {sorted(unknown)} are not among take.json's instances")
    per_frame = np.bincount(frame, minlength=T)
    entries = None if objects is None else column(objects, "entries")
    if entries is not None and len(entries) == T * len(instances):
        want = entries.reshape(T, len(instances)).sum(axis=1)
        bad = np.flatnonzero(want != per_frame)
        if len(bad):
            v.add(
                rel,
                f"{len(bad)} frame(s) whose detections differ from objects.parquet's "
                f"entries (first: frame {bad[0]}: {per_frame[bad[0]]} vs {want[bad[0]]})",
            )
    return per_frame


def _relations(
    v: Validation, rel: str, t: pa.Table, T: int, instances: list[str], per_frame: np.ndarray | None
) -> None:
    frame = column(t, "frame")
    if (p := out_of_range(frame, 0, T)) is not None:
        v.add(rel, f"frame: {p}")
        return
    for col in ("subject", "object"):
        unknown = set(column(t, col).astype(str)) - set(instances)
        if unknown:
            v.add(rel, f"{col}(s) {sorted(unknown)} are not among take.json's instances")
    for col in ("relation", "relation_file"):
        if (p := out_of_range(column(t, col), 0, len(RELATIONS))) is not None:
            v.add(rel, f"{col}: {p}")
    if per_frame is not None and t.num_rows:
        n = per_frame[frame]
        for col in ("subject_pos", "object_pos"):
            pos = column(t, col)
            bad = (pos < 0) | (pos >= n)
            if bad.any():
                v.add(
                    rel,
                    f"{col}: {int(bad.sum())} position(s) beyond their frame's "
                    "detections in detections.parquet",
                )


def _labels(v: Validation, rel: str, t: pa.Table, T: int, instances: list[str]) -> None:
    if t.num_rows == 0:
        return  # ingested with --allow-missing-labels
    if t.num_rows != 2 * T:
        v.add(rel, f"{t.num_rows} rows, expected two per frame = {2 * T}")
        return
    frame = column(t, "frame")
    if not np.array_equal(frame, np.repeat(np.arange(T), 2)):
        v.add(rel, "frame column is not 0..n_frames-1, twice each, in order")
    if not np.array_equal(column(t, "hand").astype(str), np.tile(HANDS, T)):
        v.add(rel, f"hand column is not {', '.join(HANDS)} per frame")
    if (p := out_of_range(column(t, "action"), -1, len(ACTIONS))) is not None:
        v.add(rel, f"action: {p}")
    if (p := out_of_range(column(t, "object_id"), -1, len(OBJECTS))) is not None:
        v.add(rel, f"object_id: {p}")
    target = column(t, "target")
    unknown = {x for x in target if x is not None} - set(instances)
    if unknown:
        v.add(rel, f"target(s) {sorted(unknown)} are not among take.json's instances")
    seg, start, end = column(t, "segment"), column(t, "segment_start"), column(t, "segment_end")
    # the end-frame rule (docs/ingest.md): where the ground truth ends at the last index T - 1,
    # that frame is labelled with the last segment, whose segment_end stays T - 1 as written
    last = (frame == T - 1) & (end == T - 1)
    inside = (seg < 0) | ((start <= frame) & ((frame < end) | last))
    if not inside.all():
        v.add(rel, f"{int((~inside).sum())} row(s) whose frame lies outside its segment")


def validate_dataset(root: str | Path) -> Validation:
    """Every problem of an ingested dataset folder; see the module docstring."""
    root = Path(root)
    v = Validation(root, "dataset")
    try:
        manifest = read_manifest(root)  # the consumers' structural checks (manifest_problems)
    except (FormatVersionError, InputError) as e:
        v.add(MANIFEST, str(e).split(": ", 1)[-1])
        return v
    data = manifest.data
    if data.get("kind") != "bimacs-ingest":
        v.add(MANIFEST, f"kind {data.get('kind')!r}, expected 'bimacs-ingest'")
    vocab = data.get("vocabulary")
    if vocab != DEFAULT_VOCABULARY.to_dict():
        v.add(MANIFEST, "vocabulary differs from this toolkit's (bimacs_pipeline/vocab.py)")
    if data.get("n_takes") != len(manifest.takes):
        v.add(MANIFEST, f"n_takes {data.get('n_takes')} but {len(manifest.takes)} takes listed")
    if data.get("n_frames") != sum(t["n_frames"] for t in manifest.takes):
        v.add(MANIFEST, "n_frames is not the sum of the takes' n_frames")
    listed = {rec["path"] for rec in manifest.takes}
    failed = {f["take_id"] for f in data.get("failed", [])}
    for p in sorted((root / "takes").glob("*/*/*/*/take.json")):
        rel = p.parent.relative_to(root).as_posix()
        if rel not in listed and rel.removeprefix("takes/") not in failed:
            v.add(f"{rel}/take.json", "a take the manifest does not list (nor as failed)")
    for rec in manifest.takes:
        v.count("takes")
        _take_json(v, root, rec)
        T, instances = int(rec["n_frames"]), list(rec["instances"])
        tables: dict[str, pa.Table | None] = {}
        for name, schema in TABLES.items():
            entry = rec["files"].get(name)
            if entry is None:
                v.add(f"{rec['path']}/take.json", f"records no {name} table")
                continue
            rel = f"{rec['path']}/{entry['path']}"
            check_sha256(v, root, rel, entry["sha256"], "the manifest's record")
            t = tables[name] = read_table(v, root, rel, schema)
            if t is not None and t.num_rows != entry["rows"]:
                v.add(rel, f"{t.num_rows} rows, the manifest records {entry['rows']}")
        if tables.get("objects") is not None:
            _objects(v, f"{rec['path']}/objects.parquet", tables["objects"], T, instances)
        per_frame = None
        if tables.get("detections") is not None:
            per_frame = _detections(
                v,
                f"{rec['path']}/detections.parquet",
                tables["detections"],
                T,
                instances,
                tables.get("objects"),
            )
        if tables.get("relations") is not None:
            _relations(
                v, f"{rec['path']}/relations.parquet", tables["relations"], T, instances, per_frame
            )
        if tables.get("labels") is not None:
            _labels(v, f"{rec['path']}/labels.parquet", tables["labels"], T, instances)
    return v
