"""Reading a shard folder into flat arrays: every frame of every take stored once.

:class:`GraphStore` concatenates the takes along one global frame axis (``F`` frames in all)
and pads nodes to the largest take (``N`` = max nodes); a window is then a set of indices into
these arrays, so memory per training sample does not grow with H or P.

A read verifies first: every file it reads must have the sha256 that the build recorded in
``shards.json["report"]["sha256"]`` (folders built before checksums were recorded have none and
are read as they are); a changed file is a :class:`BimacsError` naming it, never arrays built
from changed bytes. ``shards.json`` itself must hold what the readers of a store rely on
(:func:`meta_problems`, :func:`split_problems`): else a :class:`BimacsError` naming it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, TypeGuard

import h5py
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from bimacs_pipeline.errors import BimacsError, FormatVersionError
from bimacs_pipeline.graphs.config import WindowSpec
from bimacs_pipeline.graphs.format import (
    HDF5_FILE,
    HDF5_TAKE_GROUP,
    META_FILE,
    PARQUET_DIR,
    SHARD_FORMAT_VERSION,
    ShardLayout,
    ShardMeta,
    rebuild_hint,
)
from bimacs_pipeline.io import inside, reading, sha256_file
from bimacs_pipeline.vocab import DEFAULT_VOCABULARY, TASKS


@dataclass
class GraphStore:
    """All frames of a shard folder. K takes, F frames, N padded nodes, G segments."""

    meta: ShardMeta
    take_offset: np.ndarray  # (K + 1,) first global frame of each take
    n_nodes: np.ndarray  # (K,)
    object_ids: np.ndarray  # (K, N) int64, -1 for padding nodes
    task_id: np.ndarray  # (K,)
    pos: np.ndarray  # (F, N, 3) float32, canonical metres
    valid: np.ndarray  # (F, N) bool
    edges: np.ndarray  # (F, N, N) uint16
    action: np.ndarray  # (F, 2) int64
    object_: np.ndarray  # (F, 2) int64
    target: np.ndarray  # (F, 2) int64
    future_action: np.ndarray  # (F, 2) int64
    future_object: np.ndarray  # (F, 2) int64
    segment: np.ndarray  # (F, 2) int64, global index into the seg_* arrays
    seg_offset: np.ndarray  # (K + 1,) first global segment of each take
    seg_hand: np.ndarray  # (G,)
    seg_start: np.ndarray  # (G,) frame within the take
    seg_action: np.ndarray  # (G,)
    seg_object: np.ndarray  # (G,)

    @property
    def n_takes(self) -> int:
        return len(self.n_nodes)

    @property
    def take_of_frame(self) -> np.ndarray:
        """(F,) take index of every global frame."""
        return np.repeat(np.arange(self.n_takes), np.diff(self.take_offset))

    def nbytes(self) -> int:
        return sum(v.nbytes for v in self.__dict__.values() if isinstance(v, np.ndarray))


def _assemble(meta: ShardMeta, per_take: list[dict[str, np.ndarray]]) -> GraphStore:
    K = len(per_take)
    T = np.array([len(d["action"]) for d in per_take])
    Nk = np.array([len(d["object_ids"]) for d in per_take])
    N = int(Nk.max()) if K else 0
    off = np.r_[0, np.cumsum(T)]
    F = int(off[-1])
    pos = np.zeros((F, N, 3), np.float32)
    valid = np.zeros((F, N), bool)
    edges = np.zeros((F, N, N), np.uint16)
    obj = np.full((K, N), -1, np.int64)
    for k, d in enumerate(per_take):  # a loop over takes, each a block copy
        a, b, n = off[k], off[k + 1], Nk[k]
        pos[a:b, :n] = d["pos"]
        valid[a:b, :n] = d["valid"]
        edges[a:b, :n, :n] = d["edges"]
        obj[k, :n] = d["object_ids"]
    G = np.array([len(d["seg_start"]) for d in per_take])
    seg_off = np.r_[0, np.cumsum(G)]

    def cat(key: str) -> np.ndarray:
        return np.concatenate([d[key] for d in per_take]).astype(np.int64)

    segment = cat("segment") + np.repeat(seg_off[:-1], T)[:, None]
    return GraphStore(
        meta=meta,
        take_offset=off,
        n_nodes=Nk,
        object_ids=obj,
        task_id=np.array([t["task_id"] for t in meta.takes], np.int64),
        pos=pos,
        valid=valid,
        edges=edges,
        action=cat("action"),
        object_=cat("object"),
        target=cat("target"),
        future_action=cat("future_action"),
        future_object=cat("future_object"),
        segment=segment,
        seg_offset=seg_off,
        seg_hand=cat("seg_hand"),
        seg_start=cat("seg_start"),
        seg_action=cat("seg_action"),
        seg_object=cat("seg_object"),
    )


def _read_hdf5(folder: Path, meta: ShardMeta) -> list[dict[str, np.ndarray]]:
    layout = ShardLayout(folder)
    out = []
    with h5py.File(layout.hdf5, "r") as f:
        v = f.attrs.get("format_version")
        if v != SHARD_FORMAT_VERSION:
            raise FormatVersionError(
                f"{layout.hdf5}: root attribute format_version {v}, shards.json and this toolkit "
                f"say {SHARD_FORMAT_VERSION}; {rebuild_hint(folder)}"
            )
        held: list[str] = []  # every take group of the file (a group holding an "action" array)
        f["takes"].visititems(lambda name, obj: held.append(name) if (
            isinstance(obj, h5py.Group) and "action" in obj) else None)  # fmt: skip
        _check_listed(layout.hdf5, folder, len(held), meta)
        for t in meta.takes:
            try:
                g = f[HDF5_TAKE_GROUP.format(take_id=t["take_id"])]
            except (KeyError, ValueError):  # no such group, or a name HDF5 cannot hold
                g = None
            if not isinstance(g, h5py.Group) or "action" not in g:
                raise BimacsError(f"{folder / META_FILE}: lists the take graph {t['take_id']!r}, "
                                  f"{layout.hdf5} holds none of that id; "
                                  f"{rebuild_hint(folder)}")  # fmt: skip
            out.append({k: g[k][()] for k in g if k != "instances"})
    return out


def _check_listed(file: Path, folder: Path, held: int, meta: ShardMeta) -> None:
    """Refuse a ``shards.json`` whose take list is not the shard files' (cut or extended after
    the build): the store would silently hold other takes than the files."""
    listed = len(meta.takes)
    if held != listed or len({t["take_id"] for t in meta.takes}) != listed:
        raise BimacsError(f"{folder / META_FILE}: lists {listed} take graphs, {file} holds "
                          f"{held} (or a take twice); {rebuild_hint(folder)}")  # fmt: skip


def read_table(folder: Path, table: str) -> pa.Table:
    """One table of the shard folder: its part files in order, as one Arrow table."""
    layout = ShardLayout(folder)
    parts = layout.parts(table)
    if not parts:
        raise BimacsError(
            f"{layout.table_dir(table)}: no part files ({layout.rel(layout.part(table))}); "
            + rebuild_hint(folder)
        )
    tables = []
    for p in parts:
        with reading(p, "Parquet table", rebuild_hint(folder)):
            tables.append(pq.read_table(p))
    return pa.concat_tables(tables)


def _read_parquet(folder: Path, meta: ShardMeta) -> list[dict[str, np.ndarray]]:
    takes = read_table(folder, "takes").to_pandas()
    table = ShardLayout(folder).table_dir("takes")
    _check_listed(table, folder, len(takes), meta)
    if takes["take_id"].tolist() != [t["take_id"] for t in meta.takes]:
        raise BimacsError(f"{folder / META_FILE}: its take graphs are not those of {table} (in "
                          f"order); {rebuild_hint(folder)}")  # fmt: skip
    frames = read_table(folder, "frames")
    nodes = read_table(folder, "nodes")
    edges = read_table(folder, "edges")
    segs = read_table(folder, "segments")

    def split(table, key="take_idx"):  # rows are sorted by take_idx: cut by counts
        col = table.column(key).to_numpy()
        cuts = np.searchsorted(col, np.arange(len(takes) + 1))
        return {name: table.column(name).to_numpy() for name in table.column_names}, cuts

    fr, fcut = split(frames)
    nd, ncut = split(nodes)
    ed, ecut = split(edges)
    sg, scut = split(segs)
    out = []
    for k, row in takes.iterrows():
        T, N = int(row["n_frames"]), int(row["n_nodes"])
        a, b = ncut[k], ncut[k + 1]
        pos = np.stack([nd["x"][a:b], nd["y"][a:b], nd["z"][a:b]], -1).reshape(T, N, 3)
        e = np.zeros((T, N, N), np.uint16)
        a2, b2 = ecut[k], ecut[k + 1]
        e[ed["frame"][a2:b2], ed["subject"][a2:b2], ed["object"][a2:b2]] = ed["relations"][a2:b2]
        f0, f1 = fcut[k], fcut[k + 1]
        s0, s1 = scut[k], scut[k + 1]
        d = {
            "pos": pos,
            "valid": nd["valid"][a:b].reshape(T, N),
            "edges": e,
            "object_ids": np.asarray(row["object_ids"], np.int16),
            "seg_hand": sg["hand"][s0:s1],
            "seg_start": sg["start"][s0:s1],
            "seg_end": sg["end"][s0:s1],
            "seg_action": sg["action"][s0:s1],
            "seg_object": sg["object"][s0:s1],
        }
        for name in ("action", "object", "target", "segment", "future_action", "future_object"):
            d[name] = np.stack([fr[f"{name}_left"][f0:f1], fr[f"{name}_right"][f0:f1]], -1)
        out.append(d)
    return out


def shard_problems(folder: Path, meta: ShardMeta, prefix: str | None = None) -> list[str]:
    """``file: problem`` for every recorded file (under ``prefix``, a name in the folder) that is
    missing or whose sha256 differs from ``shards.json``'s."""
    out = []
    for rel, want in meta.report.get("sha256", {}).items():
        if prefix is not None and not (rel == prefix or rel.startswith(prefix + "/")):
            continue
        path = folder / rel
        if not path.is_file():
            out.append(f"{path}: missing (recorded in shards.json)")
        elif sha256_file(path) != want:
            out.append(f"{path}: sha256 differs from the one recorded in shards.json")
    return out


