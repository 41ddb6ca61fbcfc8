"""Ingest of one take: read its members, parse, canonicalise, write its tables and take.json.

Runs in a worker process. Every table is written atomically; ``take.json`` is written last and
marks the take as complete, carrying its report and the fingerprint a rerun compares against.
"""

from __future__ import annotations

import csv
import gc
import io
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa

from bimacs_pipeline import input_rules as rules
from bimacs_pipeline.errors import BimacsError, IngestError
from bimacs_pipeline.ingest import arrow
from bimacs_pipeline.ingest.canonical import (
    DuplicatePolicy,
    canonicalise,
    instance_of,
    relations_table,
)
from bimacs_pipeline.ingest.labels import NO_LABEL, GroundTruth, frame_labels, parse_ground_truth
from bimacs_pipeline.ingest.layout import Member, TakeFiles
from bimacs_pipeline.ingest.parse import loads, parse_objects, parse_relations
from bimacs_pipeline.io import atomic_write_json, atomic_write_parquet, inside
from bimacs_pipeline.schema import INGEST_FORMAT_VERSION, LABELS
from bimacs_pipeline.vocab import HANDS, OBJECTS, RELATION_ID

TABLE_FILES = ("objects", "detections", "relations", "labels")


#: Parquet codecs a take's tables may be written with (``TakeOptions.compression``)
COMPRESSIONS = ("lz4", "zstd", "snappy", "none")


@dataclass(frozen=True)
class TakeOptions:
    duplicates: DuplicatePolicy = "last"
    allow_missing_labels: bool = False
    #: the tables' Parquet codec. lz4 by default: these tables are build-graphs' input, and
    #: lz4 encodes them in 30 % less time than zstd, for files 36 % larger (docs/performance.md,
    #: "Why lz4").
    #: Not part of :meth:`key`: it changes the bytes, not what they hold, so a finished take
    #: is not rewritten for another codec
    compression: str = "lz4"

    def __post_init__(self) -> None:
        if self.compression not in COMPRESSIONS:
            raise BimacsError(
                f"unknown Parquet compression {self.compression!r}; known: {list(COMPRESSIONS)}"
            )

    def key(self) -> str:
        return f"v{INGEST_FORMAT_VERSION};dup={self.duplicates};nolab={self.allow_missing_labels}"


def take_dir(out: Path, tf: TakeFiles) -> Path:
    """``out/takes/<dataset>/<subject>/<task>/<take>``; every part was checked to be a plain
    name (layout, input_rules), and the folder is checked to lie inside ``out`` regardless."""
    return inside(out, "takes", tf.dataset, tf.subject, tf.task, tf.take)


def _contiguous(frames: dict[int, Member], where: str, what: str) -> int:
    if not frames:
        raise IngestError(where, f"no {what} frame files")
    n = max(frames) + 1
    if n > rules.MAX_FRAMES:
        raise IngestError(where, f"{what}: frame_{n - 1}.json beyond {rules.MAX_FRAMES} frames")
    if len(frames) != n:
        missing = sorted(set(range(n)) - set(frames))
        more = f" and {len(missing) - 1} more" if len(missing) > 1 else ""
        raise IngestError(
            where,
            f"{what} frames are not contiguous: frame_{missing[0]}.json"
            f"{more} missing of 0..{n - 1}",
        )
    return n


def _read_fps(data: bytes, where: str) -> tuple[float, int | None]:
    """fps and frameCount of a ``metadata.csv`` (rows ``name,type,value``), by the rules of
    input_rules: CSV values are text, so a number is what parses as one."""
    try:
        rows = {
            r["name"]: r["value"]
            for r in csv.DictReader(io.StringIO(data.decode("utf-8")))
            if r.get("name")
        }
    except (UnicodeDecodeError, csv.Error) as e:
        raise IngestError(where, f"not a readable CSV file ({e})") from None
    if "fps" not in rows:
        raise IngestError(where, "metadata.csv has no fps row")
    try:
        fps = float(str(rows["fps"]).strip())
    except ValueError:
        raise IngestError(where, f"fps = {rows['fps']!r} is not a number") from None
    rules.FPS.check_scalar(fps, where)
    count = None
    if rows.get("frameCount") is not None:
        try:
            count = int(str(rows["frameCount"]).strip())
        except ValueError:
            raise IngestError(
                where, f"frameCount = {rows['frameCount']!r} is not an integer"
            ) from None
        rules.FRAME_COUNT.check_scalar(count, where)
    return fps, count


