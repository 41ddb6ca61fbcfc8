"""``bimacs export-lerobot``: an ingested dataset in the LeRobot dataset format v3.0.

The layout (LeRobot ``codebase_version`` "v3.0"; no videos: the Bimacs derived data has none)::

    OUT/
      meta/info.json                              format version, fps, features, paths, totals
      meta/stats.json                             per feature min, max, mean, std, count
      meta/tasks.parquet                          task string (the index) -> task_index
      meta/episodes/chunk-000/file-000.parquet    one row per episode (= take)
      meta/bimacs.json                            the vocabulary and where the export came from
      data/chunk-000/file-000.parquet             one row per frame of every episode

Choices:

* **one episode per take**, in manifest order; the episode row also carries ``take_id``,
  ``subject`` and the take's ``instances`` in slot order, so that each slot can be named;
* **objects as slots**: every take's instances (hands included) fill slots ``0..N-1`` in the
  take's instance order, padded to the dataset's largest take ``N``. ``observation.boxes``
  is ``(N * 6,)`` canonical metres ``[x0, x1, y0, y1, z0, z1]`` per slot (0 where masked),
  ``observation.box_mask`` ``(N,)`` true where the slot's box is valid in the frame,
  ``observation.object_ids`` ``(N,)`` the slot's object id (``vocab.OBJECTS``, -1 padding),
  ``observation.relations`` ``(N * N,)`` the 16-bit relation mask of each ordered slot pair
  (row-major, subject first; bit r = ``vocab.RELATIONS[r]``). Features are flat vectors, as
  LeRobot's own state vectors are; ``names`` say what each entry is;
* **labels**: ``label.action``, ``label.object`` (target object id) and ``label.target_slot``,
  each ``(2,)`` for (left hand, right hand), -1 where unlabelled / none. LeRobot's ``action``
  key (a robot command) is not invented for human demonstrations;
* **tasks**: the vocabulary's task names (``task_1_k_cooking``), ``task_index`` numbering the
  tasks present in vocabulary order;
* **one fps**: a LeRobot dataset has one frame rate. Takes at another rate are resampled to
  ``fps`` (``bimacs_pipeline.preprocess.resample``: boxes interpolated, labels of the frame
  whose interval holds the new time) and their relations recomputed with the build's relation
  settings; without ``fps`` a dataset of mixed rates is refused with the rates it holds;
* **stats**: over all frames; for the boxes over valid slots only (padding would pull the
  means to 0). Data files hold whole episodes and start a new file past 100 MB.

Everything is written under a temporary folder beside ``OUT`` and moved into place at the end.
"""

from __future__ import annotations

import math
import os
import re
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import orjson
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from bimacs_pipeline.errors import BimacsError, InputError
from bimacs_pipeline.graphs.config import GraphConfig
from bimacs_pipeline.graphs.take_graph import relation_masks
from bimacs_pipeline.ingest.manifest import read_manifest
from bimacs_pipeline.ingest.takearrays import TakeArrays, load_take
from bimacs_pipeline.io import naming_target
from bimacs_pipeline.preprocess import ResampleConfig, resample
from bimacs_pipeline.vocab import DEFAULT_VOCABULARY, HANDS, TASK_ID

CODEBASE_VERSION = "v3.0"
#: the highest ``--fps`` accepted: a resampled take holds fps x duration frames
MAX_FPS = 1000.0
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
CHUNKS_SIZE = 1000  # files per chunk folder
DATA_FILES_SIZE_MB = 100
BOX = ("x0", "x1", "y0", "y1", "z0", "z1")
_PA = {"float32": pa.float32(), "int64": pa.int64(), "int32": pa.int32(), "bool": pa.bool_()}


@dataclass
class ExportResult:
    out: Path
    episodes: int
    frames: int
    slots: int
    fps: float
    resampled: list[str]  # take ids brought to ``fps``
    info: dict