def verify_shards(folder: Path, meta: ShardMeta, prefix: str | None = None) -> None:
    """:func:`shard_problems` as one :class:`BimacsError` (the first problem, and how many)."""
    problems = shard_problems(folder, meta, prefix)
    if problems:
        more = f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
        raise BimacsError(
            f"{problems[0]}{more}; the shards changed after they were built: rebuild with "
            "`bimacs build-graphs --force`"
        )


def _finite3(v: object) -> TypeGuard[list[float]]:
    """Whether ``v`` is a list of three finite numbers."""
    return (
        isinstance(v, list)
        and len(v) == 3
        and all(
            isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x) for x in v
        )
    )


def _standardiser_problem(d: object) -> bool:
    """Whether ``d`` is no standardisation (a mean and a std of three finite numbers, std > 0)."""
    if not isinstance(d, dict):
        return True
    mean, std = d.get("mean"), d.get("std")
    return not (_finite3(mean) and _finite3(std) and all(x > 0 for x in std))


def meta_problems(folder: Path, meta: ShardMeta) -> list[str]:
    """What of ``shards.json`` the readers of a store rely on and ``meta`` lacks: the toolkit's
    vocabulary, the window, the recorded files (``report.sha256``: names inside the folder, sha256
    strings), every take graph's ids and task. ``[]`` for metadata as the build writes it."""
    out: list[str] = []
    if meta.vocabulary != DEFAULT_VOCABULARY.to_dict():  # the tables' ids index this one
        out.append("vocabulary differs from this toolkit's (bimacs_pipeline/vocab.py)")
    if not isinstance(meta.window, WindowSpec):
        out.append(f"config.window {meta.config['window']!r} is not a window (H, S, P, n_past)")
    report = meta.report
    recorded = report.get("sha256", {}) if isinstance(report, dict) else None
    if not isinstance(recorded, dict):
        out.append("report.sha256 is not an object of file names and sha256 strings")
    else:
        for rel, digest in recorded.items():
            try:
                inside(folder, *rel.split("/"))
            except BimacsError:
                out.append(f"report.sha256: the file {rel!r} lies outside the shard folder")
            if not isinstance(digest, str):
                out.append(f"report.sha256: {rel!r} has no sha256 string")
    if not isinstance(meta.takes, list):
        return [*out, "takes is not a list"]
    for k, t in enumerate(meta.takes):
        if not isinstance(t, dict):
            out.append(f"takes[{k}] is not an object")
            continue
        for key in ("take_id", "source_take", "augmentation", "subject_key", "task"):
            if not isinstance(t.get(key), str):
                out.append(f"takes[{k}].{key} {t.get(key)!r} is not a string")
        task_id = t.get("task_id")
        if not isinstance(task_id, int) or isinstance(task_id, bool) or not (
                0 <= task_id < len(TASKS)):  # fmt: skip
            out.append(f"takes[{k}].task_id {task_id!r}: an integer from 0 to {len(TASKS) - 1}")
    return out


