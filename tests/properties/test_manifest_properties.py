"""Property-based: any mutation of an ingested dataset's ``manifest.json`` is either a dataset
that ``bimacs validate`` and ``bimacs build-graphs`` accept, or one both refuse cleanly; and a
dataset that ``validate`` calls valid is one ``build-graphs`` builds (valid means every later
command accepts it).

Mutations: any value (types, NaN, infinity, huge and negative numbers, strings, lists, objects)
at any key path, a deleted key, an extra key; a take's folder or one of its table files given a
hostile path (``../x``, absolute, NUL, another take's); a take listed twice. Each manifest is
written both as the standard library writes JSON (``NaN`` literals, integers beyond 64 bits) and
as orjson does (NaN as null).

Per command: exit code 0, or (``validate`` only) 1 with its table of problems, or 2 with one
stderr line ``error: ...`` naming the manifest or the take file it concerns; never 3 (a bug),
never a traceback; ``build-graphs`` that exits 0 has written its shards; nothing is written
outside ``--out``; each command is fast and allocates nothing sized by the file. Every case that
once failed stays an ``@example``. The examples are derandomised (the same on every run, so that
a failure reproduces); a wider search is the same test with a larger :data:`MAX_EXAMPLES`.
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

from bimacs_taskgraph_cli.bimacs import app
from tests._synth import synth_dataset
from tests.properties._shared import budget_start, derandomised, examples, key_paths, within_budget

MAX_EXAMPLES = examples(40)  # PROPERTY_EXAMPLES=N: a wider search, the same test
SETTINGS = derandomised(MAX_EXAMPLES)
MAX_SECONDS = 20.0  # per command: a refusal is a check, a build of two short takes a second
MAX_RSS_GROWTH_KIB = 500_000


class _Dataset(tuple):
    """(dataset folder, its manifest, the manifest's key paths)."""

    def __repr__(self) -> str:  # hypothesis prints the arguments of a failing case
        return f"<synthetic dataset {self[0]}>"


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> _Dataset:
    ds = synth_dataset(tmp_path_factory.mktemp("mprop"), 2, 1, 5)
    m = orjson.loads((ds / "manifest.json").read_bytes())
    return _Dataset((ds, m, key_paths(m)))



VALUES = st.one_of(
    st.none(), st.booleans(),
    st.integers(min_value=-(2**70), max_value=2**70),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0, 1, -1, 2, 571, 573, 10**7, 10**12, 1e308, -1e308, 0.5, 15.0, 1e-300,
                     "", "x", "nan", "objects.parquet", "task_1_k_cooking", "bowl_4", [], {},
                     [0], ["bowl_4"], [0, 4, 6, 7, 9, 14, 99], {"path": "x.parquet"}]),
    st.text(max_size=6),
    st.lists(st.integers(-3, 3), max_size=4),
    st.dictionaries(st.text(max_size=3), st.integers(-2, 2), max_size=2),
)  # fmt: skip
NAMES = st.one_of(
    st.sampled_from(["../x", "/abs", "/etc", "..", ".", "", "a\0b", "takes", "takes/synth",
                     "takes/../takes/synth/subject_1/task_1_k_cooking/take_0",
                     "takes/synth/subject_2/task_1_k_cooking/take_0", "manifest.json",
                     "../ds/manifest.json", "objects.parquet/..", "labels.parquet", "x" * 300]),
    st.text(max_size=20),
)  # fmt: skip
KINDS = ["set", "delete", "extra", "take_path", "file_path", "duplicate"]
#: (kind, which key path / take, value, hostile name, written by the standard library)
MUTATION = st.tuples(st.sampled_from(KINDS), st.integers(0, 10**6), VALUES, NAMES,
                     st.booleans())  # fmt: skip
TABLES = ("objects", "detections", "relations", "labels")


def _mutated(m: dict, paths: list[tuple], mutation: tuple) -> dict:
    kind, i, value, name, _ = mutation
    e = orjson.loads(orjson.dumps(m))
    takes = e["takes"]
    t = takes[i % len(takes)]
    if kind == "take_path":
        t["path"] = name
    elif kind == "file_path":
        t["files"][TABLES[i % len(TABLES)]]["path"] = name
    elif kind == "duplicate":
        takes.append(json.loads(json.dumps(t)))
        if i % 2:
            e["n_takes"], e["n_frames"] = len(takes), e["n_frames"] + t["n_frames"]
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


