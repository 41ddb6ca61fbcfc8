"""A ProMP library file is checked field by field before anything is built from it: each
tampering below is one line naming the file and the field, exit code 2 from ``plan-eval``,
never a traceback or an allocation sized by the file."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import pytest
from typer.testing import CliRunner

from bimacs_taskgraph_cli.taskgraph import app
from taskgraph_models.planning.evaluate import build_library
from taskgraph_models.planning.library import LibraryError, ProMPLibrary, library_problems


@pytest.fixture(scope="module")
def library(tmp_path_factory) -> Path:
    lib = build_library(["cooking"], 2, seed=0, n_weights_per_dim=6)
    return lib.save(tmp_path_factory.mktemp("lib") / "promps.json")


def _first(d: dict) -> dict:
    return next(iter(d["promps"].values()))


def _durations_inf(d: dict) -> None:
    d["durations"][next(iter(d["durations"]))] = float("inf")


def _huge_weights(d: dict) -> None:
    _first(d)["n_weights_per_dim"] = 10**6


def _end_dims_out(d: dict) -> None:
    d["conditioning"][next(iter(d["conditioning"]))]["end_dims"] = [0, 1, 99]


def _nan_weight(d: dict) -> None:
    _first(d)["weight_mean"][0] = float("nan")


def _library_width(d: dict) -> None:
    d["n_weights_per_dim"] = 10**6


CASES: dict[str, tuple[Callable[[dict], None], str]] = {
    "durations Infinity": (_durations_inf, "durations."),
    "a ProMP of 10^6 weights a dimension": (_huge_weights, "n_weights_per_dim"),
    "end_dims out of range": (_end_dims_out, "end_dims [0, 1, 99]"),
    "a NaN weight": (_nan_weight, "weight_mean"),
    "a library of 10^6 weights a dimension": (_library_width, "n_weights_per_dim 1000000"),
}


def test_the_fitted_library_has_no_problem(library):
    assert library_problems(json.loads(library.read_text())) == []
    ProMPLibrary.load(library)


@pytest.mark.parametrize("case", list(CASES))
def test_a_tampered_library_is_one_line_naming_the_field(library, tmp_path, case):
    mutate, field = CASES[case]
    d = json.loads(library.read_text())
    mutate(d)
    bad = tmp_path / "promps.json"
    bad.write_text(json.dumps(d))  # json writes inf and nan as Infinity and NaN
    with pytest.raises(LibraryError, match=str(bad)):
        ProMPLibrary.load(bad)
    r = CliRunner().invoke(app, ["plan-eval", "--policy", "expert", "--library", str(bad),
                                 "--task", "cooking", "--trials", "1", "--out",
                                 str(tmp_path / "o")])  # fmt: skip
    lines = [x for x in r.stderr.splitlines() if x.strip()]
    assert r.exit_code == 2 and len(lines) == 1, r.output
    assert str(bad) in lines[0] and field in lines[0] and "internal error" not in lines[0]


def test_plan_eval_refuses_a_bundle_whose_vocabulary_is_reordered(library, tmp_path):
    """Same names, another order: every id would mean another action or object in the
    simulator, which speaks the toolkit's vocabulary; the bundle is refused naming its file."""
    import dataclasses

    from bimacs_pipeline.graphs.config import GraphConfig, WindowSpec
    from bimacs_pipeline.preprocess.standardise import Standardiser
    from bimacs_pipeline.vocab import DEFAULT_VOCABULARY
    from taskgraph_models.bundle import Bundle
    from taskgraph_models.models import build_model

    window = WindowSpec(H=4, S=5, P=3, n_past=4)
    model = build_model("decoder_only", d_mp=16, window=window, decoder={"d_ff": 16})
    norm = Standardiser(mean=(0.0, 0.0, -1.0), std=(0.3, 0.3, 0.3))
    actions = DEFAULT_VOCABULARY.actions
    swapped = dataclasses.replace(DEFAULT_VOCABULARY, actions=(actions[1], actions[0],
                                                              *actions[2:]))  # fmt: skip
    Bundle("decoder_only", model, swapped, norm, GraphConfig(window)).save_pretrained(
        tmp_path / "b")  # fmt: skip
    args = ["plan-eval", "--policy", "model", "--checkpoint", str(tmp_path / "b"), "--library",
            str(library), "--task", "cooking", "--trials", "1", "--out", str(tmp_path / "o")]
    r = CliRunner().invoke(app, args)
    lines = [x for x in r.stderr.splitlines() if x.strip()]
    assert r.exit_code == 2 and len(lines) == 1, r.output
    assert str(tmp_path / "b") in lines[0] and "vocabulary differs" in lines[0]
    assert not (tmp_path / "o" / "trials.csv").exists()


def test_the_tasks_primitives_are_what_their_robot_executes():
    """Each task's declared primitives are exactly the actions of its scripted demonstrations
    (what a library for the task must hold)."""
    import numpy as np

    from bimacs_pipeline.vocab import ACTIONS
    from tabletop_sim import get_task
    from taskgraph_models.planning.evaluate import robot_demonstrations

    for name in ("cooking", "clear_up"):
        recs = robot_demonstrations(name, 3, np.random.default_rng(0))
        used = {ACTIONS[p.action] for r in recs for p in r.primitives}
        assert used == set(get_task(name).primitives), name


def test_a_library_lacking_a_tasks_primitive_is_warned_of(library, tmp_path):
    """A cooking library without its approach and retreat primitives, for cooking trials with
    the expert's choices on the library's motions: one warning line naming the file and what it
    lacks; the whole library gives none."""
    d = json.loads(library.read_text())
    for a in ("approach", "retreat"):
        d["promps"].pop(a, None)
        d["durations"].pop(a, None)
        d["conditioning"].pop(a, None)
    part = tmp_path / "partial.json"
    part.write_text(json.dumps(d))
    args = ["plan-eval", "--policy", "expert_promp", "--task", "cooking", "--trials", "1"]
    r = CliRunner().invoke(app, [*args, "--library", str(part), "--out", str(tmp_path / "o")])
    warned = [x for x in r.stderr.splitlines() if x.startswith("warning:")]
    assert len(warned) == 1 and str(part) in warned[0], r.output
    assert "approach, retreat" in warned[0] and "cooking" in warned[0]
    r = CliRunner().invoke(app, [*args, "--library", str(library), "--out", str(tmp_path / "p")])
    assert r.exit_code == 0 and "warning:" not in r.stderr, r.output
