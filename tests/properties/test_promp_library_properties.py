"""Property-based: any mutation of a ProMP library file is either a library that
:meth:`~taskgraph_models.planning.library.ProMPLibrary.load` reads (the reader of
``taskgraph plan-eval --library``) or one :class:`BimacsError` line naming the file (a
:class:`~taskgraph_models.planning.library.LibraryError`, or the format's
:class:`FormatVersionError`); never another exception (``OverflowError``, ``IndexError``,
``MemoryError`` ...), never a slow failure or an allocation sized by the file.

Mutations of the JSON: any value (types, NaN, infinity, huge and negative numbers, strings,
lists, objects) at any key path, a deleted key, an extra key; written both as the library
writes it (the standard library: ``NaN`` literals, integers beyond 64 bits) and as orjson does
(NaN as null). Mutations of the bytes: truncation and bit flips. Every case that once failed
stays an ``@example``. The examples are derandomised (the same on every run, so that a failure
reproduces); a wider search is the same test with a larger :data:`MAX_EXAMPLES`.
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

import orjson
import pytest
from hypothesis import example, given
from hypothesis import strategies as st

from bimacs_pipeline.errors import BimacsError
from taskgraph_models.planning.evaluate import build_library
from taskgraph_models.planning.library import ProMPLibrary
from tests.properties._shared import budget_start, derandomised, examples, key_paths, within_budget

MAX_EXAMPLES = examples(100)  # PROPERTY_EXAMPLES=N: a wider search, the same test
SETTINGS = derandomised(MAX_EXAMPLES)
MAX_SECONDS = 5.0  # a refusal is a check, a load of a few ProMPs a few milliseconds
MAX_RSS_GROWTH_KIB = 300_000


class _Library(tuple):
    """(the library file, its JSON, the JSON's key paths)."""

    def __repr__(self) -> str:  # hypothesis prints the arguments of a failing case
        return f"<ProMP library {self[0]}>"


@pytest.fixture(scope="module")
def library(tmp_path_factory: pytest.TempPathFactory) -> _Library:
    lib = build_library(["cooking"], 2, seed=0, n_weights_per_dim=6)
    path = lib.save(tmp_path_factory.mktemp("lprop") / "promps.json")
    d = json.loads(path.read_bytes())
    return _Library((path, d, key_paths(d)))



VALUES = st.one_of(
    st.none(), st.booleans(),
    st.integers(min_value=-(2**70), max_value=2**70),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0, 1, -1, 2, 3, 6, 7, 16, 17, 64, 65, 10**6, 10**400, -(10**400), 1e308,
                     -1e308, 0.5, 1e-300, "", "x", "1", "nan", "idle", [], {}, [0, 1, 2],
                     [99], [-1], [1e308] * 7, [0.0] * 7, {"start": True}]),
    st.text(max_size=6),
    st.lists(st.integers(-3, 3), max_size=4),
    st.dictionaries(st.text(max_size=3), st.integers(-2, 2), max_size=2),
)  # fmt: skip
#: (kind, which key path / byte, value, written by orjson)
MUTATION = st.tuples(st.sampled_from(["set", "delete", "extra", "cut", "flip"]),
                     st.integers(0, 10**7), VALUES, st.booleans())  # fmt: skip


def _mutated(d: dict, paths: list[tuple], mutation: tuple) -> dict:
    kind, i, value, _ = mutation
    e = json.loads(json.dumps(d))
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


def _bytes(d: dict, orjson_style: bool) -> bytes:
    if orjson_style:
        try:
            return orjson.dumps(d)  # NaN and infinity become null
        except TypeError:  # orjson writes no integer beyond 64 bits: the standard library does
            pass
    return json.dumps(d).encode()  # as ProMPLibrary.save writes: NaN, Infinity as literals


def _load_or_refuse(path: Path) -> ProMPLibrary | None:
    """The library, or None after a one-line BimacsError naming ``path``; any other exception
    fails the test. Fast and without a large allocation either way."""
    start = budget_start()
    try:
        return ProMPLibrary.load(path)
    except BimacsError as e:
        assert str(path) in str(e) and "\n" not in str(e), str(e)
        return None
    finally:
        within_budget(start, MAX_SECONDS, MAX_RSS_GROWTH_KIB)


@SETTINGS
@given(mutation=MUTATION)
@example(mutation=("set", 2729, [], False))  # a vocabulary entry that is a list
@example(mutation=("set", 0, float("nan"), False))
@example(mutation=("delete", 0, None, True))
@example(mutation=("extra", 0, 1, False))  # an unknown top-level key
@example(mutation=("cut", 10**6, None, False))
@example(mutation=("flip", 0, None, False))
# each of these once raised another exception, or one that did not name the file:
@example(mutation=("set", 126, None, False))  # a ProMP's format version: FormatVersionError
@example(mutation=("set", 169, 10**400, False))  # basis_width beyond a float: OverflowError
@example(mutation=("set", 138, float("inf"), False))  # n_demos Infinity: OverflowError
@example(mutation=("set", 132, -(10**400), False))  # sigma_y beyond a float: OverflowError
@example(mutation=("set", 137, 10**400, False))  # jitter beyond a float: OverflowError
@example(mutation=("set", 446, 10**400, False))  # a duration beyond a float: numpy's TypeError
def test_mutated_library_loads_or_is_one_error_naming_it(library, mutation):
    src, d, paths = library
    kind, i, _, orjson_style = mutation
    if kind in ("cut", "flip"):
        data = bytearray(src.read_bytes())
        if kind == "cut":
            data = data[: i % len(data)]
        else:
            data[i % len(data)] ^= 1 << (i % 8)
    else:
        data = bytearray(_bytes(_mutated(d, paths, mutation), orjson_style))
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "promps.json"
        path.write_bytes(bytes(data))
        lib = _load_or_refuse(path)
        if lib is not None:  # what loads has its ProMPs' shapes, as the file declares them
            for a in lib.actions():
                w = lib[a].weight_mean
                assert w.shape == (lib.n_dims * lib.n_weights_per_dim,)
