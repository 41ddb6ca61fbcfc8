"""A minimal, independent reader of the real Bimacs-layout archives, for tests and benchmarks.

Streams a ``.tar.xz`` once and turns every take into padded arrays in list order (index i of
frame t is the i-th entry of ``3d_objects/frame_t.json``; duplicate entries stay separate).
Deliberately separate from the package's loaders so that it can check them.
"""

from __future__ import annotations

import json
import re
import tarfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

try:
    import orjson

    _loads = orjson.loads
except ImportError:  # pragma: no cover - orjson is optional
    _loads = json.loads

from bimacs_pipeline.relations import BOX_AXES
from bimacs_pipeline.vocab import RELATION_ID

#: The real recordings, relative to the repository: ``../shared/data/real``.
REAL_DIR = Path(__file__).resolve().parents[1].parent / "shared/data/real"
ARCHIVES = ("ours_zed_cooking.tar.xz", "optitrack_cooking.tar.xz")
_FRAME = re.compile(r"frame_(\d+)\.json$")


@dataclass
class RawTake:
    """One take as padded arrays in list order, plus the published relation triples."""

    name: str  # "<archive>/<subject>/<task>/<take>"
    boxes: np.ndarray  # (T, N, 6) float64, NaN padding
    past_boxes: np.ndarray  # (T, N, 6) float64, NaN padding
    valid: np.ndarray  # (T, N) bool, False for padding
    instance_names: list[list[str]]  # per frame, in list order
    rel_frame: np.ndarray  # (R,) int64: the published triples
    rel_subject: np.ndarray
    rel_object: np.ndarray
    rel_relation: np.ndarray  # relation ids


def _box(d: dict[str, float]) -> list[float]:
    return [float(d[k]) for k in BOX_AXES]


def _take_arrays(name: str, objects: dict[int, list], relations: dict[int, list]) -> RawTake:
    frames = sorted(objects)
    if frames != list(range(len(frames))):
        raise ValueError(f"{name}: frames are not contiguous from 0")
    if sorted(relations) != frames:
        raise ValueError(f"{name}: relation frames differ from object frames")
    T, N = len(frames), max(len(v) for v in objects.values())
    boxes = np.full((T, N, 6), np.nan)
    past = np.full((T, N, 6), np.nan)
    valid = np.zeros((T, N), dtype=bool)
    names: list[list[str]] = []
    for t in frames:
        objs = objects[t]
        if objs:
            boxes[t, : len(objs)] = [_box(o["bounding_box"]) for o in objs]
            past[t, : len(objs)] = [
                _box(o["past_bounding_box"]) if o.get("past_bounding_box") else [np.nan] * 6
                for o in objs
            ]
        valid[t, : len(objs)] = True
        names.append([o.get("instance_name", "") for o in objs])
    rows = [
        (t, r["subject_index"], r["object_index"], RELATION_ID[r["relation_name"]])
        for t in frames
        for r in relations[t]
    ]
    trip = np.array(rows, dtype=np.int64).reshape(-1, 4)
    return RawTake(name, boxes, past, valid, names, *trip.T)


def read_archive(path: Path) -> list[RawTake]:
    """All takes of one archive, sorted by name; the archive is streamed once."""
    objects: dict[str, dict[int, list]] = {}
    relations: dict[str, dict[int, list]] = {}
    with tarfile.open(path, "r:xz") as tf:
        for member in tf:
            m = _FRAME.search(member.name)
            if not member.isfile() or m is None:
                continue
            parts = member.name.split("/")
            kind = parts[-2]
            if kind not in ("3d_objects", "spatial_relations"):
                continue
            key = "/".join([path.name, *parts[-5:-2]])  # archive/subject/task/take
            f = tf.extractfile(member)
            assert f is not None
            target = objects if kind == "3d_objects" else relations
            target.setdefault(key, {})[int(m.group(1))] = _loads(f.read())
    return [_take_arrays(k, objects[k], relations.get(k, {})) for k in sorted(objects)]


def read_real(real_dir: Path = REAL_DIR) -> list[RawTake]:
    """Every take of every real archive that exists under ``real_dir``."""
    return [t for a in ARCHIVES if (real_dir / a).exists() for t in read_archive(real_dir / a)]


def reference_frame(
    boxes: list[list[float] | None], past: list[list[float] | None], zeta: float = 0.5
) -> set[tuple[int, int, str]]:
    """Section 3 of the formats doc, literally: one frame, a Python loop over pairs.

    ``boxes[i]`` / ``past[i]`` are ``[x0, x1, y0, y1, z0, z1]`` or None (absent). Returns
    ``(subject, object, relation name)`` triples, compatible mode (the published writer).
    """
    out: set[tuple[int, int, str]] = set()

    def overlap(a: list[float], b: list[float]) -> bool:
        return all(a[2 * k] <= b[2 * k + 1] and b[2 * k] <= a[2 * k + 1] for k in range(3))

    def centre(a: list[float]) -> list[float]:
        return [(a[2 * k] + a[2 * k + 1]) / 2 for k in range(3)]

    def dist(p: list[float], q: list[float]) -> float:
        return sum((x - y) ** 2 for x, y in zip(p, q, strict=True)) ** 0.5

    for s in range(len(boxes)):
        for o in range(s + 1, len(boxes)):
            a, b = boxes[s], boxes[o]
            if a is None or b is None:
                continue

            def add(forward: str, backward: str, s: int = s, o: int = o) -> None:
                out.add((s, o, forward))
                out.add((o, s, backward))

            contact = overlap(a, b)
            if contact:
                add("contact", "contact")
            for k, (lo_name, hi_name) in enumerate(
                [("left of", "right of"), ("below", "above"), ("behind of", "in front of")]
            ):
                if a[2 * k + 1] < b[2 * k]:
                    add(lo_name, hi_name)
                if a[2 * k] > b[2 * k + 1]:
                    add(hi_name, lo_name)
            if (b[0] < a[0] and a[1] < b[1] and b[4] < a[4] and a[5] < b[5]
                    and b[2] < a[2] <= b[3]):  # fmt: skip
                add("inside", "surround")
            pa, pb = past[s], past[o]
            if pa is None or pb is None:
                continue
            past_contact = overlap(pa, pb)
            if contact and past_contact:
                n_still = sum(
                    dist(centre(x), centre(px)) < zeta / 2 for x, px in ((a, pa), (b, pb))
                )
                name = ["halting together", "fixed moving together", "moving together"][n_still]
                add(name, name)
            elif not contact and not past_contact:
                delta = dist(centre(a), centre(b)) - dist(centre(pa), centre(pb))
                if delta < -zeta:
                    add("getting close", "getting close")
                elif delta > zeta:
                    add("moving apart", "moving apart")
                else:
                    add("stable", "stable")
    return out
