"""Property-based: any mutation of a built shard set's ``shards.json`` is either read
(:func:`~bimacs_pipeline.graphs.read_store`, both formats, and ``taskgraph baselines``) or
refused with one :class:`BimacsError` line naming ``shards.json`` (exit code 2); never another
exception, never an internal error (exit code 3), never a slow failure or a large allocation.

Mutations: any value (types, NaN, infinity, huge and negative numbers, strings, lists, objects)
at any key path, a deleted key, an extra key; a recorded file (``report.sha256``) renamed to a
hostile path (``../x``, absolute, NUL); a take graph listed twice. Each file is written both as
the standard library writes JSON (``NaN`` literals, integers beyond 64 bits) and as orjson does
(NaN as null). Every case that once failed stays an ``@example``. The examples are
derandomised (the same on every run, so that a failure reproduces); a wider search is the same
test with a larger :data:`MAX_EXAMPLES`.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path

import orjson
import pytest
from hypothesis import example, given
from hypothesis import strategies as st
from typer.testing import CliRunner

from bimacs_pipeline.errors import BimacsError
from bimacs_pipeline.graphs import GraphStore, read_store
from bimacs_taskgraph_cli.taskgraph import app
from tests._synth import synth_shards
from tests.properties._shared import budget_start, derandomised, examples, key_paths, within_budget

MAX_EXAMPLES = examples(60)  # PROPERTY_EXAMPLES=N: a wider search, the same test
SETTINGS = derandomised(MAX_EXAMPLES)
MAX_SECONDS = 20.0  # per read: a refusal is a check, a read of two short takes a second
MAX_RSS_GROWTH_KIB = 500_000


class _Shards(tuple):
    """(shard folder, its shards.json, the file's key paths)."""

    def __repr__(self) -> str:  # hypothesis prints the arguments of a failing case
        return f"<synthetic shards {self[0]}>"


@pytest.fixture(scope="module")
def shards(tmp_path_factory: pytest.TempPathFactory) -> _Shards:
    sh = synth_shards(tmp_path_factory.mktemp("sprop"), 2, 1, 5)
    meta = orjson.loads((sh / "shards.json").read_bytes())
    return _Shards((sh, meta, key_paths(meta)))



VALUES = st.one_of(
    st.none(), st.booleans(),
    st.integers(min_value=-(2**70), max_value=2**70),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0, 1, -1, 2, 3, 4, 16, 10**7, 10**12, 1e308, -1e308, 0.5, 1e-300, "",
                     "x", "nan", "synth/subject_1", "synth/subject_9", "task_1_k_cooking",
                     "mirror", [], {}, [0.0, 0.0, 0.0], [1e-9, 0.0, 1.0], ["synth/subject_1"],
                     {"mean": [0.0, 0.0, 0.0], "std": [1.0, 1.0, 1.0]}]),
    st.text(max_size=6),
    st.lists(st.integers(-3, 3), max_size=4),
    st.dictionaries(st.text(max_size=3), st.integers(-2, 2), max_size=2),
)  # fmt: skip
NAMES = st.one_of(
    st.sampled_from(["../x", "/abs", "/etc/hostname", "..", ".", "", "a\0b", "parquet",
                     "parquet/../graphs.h5", "../sh/graphs.h5", "shards.json", "x" * 300]),
    st.text(max_size=20),
)  # fmt: skip
KINDS = ["set", "delete", "extra", "sha256_path", "duplicate"]
#: (kind, which key path / take / file, value, hostile name, written by the standard library)
MUTATION = st.tuples(st.sampled_from(KINDS), st.integers(0, 10**6), VALUES, NAMES,
                     st.booleans())  # fmt: skip


def _mutated(meta: dict, paths: list[tuple], mutation: tuple) -> dict:
    kind, i, value, name, _ = mutation
    e = orjson.loads(orjson.dumps(meta))
    if kind == "sha256_path":
        recorded = e["report"]["sha256"]
        key = sorted(recorded)[i % len(recorded)]
        recorded[name] = recorded.pop(key)
    elif kind == "duplicate":
        e["takes"].append(json.loads(json.dumps(e["takes"][i % len(e["takes"])])))
    else:
        path = paths[i % len(paths)]
        parent = e
        for k in path[:-1]:
            parent = parent[k]
        if kind == "set":
            parent[path[-1]] = value
        elif kind == "delete":
            parent.pop(path[-1])
        else:
            target = parent[path[-1]]
            holder = target if isinstance(target, dict) else parent
            (holder if isinstance(holder, dict) else e)["zz_extra"] = value
    return e