def _choose_gt(gts: list[GroundTruth], notes: list[str]) -> GroundTruth:
    """Prefer object-labelled ground truth; check that every file agrees on the actions."""
    gts = sorted(gts, key=lambda g: not g.has_objects)
    best = gts[0]
    for other in gts[1:]:
        for hand in HANDS:
            a, b = best.hands[hand], other.hands[hand]
            same = np.array_equal(a.keys, b.keys) and np.array_equal(a.action, b.action)
            if not same:
                notes.append(
                    f"{hand}: {other.where} disagrees with {best.where} on actions; "
                    f"using the latter"
                )
    return best


def _resolve_targets(
    gt: GroundTruth, instances: list[str], instance_object: np.ndarray, notes: list[str]
) -> None:
    """Map a target instance that is never detected onto the take's only instance of its class.

    The OptiTrack ground truth sometimes numbers an instance differently from the 3d_objects
    files (``whisk_4`` for the detected ``whisk_2``); the object id is right, the number is not.
    """
    known = set(instances)
    for seg in gt.hands.values():
        for i, (t, o) in enumerate(zip(seg.target, seg.object_id)):
            if t is None or t in known:
                continue
            same = [n for n, oid in zip(instances, instance_object) if oid == o]
            if len(same) == 1:
                seg.target[i] = same[0]
                note = f"ground-truth target {t} is never detected; mapped to {same[0]}"
                if note not in notes:
                    notes.append(note)


def quirks(report: dict, labels: dict) -> list[str]:
    """One line per real-data quirk found in a take, for the summary table."""
    out = []
    if report["duplicate_frames"]:
        out.append(
            f"{report['duplicate_frames']} frames list instances twice "
            f"({report['duplicate_entries']} extra entries, kept: {report['duplicate_policy']})"
        )
    if report["dropouts"]:
        out.append("dropouts " + ", ".join(f"{k} x{v}" for k, v in report["dropouts"].items()))
    if report["non_finite_boxes"]:
        out.append(f"{report['non_finite_boxes']} non-finite boxes")
    if report["order_changes"]:
        out.append(f"object order changes in {report['order_changes']} frames")
    if report["class_changes"]:
        out.append(f"class changes: {report['class_changes']}")
    if labels.get("unused_instances"):
        out.append(f"never a target: {', '.join(labels['unused_instances'])}")
    return out + list(report["notes"])


def ingest_take(*args: object, **kwargs: object) -> dict:
    """Ingest one take (see :func:`_ingest_take`) with the cyclic GC paused: parsing makes
    millions of small objects, none cyclic, and each GC pass would walk them all."""
    was = gc.isenabled()
    gc.disable()
    try:
        return _ingest_take(*args, **kwargs)  # type: ignore[arg-type]
    finally:
        if was:
            gc.enable()


