"""The documented shard reads of ``docs/reading-shards.md``, run and checked against
``read_store``: each ``<!-- read: NAME -->`` block is executed with ``SHARDS`` set, and
:data:`CHECKS` compares what it read with the toolkit's own arrays."""

from __future__ import annotations

import re
from collections.abc import Callable
from itertools import pairwise
from pathlib import Path

import numpy as np

from bimacs_pipeline.graphs.store import GraphStore
from tests.conftest import REPO

DOC = REPO / "docs" / "reading-shards.md"
_BLOCK = re.compile(r"<!-- read: (?P<name>[\w.]+) -->\s*```python\n(?P<code>.*?)```", re.S)


def doc_reads() -> dict[str, str]:
    """Reader name -> the code of its block, in document order."""
    return {m["name"]: m["code"] for m in _BLOCK.finditer(DOC.read_text())}


def run_read(name: str, shards: Path) -> dict:
    """Execute the named block; returns its variables."""
    ns: dict = {"SHARDS": str(shards)}
    exec(compile(doc_reads()[name], f"{DOC}:{name}", "exec"), ns)  # the documented code as is
    return ns


def _take0(st: GraphStore) -> tuple[slice, int]:
    return slice(int(st.take_offset[0]), int(st.take_offset[1])), int(st.n_nodes[0])


def _pandas(ns: dict, st: GraphStore) -> None:
    assert ns["takes"]["take_id"].tolist() == [t["take_id"] for t in st.meta.takes]
    f, n = _take0(st)
    nodes = ns["nodes"].sort_values(["frame", "node"])
    assert set(nodes["take_idx"]) == {0}
    xyz = nodes[["x", "y", "z"]].to_numpy().reshape(-1, n, 3)
    np.testing.assert_array_equal(xyz, st.pos[f, :n])


def _polars(ns: dict, st: GraphStore) -> None:
    e = ns["edges"]
    f, n = _take0(st)
    dense = np.zeros_like(st.edges[f, :n, :n])
    dense[e["frame"].to_numpy(), e["subject"].to_numpy(), e["object"].to_numpy()] = e[
        "relations"
    ].to_numpy()
    assert e["take_idx"].unique().to_list() == [0] and len(e) > 0
    np.testing.assert_array_equal(dense, st.edges[f, :n, :n])


def _duckdb(ns: dict, st: GraphStore) -> None:
    df = ns["per_take"]
    want = [int(np.count_nonzero(st.edges[a:b])) for a, b in pairwise(st.take_offset)]
    assert df["take_idx"].tolist() == list(range(st.n_takes))
    assert df["n_edges"].tolist() == want


def _pyarrow(ns: dict, st: GraphStore) -> None:
    t = ns["labels"]
    f, _ = _take0(st)
    assert t.column_names == ["take_idx", "frame", "action_left", "action_right"]
    got = np.stack([t["action_left"].to_numpy(), t["action_right"].to_numpy()], -1)
    np.testing.assert_array_equal(got, st.action[f])
    np.testing.assert_array_equal(t["frame"].to_numpy(), np.arange(f.stop - f.start))


def _h5py(ns: dict, st: GraphStore) -> None:
    f, n = _take0(st)
    assert ns["take_id"] == st.meta.takes[0]["take_id"]
    np.testing.assert_array_equal(ns["pos"], st.pos[f, :n])
    assert ns["instances"] == st.meta.takes[0]["instances"]
    assert ns["arrays"]["pos"] == ("float32", "T,N,3")
    assert ns["arrays"]["edges"] == ("uint16", "T,N,N")


def _datasets(ns: dict, st: GraphStore) -> None:
    ds = ns["segments"]
    assert len(ds) == len(st.seg_start)
    np.testing.assert_array_equal(np.asarray(ds["start"]), st.seg_start)
    np.testing.assert_array_equal(np.asarray(ds["action"]), st.seg_action)
    takes = np.asarray(ds["take_idx"])
    np.testing.assert_array_equal(np.bincount(takes, minlength=st.n_takes), np.diff(st.seg_offset))


#: reader name -> the check of what its block read
CHECKS: dict[str, Callable[[dict, GraphStore], None]] = {
    "pandas": _pandas,
    "polars": _polars,
    "duckdb": _duckdb,
    "pyarrow.dataset": _pyarrow,
    "h5py": _h5py,
    "datasets": _datasets,
}
