"""Validation of a shard folder (``shards.json``, ``parquet/<table>/``, ``graphs.h5``).

Checked:

* ``shards.json``: readable, the shard format version, this toolkit's vocabulary;
* each table of :data:`bimacs_pipeline.graphs.format.TABLES`: its dataset folder
  ``parquet/<table>/`` holds part files, each readable and of the declared schema; every file
  the build recorded in ``report.sha256`` is present with that sha256;
* the tables against each other and against ``shards.json``: ``takes`` lists the take graphs of
  ``shards.json`` in order with their frame and node counts; ``frames`` has each take's frames
  0..T-1 in order; ``nodes`` T x N rows per take with nodes below N; ``edges`` only ordered pairs
  of distinct nodes of the take, frames below T and non-zero masks; ``segments`` lie inside
  their take and the frames' segment indices point at a segment of the same hand; labels lie in
  the vocabulary;
* ``graphs.h5`` where the build wrote it: the root's attributes (``format.hdf5_root_attrs``),
  a group per take with every array of ``format.HDF5_ARRAYS`` in its dtype, and positions,
  validity, relation masks and actions equal to the Parquet tables (the two formats hold the
  same content).
"""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pyarrow as pa

from bimacs_pipeline.errors import FormatVersionError
from bimacs_pipeline.graphs.format import (
    HDF5_ARRAYS,
    HDF5_FILE,
    HDF5_TAKE_GROUP,
    META_FILE,
    PARQUET_DIR,
    PARQUET_TABLE_DIR,
    TABLES,
    ShardLayout,
    ShardMeta,
    hdf5_root_attrs,
)
from bimacs_pipeline.inspect.problems import (
    Validation,
    check_sha256,
    column,
    out_of_range,
    read_table,
)
from bimacs_pipeline.vocab import ACTIONS, DEFAULT_VOCABULARY, OBJECTS

_TAKE_KEYS = ("take_id", "n_frames", "n_nodes")
#: each table's dataset folder, relative to the shard folder (how problems name it)
_REL = {name: PARQUET_TABLE_DIR.format(table=name) for name in TABLES}


def _cuts(t: pa.Table, K: int) -> tuple[np.ndarray, bool]:
    """Row offsets (K + 1,) of each take's rows, and whether take_idx is sorted."""
    k = column(t, "take_idx")
    return np.searchsorted(k, np.arange(K + 1)), bool(np.all(np.diff(k) >= 0))


def _sorted_rows(v: Validation, rel: str, t: pa.Table, K: int
                 ) -> tuple[np.ndarray, np.ndarray] | None:  # fmt: skip
    """Row offsets (K + 1,) and each row's take (rows,) of a table with any number of rows per
    take; None (reported) when take_idx is not sorted."""
    cuts, ordered = _cuts(t, K)
    if not ordered:
        v.add(rel, "rows are not sorted by take_idx")
        return None
    return cuts, np.repeat(np.arange(K), np.diff(cuts))


def _per_take_counts(v: Validation, rel: str, t: pa.Table, want: np.ndarray) -> np.ndarray | None:
    """Row offsets when every take has ``want[k]`` rows (in take_idx order), else None."""
    cuts, ordered = _cuts(t, len(want))
    if not ordered:
        v.add(rel, "rows are not sorted by take_idx")
        return None
    if (p := out_of_range(column(t, "take_idx"), 0, len(want))) is not None:
        v.add(rel, f"take_idx: {p}")
    got = np.diff(cuts)
    bad = np.flatnonzero(got != want)
    if len(bad):
        v.add(
            rel,
            f"{len(bad)} take(s) with another row count than shards.json implies "
            f"(first: take_idx {bad[0]}: {got[bad[0]]} rows, expected {want[bad[0]]})",
        )
        return None
    return cuts