def features(N: int) -> dict[str, dict]:
    """The ``info.json`` features for ``N`` object slots."""
    slots = [f"slot{n}" for n in range(N)]
    hands = list(HANDS)

    def f(dtype: str, shape: int, names: list[str] | None) -> dict:
        return {"dtype": dtype, "shape": [shape], "names": names}

    return {
        "observation.boxes": f("float32", N * 6, [f"{s}.{a}" for s in slots for a in BOX]),
        "observation.box_mask": f("bool", N, slots),
        "observation.object_ids": f("int64", N, slots),
        "observation.relations": f("int32", N * N, [f"{s}->{o}" for s in slots for o in slots]),
        "label.action": f("int64", 2, hands),
        "label.object": f("int64", 2, hands),
        "label.target_slot": f("int64", 2, hands),
        "timestamp": f("float32", 1, None),
        "frame_index": f("int64", 1, None),
        "episode_index": f("int64", 1, None),
        "index": f("int64", 1, None),
        "task_index": f("int64", 1, None),
    }


def episode_arrays(take: TakeArrays, N: int, episode: int, first: int, task: int) -> dict:
    """One take's frames as the feature arrays (rows = frames), slots padded to ``N``."""
    T, n = take.n_frames, take.n_nodes
    boxes = np.zeros((T, N, 6), np.float32)
    boxes[:, :n] = np.where(take.valid[..., None], take.boxes, 0.0)
    mask = np.zeros((T, N), bool)
    mask[:, :n] = take.valid
    ids = np.full((T, N), -1, np.int64)
    ids[:, :n] = take.object_ids
    rel = np.zeros((T, N, N), np.int32)
    rel[:, :n, :n], _ = relation_masks(take, GraphConfig())
    frames = np.arange(T, dtype=np.int64)
    return {
        "observation.boxes": boxes.reshape(T, N * 6),
        "observation.box_mask": mask,
        "observation.object_ids": ids,
        "observation.relations": rel.reshape(T, N * N),
        "label.action": take.action.astype(np.int64),
        "label.object": take.object_.astype(np.int64),
        "label.target_slot": take.target.astype(np.int64),
        "timestamp": (frames / take.fps).astype(np.float32),
        "frame_index": frames,
        "episode_index": np.full(T, episode, np.int64),
        "index": first + frames,
        "task_index": np.full(T, task, np.int64),
    }


def _arrow(cols: dict[str, np.ndarray], feats: dict[str, dict]) -> pa.Table:
    """Feature arrays -> a table; vectors as fixed-size lists (LeRobot's fixed-length sequences)."""
    out = {}
    for name, arr in cols.items():
        typ = _PA[feats[name]["dtype"]]
        if arr.ndim == 1:
            out[name] = pa.array(arr, typ)
        else:
            flat = pa.array(arr.reshape(-1), typ)
            out[name] = pa.FixedSizeListArray.from_arrays(flat, arr.shape[1])
    return pa.table(out)


def moments(x: np.ndarray, valid: np.ndarray | None = None) -> dict[str, list]:
    """Per column of (F, D) ``x``: min, max, mean, std, count (over ``valid`` entries only)."""
    x = x.astype(np.float64).reshape(len(x), -1)
    m = np.ones_like(x, bool) if valid is None else valid.reshape(x.shape)
    count = m.sum(axis=0)
    safe = np.maximum(count, 1)
    mean = np.where(m, x, 0.0).sum(axis=0) / safe
    var = np.where(m, (x - mean) ** 2, 0.0).sum(axis=0) / safe
    lo = np.where(count > 0, np.where(m, x, np.inf).min(axis=0, initial=np.inf), 0.0)
    hi = np.where(count > 0, np.where(m, x, -np.inf).max(axis=0, initial=-np.inf), 0.0)
    return {
        "min": lo.tolist(),
        "max": hi.tolist(),
        "mean": mean.tolist(),
        "std": np.sqrt(var).tolist(),
        "count": count.tolist(),
    }


def feature_stats(cols: dict[str, np.ndarray]) -> dict[str, dict]:
    """:func:`moments` of every feature; boxes over their valid slots."""
    box_valid = np.repeat(cols["observation.box_mask"], 6, axis=1)
    return {
        name: moments(arr, box_valid if name == "observation.boxes" else None)
        for name, arr in cols.items()
    }


