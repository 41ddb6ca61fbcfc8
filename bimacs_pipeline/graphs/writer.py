"""Writing take graphs into a shard folder (Parquet and HDF5), atomically.

Everything is written under temporary names and renamed into place when the whole build has
succeeded; ``shards.json`` is written last. The paths are :class:`~bimacs_pipeline.graphs.format.
ShardLayout`'s: each table its own dataset folder ``parquet/<table>/`` (one part file, one row
group per take), ``graphs.h5`` with the arrays of ``format.HDF5_ARRAYS`` and a self-describing
root (``format.hdf5_root_attrs``). A commit also removes what the folder held that the new
build does not describe: a format-2 ``graphs.parquet/`` and the files of a format not built.
The temporary folder carries the builder's process id (``.building-<pid>``), so that the next
build removes what a killed one left (``build.py``).
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import h5py
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from bimacs_pipeline.graphs.format import (
    HDF5_ARRAYS,
    HDF5_FILE,
    HDF5_TAKE_GROUP,
    LEGACY_PARQUET_DIR,
    PARQUET_DIR,
    TABLES,
    ShardLayout,
    hdf5_root_attrs,
)
from bimacs_pipeline.graphs.take_graph import TakeGraph
from bimacs_pipeline.io import naming_target
from bimacs_pipeline.vocab import TASK_ID

HANDS_COL = ("left", "right")


def _label_arrays(g: TakeGraph) -> list[tuple[str, np.ndarray]]:
    """The per-frame, per-hand (T, 2) label arrays under their shard names."""
    return [("action", g.action), ("object", g.object_), ("target", g.target),
            ("segment", g.segment), ("future_action", g.future_action),
            ("future_object", g.future_object)]  # fmt: skip


def _tables(g: TakeGraph, k: int) -> dict[str, pa.Table]:
    T, N = g.n_frames, g.n_nodes
    frames = np.arange(T, dtype=np.int32)
    frame_cols = {"take_idx": np.full(T, k, np.int32), "frame": frames}
    for name, arr in _label_arrays(g):
        for h, hand in enumerate(HANDS_COL):
            frame_cols[f"{name}_{hand}"] = arr[:, h]
    s, o = np.nonzero(~np.eye(N, dtype=bool))  # ordered pairs s != o
    rel = g.edges[:, s, o]  # (T, N*(N-1))
    ef, ep = np.nonzero(rel)
    return {
        "takes": pa.table({
            "take_idx": [k], "take_id": [g.take_id], "source_take": [g.source_take],
            "augmentation": [g.augmentation], "dataset": [g.dataset], "subject": [g.subject],
            "task": [g.task], "task_id": [TASK_ID[g.task]], "fps": [g.fps], "n_frames": [T],
            "n_nodes": [N], "instances": [g.instances], "object_ids": [g.object_ids.tolist()],
        }, schema=TABLES["takes"]),
        "frames": pa.table(frame_cols, schema=TABLES["frames"]),
        "nodes": pa.table({
            "take_idx": np.full(T * N, k, np.int32),
            "frame": np.repeat(frames, N),
            "node": np.tile(np.arange(N, dtype=np.int16), T),
            "x": g.pos[..., 0].ravel(), "y": g.pos[..., 1].ravel(), "z": g.pos[..., 2].ravel(),
            "valid": g.valid.ravel(),
        }, schema=TABLES["nodes"]),
        "edges": pa.table({
            "take_idx": np.full(len(ef), k, np.int32), "frame": ef.astype(np.int32),
            "subject": s[ep].astype(np.int16), "object": o[ep].astype(np.int16),
            "relations": rel[ef, ep],
        }, schema=TABLES["edges"]),
        "segments": pa.table({
            "take_idx": np.full(len(g.seg_start), k, np.int32),
            "segment": np.arange(len(g.seg_start), dtype=np.int32), "hand": g.seg_hand,
            "start": g.seg_start, "end": g.seg_end, "action": g.seg_action,
            "object": g.seg_object,
        }, schema=TABLES["segments"]),
    }  # fmt: skip


def _hdf5_arrays(g: TakeGraph) -> dict[str, np.ndarray]:
    """The take's arrays under the names of ``format.HDF5_ARRAYS``."""
    arrays = {"pos": g.pos, "valid": g.valid, "edges": g.edges, **dict(_label_arrays(g)),
              "object_ids": g.object_ids, "seg_hand": g.seg_hand, "seg_start": g.seg_start,
              "seg_end": g.seg_end, "seg_action": g.seg_action, "seg_object": g.seg_object,
              "instances": np.array(g.instances, dtype=object)}  # fmt: skip
    return {a.name: arrays[a.name] for a in HDF5_ARRAYS}