def _consistency(v: Validation, meta: ShardMeta, t: dict[str, pa.Table]) -> dict | None:
    """Cross-table checks; returns the arrays the HDF5 comparison needs."""
    takes = t["takes"]
    K = len(meta.takes)
    if takes.num_rows != K:
        v.add(_REL["takes"], f"{takes.num_rows} rows, shards.json lists {K} takes")
        return None
    if not np.array_equal(column(takes, "take_idx"), np.arange(K)):
        v.add(_REL["takes"], "take_idx is not 0..K-1 in order")
    rows = takes.to_pylist()
    for k, (row, want) in enumerate(zip(rows, meta.takes)):
        for key in _TAKE_KEYS:
            if row[key] != want[key]:
                v.add(
                    _REL["takes"],
                    f"take_idx {k}: {key} {row[key]!r}, shards.json says {want[key]!r}",
                )
        if len(row["instances"]) != row["n_nodes"] or len(row["object_ids"]) != row["n_nodes"]:
            v.add(_REL["takes"], f"take_idx {k}: instances/object_ids are not n_nodes")
    T = column(takes, "n_frames").astype(np.int64)
    N = column(takes, "n_nodes").astype(np.int64)
    out: dict = {"T": T, "N": N}

    rel = _REL["frames"]
    if (fcut := _per_take_counts(v, rel, t["frames"], T)) is not None:
        fr = t["frames"]
        local = np.arange(fr.num_rows) - np.repeat(fcut[:-1], T)
        if not np.array_equal(column(fr, "frame"), local):
            v.add(rel, "frame is not 0..T-1 in order within each take")
        for hand in ("left", "right"):
            for c, hi in (
                ("action", len(ACTIONS)),
                ("future_action", len(ACTIONS)),
                ("object", len(OBJECTS) + 1),
                ("future_object", len(OBJECTS) + 1),
            ):
                if (p := out_of_range(column(fr, f"{c}_{hand}"), -1, hi)) is not None:
                    v.add(rel, f"{c}_{hand}: {p}")
        out["fcut"] = fcut

    rel = _REL["nodes"]
    if (ncut := _per_take_counts(v, rel, t["nodes"], T * N)) is not None:
        node = column(t["nodes"], "node")
        if np.any(node >= np.repeat(N, T * N)) or np.any(node < 0):
            v.add(rel, "node index beyond the take's n_nodes")
        out["ncut"] = ncut

    rel = _REL["edges"]
    ed = t["edges"]
    if (rows := _sorted_rows(v, rel, ed, K)) is not None:
        ecut, k = rows
        f, s, o = column(ed, "frame"), column(ed, "subject"), column(ed, "object")
        if np.any(f >= T[k]) or np.any(f < 0):
            v.add(rel, "frame beyond the take's n_frames")
        if np.any((s >= N[k]) | (o >= N[k]) | (s < 0) | (o < 0)):
            v.add(rel, "subject/object beyond the take's n_nodes")
        if np.any(s == o):
            v.add(rel, f"{int(np.sum(s == o))} self edge(s) (subject == object)")
        if np.any(column(ed, "relations") == 0):
            v.add(rel, "edges with an empty relation mask (absent pairs are not stored)")
        out["ecut"] = ecut

    rel = _REL["segments"]
    sg = t["segments"]
    if (rows := _sorted_rows(v, rel, sg, K)) is not None:
        scut, k = rows
        start, end, hand = column(sg, "start"), column(sg, "end"), column(sg, "hand")
        if np.any((start < 0) | (end <= start) | (end > T[k])):
            v.add(rel, "segments that are empty or outside their take's frames")
        if (p := out_of_range(hand, 0, 2)) is not None:
            v.add(rel, f"hand: {p}")
        if (p := out_of_range(column(sg, "action"), -1, len(ACTIONS))) is not None:
            v.add(rel, f"action: {p}")
        if "fcut" in out and not np.any((hand < 0) | (hand > 1)):
            fr = t["frames"]
            kf = np.repeat(np.arange(K), T)
            G = np.diff(scut)
            for h, name in enumerate(("left", "right")):
                seg = column(fr, f"segment_{name}").astype(np.int64)
                ok = (seg >= 0) & (seg < G[kf])  # (F,) inside the take's segment table
                if len(hand):  # ... and that segment is this hand's
                    ok &= hand[np.where(ok, seg + scut[:-1][kf], 0)] == h
                if not np.all(ok):
                    v.add(
                        _REL["frames"],
                        f"segment_{name}: {int(np.sum(~ok))} frame(s) "
                        f"not pointing at a {name}-hand segment of their take",
                    )
    return out


def _hdf5_root(v: Validation, f: h5py.File, meta: ShardMeta) -> None:
    """The root attributes must be what the build writes for these takes."""
    want = hdf5_root_attrs([t["take_id"] for t in meta.takes])
    for key, val in want.items():
        if key not in f.attrs:
            v.add(HDF5_FILE, f"root attribute {key} missing")
            continue
        got = f.attrs[key]
        got = [str(x) for x in got] if isinstance(val, list) else got
        got = got.decode() if isinstance(got, bytes) else got
        if got != val:
            v.add(HDF5_FILE, f"root attribute {key} is {got!r}, expected {val!r}")