def _load(dataset: Path, fps: float | None) -> tuple[list[TakeArrays], float, list[str]]:
    manifest = read_manifest(dataset)
    if not manifest.takes:
        raise BimacsError(f"{dataset}: the manifest lists no takes")
    takes = [load_take(manifest, rec) for rec in manifest.takes]
    rates = sorted({t.fps for t in takes})
    if fps is None:
        if len(rates) > 1:
            counts = ", ".join(f"{r:g} fps: {sum(t.fps == r for t in takes)}" for r in rates)
            raise BimacsError(
                f"{dataset}: takes at several frame rates ({counts}); a LeRobot dataset has "
                "one: pass --fps to resample the others to it"
            )
        fps = rates[0]
    resampled = [t.take_id for t in takes if t.fps != fps]
    cfg = ResampleConfig(target_fps=fps)
    return [resample(t, cfg) if t.fps != fps else t for t in takes], fps, resampled


def _write_parquet(path: Path, table: pa.Table) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path, compression="zstd")


#: the files an export writes, relative to its folder (what :func:`foreign_files` accepts)
_EXPORT_FILE = re.compile(
    r"meta/(info|stats|bimacs)\.json|meta/tasks\.parquet"
    r"|(meta/episodes|data)/chunk-\d{3}/file-\d{3}\.parquet"
)


def foreign_files(out: Path) -> list[str]:
    """What in ``out`` an export did not write: ``[]`` for a finished export of this format
    (its ``meta/info.json`` of this codebase version and its ``meta/bimacs.json`` marker,
    every other file one of its layout's), else the paths (relative) that make it foreign."""
    info, marker = out / "meta" / "info.json", out / "meta" / "bimacs.json"
    if not info.is_file() or not marker.is_file():
        return [p.relative_to(out).as_posix() for p in sorted(out.iterdir())][:3] or ["(empty)"]
    try:
        version = orjson.loads(info.read_bytes()).get("codebase_version")
    except (orjson.JSONDecodeError, AttributeError):
        version = None
    if version != CODEBASE_VERSION:
        return ["meta/info.json (not a LeRobot v3.0 export of bimacs)"]
    files = (p for p in sorted(out.rglob("*")) if not p.is_dir() or p.is_symlink())
    return [r for r in (p.relative_to(out).as_posix() for p in files)
            if not _EXPORT_FILE.fullmatch(r)]  # fmt: skip


