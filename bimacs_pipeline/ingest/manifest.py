"""The dataset manifest: ``DATASET_DIR/manifest.json``, the index of every ingested take.

It is rebuilt from the per-take ``take.json`` records after every ingest, so takes added by
several ingest runs into one folder all appear, and a crash mid-run never leaves a manifest that
lists a half-written take (``take.json`` is written last).
"""

from __future__ import annotations

import datetime as _dt
import math
from dataclasses import dataclass
from pathlib import Path

import orjson

from bimacs_pipeline import __version__
from bimacs_pipeline.errors import BimacsError, FormatVersionError, InputError
from bimacs_pipeline.io import atomic_write_json, inside
from bimacs_pipeline.schema import INGEST_FORMAT_VERSION
from bimacs_pipeline.vocab import DEFAULT_VOCABULARY

MANIFEST = "manifest.json"

CANONICAL_FRAME = {
    "unit": "m",
    "axes": "x to the right of the camera image, y up, z towards the camera (right-handed); "
    "the demonstrator faces +z, their right hand at smaller x",
    "box": "axis-aligned [x0, x1, y0, y1, z0, z1], min <= max",
}


def _take_records(out: Path) -> list[dict]:
    recs = []
    for p in sorted((out / "takes").glob("*/*/*/*/take.json")):
        try:
            rec = orjson.loads(p.read_bytes())
        except (OSError, orjson.JSONDecodeError):
            continue  # not written by ingest (which writes it atomically): never listed
        if not isinstance(rec, dict) or "take_id" not in rec or "n_frames" not in rec:
            continue
        rec["path"] = p.parent.relative_to(out).as_posix()
        recs.append(rec)
    return recs


def write_manifest(
    out: Path, failed: dict[str, str | None], cam_norm: list[tuple[str, object]]
) -> Path:
    """(Re)build the manifest from the take records under ``out``; ``failed``: take id -> error
    of the takes that failed in this run."""
    takes = [r for r in _take_records(out) if r["take_id"] not in failed]
    manifest = {
        "format_version": INGEST_FORMAT_VERSION,
        "kind": "bimacs-ingest",
        "toolkit_version": __version__,
        "written": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "canonical_frame": CANONICAL_FRAME,
        "vocabulary": DEFAULT_VOCABULARY.to_dict(),
        "n_takes": len(takes),
        "n_frames": sum(t["n_frames"] for t in takes),
        "takes": takes,
        "failed": [{"take_id": k, "error": e} for k, e in failed.items()],
        "cam_norm": [{"file": f, "content": c} for f, c in cam_norm],
    }
    path = out / MANIFEST
    atomic_write_json(path, manifest)
    return path


@dataclass(frozen=True)
class Manifest:
    """A read manifest (see :func:`read_manifest`)."""

    root: Path
    data: dict

    @property
    def takes(self) -> list[dict]:
        return self.data["takes"]

    def take_path(self, take: dict, table: str) -> Path:
        """The table's file; a path in the manifest that leads outside the dataset folder is a
        :class:`BimacsError`."""
        return inside(self.root, *take["path"].split("/"), take["files"][table]["path"])


#: the bounds of a take's record that every reader relies on (a larger value is refused before
#: anything is allocated for it)
MAX_FRAMES = 10_000_000  # frames of one take (about 93 hours at 30 fps)
MAX_FPS = 1000.0
MAX_INSTANCES = 256  # object instances of one take


def _record_problem(root: Path, path: str, rec: dict) -> str | None:
    """Why a take's record differs from its ``take.json`` (the manifest lists each take's
    ``take.json`` as ingest wrote it with its tables, plus its ``path``), or None when it is
    that record."""
    rel = f"{path}/take.json"
    try:
        own = orjson.loads(root.joinpath(*path.split("/"), "take.json").read_bytes())
    except OSError as e:
        return f"{rel}: {e.strerror or e}; re-run `bimacs ingest`"
    except orjson.JSONDecodeError:
        return f"{rel}: not valid JSON"
    if not isinstance(own, dict):
        return f"{rel}: not an object"
    keys = sorted({*own, *rec} - {"path"})
    differ = [k for k in keys if k not in own or k not in rec or own[k] != rec[k]]
    if differ:
        return (f"the record differs from {rel} (written with the take's tables) in "
                f"{', '.join(differ[:3])}; re-run `bimacs ingest`")  # fmt: skip
    return None