def _write(manifest: dict, file: Path, stdlib: bool) -> None:
    try:
        if not stdlib:
            file.write_bytes(orjson.dumps(manifest))  # NaN and infinity become null
            return
    except TypeError:  # orjson writes no integer beyond 64 bits: the standard library does
        pass
    file.write_text(json.dumps(manifest, allow_nan=True))  # NaN, Infinity as literals


def _listing(root: Path) -> dict[str, tuple[int, int]]:
    """Every file and folder below ``root``: its size and modification time."""
    return {p.relative_to(root).as_posix(): (p.stat().st_size if p.is_file() else -1,
                                             p.stat().st_mtime_ns)
            for p in root.rglob("*")}  # fmt: skip


def _lines(text: str) -> list[str]:
    return [x for x in text.splitlines() if x.strip()]


def _run(args: list[str], ds: Path) -> int:
    """Run one ``bimacs`` command; assert the outcomes of the module docstring; its exit code."""
    start = budget_start()
    r = CliRunner().invoke(app, args)
    within_budget(start, MAX_SECONDS, MAX_RSS_GROWTH_KIB)
    assert "Traceback" not in r.output and "internal error" not in r.output, r.output
    assert r.exit_code in ((0, 1, 2) if args[0] == "validate" else (0, 2)), r.output
    if r.exit_code == 1:  # validate's findings: its table, then its summary line
        assert isinstance(r.exception, SystemExit) and "problem(s)" in r.stderr, r.output
    if r.exit_code == 2:
        lines = _lines(r.stderr)
        assert len(lines) == 1 and lines[0].startswith("error: "), r.output
        assert str(ds / "manifest.json") in lines[0] or str(ds / "takes") in lines[0], r.output
    return r.exit_code


@SETTINGS
@given(mutation=MUTATION)
@example(mutation=("set", 0, float("nan"), "", True))  # NaN literal: not JSON
@example(mutation=("delete", 0, None, "", False))
@example(mutation=("extra", 0, 1, "", False))  # an unknown top-level key: still valid
@example(mutation=("take_path", 0, None, "../x", False))
@example(mutation=("take_path", 1, None, "/etc", False))
@example(mutation=("file_path", 0, None, "../../../../manifest.json", False))
@example(mutation=("duplicate", 1, None, "", False))
# each of these once ended in an internal error (exit code 3) of validate or build-graphs:
@example(mutation=("set", 51, None, "", False))  # an instance_object_ids entry null; "valid"
@example(mutation=("delete", 159, None, "", False))  # no instance_object_ids; "valid"
@example(mutation=("delete", 45, None, "", False))  # an instance left out: a reshape failed
@example(mutation=("set", 45, [-1, 0], "", False))  # an instance name a list: unhashable
@example(mutation=("set", 40, 571, "", False))  # n_frames one less than the tables hold
@example(mutation=("delete", 81, None, "", False))  # a table's rows: KeyError in validate
@example(mutation=("delete", 93, None, "", False))  # a table's sha256: KeyError in validate
@example(mutation=("set", 206, {"a": 1}, "", False))  # a table's path an object
@example(mutation=("set", 34, [1], "", False))  # take_id a list: unhashable
@example(mutation=("set", 249, 5, "", False))  # 'failed' not a list
@example(mutation=("set", 249, [1], "", False))  # 'failed' a list of numbers
@example(mutation=("set", 149, "task_99", "", False))  # a task the vocabulary lacks
def test_mutated_manifest_is_accepted_or_refused_in_one_line(dataset, mutation):
    src, m, paths = dataset
    with tempfile.TemporaryDirectory() as tmp:
        box = Path(tmp)
        ds = shutil.copytree(src, box / "ds", copy_function=os.link)  # tables shared, read-only
        (ds / "manifest.json").unlink()  # a file of its own, not the fixture's
        _write(_mutated(m, paths, mutation), ds / "manifest.json", stdlib=mutation[4])
        before = _listing(box)
        valid = _run(["validate", str(ds)], ds)
        out = box / "out"
        built = _run(["build-graphs", str(ds), "--out", str(out), "-q"], ds)
        after = _listing(box)
        assert {k: v for k, v in after.items() if not k.startswith("out")} == before
        if built == 0:
            assert (out / "shards.json").is_file()
        else:
            assert not (out / "shards.json").exists()
        assert valid != 0 or built == 0, "validate calls it valid, build-graphs refuses it"