class ShardWriter:
    """Streams take graphs into ``<out>/parquet/<table>/part-00000.parquet`` and
    ``<out>/graphs.h5``. An ``OSError`` names the file in ``out``, not its temporary copy."""

    def __init__(self, out: Path, formats: tuple[str, ...] = ("parquet", "hdf5")) -> None:
        self.out = out
        self.formats = formats
        self._tmp = out / f".building-{os.getpid()}"
        with naming_target(self.out, self._tmp):
            shutil.rmtree(self._tmp, ignore_errors=True)
            self._tmp.mkdir(parents=True)
            self._layout = ShardLayout(self._tmp)
            self._pq: dict[str, pq.ParquetWriter] = {}
            self._h5 = h5py.File(self._layout.hdf5, "w") if "hdf5" in formats else None
        self._take_ids: list[str] = []
        self.n = 0

    def add(self, g: TakeGraph) -> int:
        """Append one take graph; returns its take_idx."""
        with naming_target(self.out, self._tmp):
            return self._add(g)

    def _add(self, g: TakeGraph) -> int:
        k = self.n
        if "parquet" in self.formats:
            for name, table in _tables(g, k).items():
                if name not in self._pq:
                    path = self._layout.part(name, 0)
                    path.parent.mkdir(parents=True)
                    self._pq[name] = pq.ParquetWriter(
                        path,
                        TABLES[name],
                        compression="zstd",
                        use_dictionary=[
                            "take_id",
                            "source_take",
                            "augmentation",
                            "dataset",
                            "subject",
                            "task",
                        ],
                        write_statistics=["take_idx", "frame"],
                    )
                self._pq[name].write_table(table)  # one row group per take
        if self._h5 is not None:
            grp = self._h5.create_group(HDF5_TAKE_GROUP.format(take_id=g.take_id))
            grp.attrs.update(
                take_idx=k,
                source_take=g.source_take,
                augmentation=g.augmentation,
                dataset=g.dataset,
                subject=g.subject,
                task=g.task,
                fps=g.fps,
            )
            opts = {"compression": "gzip", "compression_opts": 1, "shuffle": True}
            for name, arr in _hdf5_arrays(g).items():
                if arr.dtype == object:  # the instance names
                    grp.create_dataset(name, data=arr, dtype=h5py.string_dtype())
                else:
                    grp.create_dataset(name, data=arr, **(opts if arr.size > 1024 else {}))
        self._take_ids.append(g.take_id)
        self.n += 1
        return k

    def close(self, commit: bool = True) -> list[Path]:
        """Finish the files; with ``commit`` move them into place (replacing older shards) and
        remove the outputs the new build does not describe."""
        with naming_target(self.out, self._tmp):
            return self._close(commit)

    def _close(self, commit: bool) -> list[Path]:
        for w in self._pq.values():
            w.close()
        if self._h5 is not None:
            self._h5.attrs.update(hdf5_root_attrs(self._take_ids))
            self._h5.close()
        if not commit:
            shutil.rmtree(self._tmp, ignore_errors=True)
            return []
        written = []
        built = {PARQUET_DIR: "parquet" in self.formats, HDF5_FILE: self._h5 is not None}
        for name, is_built in built.items():
            src, dst = self._tmp / name, self.out / name
            if is_built:
                _replace(src, dst, self.out / f".old-{os.getpid()}-{name}")
                written.append(dst)
            else:
                _remove(dst)
        _remove(self.out / LEGACY_PARQUET_DIR)
        shutil.rmtree(self._tmp, ignore_errors=True)
        return written


def _replace(src: Path, dst: Path, old: Path) -> None:
    """Move ``src`` to ``dst``; a folder at ``dst`` is first renamed to ``old`` (a rename cannot
    replace a non-empty folder) and removed after."""
    with naming_target(dst, old):
        if dst.is_dir():
            os.replace(dst, old)
            os.replace(src, dst)
            shutil.rmtree(old)
        else:
            os.replace(src, dst)


def _remove(path: Path) -> None:
    if path.is_dir():
        shutil.rmtree(path)
    elif path.exists():
        path.unlink()
