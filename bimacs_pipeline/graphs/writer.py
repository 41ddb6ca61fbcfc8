"""Writing take graphs into a shard folder (Parquet and HDF5), atomically.

Everything is written under temporary names and renamed into place when the whole build has
succeeded; ``shards.json`` is written last. The temporary folder carries the builder's process id
(``.building-<pid>``), so that the next build removes what a killed one left (``build.py``).
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import h5py
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from bimacs_pipeline.graphs.format import HDF5_FILE, PARQUET_DIR, TABLES
from bimacs_pipeline.graphs.take_graph import TakeGraph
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


class ShardWriter:
    """Streams take graphs into ``<out>/graphs.parquet/*.parquet`` and ``<out>/graphs.h5``."""

    def __init__(self, out: Path, formats: tuple[str, ...] = ("parquet", "hdf5")) -> None:
        self.out = out
        self.formats = formats
        self._tmp = out / f".building-{os.getpid()}"
        shutil.rmtree(self._tmp, ignore_errors=True)
        (self._tmp / PARQUET_DIR).mkdir(parents=True)
        self._pq: dict[str, pq.ParquetWriter] = {}
        self._h5 = h5py.File(self._tmp / HDF5_FILE, "w") if "hdf5" in formats else None
        self.n = 0

    def add(self, g: TakeGraph) -> int:
        """Append one take graph; returns its take_idx."""
        k = self.n
        if "parquet" in self.formats:
            for name, table in _tables(g, k).items():
                if name not in self._pq:
                    self._pq[name] = pq.ParquetWriter(
                        self._tmp / PARQUET_DIR / f"{name}.parquet",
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
            grp = self._h5.create_group(f"takes/{g.take_id}")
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
            for name, arr in (
                ("pos", g.pos),
                ("valid", g.valid),
                ("edges", g.edges),
                *_label_arrays(g),
                ("object_ids", g.object_ids),
                ("seg_hand", g.seg_hand),
                ("seg_start", g.seg_start),
                ("seg_end", g.seg_end),
                ("seg_action", g.seg_action),
                ("seg_object", g.seg_object),
            ):
                grp.create_dataset(name, data=arr, **(opts if arr.size > 1024 else {}))
            grp.create_dataset(
                "instances", data=np.array(g.instances, dtype=object), dtype=h5py.string_dtype()
            )
        self.n += 1
        return k

    def close(self, commit: bool = True) -> list[Path]:
        """Finish the files; with ``commit`` move them into place (replacing older shards)."""
        for w in self._pq.values():
            w.close()
        if self._h5 is not None:
            self._h5.close()
        if not commit:
            shutil.rmtree(self._tmp, ignore_errors=True)
            return []
        written = []
        for name in (PARQUET_DIR, HDF5_FILE):
            src = self._tmp / name
            if name == HDF5_FILE and self._h5 is None:
                continue
            dst = self.out / name
            if dst.is_dir():
                old = self.out / f".old-{os.getpid()}-{name}"
                os.replace(dst, old)
                os.replace(src, dst)
                shutil.rmtree(old)
            else:
                os.replace(src, dst)
            written.append(dst)
        shutil.rmtree(self._tmp, ignore_errors=True)
        return written