def export_lerobot(
    dataset: str | Path,
    out: str | Path,
    fps: float | None = None,
    on_progress: Callable[[int, int, str], None] | None = None,
    force: bool = False,
) -> ExportResult:
    """Write ``dataset`` (an ingested dataset folder) to ``out`` in the LeRobot v3.0 layout.

    ``out`` must be absent or empty; a finished export there (:func:`foreign_files` finds
    nothing else in it) is replaced with ``force`` only, and any other folder never: the new
    export is written beside it and renamed into place, so nothing it did not write is lost."""
    dataset, out = Path(dataset), Path(out)
    if fps is not None and not (math.isfinite(fps) and 0 < fps <= MAX_FPS):  # before any read
        raise InputError(f"--fps {fps:g}: a frame rate must be > 0 and at most {MAX_FPS:g}")
    if out.is_symlink() or (out.exists() and not out.is_dir()):
        raise InputError(f"{out}: exists and is not a folder; give an empty or new folder")
    if out.is_dir() and any(out.iterdir()):
        foreign = foreign_files(out)
        if foreign:
            raise InputError(f"{out}: exists and is not a LeRobot export of bimacs (it holds "
                             f"{', '.join(foreign[:3])}); give an empty or new folder")  # fmt: skip
        if not force:
            raise InputError(f"{out}: holds a LeRobot export already; --force replaces it")
    takes, fps, resampled = _load(dataset, fps)
    N = max(t.n_nodes for t in takes)
    feats = features(N)
    tasks = sorted({t.task for t in takes}, key=lambda t: TASK_ID.get(t, len(TASK_ID)))
    task_index = {t: i for i, t in enumerate(tasks)}
    tmp = out.parent / f".{out.name}.export-{os.getpid()}"
    old = out.parent / f".{out.name}.old-{os.getpid()}"
    with naming_target(out, tmp, old):  # an error names the export, not its temporary
        shutil.rmtree(tmp, ignore_errors=True)
        try:
            episodes, file_cols, all_cols = [], [], []
            chunk = file = first = file_bytes = 0

            def flush() -> None:
                nonlocal file_bytes
                table = pa.concat_tables([_arrow(c, feats) for c in file_cols])
                _write_parquet(tmp / DATA_PATH.format(chunk_index=chunk, file_index=file), table)
                file_cols.clear()
                file_bytes = 0

            for k, take in enumerate(takes):
                cols = episode_arrays(take, N, k, first, task_index[take.task])
                nbytes = sum(a.nbytes for a in cols.values())
                if file_cols and file_bytes + nbytes > DATA_FILES_SIZE_MB * 1e6:
                    flush()
                    file += 1
                    chunk, file = (chunk + 1, 0) if file == CHUNKS_SIZE else (chunk, file)
                file_cols.append(cols)
                all_cols.append(cols)
                file_bytes += nbytes
                T = take.n_frames
                row = {
                    "episode_index": k,
                    "tasks": [take.task],
                    "length": T,
                    "data/chunk_index": chunk,
                    "data/file_index": file,
                    "dataset_from_index": first,
                    "dataset_to_index": first + T,
                    "meta/episodes/chunk_index": 0,
                    "meta/episodes/file_index": 0,
                    "take_id": take.take_id,
                    "subject": f"{take.dataset}/{take.subject}",
                    "instances": list(take.instances),
                }
                for name, st in feature_stats(cols).items():
                    for key, val in st.items():
                        row[f"stats/{name}/{key}"] = val
                episodes.append(row)
                first += T
                if on_progress:
                    on_progress(k + 1, len(takes), take.take_id)
            if file_cols:
                flush()
            _write_parquet(tmp / EPISODES_PATH.format(chunk_index=0, file_index=0),
                           pa.Table.from_pylist(episodes))  # fmt: skip
            tasks_df = pd.DataFrame({"task_index": list(range(len(tasks)))}, index=pd.Index(tasks))
            tasks_df.index.name = "task"
            (tmp / "meta").mkdir(parents=True, exist_ok=True)
            tasks_df.to_parquet(tmp / "meta" / "tasks.parquet")
            merged = {name: np.concatenate([c[name] for c in all_cols]) for name in feats}
            info = {
                "codebase_version": CODEBASE_VERSION,
                "robot_type": "human_bimanual",
                "total_episodes": len(takes),
                "total_frames": first,
                "total_tasks": len(tasks),
                "chunks_size": CHUNKS_SIZE,
                "data_files_size_in_mb": DATA_FILES_SIZE_MB,
                "video_files_size_in_mb": 200,
                "fps": fps,
                "splits": {"train": f"0:{len(takes)}"},
                "data_path": DATA_PATH,
                "video_path": None,
                "features": feats,
            }
            dump = {"option": orjson.OPT_INDENT_2 | orjson.OPT_SERIALIZE_NUMPY}
            (tmp / "meta" / "info.json").write_bytes(orjson.dumps(info, **dump))
            (tmp / "meta" / "stats.json").write_bytes(orjson.dumps(feature_stats(merged), **dump))
            bimacs = {
                "source": str(dataset),
                "vocabulary": DEFAULT_VOCABULARY.to_dict(),
                "slots": N,
                "resampled": resampled,
                "task_ids": {t: TASK_ID.get(t) for t in tasks},
            }
            (tmp / "meta" / "bimacs.json").write_bytes(orjson.dumps(bimacs, **dump))
            if out.exists():
                os.replace(out, old)
                os.replace(tmp, out)
                shutil.rmtree(old)
            else:
                out.parent.mkdir(parents=True, exist_ok=True)
                os.replace(tmp, out)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    return ExportResult(out, len(takes), first, N, fps, resampled, info)
