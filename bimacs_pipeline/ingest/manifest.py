"""The dataset manifest: ``DATASET_DIR/manifest.json``, the index of every ingested take.

It is rebuilt from the per-take ``take.json`` records after every ingest, so takes added by
several ingest runs into one folder all appear, and a crash mid-run never leaves a manifest that
lists a half-written take (``take.json`` is written last).
"""

from __future__ import annotations

import datetime as _dt
from dataclasses import dataclass
from pathlib import Path

import orjson

from bimacs_pipeline import __version__
from bimacs_pipeline.errors import FormatVersionError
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


def read_manifest(root: str | Path) -> Manifest:
    """Read ``root/manifest.json``; refuse a format version this code cannot read."""
    root = Path(root)
    path = root / MANIFEST
    try:
        data = orjson.loads(path.read_bytes())
    except FileNotFoundError:
        raise FormatVersionError(f"{path}: no manifest; run `bimacs ingest` first") from None
    except orjson.JSONDecodeError as e:
        raise FormatVersionError(f"{path}: not valid JSON ({e})") from None
    v = data.get("format_version")
    if v != INGEST_FORMAT_VERSION:
        raise FormatVersionError(
            f"{path}: ingest format version {v}, this toolkit reads "
            f"{INGEST_FORMAT_VERSION}; re-run `bimacs ingest`"
        )
    return Manifest(root, data)
