"""plan-eval end to end: expert reference, a trained bundle through the CLI, the ProMP library."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from bimacs_pipeline.graphs import GraphConfig, WindowSpec, build_graphs, read_store
from bimacs_pipeline.ingest.run import ingest
from bimacs_pipeline.synth import SynthConfig, generate
from bimacs_taskgraph_cli.taskgraph import app
from taskgraph_models.bundle import Bundle
from taskgraph_models.data import loso_takes
from taskgraph_models.planning.evaluate import build_library, plan_eval
from taskgraph_models.planning.library import ProMPLibrary
from taskgraph_models.planning.planner import PlannerConfig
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
    window = WindowSpec(H=4, S=5, P=3, n_past=4)
    build_graphs(root / "ds", root / "sh", GraphConfig(window, mirror=False))
    st = read_store(root / "sh")
    tr, te = loso_takes(st, st.meta.split["subjects"][0])
    cfg = TrainConfig(epochs=1, batch_size=16, max_steps_per_epoch=3)
    train_run(st, tr, te, "mpnn", root / "run", cfg, None, TINY)
    r = CliRunner().invoke(app, ["export", "--checkpoint", str(root / "run" / "final"),
                                 "--out", str(root / "bundle")])  # fmt: skip
    assert r.exit_code == 0, r.output
    return root / "bundle"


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


# Pinned results: the refactoring of the simulator into ``tabletop_sim`` changed no trial outcome,
# no robot demonstration byte and no ProMP. Written before the refactoring, on the old code. The
# library's pin was its bytes, then (when numpy 2.4.6 moved the last bits while every
# pinned trial, to 6 digits, still held) its floats at 10 significant digits, which a later
# fresh install broke through the near-zero covariances; it is now (structure digest, float
# sums) of _library_fingerprint, the sums compared with a tolerance.
PINNED_LIBRARY = (
    "24104fcf74b89ec29a32b4cbaae4f738d70809085b933d770603d26a3b09b8c4",
    [5.458704397996023, 216.57971125587528, 284.8619974202286, 1.118493146327571,
     -2.3347331039470616],
)
PINNED_RELEASE = "3a8abe79b821a6b6c92b944d1e5e2cf494cfb58dc86bb8fb9cbe278f4e34642a"
HEAD = "model,task,trial,success_rate,infeasibility_rate,motion_rmse_m,queries,failed,seconds\n"
PINNED_TRIALS = {
    ("clear_up", "expert", 4): "expert,clear_up,0,1.0,0.0,,0,False,30.033333333333335\n"
    "expert,clear_up,1,1.0,0.0,,0,False,11.133333333333333\n",
    # re-pinned for the gripper command clipped to [0, 1] (primitive_trajectory) and every
    # ProMP conditioned on its goal: no rejections of the ProMP means left
    ("cooking", "expert_promp", 3): "expert_promp,cooking,0,0.3333333333333333,0.0,,22,False,"
    "61.833333333333336\nexpert_promp,cooking,1,1.0,0.0,,12,False,17.933333333333334\n",
    ("clear_up", "expert_promp", 5): "expert_promp,clear_up,0,1.0,0.0,,12,False,"
    "13.466666666666667\nexpert_promp,clear_up,1,1.0,0.0,,16,False,13.466666666666667\n",
}
# re-pinned for intended changes: the models and training (copy skip, residual motion,
# beta_MSE on metres, validation); the one Standardiser (float32 centres standardised as
# offline, RMSEs moved in their 8th digit); the planner deciding on the next segment with the
# rollout's error variance in the ProMP distance and goal-conditioned ProMPs; the copy gate
# (the motion RMSEs moved, successes and queries did not). The seams must not move it.
PINNED_MODEL_TRIALS = (
    HEAD
    + "mpnn,cooking,0,0.0,0.0,0.0359658923341801,32,False,8.0\n"
    + HEAD
    + "mpnn,clear_up,0,0.0,0.0,0.03531804513928836,32,False,8.0\n"
)
PINNED_MODEL_TRIALS_RULE = (
    HEAD
    + "mpnn,cooking,0,0.0,0.0,0.04222675533035849,19,False,8.0\n"
    + HEAD
    + "mpnn,clear_up,0,0.0,0.0,0.04495529939356328,23,False,8.0\n"
)


def test_pinned_library_and_robot_demos(library, tmp_path):
    import hashlib

    from tabletop_sim import robot_demonstrations, write_release

    structure, sums = _library_fingerprint(library)
    assert structure == PINNED_LIBRARY[0]
    assert sums == pytest.approx(PINNED_LIBRARY[1], rel=1e-9, abs=1e-9)
    rng = np.random.default_rng(0)
    recs = robot_demonstrations("cooking", 2, rng) + robot_demonstrations("clear_up", 2, rng)
    h = hashlib.sha256()
    for f in write_release(recs, tmp_path / "rel"):
        h.update(f.read_bytes())
    assert h.hexdigest() == PINNED_RELEASE


@pytest.mark.parametrize(("task", "policy", "seed"), list(PINNED_TRIALS))
def test_pinned_reference_trials(library, tmp_path, task, policy, seed):
    plan_eval(task, 2, ProMPLibrary.load(library), tmp_path, policy=policy, seed=seed)
    assert (tmp_path / "trials.csv").read_text() == HEAD + PINNED_TRIALS[task, policy, seed]


@pytest.mark.parametrize("deadlock_rule", [False, True])
def test_pinned_model_trial(bundle, library, tmp_path, deadlock_rule):
    """Pinned with the paper's planner (the rule off: the values pinned before the rule) and
    with the default planner (never both hands idle: fewer queries of the untrained model)."""
    b, lib = Bundle.from_pretrained(bundle), ProMPLibrary.load(library)
    cfg = PlannerConfig(break_idle_deadlock=deadlock_rule)
    plan_eval("cooking", 1, lib, tmp_path, b, cfg=cfg, seed=1, max_seconds=8)
    plan_eval("clear_up", 1, lib, tmp_path / "c", b, cfg=cfg, seed=2, max_seconds=8)
    got = (tmp_path / "trials.csv").read_text() + (tmp_path / "c" / "trials.csv").read_text()
    want = PINNED_MODEL_TRIALS_RULE if deadlock_rule else PINNED_MODEL_TRIALS
    assert _digits(got) == _digits(want)
    _check_query_log(tmp_path)
    _check_query_log(tmp_path / "c")


def _check_query_log(out: Path) -> None:
    """queries.jsonl: one record per query of trials.csv, each decision among its candidates,
    each score p x m (w = 1), the rejected ones with their reason."""
    import json

    import pandas as pd

    recs = [json.loads(x) for x in (out / "queries.jsonl").read_text().splitlines()]
    trials = pd.read_csv(out / "trials.csv")
    assert len(recs) == trials["queries"].sum() > 0
    assert [r["trial"] for r in recs] == sorted(r["trial"] for r in recs)
    frames = [r["frame"] for r in recs]
    assert frames == sorted(frames)  # one trial here: in the order they were asked
    for r in recs:
        assert r["hand"] in (0, 1) and r["failed"] == (r["decision"] is None)
        for c in r["candidates"]:
            assert c["score"] == pytest.approx(c["p"] * c["motion"])
        if r["decision"] is not None:
            assert r["decision"] in [{"action": c["action"], "target": c["target"]}
                                     for c in r["candidates"]]  # fmt: skip
        assert all(x["why"] for x in r["rejected"])
    infeasible = sum(len(r["rejected"]) for r in recs)
    assert infeasible == round((trials["infeasibility_rate"] * trials["queries"]).sum())


def _library_fingerprint(path: Path) -> tuple[str, list[float]]:
    """A library file as (sha256 of its structure, every float replaced by 0.0; five sums of
    its floats). The floats are compared with a tolerance, not hashed: a least-squares fit's
    last bits follow the BLAS build (numpy 2.4's moved them), and the covariances hold
    hundreds of entries that are zero up to rounding (1e-24 to 1e-12), whose digits are noise
    however many are kept. The sums weigh each float by its position too, so a permutation or a
    sign flip shows."""
    import hashlib
    import json

    floats: list[float] = []

    def strip(x: object) -> object:
        if isinstance(x, float):
            floats.append(x)
            return 0.0
        if isinstance(x, list):
            return [strip(v) for v in x]
        if isinstance(x, dict):
            return {k: strip(v) for k, v in x.items()}
        return x

    text = json.dumps(strip(json.loads(path.read_text())), sort_keys=True)
    v = np.array(floats)
    w = np.cos(np.arange(len(v)))  # position weights
    sums = [v.sum(), np.abs(v).sum(), (v * v).sum(), (w * v).sum(), (w * np.abs(v)).sum()]
    return hashlib.sha256(text.encode()).hexdigest(), [float(x) for x in sums]


def _digits(csv: str) -> list[list[str]]:
    """CSV cells with every number to 6 significant digits: float reductions differ in the
    last bits with the thread count, the printed digits must not."""

    def cell(x: str) -> str:
        try:
            return f"{float(x):.6g}"
        except ValueError:
            return x

    return [[cell(x) for x in line.split(",")] for line in csv.splitlines()]


def test_plan_eval_reports_each_trial(library, tmp_path):
    seen = []
    df = plan_eval("cooking", 2, ProMPLibrary.load(library), tmp_path, policy="expert", seed=3,
                   on_trial=lambda i, r: seen.append((i, r.success_rate)))  # fmt: skip
    assert [i for i, _ in seen] == [0, 1]
    assert [s for _, s in seen] == df["success_rate"].tolist()
