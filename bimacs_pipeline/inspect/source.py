"""One view of a take, whether it comes from an ingested dataset or from a shard folder.

``bimacs stats`` and ``bimacs show`` work on both kinds of folder. They need the same few arrays
per take, so both readers produce a :class:`TakeView`:

* from an ingested dataset (``manifest.json``): the take as ingested
  (:func:`~bimacs_pipeline.ingest.takearrays.load_take`): boxes, the files' relations, labels,
  the quirks found at ingest;
* from a shard folder (``shards.json``): the take graph as the model sees it, after
  preprocessing and augmentation (``#mirror`` copies are takes of their own); node positions are
  box centres, so there are no box extents (``boxes is None``), and the quirks are the build's
  per-stage notes of the recording.

The folder kind is told by its metadata file; anything else is an error naming both.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from bimacs_pipeline.errors import BimacsError
from bimacs_pipeline.graphs.format import META_FILE, ShardMeta
from bimacs_pipeline.graphs.store import GraphStore, read_store
from bimacs_pipeline.ingest.manifest import MANIFEST, Manifest, read_manifest
from bimacs_pipeline.ingest.takearrays import load_take
from bimacs_pipeline.vocab import OBJECT_ID

FolderKind = Literal["dataset", "shards"]


@dataclass
class TakeView:
    """A take's arrays for inspection. T frames, N instances (nodes), hands (left, right)."""

    take_id: str
    dataset: str
    subject: str
    task: str
    take: str
    augmentation: str  # "" for a recording, e.g. "mirror" for a shard's augmented copy
    fps: float
    instances: list[str]  # (N,)
    object_ids: np.ndarray  # (N,) int64 vocab.OBJECTS id
    centres: np.ndarray  # (T, N, 3) float64 canonical metres, NaN where not valid
    boxes: np.ndarray | None  # (T, N, 6) float64 [x0, x1, y0, y1, z0, z1], None for shards
    valid: np.ndarray  # (T, N) bool
    relations: np.ndarray  # (T, N, N) uint16 masks, bit r = vocab.RELATIONS[r]
    action: np.ndarray  # (T, 2) int64, -1 = unlabelled
    object_: np.ndarray  # (T, 2) int64 target object id, -1 = none
    target: np.ndarray  # (T, 2) int64 target node, -1 = none
    quirks: list[str] = field(default_factory=list)
    #: shards only: the model's window, the frames of the history (H frames every S) and of the
    #: prediction targets (P steps every future stride) relative to the current frame
    history_offsets: np.ndarray | None = None  # (H,) e.g. -90, -80, ..., 0
    future_offsets: np.ndarray | None = None  # (P,) e.g. 10, 20, ..., 100

    @property
    def n_frames(self) -> int:
        return self.valid.shape[0]

    @property
    def n_nodes(self) -> int:
        return self.valid.shape[1]

    @property
    def subject_key(self) -> str:
        return f"{self.dataset}/{self.subject}"

    def hand_nodes(self) -> np.ndarray:
        """(2,) node of the left and the right hand, -1 where the take has none."""
        out = np.full(2, -1)
        for h, hand in enumerate(("left_hand", "right_hand")):
            idx = np.flatnonzero(self.object_ids == OBJECT_ID[hand])
            if len(idx):
                out[h] = idx[0]
        return out


def folder_kind(folder: str | Path) -> FolderKind:
    """``dataset`` (has ``manifest.json``) or ``shards`` (has ``shards.json``)."""
    folder = Path(folder)
    if (folder / MANIFEST).exists():
        return "dataset"
    if (folder / META_FILE).exists():
        return "shards"
    raise BimacsError(
        f"{folder}: neither an ingested dataset ({MANIFEST}) nor a shard folder ({META_FILE}); "
        "run `bimacs ingest` or `bimacs build-graphs` first"
    )


def _take_name(take_id: str) -> str:
    return take_id.split("#", 1)[0].rsplit("/", 1)[-1]


