"""Property-based: any mutation of a valid sweep config is either planned into a bounded number
of jobs (:func:`~taskgraph_models.sweep.config.load_config`, then
:func:`~taskgraph_models.sweep.jobs.plan_sweep`) or refused with one :class:`BimacsError`
naming the config file (or, once planning reads them, the shards or the checkpoint the config
names); never another exception, never a slow failure or a large allocation.

Mutations of the parsed config: any value (types, NaN, infinity, huge and negative numbers,
strings, lists, tables) at any key path, a deleted key, an extra key; the experiment repeated
under new names; the held-out subjects repeated; each written back as TOML and as YAML. And of
the TOML text itself: any few characters inserted anywhere. The loader's bounds (at most 1000
seeds, the registered models, :data:`~taskgraph_models.sweep.config.MAX_EXPERIMENTS`
experiments and :data:`~taskgraph_models.sweep.config.MAX_RUNS` runs per fold) keep a planned
sweep below :data:`MAX_JOBS` here. Every case that once failed stays an ``@example``. The
examples are derandomised (the same on every run, so that a failure reproduces); a wider search
is the same test with a larger :data:`MAX_EXAMPLES`.
"""

from __future__ import annotations

import json
import math
import re
import tempfile
import tomllib
from pathlib import Path
from typing import Any

import pytest
import yaml
from hypothesis import example, given
from hypothesis import strategies as st

from bimacs_pipeline.errors import BimacsError, UnknownNameError
from taskgraph_models.sweep.config import MAX_RUNS, load_config
from taskgraph_models.sweep.jobs import plan_sweep
from tests._synth import synth_shards
from tests.properties._shared import budget_start, derandomised, examples, within_budget
from tests.sweep._sweeps import write_config

MAX_EXAMPLES = examples(100)  # PROPERTY_EXAMPLES=N: a wider search, the same test
SETTINGS = derandomised(MAX_EXAMPLES)
MAX_SECONDS = 20.0
MAX_RSS_GROWTH_KIB = 500_000
N_SUBJECTS = 2  # of the fixture's shards: every run is planned once per held-out subject
MAX_JOBS = MAX_RUNS * N_SUBJECTS


class _Config(tuple):
    """(folder, the valid config's text, its parsed tables, their key paths)."""

    def __repr__(self) -> str:  # hypothesis prints the arguments of a failing case
        return f"<sweep config in {self[0]}>"


@pytest.fixture(scope="module")
def config(tmp_path_factory: pytest.TempPathFactory) -> _Config:
    root = tmp_path_factory.mktemp("cprop")
    shards = synth_shards(root, N_SUBJECTS, 1, 5)
    text = write_config(root / "valid.toml", shards).read_text()
    d = tomllib.loads(text)
    return _Config((root, text, d, _paths(d)))


def _paths(d: Any, prefix: tuple = ()) -> list[tuple]:
    """Every key path of the tree (lists: their first four items)."""
    out = [prefix] if prefix else []
    if isinstance(d, dict):
        for k, v in d.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(d, list):
        for i, v in enumerate(d[:4]):
            out += _paths(v, (*prefix, i))
    return out


VALUES = st.one_of(
    st.none(), st.booleans(),
    st.integers(min_value=-(2**70), max_value=2**70),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0, 1, -1, 2, 1000, 1001, 10**9, 1e308, 0.5, "", "x", "all", "mpnn",
                     "cooking", "finetune", "../x", "/abs", "synth/subject_1", [], {},
                     ["all"], list(range(1000)), [0, 0], ["synth/subject_1"] * 2,
                     ["synth/subject_9"], {"epochs": 1}, {"cpus": 10**9}, {"gpus": math.inf}]),
    st.text(max_size=6),
    st.lists(st.integers(-3, 3), max_size=4),
    st.dictionaries(st.text(max_size=3), st.integers(-2, 2), max_size=2),
)  # fmt: skip
TEXT = st.one_of(st.sampled_from(["\n", "[", "]", "=", '"', "[[experiment]]\n", "\0", "\x7f",
                                  "\ufeff", "#", "\\", "'''", "= 1\n"]),
                 st.text(max_size=8))  # fmt: skip
KINDS = ["set", "delete", "extra", "experiments", "subjects", "text"]
#: (kind, which key path / how many / where, value, inserted text, written as YAML)
MUTATION = st.tuples(st.sampled_from(KINDS), st.integers(0, 10**6), VALUES, TEXT,
                     st.booleans())  # fmt: skip


