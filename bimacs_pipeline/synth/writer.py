"""The release-format writer: KIT Bimacs archives (or unpacked folders) from synthetic takes.

Layout (``../shared/docs/bimacs-formats.md`` section 1), one archive per row:

- ``bimacs_derived_data_3d_objects.zip``:
  ``bimacs_derived_data/<s>/<t>/<k>/3d_objects/frame_<i>.json``
- ``bimacs_derived_data_spatial_relations.zip``:
  ``bimacs_derived_data/<s>/<t>/<k>/spatial_relations/frame_<i>.json``
- ``bimacs_rgbd_data_ground_truth.zip``: ``bimacs_rgbd_data_ground_truth/<s>/<t>/<k>.json``
- ``bimacs_rgbd_data_ground_truth_objects.zip``:
  ``bimacs_rgbd_data_ground_truth_objects/<s>/<t>/<k>.json``
- ``bimacs_rgbd_data_metadata.zip``: ``bimacs_rgbd_data/<s>/<t>/<k>/rgb/metadata.csv``
- ``bimacs_rgbd_data_cam_norm.json``: a plain file

With ``format="dir"`` the archive name minus ``.zip`` becomes a folder holding the same members.

Frame files are written the way Python's ``json.dumps(..., indent=2)`` writes them (as the real
files are): 3d_objects keys sorted, relation keys in the order ``subject_index, relation_name,
object_index``, no trailing newline, non-finite numbers as ``NaN``/``Infinity``. Floats are
``repr`` of values rounded to 1/1000 mm (certainty to 1e-4), so every byte is reproducible. Zip
members carry a fixed date, fixed permissions and are written in a fixed order, so the archives
are byte-identical across runs.
"""

from __future__ import annotations

import json
import math
import zipfile
from collections.abc import Iterable
from pathlib import Path
from typing import Protocol

import numpy as np

from bimacs_pipeline.relations import BOX_AXES
from bimacs_pipeline.synth.groundtruth import GroundTruthChoice, kit_json, objects_json
from bimacs_pipeline.synth.scene import Scene
from bimacs_pipeline.synth.script import Plan
from bimacs_pipeline.synth.sensor import Observation
from bimacs_pipeline.vocab import RELATION_ID, RELATIONS

ZIP_DATE = (2020, 6, 1, 0, 0, 0)
OBJECTS_ZIP = "bimacs_derived_data_3d_objects.zip"
RELATIONS_ZIP = "bimacs_derived_data_spatial_relations.zip"
GT_ZIP = "bimacs_rgbd_data_ground_truth.zip"
GT_OBJECTS_ZIP = "bimacs_rgbd_data_ground_truth_objects.zip"
METADATA_ZIP = "bimacs_rgbd_data_metadata.zip"
CAM_NORM = "bimacs_rgbd_data_cam_norm.json"
FRAMES_PER_CHUNK = 100

#: Relations the published writer emits: the six directions and the six dynamic relations.
WRITTEN_RELATIONS: tuple[str, ...] = (
    "above", "below", "left of", "right of", "behind of", "in front of",
    "moving together", "halting together", "fixed moving together", "getting close",
    "moving apart", "stable",
)  # fmt: skip
WRITTEN_MASK = np.uint16(sum(1 << RELATION_ID[r] for r in WRITTEN_RELATIONS))

#: Order of a pair's relations within a file: x direction, y direction, z direction, dynamic.
_RANK = np.full(len(RELATIONS), 3, dtype=np.int64)
for _name, _rank in (
    ("left of", 0),
    ("right of", 0),
    ("below", 1),
    ("above", 1),
    ("behind of", 2),
    ("in front of", 2),
):
    _RANK[RELATION_ID[_name]] = _rank


class Sink(Protocol):
    def write(self, member: str, data: bytes) -> None: ...
    def close(self) -> Path: ...


