"""Property-based: any mutation of a real (tiny) bundle either loads or is a BundleError naming
the bundle's file; never another exception, never a large allocation or a slow failure.

Mutations of ``config.json``: any value (types, NaN, infinity, huge and negative numbers,
strings, lists, objects) at any key, a deleted key, an extra key; written both as the standard
library writes JSON (``NaN`` literals) and as orjson does (NaN as null). Mutations of
``model.safetensors``: truncation and bit flips, with the recorded checksum left alone (then
only a checksum error is acceptable) or rewritten to match (a deliberate tamper: the
safetensors reader must still fail cleanly). Every case that once failed stays an ``@example``.
The examples are derandomised (the same on every run, so that a failure reproduces), as the
ingest property suites' are; a wider search is the same test with more ``max_examples``.
"""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path
from typing import Any

import orjson
import pytest
import torch
from hypothesis import example, given
from hypothesis import strategies as st

from bimacs_pipeline.io import sha256_file
from taskgraph_models.bundle import Bundle, BundleError, load_optimizer_state
from tests._tiny_bundle import tiny_run
from tests.properties._shared import budget_start, derandomised, examples, within_budget

SETTINGS = derandomised(examples(40))
MAX_SECONDS = 5.0  # a refusal is a validation, not an allocation
MAX_RSS_GROWTH_KIB = 500_000


class _Run(tuple):
    """(run folder, its final config.json, the config's key paths, the final weights)."""

    def __repr__(self) -> str:  # hypothesis prints the arguments of a failing case
        return f"<tiny run {self[0]}>"


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    _, run = tiny_run(tmp_path_factory.mktemp("prop"))
    final = run / "final"
    d = orjson.loads((final / "config.json").read_bytes())
    weights = Bundle.from_pretrained(final).model.state_dict()
    return _Run((run, d, _paths(d), weights))


def _paths(d: Any, prefix: tuple = ()) -> list[tuple]:
    """Every key path of the JSON tree (provenance: its top-level keys only)."""
    out = [prefix] if prefix else []
    if isinstance(d, dict):
        for k, v in d.items():
            out += [(*prefix, k)] if prefix == ("provenance",) else _paths(v, (*prefix, k))
    elif isinstance(d, list):
        for i, v in enumerate(d[:4]):
            out += _paths(v, (*prefix, i))
    return out


VALUES = st.one_of(
    st.none(), st.booleans(),
    st.integers(min_value=-(2**70), max_value=2**70),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0, 1, -1, 2, 3, 10**7, 1e7, 1e308, -1e308, 4096, 4097, 1000, 1001, 0.5,
                     1e-300, "", "mpnn", "nan", [], {}, [0.0, 0.0, 0.0], [1e-9, 1.0, 1.0]]),
    st.text(max_size=6),
    st.lists(st.integers(-3, 3), max_size=4),
    st.dictionaries(st.text(max_size=3), st.integers(-2, 2), max_size=2),
)  # fmt: skip
MUTATION = st.tuples(st.sampled_from(["set", "delete", "extra"]), st.integers(0, 10**6), VALUES,
                     st.booleans())  # fmt: skip


def _mutated(d: dict, paths: list[tuple], mutation: tuple) -> tuple[dict, tuple]:
    kind, i, value, _ = mutation
    e = orjson.loads(orjson.dumps(d))
    path = paths[i % len(paths)]
    parent = e
    for k in path[:-1]:
        parent = parent[k]
    if kind == "set":
        parent[path[-1]] = value
    elif kind == "delete" and isinstance(parent, dict):
        del parent[path[-1]]
    elif kind == "delete":
        parent.pop(path[-1])
    else:
        target = parent[path[-1]]
        holder = target if isinstance(target, dict) else parent
        (holder if isinstance(holder, dict) else e)["zz_extra"] = value
    return e, path


def _write(config: dict, file: Path, stdlib: bool) -> None:
    try:
        if not stdlib:
            file.write_bytes(orjson.dumps(config))  # NaN and infinity become null
            return
    except TypeError:  # orjson writes no integer beyond 64 bits: the standard library does
        pass
    file.write_text(json.dumps(config, allow_nan=True))  # NaN, Infinity as literals (not JSON)


def _load_or_refuse(path: Path) -> Bundle | None:
    """The bundle, or None after a BundleError that names a file of ``path`` in one line;
    any other exception fails the test. Fast and without a large allocation either way."""
    start = budget_start()
    try:
        return Bundle.from_pretrained(path)
    except BundleError as e:
        assert str(path) in str(e) and "\n" not in str(e), str(e)
        return None
    finally:
        within_budget(start, MAX_SECONDS, MAX_RSS_GROWTH_KIB)


@SETTINGS
@given(mutation=MUTATION)
@example(mutation=("set", 0, float("nan"), True))
@example(mutation=("delete", 0, None, False))
@example(mutation=("extra", 0, 1, False))
@example(mutation=("set", 2, -(2**63) - 1, False))  # an integer orjson cannot write
@example(mutation=("set", 325, None, False))  # a profile's enable list set to null
@example(mutation=("set", 1, [], False))  # "model": [] (was a TypeError: unhashable)
def test_mutated_config_loads_or_is_a_bundle_error(run, mutation):
    run_dir, d, paths, weights = run
    with tempfile.TemporaryDirectory() as tmp:
        b = shutil.copytree(run_dir / "final", Path(tmp) / "b")
        config, _ = _mutated(d, paths, mutation)
        _write(config, b / "config.json", stdlib=mutation[3])
        bundle = _load_or_refuse(b)
        if bundle is not None:  # what loads has the file's weights, unchanged
            own = bundle.model.state_dict()
            assert all(torch.equal(own[k], weights[k]) for k in weights)


FLIPS = st.lists(st.tuples(st.integers(0, 10**9), st.integers(0, 7)), min_size=1, max_size=3)


@SETTINGS
@given(cut=st.one_of(st.none(), st.integers(0, 10**9)), flips=FLIPS, rehash=st.booleans(),
       file=st.sampled_from(["model.safetensors", "optimizer.safetensors"]))  # fmt: skip
@example(cut=None, flips=[(0, 0)], rehash=True, file="model.safetensors")  # header length
@example(cut=None, flips=[(8, 3)], rehash=True, file="model.safetensors")  # header JSON
@example(cut=8, flips=[(0, 0)], rehash=True, file="optimizer.safetensors")
def test_damaged_weight_file_loads_or_is_a_bundle_error(run, cut, flips, rehash, file):
    run_dir = run[0]
    with tempfile.TemporaryDirectory() as tmp:
        b = shutil.copytree(run_dir / "last", Path(tmp) / "b")  # both weight files
        f = b / file
        data = bytearray(f.read_bytes())
        if cut is not None:
            data = data[: cut % (len(data) + 1)]
        for pos, bit in flips:
            if data:
                data[pos % len(data)] ^= 1 << bit
        changed = bytes(data) != f.read_bytes()
        f.write_bytes(bytes(data))
        if rehash:
            c = orjson.loads((b / "config.json").read_bytes())
            c["sha256"][file] = sha256_file(f)
            (b / "config.json").write_bytes(orjson.dumps(c))
        bundle = _load_or_refuse(b)
        if changed and not rehash:
            assert bundle is None  # the checksum catches every change
        if bundle is not None and file == "optimizer.safetensors":
            try:
                load_optimizer_state(b)
            except BundleError as e:
                assert str(f) in str(e)