def manifest_problems(root: Path, data: object) -> list[str]:
    """What makes a manifest's structure unreadable for the commands that consume it: not an
    object, no list of takes, a take listed twice, a path that leaves the dataset folder, an
    fps, ``n_frames`` or instance count out of bounds, a take's record that is not its
    ``take.json``, a list of failed takes that is not one. ``[]`` for a readable one (the
    tables' contents are ``bimacs validate``'s)."""
    if not isinstance(data, dict):
        return [f"a JSON {type(data).__name__}, expected an object"]
    takes = data.get("takes")
    if not isinstance(takes, list):
        return ["'takes' is not a list"]
    out: list[str] = []
    failed = data.get("failed", [])
    if not isinstance(failed, list) or not all(
        isinstance(f, dict) and isinstance(f.get("take_id"), str) for f in failed
    ):
        out.append("'failed' is not a list of objects with a 'take_id' string")
    seen_ids: set[str] = set()
    seen_paths: set[str] = set()
    for i, t in enumerate(takes):
        if not isinstance(t, dict):
            out.append(f"takes[{i}] is not an object")
            continue
        name = t.get("take_id", f"takes[{i}]")
        if not isinstance(name, str):
            out.append(f"takes[{i}]: take_id {name!r} is not a string")
            name = f"takes[{i}]"
        path, files = t.get("path"), t.get("files")
        if not isinstance(path, str) or not isinstance(files, dict):
            out.append(f"{name}: no 'path' string and 'files' object")
            continue
        if name in seen_ids or path in seen_paths:
            out.append(f"{name}: listed twice")
        seen_ids.add(name)
        seen_paths.add(path)
        try:
            inside(root, *path.split("/"))
            for f in files.values():
                inside(root, *path.split("/"), str(f.get("path", "")) if isinstance(f, dict)
                       else "")  # fmt: skip
        except BimacsError:
            out.append(f"{name}: path {path!r} or one of its files lies outside the dataset")
            path = None
        fps, n, inst = t.get("fps"), t.get("n_frames"), t.get("instances")
        if not isinstance(fps, int | float) or not (math.isfinite(fps) and 0 < fps <= MAX_FPS):
            out.append(f"{name}: fps {fps!r}, expected a number > 0 and at most {MAX_FPS:g}")
        if not isinstance(n, int) or isinstance(n, bool) or not 1 <= n <= MAX_FRAMES:
            out.append(f"{name}: n_frames {n!r}, expected an integer from 1 to {MAX_FRAMES}")
        if not isinstance(inst, list) or len(inst) > MAX_INSTANCES:
            out.append(f"{name}: instances is not a list of at most {MAX_INSTANCES} names")
        if path is not None and (problem := _record_problem(root, path, t)) is not None:
            out.append(f"{name}: {problem}")
    return out


def read_manifest(root: str | Path) -> Manifest:
    """Read ``root/manifest.json``; refuse a format version this code cannot read, and a
    structure no command can consume (:func:`manifest_problems`, all named in one error)."""
    root = Path(root)
    path = root / MANIFEST
    try:
        data = orjson.loads(path.read_bytes())
    except FileNotFoundError:
        raise FormatVersionError(f"{path}: no manifest; run `bimacs ingest` first") from None
    except orjson.JSONDecodeError as e:
        raise FormatVersionError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(data, dict):
        raise InputError(f"{path}: a JSON {type(data).__name__}, expected an object")
    v = data.get("format_version")
    if v != INGEST_FORMAT_VERSION:
        raise FormatVersionError(
            f"{path}: ingest format version {v}, this toolkit reads "
            f"{INGEST_FORMAT_VERSION}; re-run `bimacs ingest`"
        )
    problems = manifest_problems(root, data)
    if problems:
        more = f" (and {len(problems) - 3} more)" if len(problems) > 3 else ""
        raise InputError(f"{path}: {'; '.join(problems[:3])}{more}")
    return Manifest(root, data)