class ZipSink:
    """Members into one deterministic zip archive."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._zip = zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=6)

    def write(self, member: str, data: bytes) -> None:
        info = zipfile.ZipInfo(member, date_time=ZIP_DATE)
        info.compress_type = zipfile.ZIP_DEFLATED
        info.create_system = 3
        info.external_attr = 0o100644 << 16
        self._zip.writestr(info, data, compresslevel=6)

    def close(self) -> Path:
        self._zip.close()
        return self.path


class DirSink:
    """Members as files below one folder."""

    def __init__(self, root: Path) -> None:
        self.root = root
        root.mkdir(parents=True, exist_ok=True)

    def write(self, member: str, data: bytes) -> None:
        path = self.root / member
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)

    def close(self) -> Path:
        return self.root


def open_sink(out: Path, archive: str, fmt: str) -> Sink:
    if fmt == "zip":
        return ZipSink(out / archive)
    if fmt == "dir":
        return DirSink(out / archive.removesuffix(".zip"))
    raise ValueError(f"unknown format {fmt!r}; expected 'zip' or 'dir'")


def _num(v: float) -> str:
    if math.isfinite(v):
        return repr(v)
    if math.isnan(v):
        return "NaN"
    return "Infinity" if v > 0 else "-Infinity"


def _box_lines(box: list[float]) -> str:
    rows = ",\n".join(f'      "{k}": {_num(v)}' for k, v in zip(BOX_AXES, box, strict=True))
    return "{\n" + rows + "\n    }"


def objects_frames(scene: Scene, obs: Observation) -> list[bytes]:
    """One ``3d_objects/frame_<t>.json`` body per frame."""
    heads = []
    for kind, name in zip(scene.kinds, scene.instance_names, strict=True):
        colour = ",\n".join(f"      {c}" for c in kind.colour)
        heads.append(
            f'    "class_index": {kind.class_index},\n'
            f'    "class_name": "{kind.class_name}",\n'
            f'    "colour": [\n{colour}\n    ],\n'
            f'    "instance_name": "{name}",\n'
        )
    boxes, past, cert = obs.boxes.tolist(), obs.past.tolist(), obs.certainty.tolist()
    out = []
    for t in range(obs.present.shape[0]):
        items = []
        for n in obs.order[t, : obs.count[t]].tolist():
            items.append(
                '  {\n    "bounding_box": '
                + _box_lines(boxes[t][n])
                + f',\n    "certainty": {_num(cert[t][n])},\n'
                + heads[n]
                + '    "past_bounding_box": '
                + _box_lines(past[t][n])
                + "\n  }"
            )
        out.append(("[\n" + ",\n".join(items) + "\n]" if items else "[]").encode())
    return out


def relation_frames(masks: np.ndarray, obs: Observation) -> list[bytes]:
    """One ``spatial_relations/frame_<t>.json`` body per frame from canonical-order masks
    (T, N, N); only :data:`WRITTEN_RELATIONS` are written, indices are list positions."""
    T = masks.shape[0]
    m = masks & WRITTEN_MASK
    bits = (m[..., None] >> np.arange(len(RELATIONS), dtype=np.uint16)) & np.uint16(1)
    f, s, o, r = np.nonzero(bits)
    pos = obs.positions()
    ps, po = pos[f, s], pos[f, o]
    if len(f) and (ps.min() < 0 or po.min() < 0):
        raise AssertionError("a relation names an object that is not listed")
    idx = np.lexsort((_RANK[r], po, ps, f))
    f, ps, po, r = f[idx], ps[idx], po[idx], r[idx]
    bounds = np.searchsorted(f, np.arange(T + 1))
    names = [f'    "relation_name": "{n}",\n' for n in RELATIONS]
    out = []
    for t in range(T):
        a, b = bounds[t], bounds[t + 1]
        rows = zip(ps[a:b].tolist(), po[a:b].tolist(), r[a:b].tolist(), strict=True)
        items = [
            f'  {{\n    "subject_index": {si},\n' + names[ri] + f'    "object_index": {oi}\n  }}'
            for si, oi, ri in rows
        ]
        out.append(("[\n" + ",\n".join(items) + "\n]" if items else "[]").encode())
    return out


def metadata_csv(fps: int, n_frames: int) -> bytes:
    """The ``rgb/metadata.csv`` of a take."""
    rows = [
        "name,type,value",
        f"fps,int,{fps}",
        f"frameCount,int,{n_frames}",
        f"framesPerChunk,int,{FRAMES_PER_CHUNK}",
    ]
    return ("\n".join(rows) + "\n").encode()


def cam_norm_json(seed: int, subjects: list[int], takes_per_subject: int) -> bytes:
    """Camera normalisation: one range of recording numbers per subject (a recording session).

    ``{"key_indices": [first recording number of each range], "map": {"<key>": {"angle": deg,
    "offset_rl": mm, "offset_h": mm, "offset_d": mm}}}``; recording numbers count the takes in
    the order they are written (subject, task, take)."""
    keys, table = [], {}
    for i, subject in enumerate(subjects):
        rng = np.random.default_rng([seed, 4241, subject])
        key = i * takes_per_subject
        keys.append(key)
        table[str(key)] = {
            "angle": round(float(rng.uniform(28.0, 36.0)), 2),
            "offset_rl": round(float(rng.normal(0.0, 15.0)), 1),
            "offset_h": round(float(rng.uniform(790.0, 815.0)), 1),
            "offset_d": round(float(rng.uniform(1120.0, 1220.0)), 1),
        }
    return (json.dumps({"key_indices": keys, "map": table}, indent=2) + "\n").encode()


class ReleaseTake(Protocol):
    """What the writer needs of one take: a synthetic take, or a recording exported to the
    release format (the robot demonstrations of :mod:`tabletop_sim`)."""

    @property
    def key(self) -> str: ...  # "<subject>/<task>/<take>"
    @property
    def plan(self) -> Plan: ...  # scene and per-hand ground-truth segments
    @property
    def observation(self) -> Observation: ...  # detector output, millimetres
    @property
    def masks(self) -> np.ndarray: ...  # (T, N, N) uint16 relation masks, canonical order
    @property
    def ground_truth(self) -> GroundTruthChoice: ...


def write_take(sinks: dict[str, Sink], t: ReleaseTake) -> None:
    """Every file of one take into the open archives (the object-labelled ground truth only
    when its archive is among ``sinks``)."""
    derived = f"bimacs_derived_data/{t.key}"
    for i, body in enumerate(objects_frames(t.plan.scene, t.observation)):
        sinks[OBJECTS_ZIP].write(f"{derived}/3d_objects/frame_{i}.json", body)
    for i, body in enumerate(relation_frames(t.masks, t.observation)):
        sinks[RELATIONS_ZIP].write(f"{derived}/spatial_relations/frame_{i}.json", body)
    sinks[GT_ZIP].write(
        f"bimacs_rgbd_data_ground_truth/{t.key}.json", kit_json(t.plan, t.ground_truth)
    )
    if GT_OBJECTS_ZIP in sinks:
        sinks[GT_OBJECTS_ZIP].write(
            f"bimacs_rgbd_data_ground_truth_objects/{t.key}.json",
            objects_json(t.plan, t.ground_truth),
        )
    sinks[METADATA_ZIP].write(
        f"bimacs_rgbd_data/{t.key}/rgb/metadata.csv", metadata_csv(t.plan.fps, t.plan.n_frames)
    )


def release_archives(object_labels: bool = True) -> list[str]:
    """The archive names of a release, in writing order."""
    names = [OBJECTS_ZIP, RELATIONS_ZIP, GT_ZIP, METADATA_ZIP]
    if object_labels:
        names.insert(3, GT_OBJECTS_ZIP)
    return names


def write_release(
    out: Path,
    takes: Iterable[ReleaseTake],
    cam_norm: bytes,
    fmt: str = "zip",
    object_labels: bool = True,
) -> list[Path]:
    """Write ``takes`` (consumed in order) in the release format below ``out``, plus the
    ``cam_norm`` file (:func:`cam_norm_json`); returns the top-level files / folders written."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    sinks = {name: open_sink(out, name, fmt) for name in release_archives(object_labels)}
    try:
        for t in takes:
            write_take(sinks, t)
    finally:
        paths = [sink.close() for sink in sinks.values()]
    cam = out / CAM_NORM
    cam.write_bytes(cam_norm)
    return [*paths, cam]
