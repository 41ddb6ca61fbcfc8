"""The seed ensemble (taskgraph_models.ensemble) and ``taskgraph evaluate``: the mean of the
members' probabilities and motion, the refusals, and the rows scored beside the floors."""

from __future__ import annotations

import json
import math
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from typer.testing import CliRunner

from bimacs_pipeline.graphs import read_store
from bimacs_taskgraph_cli.taskgraph import app
from taskgraph_models.bundle import Bundle, BundleError
from taskgraph_models.data import GraphWindows, loso_takes
from taskgraph_models.ensemble import MOTION, SeedEnsemble, load_ensemble
from taskgraph_models.recipes import recipe
from taskgraph_models.training.bundle_eval import ensemble_metrics, evaluate_bundles
from taskgraph_models.training.cv import cross_validate, floor_rows
from taskgraph_models.training.floors import Floor
from taskgraph_models.training.metrics import METRICS, evaluate
from taskgraph_models.training.switches import report_from, switch_report
from taskgraph_models.training.trainer import TrainConfig, train_run
from tests._synth import synth_shards
from tests._tiny_bundle import TINY


def _two_seeds(store, root: Path, subject: str, max_steps: int = 3) -> list[Path]:
    tr, te = loso_takes(store, subject)
    norm = store.meta.normalisation["folds"][subject]
    runs = []
    for seed in (0, 1):
        cfg = TrainConfig(epochs=1, batch_size=16, max_steps_per_epoch=max_steps, seed=seed)
        train_run(store, tr, te, "mpnn", root / f"s{seed}", cfg, norm, TINY)
        runs.append(root / f"s{seed}" / "final")
    return runs


@pytest.fixture(scope="module")
def synth(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str, list[Path]]:
    root = tmp_path_factory.mktemp("ens")
    shards = synth_shards(root, 2, 1, 5)
    store = read_store(shards)
    subject = store.meta.split["subjects"][0]
    return shards, subject, _two_seeds(store, root, subject)


def _batch(shards: Path, subject: str, n: int = 12) -> dict[str, torch.Tensor]:
    store = read_store(shards)
    _, te = loso_takes(store, subject)
    ds = GraphWindows(store, te, store.meta.normalisation["folds"][subject])
    return ds.batch(np.arange(min(n, len(ds))))


def test_ensemble_is_the_mean_probability_and_the_mean_motion(synth):
    shards, subject, paths = synth
    ens, bundles = load_ensemble(paths)
    b = _batch(shards, subject)
    outs = [m.model(b) for m in bundles]
    got = ens(b)
    assert set(got) == set(outs[0])
    for k, v in got.items():
        if k == MOTION:
            torch.testing.assert_close(v, (outs[0][k] + outs[1][k]) / 2)
        else:
            mean_p = (outs[0][k].softmax(-1) + outs[1][k].softmax(-1)) / 2
            torch.testing.assert_close(v.exp(), mean_p)
    # the members differ (else the test above would prove nothing)
    assert not torch.allclose(outs[0][MOTION], outs[1][MOTION])


def test_an_ensemble_of_one_scores_as_its_member(synth):
    shards, subject, paths = synth
    ens, (bundle,) = load_ensemble(paths[:1])
    store = read_store(shards)
    _, te = loso_takes(store, subject)
    ds = GraphWindows(store, te, bundle.standardiser.to_dict())
    assert evaluate(ens, ds) == pytest.approx(evaluate(bundle.model, ds))


def test_an_ensemble_cannot_be_put_in_training_mode(synth):
    ens, _ = load_ensemble(synth[2])
    with pytest.raises(RuntimeError, match="for evaluation"):
        ens.train()
    assert not ens.training and not any(m.training for m in ens.members)
    with pytest.raises(ValueError, match="at least one member"):
        SeedEnsemble([])