def _ingest_take(
    tf: TakeFiles,
    read: Callable[[Member], bytes],
    describe: Callable[[Member], str],
    source_paths: list[str],
    out: Path,
    options: TakeOptions,
    fingerprint: str | Callable[[], str],
) -> dict:
    """Ingest one take; returns its take.json record. Raises :class:`IngestError` on bad input.
    ``fingerprint``: the take's input fingerprint, or how to take it once every member is read."""
    profile = tf.profile
    take_where = f"take {tf.take_id}"
    if tf.problems:  # names, conflicts, duplicates found by the layout: nothing is read
        more = f" (and {len(tf.problems) - 1} more problem(s))" if len(tf.problems) > 1 else ""
        raise IngestError(take_where, tf.problems[0] + more)
    T = _contiguous(tf.objects, take_where, "3d_objects")
    blobs = [read(tf.objects[t]) for t in range(T)]
    raw = parse_objects(blobs, lambda t: describe(tf.objects[t]), profile.scale_to_m)
    del blobs
    obj_where = describe(tf.objects[0]).replace("frame_0.json", "frame_{frame}.json")
    ct = canonicalise(raw, profile, obj_where, options.duplicates)
    if len(ct.instances) > rules.MAX_INSTANCES:
        raise IngestError(
            obj_where, f"{len(ct.instances)} instances, more than {rules.MAX_INSTANCES} per take"
        )
    notes: list[str] = []

    rel_frames = {t: m for t, m in tf.relations.items() if t < T}
    if len(tf.relations) > len(rel_frames):
        notes.append(
            f"{len(tf.relations) - len(rel_frames)} relation files beyond the last frame ignored"
        )
    if tf.relations and len(rel_frames) < T:
        notes.append(f"relation files for {len(rel_frames)} of {T} frames")
    rel_raw = parse_relations(
        {t: read(m) for t, m in sorted(rel_frames.items())},
        raw.counts,
        RELATION_ID,
        lambda t: describe(tf.relations[t]),
    )
    relations, rel_stats = relations_table(rel_raw, raw, ct.det_instance, ct.instances, profile)

    fps, fps_source = profile.default_fps, "profile default"
    if tf.metadata is not None:
        fps, count = _read_fps(read(tf.metadata), describe(tf.metadata))
        fps_source = "metadata.csv"
        if count is not None and count != T:
            notes.append(f"metadata.csv frameCount {count} but {T} frame files")

    gts = [
        parse_ground_truth(
            loads(read(m), describe(m)), describe(m), lambda s: instance_of(s, profile) or s
        )
        for m in sorted(tf.ground_truth)
    ]
    if not gts and not options.allow_missing_labels:
        raise IngestError(
            take_where,
            "missing ground truth: no <take>.json for this take in any "
            "source (pass --allow-missing-labels to ingest it unlabelled)",
        )
    labels_info: dict[str, object] = {"files": [describe(m) for m in sorted(tf.ground_truth)]}
    if gts:
        gt = _choose_gt(gts, notes)
        notes.extend(gt.notes)
        _resolve_targets(gt, ct.instances, ct.instance_object, notes)
        fl = frame_labels(gt, T)
        notes.extend(fl.notes)
        labels_info.update(
            format="objects" if gt.has_objects else "kit",
            used=gt.where,
            end_frames={h: int(gt.hands[h].keys[-1]) for h in HANDS},
        )
        unknown = sorted(set(fl.target_names) - set(ct.instances))
        if unknown:
            notes.append(f"ground-truth targets not among the detected instances: {unknown}")
        targets = set(fl.target_names)
        if gt.has_objects:
            labels_info["unused_instances"] = [
                i
                for i, oid in zip(ct.instances, ct.instance_object)
                if OBJECTS[oid] not in HANDS and i not in targets
            ]
        # (2, T) -> rows sorted by frame, hand
        hand_col = np.tile(np.arange(2), T)
        sel = (hand_col, np.repeat(np.arange(T), 2))
        tcode = fl.target[sel]
        names = fl.target_names
        target = arrow.dictionary(
            np.where(tcode < 0, 0, tcode), names if names else [""], mask=tcode < 0
        )
        labels = arrow.table(
            {
                "frame": arrow.array(np.repeat(np.arange(T), 2), pa.int32()),
                "hand": arrow.dictionary(hand_col, list(HANDS)),
                "action": arrow.array(fl.action[sel], pa.int8()),
                "object_id": arrow.array(fl.object_id[sel], pa.int8()),
                "target": target,
                "segment": arrow.array(fl.segment[sel], pa.int16()),
                "segment_start": arrow.array(fl.segment_start[sel], pa.int32()),
                "segment_end": arrow.array(fl.segment_end[sel], pa.int32()),
            },
            LABELS,
        )
        labels_info["labelled_frames"] = {
            h: int(np.sum(fl.action[i] != NO_LABEL)) for i, h in enumerate(HANDS)
        }
    else:
        labels = LABELS.empty_table()
        labels_info["format"] = None

    folder = take_dir(out, tf)
    # the take's record goes first and comes back last: a kill in between leaves a folder
    # without take.json, which no manifest lists and the next run re-ingests
    (folder / "take.json").unlink(missing_ok=True)
    files: dict[str, dict] = {}
    for name, table in (
        ("objects", ct.objects),
        ("detections", ct.detections),
        ("relations", relations),
        ("labels", labels),
    ):
        path = folder / f"{name}.parquet"
        size, sha256 = atomic_write_parquet(path, table, compression=options.compression)
        files[name] = {"path": f"{name}.parquet", "rows": table.num_rows, "bytes": size,
                       "sha256": sha256}  # fmt: skip
    record = {
        "format_version": INGEST_FORMAT_VERSION,
        "take_id": tf.take_id,
        "dataset": tf.dataset,
        "source_profile": profile.name,
        "subject": tf.subject,
        "task": tf.task,
        "take": tf.take,
        "n_frames": T,
        "fps": fps,
        "fps_source": fps_source,
        "instances": ct.instances,
        "instance_object_ids": ct.instance_object.tolist(),
        "conversion": profile.conversion(),
        "past_box": profile.past_box,
        "inputs": [source_paths[si] for si in sorted({si for si, _ in tf.members()})],
        "input_fingerprint": fingerprint if isinstance(fingerprint, str) else fingerprint(),
        "options": options.key(),
        "files": files,
        "labels": labels_info,
        "report": {**ct.stats, **rel_stats, "notes": notes},
    }
    record["quirks"] = quirks(record["report"], labels_info)
    atomic_write_json(folder / "take.json", record)
    return record