def _hdf5(v: Validation, root: Path, meta: ShardMeta, t: dict[str, pa.Table], idx: dict) -> None:
    """Compare graphs.h5's root attributes and every take group with the Parquet tables."""
    try:
        f = h5py.File(root / HDF5_FILE, "r")
    except OSError as e:
        v.add(HDF5_FILE, f"unreadable HDF5 ({e})")
        return
    with f:
        _hdf5_root(v, f, meta)
        nodes, edges, frames = t["nodes"], t["edges"], t["frames"]
        x, y, z = (column(nodes, c) for c in "xyz")
        valid = column(nodes, "valid")
        act = np.stack([column(frames, "action_left"), column(frames, "action_right")], -1)
        for k, rec in enumerate(meta.takes):
            group = HDF5_TAKE_GROUP.format(take_id=rec["take_id"])
            where = f"{HDF5_FILE}:/{group}"
            g = f.get(group)
            if g is None:
                v.add(HDF5_FILE, f"no group /{group}")
                continue
            wrong = [
                f"{a.name} ({'missing' if a.name not in g else g[a.name].dtype})"
                for a in HDF5_ARRAYS
                if a.name not in g or (a.dtype != "str" and g[a.name].dtype != np.dtype(a.dtype))
            ]
            if wrong:
                v.add(where, f"arrays missing or of another dtype than format.HDF5_ARRAYS: "
                             f"{', '.join(wrong)}")  # fmt: skip
                continue
            Tk, Nk = int(idx["T"][k]), int(idx["N"][k])
            try:
                pos, val, e, a = g["pos"][()], g["valid"][()], g["edges"][()], g["action"][()]
            except (KeyError, OSError) as err:
                v.add(where, f"unreadable ({err})")
                continue
            if pos.shape != (Tk, Nk, 3) or e.shape != (Tk, Nk, Nk) or a.shape != (Tk, 2):
                v.add(
                    where,
                    f"shapes pos {pos.shape}, edges {e.shape}, action {a.shape} do not "
                    f"fit T={Tk}, N={Nk}",
                )
                continue
            differs = []
            if "ncut" in idx:
                n0, n1 = idx["ncut"][k], idx["ncut"][k + 1]
                xyz = np.stack([x[n0:n1], y[n0:n1], z[n0:n1]], -1).reshape(Tk, Nk, 3)
                if not np.array_equal(xyz, pos):
                    differs.append("pos")
                if not np.array_equal(valid[n0:n1].reshape(Tk, Nk), val):
                    differs.append("valid")
            if "ecut" in idx:
                e0, e1 = idx["ecut"][k], idx["ecut"][k + 1]
                dense = np.zeros((Tk, Nk, Nk), np.uint16)
                dense[
                    column(edges, "frame")[e0:e1],
                    column(edges, "subject")[e0:e1],
                    column(edges, "object")[e0:e1],
                ] = column(edges, "relations")[e0:e1]
                if not np.array_equal(dense, e):
                    differs.append("edges")
            if "fcut" in idx and not np.array_equal(act[idx["fcut"][k] : idx["fcut"][k + 1]], a):
                differs.append("action")
            if differs:
                v.add(where, f"{', '.join(differs)} differ from {PARQUET_DIR}/")


def _read_dataset(v: Validation, layout: ShardLayout, name: str, schema: pa.Schema
                  ) -> pa.Table | None:  # fmt: skip
    """A table's part files, each read and checked against its schema, as one table; None
    (reported) when the folder has none or any part is unusable."""
    parts = layout.parts(name)
    if not parts:
        v.add(_REL[name], f"table missing (no {PARQUET_DIR}/{name}/part-*.parquet)")
        return None
    read = [read_table(v, layout.root, layout.rel(p), schema) for p in parts]
    if any(t is None for t in read):
        return None
    return pa.concat_tables(read)  # type: ignore[arg-type]


def validate_shards(root: str | Path) -> Validation:
    """Every problem of a shard folder; see the module docstring."""
    root = Path(root)
    v = Validation(root, "shards")
    try:
        meta = ShardMeta.read(root)
    except FormatVersionError as e:
        v.add(META_FILE, str(e).split(": ", 1)[-1])
        return v
    except (TypeError, ValueError) as e:  # not JSON, or fields that are not ShardMeta's
        v.add(META_FILE, f"not a shard metadata file ({e})")
        return v
    if meta.vocabulary != DEFAULT_VOCABULARY.to_dict():
        v.add(META_FILE, "vocabulary differs from this toolkit's (bimacs_pipeline/vocab.py)")
    v.count("takes", len(meta.takes))
    sums: dict[str, str] = meta.report.get("sha256", {})
    layout = ShardLayout(root)
    for rel, want in sums.items():
        if (root / rel).exists():
            check_sha256(v, root, rel, want, "shards.json's report.sha256")
        else:
            v.add(rel, "missing (shards.json records a checksum for it)")
    tables = {}
    if "parquet" in meta.formats:
        for name, schema in TABLES.items():
            tables[name] = _read_dataset(v, layout, name, schema)
    idx = None
    if tables and all(x is not None for x in tables.values()):
        idx = _consistency(v, meta, tables)  # type: ignore[arg-type]
    if "hdf5" in meta.formats:
        if not (root / HDF5_FILE).exists():
            if HDF5_FILE not in sums:
                v.add(HDF5_FILE, "missing (shards.json lists the hdf5 format)")
        elif idx is not None:
            _hdf5(v, root, meta, tables, idx)  # type: ignore[arg-type]
    return v