class DatasetReader:
    """Takes of an ingested dataset, read one at a time."""

    kind: FolderKind = "dataset"

    def __init__(self, root: Path) -> None:
        self.root = root
        self.manifest: Manifest = read_manifest(root)
        self._records = {t["take_id"]: t for t in self.manifest.takes}

    @property
    def take_ids(self) -> list[str]:
        return list(self._records)

    def load(self, take_id: str) -> TakeView:
        rec = self._records[resolve_take(self, take_id)]
        t = load_take(self.manifest, rec)
        return TakeView(
            take_id=t.take_id,
            dataset=t.dataset,
            subject=t.subject,
            task=t.task,
            take=rec["take"],
            augmentation="",
            fps=t.fps,
            instances=list(t.instances),
            object_ids=t.object_ids,
            centres=t.centres(),
            boxes=t.boxes,
            valid=t.valid,
            relations=t.relations
            if t.relations is not None
            else np.zeros((t.n_frames, t.n_nodes, t.n_nodes), np.uint16),
            action=t.action,
            object_=t.object_,
            target=t.target,
            quirks=list(rec.get("quirks", [])),
        )


class ShardReader:
    """Take graphs of a shard folder (read once, as a :class:`GraphStore`)."""

    kind: FolderKind = "shards"

    def __init__(self, root: Path) -> None:
        self.root = root
        self.meta = ShardMeta.read(root)
        fmt = "hdf5" if "hdf5" in self.meta.formats else "parquet"
        self.store: GraphStore = read_store(root, fmt)  # type: ignore[arg-type]
        self._index = {t["take_id"]: k for k, t in enumerate(self.meta.takes)}
        self._notes = {t["take_id"]: t["history"] for t in self.meta.report.get("takes", [])}
        w = self.meta.window
        self._history = -w.S * np.arange(w.H - 1, -1, -1)
        self._future = w.stride * np.arange(1, w.P + 1)

    @property
    def take_ids(self) -> list[str]:
        return list(self._index)

    def load(self, take_id: str) -> TakeView:
        k = self._index[resolve_take(self, take_id)]
        s, t = self.store, self.meta.takes[k]
        a, b, n = s.take_offset[k], s.take_offset[k + 1], int(s.n_nodes[k])
        valid = s.valid[a:b, :n]
        return TakeView(
            take_id=t["take_id"],
            dataset=t["dataset"],
            subject=t["subject"],
            task=t["task"],
            take=_take_name(t["take_id"]),
            augmentation=t["augmentation"],
            fps=float(t["fps"]),
            instances=list(t["instances"]),
            object_ids=s.object_ids[k, :n].copy(),
            centres=np.where(valid[..., None], s.pos[a:b, :n], np.nan).astype(np.float64),
            boxes=None,
            valid=valid,
            relations=s.edges[a:b, :n, :n],
            action=s.action[a:b],
            object_=s.object_[a:b],
            target=s.target[a:b],
            quirks=[f"build: {h}" for h in self._notes.get(t["source_take"], [])],
            history_offsets=self._history,
            future_offsets=self._future,
        )


Reader = DatasetReader | ShardReader


def open_folder(folder: str | Path) -> Reader:
    """A reader for an ingested dataset or a shard folder (see :func:`folder_kind`)."""
    folder = Path(folder)
    return DatasetReader(folder) if folder_kind(folder) == "dataset" else ShardReader(folder)


def resolve_take(reader: Reader, take: str) -> str:
    """The take id ``take`` names: the full id, or a suffix of exactly one id
    (``subject_2/task_1_k_cooking/take_0``). Otherwise an error that lists the takes."""
    ids = reader.take_ids
    if take in ids:
        return take
    hits = [t for t in ids if t.endswith("/" + take.lstrip("/"))]
    if len(hits) == 1:
        return hits[0]
    what = "is ambiguous" if hits else "is not a take"
    listed = hits or ids
    more = f" ... and {len(listed) - 40} more" if len(listed) > 40 else ""
    raise BimacsError(
        f"{take!r} {what} of the {reader.kind} {reader.root} ({len(ids)} takes): "
        + ", ".join(listed[:40])
        + more
    )
