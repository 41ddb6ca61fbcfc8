"""plan-eval end to end: expert reference, a trained bundle through the CLI, the ProMP library."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from bimacs_pipeline.graphs import GraphConfig, build_graphs, read_store
from bimacs_pipeline.ingest.run import ingest
from bimacs_pipeline.synth import SynthConfig, generate
from bimacs_taskgraph_cli.taskgraph import app
from taskgraph_models.data import loso_takes
from taskgraph_models.planning.evaluate import build_library, plan_eval
from taskgraph_models.planning.library import ProMPLibrary
from taskgraph_models.training.export import export_bundle
from taskgraph_models.training.trainer import TrainConfig, train_run

TINY = {"d_mp": 16, "decoder": {"d_ff": 16, "mlp_hidden": 16, "motion_hidden": 8}}


@pytest.fixture(scope="module")
def library(tmp_path_factory):
    lib = build_library(["cooking", "clear_up"], 3, seed=0, n_weights_per_dim=6)
    path = lib.save(tmp_path_factory.mktemp("lib") / "promps.json")
    return path


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    root = tmp_path_factory.mktemp("pe")
    generate(root / "rel", SynthConfig(subjects=2, takes=1, fps_15_fraction=0.0, seed=2))
    ingest([root / "rel"], root / "ds", jobs=1)
    build_graphs(root / "ds", root / "sh", GraphConfig(H=4, S=5, P=3, n_past=4, mirror=False))
    st = read_store(root / "sh")
    tr, te = loso_takes(st, st.meta.split["subjects"][0])
    train_run(
        st,
        tr,
        te,
        "mpnn",
        root / "run",
        TrainConfig(epochs=1, batch_size=16, max_steps_per_epoch=3),
        None,
        TINY,
    )
    return export_bundle(root / "run" / "final", root / "bundle")


def test_library_covers_the_robot_primitives(library):
    lib = ProMPLibrary.load(library)
    for a in ("approach", "lift", "place", "retreat", "stir", "pour", "hold", "idle"):
        assert a in lib and lib.duration(a) > 0


@pytest.mark.parametrize("task", ["cooking", "clear_up"])
def test_expert_reference_completes_every_subtask(library, tmp_path, task):
    df = plan_eval(task, 2, ProMPLibrary.load(library), tmp_path, policy="expert", seed=4)
    assert (df["success_rate"] == 1.0).all() and (df["infeasibility_rate"] == 0).all()
    assert "| expert |" in (tmp_path / "summary.md").read_text()


def test_plan_eval_cli_with_a_trained_bundle(bundle, library, tmp_path):
    r = CliRunner().invoke(
        app,
        [
            "plan-eval",
            "--checkpoint",
            str(bundle),
            "--task",
            "cooking",
            "--trials",
            "2",
            "--library",
            str(library),
            "--max-seconds",
            "6",
            "--out",
            str(tmp_path),
        ],
    )
    assert r.exit_code == 0, r.output
    df = pd.read_csv(tmp_path / "trials.csv")
    assert len(df) == 2 and (df["queries"] > 0).all()
    assert df["success_rate"].between(0, 1).all()
    assert df["infeasibility_rate"].between(0, 10).all()
    assert np.isfinite(df["motion_rmse_m"]).all() and (df["motion_rmse_m"] > 0).all()
    assert (tmp_path / "trial0.png").stat().st_size > 10_000
    assert "| mpnn | cooking |" in (tmp_path / "summary.md").read_text()


def test_plan_eval_cli_errors(tmp_path):
    r = CliRunner().invoke(app, ["plan-eval", "--out", str(tmp_path), "--policy", "model"])
    assert r.exit_code != 0 and "--checkpoint" in r.output


def test_robot_demos_cli_ingests_and_collect_eval(tmp_path, library):
    r = CliRunner().invoke(
        app, ["robot-demos", "--task", "cooking", "--n", "2", "--out", str(tmp_path / "rel")]
    )
    assert r.exit_code == 0, r.output
    res = ingest([tmp_path / "rel"], tmp_path / "ds", name="robot", jobs=1)
    assert [x.status for x in res.results] == ["ingested", "ingested"]
    for task in ("cooking", "clear_up"):
        plan_eval(task, 1, ProMPLibrary.load(library), tmp_path / "eval" / task, policy="expert")
    r = CliRunner().invoke(app, ["collect-eval", str(tmp_path / "eval")])
    assert r.exit_code == 0, r.output
    table = (tmp_path / "eval" / "table2.md").read_text()
    assert "| expert | cooking |" in table and "| expert | clear_up |" in table


def test_expert_choices_with_promp_motions(library, tmp_path):
    df = plan_eval(
        "clear_up", 2, ProMPLibrary.load(library), tmp_path, policy="expert_promp", seed=4
    )
    assert (df["queries"] > 0).all() and df["success_rate"].between(0, 1).all()
    assert df["success_rate"].mean() > 0.5  # ProMP means reach the objects the expert picks
    assert "| expert_promp | clear_up |" in (tmp_path / "summary.md").read_text()