def _mutated(d: dict, paths: list[tuple], mutation: tuple) -> dict:
    kind, i, value, _, _ = mutation
    e = json.loads(json.dumps(d))
    if kind == "experiments":  # the experiment again under new names: up to twice the bound
        first = e["experiment"][0]
        e["experiment"] = [{**first, "name": f"e{k}"} for k in range(1 + i % 250)]
    elif kind == "subjects":  # the held-out subjects: a list given, or one again and again
        e["subjects"] = value if isinstance(value, list) else ["synth/subject_1"] * (1 + i % 3000)
    elif kind in ("set", "delete", "extra"):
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


_BARE = re.compile(r"^[A-Za-z0-9_-]+$")


def _key(k: str) -> str:
    return k if _BARE.match(k) else json.dumps(k, ensure_ascii=False)


def _value(v: Any) -> str:
    """A TOML value (tables inline); None, which TOML lacks, as an empty inline table."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float) and math.isnan(v):
        return "nan"
    if isinstance(v, float) and math.isinf(v):
        return "inf" if v > 0 else "-inf"
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)  # JSON's escapes are TOML's
    if isinstance(v, list):
        return "[" + ", ".join(map(_value, v)) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_key(k)} = {_value(x)}" for k, x in v.items()) + "}"
    return "{}"


def _toml(d: dict) -> str:
    """``d`` as TOML: plain keys first, then a ``[table]`` per table, a ``[[table]]`` per item
    of a list of tables."""
    tables = {k: v for k, v in d.items() if isinstance(v, dict)}
    arrays = {k: v for k, v in d.items()
              if isinstance(v, list) and v and all(isinstance(x, dict) for x in v)}  # fmt: skip
    lines = [f"{_key(k)} = {_value(v)}" for k, v in d.items()
             if k not in tables and k not in arrays]  # fmt: skip
    for k, v in tables.items():
        lines += [f"[{_key(k)}]", *(f"{_key(a)} = {_value(b)}" for a, b in v.items())]
    for k, items in arrays.items():
        for item in items:
            lines += [f"[[{_key(k)}]]", *(f"{_key(a)} = {_value(b)}" for a, b in item.items())]
    return "\n".join(lines) + "\n"


def _plan_or_refuse(path: Path) -> int | None:
    """The number of planned jobs, or None after a one-line BimacsError: of the loader, naming
    the config file; of the planner, naming the config file, the shards or checkpoint the config
    names, or (an unknown held-out subject) the config file and that subject. Any other exception
    fails the test."""
    start = budget_start()
    try:
        try:
            cfg = load_config(path)
        except BimacsError as e:
            assert str(path) in str(e) and "\n" not in str(e), str(e)
            return None
        try:
            return len(plan_sweep(cfg, path).jobs)
        except UnknownNameError as e:  # an unknown held-out subject: the file, the subject
            assert str(path) in str(e) and "\n" not in str(e), str(e)
            assert any(f"{s!r}" in str(e) for s in cfg.subjects or ()), str(e)
            return None
        except BimacsError as e:
            msg = str(e)
            assert "\n" not in msg and (str(path) in msg or "shards.json" in msg
                                        or "bundle" in msg), msg  # fmt: skip
            return None
    finally:
        within_budget(start, MAX_SECONDS, MAX_RSS_GROWTH_KIB)


@SETTINGS
@given(mutation=MUTATION)
@example(mutation=("set", 0, math.nan, "", False))
@example(mutation=("delete", 0, None, "", True))
@example(mutation=("extra", 0, 1, "", False))  # an unknown key
@example(mutation=("text", 10**6, None, "[[experiment]]\n", False))
@example(mutation=("text", 0, None, "\0", False))
@example(mutation=("set", 14, 0, "", False))  # model.decoder 0: a TypeError once
@example(mutation=("experiments", 249, None, "", False))  # 250 experiments: all planned once
@example(mutation=("subjects", 2999, None, "", False))  # a subject 3000 times: 6000 jobs once
@example(mutation=("subjects", 0, ["synth/subject_9"], "", False))  # no such subject
@example(mutation=("set", 3, list(range(1000)), "", True))  # 1000 seeds: within the bounds
def test_mutated_config_plans_or_is_one_error_naming_it(config, mutation):
    root, text, d, paths = config
    kind, i, _, inserted, as_yaml = mutation
    with tempfile.TemporaryDirectory(dir=root) as tmp:  # beside the shards: relative paths hold
        if kind == "text":
            path = Path(tmp) / "sweep.toml"
            at = i % (len(text) + 1)
            path.write_text(text[:at] + inserted + text[at:], encoding="utf-8")
        elif as_yaml:
            path = Path(tmp) / "sweep.yaml"
            path.write_text(yaml.safe_dump(_mutated(d, paths, mutation)), encoding="utf-8")
        else:
            path = Path(tmp) / "sweep.toml"
            path.write_text(_toml(_mutated(d, paths, mutation)), encoding="utf-8")
        jobs = _plan_or_refuse(path)
        assert jobs is None or 1 <= jobs <= MAX_JOBS, jobs