def split_problems(meta: ShardMeta) -> list[str]:
    """What of ``shards.json``'s split and standardisation the folds rely on and ``meta``
    lacks, once its take list has passed :func:`meta_problems` and matches the shard files: the
    split's subjects are the take graphs' subject keys, and each standardisation (all takes',
    each fold's) is a mean and a std of three finite numbers, std > 0."""
    out: list[str] = []
    split = meta.split
    subjects = split.get("subjects") if isinstance(split, dict) else None
    keys = sorted({t["subject_key"] for t in meta.takes})
    if subjects != keys:
        out.append(f"split.subjects {subjects!r} are not the take graphs' subject keys {keys}")
        subjects = []
    norm = meta.normalisation
    folds = norm.get("folds") if isinstance(norm, dict) else None
    if not isinstance(norm, dict) or _standardiser_problem(norm.get("all")):
        out.append("normalisation.all is not a mean and a std of 3 finite numbers (std > 0)")
    if not isinstance(folds, dict):
        out.append("normalisation.folds is not an object")
    else:
        out += [f"normalisation.folds.{s} is not a mean and a std of 3 finite numbers (std > 0)"
                for s, d in folds.items() if _standardiser_problem(d)]  # fmt: skip
        if len(subjects) > 1:  # every fold has training takes: each has its standardisation
            out += [f"normalisation.folds has no {s!r}" for s in subjects if s not in folds]
    return out


def read_store(
    folder: str | Path, fmt: Literal["hdf5", "parquet"] = "hdf5", verify: bool = True
) -> GraphStore:
    """Load a shard folder (either format: same content) into a :class:`GraphStore`; with
    ``verify`` the files read are checked against their recorded sha256 first."""
    folder = Path(folder)
    meta = ShardMeta.read(folder)
    _refuse(folder, meta_problems(folder, meta))
    if verify:
        verify_shards(folder, meta, HDF5_FILE if fmt == "hdf5" else PARQUET_DIR)
    per_take = _read_hdf5(folder, meta) if fmt == "hdf5" else _read_parquet(folder, meta)
    _refuse(folder, split_problems(meta))  # the take list is the files' by now
    return _assemble(meta, per_take)


def _refuse(folder: Path, problems: list[str]) -> None:
    """``problems`` of ``folder``'s ``shards.json`` as one :class:`BimacsError` (none: nothing)."""
    if problems:
        more = f" (and {len(problems) - 3} more)" if len(problems) > 3 else ""
        raise BimacsError(
            f"{folder / META_FILE}: {'; '.join(problems[:3])}{more}; {rebuild_hint(folder)}"
        )