def _write(meta: dict, file: Path, stdlib: bool) -> None:
    try:
        if not stdlib:
            file.write_bytes(orjson.dumps(meta))  # NaN and infinity become null
            return
    except TypeError:  # orjson writes no integer beyond 64 bits: the standard library does
        pass
    file.write_text(json.dumps(meta, allow_nan=True))  # NaN, Infinity as literals



def _names_it(message: str, sh: Path) -> bool:
    """One line naming ``shards.json``, or a file of the folder as ``shards.json`` records it
    (missing, or another sha256)."""
    names = str(sh / "shards.json") in message or (str(sh) in message and "shards.json" in message)
    return names and "\n" not in message


def _read_or_refuse(sh: Path, fmt: str) -> GraphStore | None:
    """The store, or None after a one-line BimacsError naming shards.json; any other exception
    fails the test."""
    start = budget_start()
    try:
        return read_store(sh, fmt)  # type: ignore[arg-type]
    except BimacsError as e:
        assert _names_it(str(e), sh), str(e)
        return None
    finally:
        within_budget(start, MAX_SECONDS, MAX_RSS_GROWTH_KIB)


@SETTINGS
@given(mutation=MUTATION)
@example(mutation=("set", 0, float("nan"), "", True))  # NaN literal: not JSON
@example(mutation=("delete", 0, None, "", False))
@example(mutation=("extra", 0, 1, "", False))  # an unknown top-level key
@example(mutation=("sha256_path", 0, None, "../x", False))
@example(mutation=("sha256_path", 5, None, "/etc/hostname", False))
@example(mutation=("duplicate", 0, None, "", False))
# each of these once ended in another exception (baselines: an internal error, exit code 3):
@example(mutation=("set", 255, None, "", False))  # report.sha256 null: AttributeError
@example(mutation=("set", 189, {}, "", False))  # a fold's mean an object: TypeError
@example(mutation=("set", 193, 0.0, "", False))  # a fold's std 0: ValueError
@example(mutation=("delete", 140, None, "", False))  # a take graph without take_id: KeyError
@example(mutation=("set", 140, "x", "", False))  # a take_id graphs.h5 lacks: KeyError
@example(mutation=("set", 1, {"cv": 2}, "", False))  # vocabulary another object: KeyError
@example(mutation=("set", 23, 0, "", False))  # config.window 0: AttributeError
# ... or in an error that did not name shards.json:
@example(mutation=("set", 121, "x", "", False))  # a subject key the split lacks
@example(mutation=("set", 165, "synth/subject_9", "", False))  # a subject no take has
@example(mutation=("sha256_path", 0, None, "parquet", False))  # a folder recorded as a file
# ... or was read as if nothing were wrong:
@example(mutation=("delete", 3, None, "", False))  # an action left out of the vocabulary
@example(mutation=("set", 123, 99, "", False))  # a task id beyond the vocabulary
def test_mutated_shards_json_reads_or_is_one_error_naming_it(shards, mutation):
    src, meta, paths = shards
    with tempfile.TemporaryDirectory() as tmp:
        sh = shutil.copytree(src, Path(tmp) / "sh", copy_function=os.link)  # read-only use
        (sh / "shards.json").unlink()  # a file of its own, not the fixture's
        _write(_mutated(meta, paths, mutation), sh / "shards.json", stdlib=mutation[4])
        stores = [_read_or_refuse(sh, fmt) for fmt in ("hdf5", "parquet")]
        start = budget_start()
        r = CliRunner().invoke(app, ["baselines", "--shards", str(sh)])
        within_budget(start, MAX_SECONDS, MAX_RSS_GROWTH_KIB)
        assert "Traceback" not in r.output and "internal error" not in r.output, r.output
        assert r.exit_code in (0, 2), r.output
        if r.exit_code == 2:
            lines = [x for x in r.stderr.splitlines() if x.strip()]
            assert len(lines) == 1 and lines[0].startswith("error: "), r.output
            assert _names_it(lines[0], sh), r.output
        if r.exit_code == 0:
            assert stores[0] is not None  # what baselines reads (HDF5), read_store reads