def test_members_of_another_fold_are_refused_naming_both(synth, tmp_path):
    _, _, paths = synth
    other = shutil.copytree(paths[1], tmp_path / "other")
    cfg = json.loads((other / "config.json").read_text())
    cfg["standardiser"]["mean"][0] += 0.25  # another fold's statistics
    (other / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(BundleError, match="different folds") as e:
        load_ensemble([paths[0], other])
    assert str(other) in str(e.value) and str(paths[0]) in str(e.value)


def test_a_bundle_that_saw_the_test_subject_is_refused(synth):
    shards, subject, paths = synth
    store = read_store(shards)
    trained_on = next(s for s in store.meta.split["subjects"] if s != subject)
    with pytest.raises(BundleError, match="trained or validated on") as e:
        evaluate_bundles(store, paths, trained_on)
    assert str(paths[0]) in str(e.value)


def test_evaluate_rows_match_the_trainer_and_the_floors(synth):
    shards, subject, paths = synth
    store = read_store(shards)
    rows = pd.DataFrame(evaluate_bundles(store, paths, subject))
    assert list(rows["model"]) == ["mpnn", "mpnn", "mpnn:ensemble", *(
        r["model"] for r in floor_rows(store, subjects=[subject]))]  # fmt: skip
    assert list(rows["seed"][:3]) == [0, 1, -1]
    for i, p in enumerate(paths):  # the trainer's own test metrics, from the same metric code
        trained = Bundle.from_pretrained(p).metrics
        assert {m: rows.loc[i, m] for m in METRICS} == pytest.approx(
            {m: trained[m] for m in METRICS}, nan_ok=True
        )
    floors = pd.DataFrame(floor_rows(store, subjects=[subject])).set_index("model")
    got = rows.set_index("model").loc[floors.index]
    for m in METRICS:
        np.testing.assert_allclose(got[m], floors[m], rtol=1e-6)


def _evaluate_cli(synth, out: Path, *flags: str):
    """``taskgraph evaluate`` of the two synthetic seeds into ``out``, with ``flags``."""
    shards, subject, paths = synth
    bundles = [x for p in paths for x in ("--bundle", str(p))]
    return CliRunner().invoke(app, ["evaluate", "--shards", str(shards), "--test-subject",
                                    subject, "--out", str(out), *flags, *bundles])  # fmt: skip


def test_cli_evaluate_writes_the_table(synth, tmp_path):
    shards, subject, _ = synth
    r = _evaluate_cli(synth, tmp_path / "ev")
    assert r.exit_code == 0, r.output
    assert "mpnn seed 0" in r.output and "mpnn:ensemble" in r.output
    df = pd.read_csv(tmp_path / "ev" / "results.csv")
    assert len(df) == 3 + len(floor_rows(read_store(shards), subjects=[subject]))
    assert (tmp_path / "ev" / "summary.md").exists()


def test_cli_evaluate_names_a_missing_bundle(synth, tmp_path):
    shards, subject, _ = synth
    r = CliRunner().invoke(app, ["evaluate", "--shards", str(shards), "--test-subject", subject,
                                 "--bundle", str(tmp_path / "nowhere")])  # fmt: skip
    assert r.exit_code == 2
    assert "nowhere" in r.output


def test_ensemble_of_two_real_seeds_beside_the_floors(real_store, tmp_path):
    """On the real recordings (zed/subject_3 held out): the members' rows are the trainer's
    own test metrics, and the ensemble's motion error is at most the members' mean (the
    squared error of a mean is at most the mean of the squared errors, Jensen)."""
    subject = "zed/subject_3"
    paths = _two_seeds(real_store, tmp_path, subject, max_steps=2)
    rows = pd.DataFrame(evaluate_bundles(real_store, paths, subject)).set_index("model")
    members, ens = rows.loc["mpnn"], rows.loc["mpnn:ensemble"]
    for (_, r), p in zip(members.iterrows(), paths, strict=True):
        assert r["motion_rmse_m"] == pytest.approx(Bundle.from_pretrained(p).metrics[
            "motion_rmse_m"])  # fmt: skip
    assert ens["motion_rmse_m"] ** 2 <= (members["motion_rmse_m"] ** 2).mean() + 1e-9
    assert math.isfinite(rows.loc["floor:repeat_hold", "motion_rmse_m"])


# --- taskgraph cv --ensemble -----------------------------------------------------------------


def test_cv_ensemble_rows_are_each_fold_s_seed_ensemble(tmp_path):
    """``taskgraph cv --ensemble``: one ``<model>:ensemble`` row per held-out subject, equal to
    the ensemble of that fold's seeds scored directly, in the tables and the summary; a fold
    with one seed has none."""
    shards = synth_shards(tmp_path, 2, 1, 5)
    out = tmp_path / "cv"
    args = ["cv", "--shards", str(shards), "--out", str(out), "--model", "decoder_only",
            "--seeds", "2", "--epochs", "1", "--max-steps", "2", "--batch", "16", "-q",
            "--ensemble"]  # fmt: skip
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 0, r.output
    df = pd.read_csv(out / "results.csv")
    store = read_store(shards)
    subjects = store.meta.split["subjects"]
    ens = df[df["model"] == "decoder_only:ensemble"].set_index("subject")
    assert sorted(ens.index) == sorted(subjects) and (ens["seed"] == -1).all()
    for subject in subjects:
        _, test = loso_takes(store, subject)
        folder = out / "decoder_only" / subject.replace("/", "_")
        want = ensemble_metrics(store, [folder / "seed0" / "final", folder / "seed1" / "final"],
                                test, subject)  # fmt: skip
        for m in METRICS:
            assert ens.loc[subject, m] == pytest.approx(want[m]), (subject, m)
        # the ensemble is not simply one of its members
        members = df[(df["model"] == "decoder_only") & (df["subject"] == subject)]
        assert len(members) == 2
        assert not np.isclose(members["motion_rmse_m"], ens.loc[subject, "motion_rmse_m"]).any()
    assert "decoder_only:ensemble" in (out / "summary.md").read_text()
    # the same job through the library (the default recipe's settings, as the command ran it):
    # its finished seed-0 runs are reused, and one seed per fold has no ensemble
    d = recipe("default").settings
    cfg = replace(d.train, epochs=1, batch_size=16, max_steps_per_epoch=2)
    one = cross_validate(store, ["decoder_only"], out, seeds=(0,), ensemble=True, cfg=cfg,
                         model_overrides=d.model_overrides())  # fmt: skip
    assert not one["model"].str.endswith(":ensemble").any()  # one finished seed per fold


def test_cv_on_another_executor_scores_the_recipe_s_ensembles(tmp_path, monkeypatch):
    """`taskgraph cv --executor ray` plans the same grid as a sweep whose experiment scores the
    seed ensembles as the settings say (the default recipe: on; `--no-ensemble`: off)."""
    from taskgraph_models.sweep import run as sweep_run

    shards = synth_shards(tmp_path, 2, 1, 5)
    planned = []

    class StopError(Exception):
        pass

    def capture(plan, *a, **k):
        planned.append(plan)
        raise StopError

    monkeypatch.setattr(sweep_run, "run_sweep", capture)
    for extra, want in (([], True), (["--no-ensemble"], False)):
        r = CliRunner().invoke(app, ["--debug", "cv", "--shards", str(shards), "--out",
                                     str(tmp_path / "o"), "--executor", "ray", "--seeds", "2",
                                     *extra])  # fmt: skip
        assert isinstance(r.exception, StopError), r.output
        (exp,) = planned[-1].experiments
        assert exp.ensemble is want and exp.seeds == [0, 1]
        assert {j.recipe for j in exp.jobs} == {"default"}


# --- the next-step switch report (taskgraph_models/training/switches.py) ----------------------


def test_switch_report_by_hand():
    """Six entries, three classes: the current label, the target and the probabilities."""
    current = np.array([0, 0, 1, 1, 2, 2])
    target = np.array([0, 1, 1, 2, 2, 0])  # changes at entries 1, 3, 5
    prob = np.array([
        [0.9, 0.05, 0.05],  # stays, the model stays: P(change) 0.1
        [0.3, 0.6, 0.1],  # changes to 1, the model says 1: P(change) 0.7
        [0.2, 0.7, 0.1],  # stays: P(change) 0.3
        [0.5, 0.4, 0.1],  # changes to 2, the model says 0 (its best other is 0): P(change) 0.6
        [0.1, 0.1, 0.8],  # stays: P(change) 0.2
        [0.45, 0.1, 0.45],  # changes to 0; argmax ties to 0, the change: P(change) 0.55
    ])  # fmt: skip
    r = report_from(current, target, prob)
    assert r["entries"] == 6 and r["switch_rate"] == 0.5 and r["repeat"] == 0.5
    assert r["accuracy"] == pytest.approx(5 / 6)  # all but entry 3 (the model says 0)
    assert r["told_when"] == pytest.approx(5 / 6)  # only entry 3's best other (0) is wrong
    # P(change) of the changes 0.7, 0.6, 0.55 against 0.1, 0.3, 0.2: every pair ranked right
    assert r["auc"] == 1.0
    assert r["switch_recall"] == 1.0  # a change predicted at 1, 3 and 5 (3 to the wrong label)
    assert r["switch_precision"] == 1.0  # and nowhere else
    # changing on the top 1 (entry 1, +1), top 2 (+ entry 3, wrong: +0), top 3 (+ entry 5, +1)
    assert r["best_threshold"] == pytest.approx(0.5 + 2 / 6)


def test_switch_report_agrees_with_the_metrics_and_bounds_every_threshold(synth):
    """The report's accuracy is the metric's and its repeat the repeat floor's; no threshold
    on P(change) beats its best_threshold."""
    shards, subject, paths = synth
    store = read_store(shards)
    train, test = loso_takes(store, subject)
    _, (bundle,) = load_ensemble(paths[:1])
    norm = bundle.standardiser.to_dict()
    ds = GraphWindows(store, test, norm)
    rep = switch_report(bundle.model, ds)
    metrics = evaluate(bundle.model, ds)
    repeat = evaluate(Floor.for_fold("repeat_hold", GraphWindows(store, train, norm)), ds)
    for m in ("a_next", "o_next"):
        assert rep[m]["accuracy"] == pytest.approx(metrics[m])
        assert rep[m]["repeat"] == pytest.approx(repeat[m])
        assert rep[m]["best_threshold"] >= rep[m]["repeat"]
        assert 0 <= rep[m]["switch_rate"] <= 1 and rep[m]["told_when"] >= rep[m]["repeat"]
    # the bound against explicit thresholds, on random entries
    rng = np.random.default_rng(0)
    cur, tgt = rng.integers(0, 4, 300), rng.integers(0, 4, 300)
    prob = rng.dirichlet(np.ones(4), 300)
    r = report_from(cur, tgt, prob)
    other = prob.copy()
    other[np.arange(300), cur] = -1
    p_change = 1 - prob[np.arange(300), cur]
    for thr in np.linspace(0, 1, 41):
        pred = np.where(p_change > thr, other.argmax(1), cur)
        assert np.mean(pred == tgt) <= r["best_threshold"] + 1e-12


def test_cli_evaluate_switches_writes_the_table(synth, tmp_path):
    r = _evaluate_cli(synth, tmp_path / "ev", "--switches")
    assert r.exit_code == 0, r.output
    sw = pd.read_csv(tmp_path / "ev" / "switches.csv")
    # two bundles, their ensemble and three floors, each for a_{t+1} and o_{t+1}
    assert len(sw) == 2 * 6 and set(sw["metric"]) == {"a_next", "o_next"}
    res = pd.read_csv(tmp_path / "ev" / "results.csv")
    for _, row in sw.iterrows():
        match = res[(res["model"] == row["model"]) & (res["seed"] == row["seed"])]
        assert row["accuracy"] == pytest.approx(float(match[row["metric"]].iloc[0]))
    assert "told when" in (tmp_path / "ev" / "switches.md").read_text()


def test_best_threshold_never_cuts_inside_a_tie():
    """The bound a threshold rule can reach: a perfect ranking of the switches reaches 1 with
    the right labels; a score equal everywhere leaves repeat-current (no threshold separates
    entries of one score); wrong labels at the switches make changing worth nothing."""
    from taskgraph_models.training.switches import best_threshold

    switch = np.array([True, False, False, True, False, False, False, False])
    assert best_threshold(switch, switch, switch.astype(float)) == 1.0
    assert best_threshold(switch, switch, np.full(8, 0.3)) == 0.75
    assert best_threshold(switch, np.zeros(8, bool), switch.astype(float)) == 0.75
    score = np.array([0.9, 0.8, 0.1, 0.7, 0.2, 0.1, 0.1, 0.1])  # one stay between the switches
    assert best_threshold(switch, switch, score) == 0.875  # change at the top three: +2 - 1


# --- the motion report (taskgraph_models/training/motion_report.py) -------------------------


def test_motion_report_by_hand():
    """Half the true displacement: a gain of 2 fits it and points the right way; at right
    angles nothing fits; no displacement is hold position."""
    from taskgraph_models.training.motion_report import report_from as motion_from

    y = np.array([[1.0, 0.0, 0.0], [0.0, 2.0, 0.0]])
    r = motion_from(y, 0.5 * y)
    assert r["entries"] == 2 and r["hold_m"] == pytest.approx((5 / 2) ** 0.5)
    assert r["rmse_m"] == pytest.approx((1.25 / 2) ** 0.5) and r["x_hold"] == pytest.approx(0.5)
    assert r["scale"] == pytest.approx(2.0) and r["length_ratio"] == pytest.approx(0.5)
    assert r["cosine"] == pytest.approx(1.0) and r["rmse_best_scale_m"] == pytest.approx(0.0)
    turned = motion_from(y, y[:, [1, 0, 2]] * [[1, -1, 1]])  # each rotated by 90 degrees
    assert turned["cosine"] == pytest.approx(0.0) and turned["scale"] == pytest.approx(0.0)
    assert turned["rmse_best_scale_m"] == pytest.approx(turned["hold_m"])
    held = motion_from(y, np.zeros_like(y))
    assert held["rmse_m"] == held["hold_m"] and math.isnan(held["scale"])
    assert math.isnan(held["cosine"]) and held["rmse_best_scale_m"] == held["hold_m"]
    assert motion_from(y[:0], y[:0])["entries"] == 0


def _check_motion_report(rep: list[dict], rmse: float, hold: float, P: int) -> None:
    by = {(r["group"], r["step"]): r for r in rep}
    every = by[("all", 0)]
    assert every["rmse_m"] == pytest.approx(rmse, rel=1e-5)  # the metric's motion_rmse_m
    assert every["hold_m"] == pytest.approx(hold, rel=1e-5)  # the hold floor's
    steps = [by[("all", p)] for p in range(1, P + 1)]
    assert sum(s["entries"] for s in steps) == every["entries"] > 0
    assert by[("hands", 0)]["entries"] + by[("objects", 0)]["entries"] == every["entries"]
    assert by[("hands", 0)]["entries"] > 0 and by[("objects", 0)]["entries"] > 0
    pooled = sum(s["entries"] * s["rmse_m"] ** 2 for s in steps) / every["entries"]
    assert pooled == pytest.approx(every["rmse_m"] ** 2, rel=1e-6)
    for r in rep:
        assert r["rmse_best_scale_m"] <= r["rmse_m"] + 1e-9
        if r["cosine"] == r["cosine"]:  # the best length leaves sqrt(1 - cos^2) of hold
            best = r["hold_m"] * (1 - r["cosine"] ** 2) ** 0.5
            assert r["rmse_best_scale_m"] == pytest.approx(best, rel=1e-6, abs=1e-9)


def test_motion_report_agrees_with_the_metric_and_the_hold_floor(synth):
    from taskgraph_models.training.motion_report import motion_report

    shards, subject, paths = synth
    store = read_store(shards)
    train, test = loso_takes(store, subject)
    _, (bundle,) = load_ensemble(paths[:1])
    norm = bundle.standardiser.to_dict()
    ds = GraphWindows(store, test, norm)
    hold = evaluate(Floor.for_fold("repeat_hold", GraphWindows(store, train, norm)), ds)
    rep = motion_report(bundle.model, ds)
    _check_motion_report(rep, evaluate(bundle.model, ds)["motion_rmse_m"],
                         hold["motion_rmse_m"], store.meta.window.P)  # fmt: skip
    assert -1 <= rep[0]["cosine"] <= 1 and rep[0]["scale"] == rep[0]["scale"]  # not nan


def test_motion_report_of_the_floors_on_real_recordings(real_store):
    """zed/subject_3 held out: hold position's report is its own hold row (no displacement, so
    no gain or direction); constant velocity's agrees with its metric, and points against the
    true displacement one step ahead (the motion reverses within a stride, docs/training.md,
    "Scoring bundles, and seed ensembles"), so that only a negative gain would fit it."""
    from taskgraph_models.training.motion_report import motion_report

    subject = "zed/subject_3"
    train, test = loso_takes(real_store, subject)
    norm = real_store.meta.normalisation["folds"][subject]
    train_ds, ds = GraphWindows(real_store, train, norm), GraphWindows(real_store, test, norm)
    hold_floor = Floor.for_fold("repeat_hold", train_ds)
    hold = evaluate(hold_floor, ds)["motion_rmse_m"]
    held = motion_report(hold_floor, ds, batch_size=512)
    _check_motion_report(held, hold, hold, real_store.meta.window.P)
    assert all(math.isnan(r["scale"]) and math.isnan(r["cosine"]) for r in held)
    velocity = Floor.for_fold("successor_velocity", train_ds)
    rep = motion_report(velocity, ds, batch_size=512)
    _check_motion_report(rep, evaluate(velocity, ds)["motion_rmse_m"], hold,
                         real_store.meta.window.P)  # fmt: skip
    first = next(r for r in rep if r["group"] == "all" and r["step"] == 1)
    assert -1 < first["cosine"] < 0 and first["scale"] < 0
    assert first["rmse_best_scale_m"] < first["hold_m"] < first["rmse_m"]


def test_cli_evaluate_motion_writes_the_table(synth, tmp_path):
    shards = synth[0]
    r = _evaluate_cli(synth, tmp_path / "ev", "--motion")
    assert r.exit_code == 0, r.output
    mo = pd.read_csv(tmp_path / "ev" / "motion.csv")
    P = read_store(shards).meta.window.P
    # two bundles, their ensemble and three floors, each: every entry, P steps, hands, objects
    assert len(mo) == 6 * (P + 3)
    res = pd.read_csv(tmp_path / "ev" / "results.csv")
    for _, row in mo[(mo["group"] == "all") & (mo["step"] == 0)].iterrows():
        match = res[(res["model"] == row["model"]) & (res["seed"] == row["seed"])]
        assert row["rmse_m"] == pytest.approx(float(match["motion_rmse_m"].iloc[0]), rel=1e-5)
    md = (tmp_path / "ev" / "motion.md").read_text()
    assert "cosine" in md and f"t+{P}" in md and "motion.csv" in r.output
