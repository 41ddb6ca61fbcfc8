"""Per-take scores: ``evaluate_per_take``, the ``per_take`` rows of ``taskgraph evaluate`` and
``taskgraph cv`` (``per_take.csv``, ``per_take.md``) and the summary's takes under a floor."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import orjson
import pandas as pd
import pytest
from typer.testing import CliRunner

from bimacs_pipeline.graphs import read_store
from bimacs_taskgraph_cli.taskgraph import app
from taskgraph_models.batch import IGNORE
from taskgraph_models.bundle import Bundle
from taskgraph_models.data import GraphWindows, loso_takes
from taskgraph_models.ensemble import load_ensemble
from taskgraph_models.training.bundle_eval import ensemble_scores, score_bundles
from taskgraph_models.training.cv import (
    CVRun,
    cross_validate,
    floor_rows,
    floor_scores,
    run_dir,
)
from taskgraph_models.training.floors import FLOORS, Floor
from taskgraph_models.training.metrics import (
    ACCURACIES,
    BALANCED,
    METRICS,
    evaluate,
    evaluate_per_take,
    evaluate_with_takes,
    windows_per_take,
)
from taskgraph_models.training.report import (
    per_take_markdown,
    takes_under_floor,
    takes_under_floor_counts,
    write_results,
)
from taskgraph_models.training.trainer import TrainConfig, train_run
from tests._synth import synth_shards
from tests.sweep._sweeps import TINY_MODEL

ALL = (*METRICS, *BALANCED)
#: a 2-step budget on one thread (the decoder-only model scores ten times faster than mpnn)
TINY_CFG = TrainConfig(epochs=1, batch_size=16, max_steps_per_epoch=2, device="cpu", threads=1)


@pytest.fixture(scope="module")
def synth(tmp_path_factory: pytest.TempPathFactory):
    """Two subjects x two takes (so every test split holds two takes) and two tiny seeds of
    the fold that holds out the first subject."""
    root = tmp_path_factory.mktemp("per_take")
    shards = synth_shards(root, 2, 2, 5)
    store = read_store(shards)
    subject = store.meta.split["subjects"][0]
    train, test = loso_takes(store, subject)
    norm = store.meta.normalisation["folds"][subject]
    paths = []
    for seed in (0, 1):
        cfg = replace(TINY_CFG, seed=seed)
        train_run(store, train, test, "decoder_only", root / f"s{seed}", cfg, norm, TINY_MODEL)
        paths.append(root / f"s{seed}" / "final")
    return shards, store, subject, paths


def _test_ds(store, subject: str, takes=None) -> GraphWindows:
    _, test = loso_takes(store, subject)
    return GraphWindows(store, test if takes is None else np.asarray(takes),
                        store.meta.normalisation["folds"][subject])  # fmt: skip


def _same(a: dict, b: dict, keys=ALL) -> None:
    assert {k: a[k] for k in keys} == pytest.approx({k: b[k] for k in keys}, nan_ok=True)


# --- evaluate_per_take -------------------------------------------------------------------------


def test_one_take_per_take_is_evaluate(synth):
    """On a single-take dataset the one per-take entry is :func:`evaluate`, for a model and a
    floor, with batches that do not divide the take."""
    _, store, subject, paths = synth
    _, test = loso_takes(store, subject)
    model = Bundle.from_pretrained(paths[0]).model
    train, _ = loso_takes(store, subject)
    floor = Floor.for_fold("timing_hold", _test_ds(store, subject, train))
    for k in test:
        ds = _test_ds(store, subject, [k])
        for m in (model, floor):
            got = evaluate_per_take(m, ds, batch_size=100)
            assert list(got) == [int(k)]
            _same(got[int(k)], evaluate(m, ds, batch_size=100))


def test_per_take_pools_back_to_the_pooled_metrics(synth):
    """Over two takes, with a batch that straddles them: each take's entry is that take scored
    alone; the windows add up; every accuracy pools by its labelled entries to the pooled value
    (the accumulator counts entries, not windows), those with as many entries in every window
    by window weights too, the RMSE by its motion entries; the pooled value is
    :func:`evaluate`'s exactly."""
    _, store, subject, paths = synth
    model = Bundle.from_pretrained(paths[0]).model
    ds = _test_ds(store, subject)
    _, test = loso_takes(store, subject)
    n = windows_per_take(ds)
    assert sorted(n) == sorted(test.tolist()) and sum(n.values()) == len(ds)
    assert all(v % 100 for v in n.values())  # batches of 100 straddle the take boundary
    pooled, per_take = evaluate_with_takes(model, ds, batch_size=100)
    assert pooled == evaluate(model, ds, batch_size=100)  # bit for bit: the same batches
    assert per_take == evaluate_per_take(model, ds, batch_size=100)
    for k, got in per_take.items():
        _same(got, evaluate(model, _test_ds(store, subject, [k])))
    for k, got in evaluate_per_take(model, ds, batch_size=97).items():
        _same(got, per_take[k])
    b = ds.batch(np.arange(len(ds)))
    take_of = store.take_of_frame[ds.frames]  # (M,)
    labelled = {m: (b[y] != IGNORE).reshape(len(ds), -1).sum(1).numpy()  # (M,) entries
                for m, (_, y) in ACCURACIES.items()}  # fmt: skip
    for m, c in labelled.items():  # every accuracy pools by its labelled entries
        e = {k: c[take_of == k].sum() for k in n}
        weighted = sum(e[k] * per_take[k][m] for k in n) / sum(e.values())
        assert weighted == pytest.approx(pooled[m], rel=1e-12), m
    fixed = [m for m, c in labelled.items() if (c == c[0]).all()]
    assert {"a_next", "o_next"} <= set(fixed)  # both hands labelled at t and t + stride
    assert "a_horizon" not in fixed  # the horizon is cut at a take's end
    for m in fixed:  # where every window has as many entries, by window weights too
        weighted = sum(n[k] * per_take[k][m] for k in n) / len(ds)
        assert weighted == pytest.approx(pooled[m], rel=1e-12)
    entries = b["motion_mask"].reshape(len(ds), -1).sum(1).numpy()  # (M,) motion entries
    e = {k: entries[take_of == k].sum() for k in n}
    mse = sum(e[k] * per_take[k]["motion_rmse_m"] ** 2 for k in n) / sum(e.values())
    assert math.sqrt(mse) == pytest.approx(pooled["motion_rmse_m"], rel=1e-6)
    # the takes differ: a per-take row is not the pooled row repeated
    assert len({round(v["motion_rmse_m"], 9) for v in per_take.values()}) == 2


# --- taskgraph evaluate ------------------------------------------------------------------------


def test_score_bundles_per_take_rows_are_each_contender_per_take(synth):
    """One row per (contender, test take); the ensemble's and the floors' rows are the
    per-take evaluation of those models; a bundle's rows are what its run recorded."""
    _, store, subject, paths = synth
    scores = score_bundles(store, paths, subject)
    ds = _test_ds(store, subject)
    _, test = loso_takes(store, subject)
    ids = [store.meta.takes[k]["take_id"] for k in test]
    pt = pd.DataFrame(scores.per_take)
    assert len(scores.rows) == 2 + 1 + len(FLOORS)
    assert len(pt) == len(scores.rows) * len(ids)
    assert list(pt.columns[:7]) == ["model", "subject", "seed", "bundle", "take", "windows",
                                    "a_next"]  # fmt: skip
    for row in scores.rows:
        mine = pt[(pt["model"] == row["model"]) & (pt["seed"] == row["seed"])
                  & (pt["bundle"] == row["bundle"])]  # fmt: skip
        assert list(mine["take"]) == ids and mine["windows"].sum() == len(ds)
    n = windows_per_take(ds)
    assert list(pt["windows"][:2]) == [n[int(k)] for k in test]
    by = pt.set_index(["model", "take"])
    ensemble, _ = load_ensemble(paths)
    train, _ = loso_takes(store, subject)
    train_ds = GraphWindows(store, train, Bundle.from_pretrained(paths[0]).standardiser.to_dict())
    want = {"decoder_only:ensemble": evaluate_per_take(ensemble, ds)}
    want |= {f"floor:{k}": evaluate_per_take(Floor.for_fold(k, train_ds), ds) for k in FLOORS}
    for model, per_take in want.items():
        for k, m in per_take.items():
            _same(by.loc[(model, store.meta.takes[k]["take_id"])], m)
    for p in paths:  # the trainer stored the same rows in metrics.json
        recorded = orjson.loads((p.parent / "metrics.json").read_bytes())["test_per_take"]
        mine = pt[pt["bundle"] == str(p)].reset_index(drop=True)
        assert [r["take"] for r in recorded] == list(mine["take"])
        for i, r in enumerate(recorded):
            assert r["windows"] == mine.loc[i, "windows"]
            _same(mine.loc[i], {k: np.nan if v is None else v for k, v in r.items()})
    # the pooled rows are unchanged: each is the evaluate of its model
    pooled = next(r for r in scores.rows if r["model"] == "decoder_only:ensemble")
    _same(pooled, evaluate(ensemble, ds))


def test_cli_evaluate_writes_per_take_files(synth, tmp_path):
    shards, _, subject, paths = synth
    bundles = [x for p in paths for x in ("--bundle", str(p))]
    r = CliRunner().invoke(app, ["evaluate", "--shards", str(shards), "--test-subject", subject,
                                 "--out", str(tmp_path / "ev"), "--device", "cpu",
                                 *bundles])  # fmt: skip
    assert r.exit_code == 0, r.output
    assert "per_take.csv" in r.output
    pt = pd.read_csv(tmp_path / "ev" / "per_take.csv")
    assert len(pt) == 6 * 2 and set(ALL) <= set(pt.columns)
    md = (tmp_path / "ev" / "per_take.md").read_text()
    for take in pt["take"].unique():
        assert f"| {take} | floor:repeat_hold |" in md and f"| {take} | decoder_only seed 0 |" in md
    summary = (tmp_path / "ev" / "summary.md").read_text()
    lines = takes_under_floor(pt)
    assert lines is not None
    if lines:
        assert "**Takes under a floor**" in summary and all(x in md for x in lines)
    else:
        assert "Every model is within 0.01 of the best floor on every take" in summary


# --- taskgraph cv -----------------------------------------------------------------------------


def test_cv_writes_per_take_rows_and_recomputes_them_for_old_runs(tmp_path):
    """``per_take.csv`` holds every fold's runs, floors and seed ensemble on every test take;
    a run whose ``metrics.json`` predates ``test_per_take`` gets the same rows, computed from
    its ``final/`` bundle."""
    shards = synth_shards(tmp_path, 2, 2, 5)
    store = read_store(shards)
    out = tmp_path / "cv"

    def cv() -> pd.DataFrame:
        cross_validate(store, ["decoder_only"], out, seeds=(0, 1), cfg=TINY_CFG,
                       model_overrides=TINY_MODEL, ensemble=True)  # fmt: skip
        return pd.read_csv(out / "per_take.csv")

    pt = cv()
    subjects = store.meta.split["subjects"]
    floors = floor_scores(store, subjects=subjects)
    assert len(pt) == len(subjects) * 2 * (len(FLOORS) + 2 + 1)  # takes x (floors, seeds, ens)
    for subject in subjects:
        _, test = loso_takes(store, subject)
        ids = sorted(store.meta.takes[k]["take_id"] for k in test)
        mine = pt[pt["subject"] == subject]
        for (model, seed), g in mine.groupby(["model", "seed"]):
            assert sorted(g["take"]) == ids, (model, seed)
            assert g["windows"].sum() == len(_test_ds(store, subject))
        assert set(zip(mine["model"], mine["seed"], strict=True)) == {
            *((f"floor:{k}", -1) for k in FLOORS), ("decoder_only", 0), ("decoder_only", 1),
            ("decoder_only:ensemble", -1)}  # fmt: skip
        folder = out / "decoder_only" / subject.replace("/", "_")
        _, ens = ensemble_scores(store, [folder / "seed0" / "final", folder / "seed1" / "final"],
                                 test, subject)  # fmt: skip
        got = mine[mine["model"] == "decoder_only:ensemble"].set_index("take")
        for r in ens:
            _same(got.loc[r["take"]], r)
    want_floors = pd.DataFrame(floors.per_take).set_index(["subject", "model", "take"])
    got_floors = pt[pt["seed"] == -1].set_index(["subject", "model", "take"])
    for key, r in want_floors.iterrows():
        _same(got_floors.loc[key], r)
    assert floor_rows(store, subjects=subjects) == floors.rows  # the pooled floors unchanged

    # a run finished before test_per_take existed: the key deleted, the tables re-aggregated
    subject = subjects[0]
    run = run_dir(out, CVRun("decoder_only", subject, 1))
    metrics = orjson.loads((run / "metrics.json").read_bytes())
    stored = metrics.pop("test_per_take")
    assert len(stored) == 2
    (run / "metrics.json").write_bytes(orjson.dumps(metrics))
    again = cv()
    assert "test_per_take" not in orjson.loads((run / "metrics.json").read_bytes())  # read only
    assert len(again) == len(pt)
    rec = again[(again["model"] == "decoder_only") & (again["seed"] == 1)
                & (again["subject"] == subject)]  # fmt: skip
    assert list(rec["take"]) == [r["take"] for r in stored]
    for (_, r), s in zip(rec.iterrows(), stored, strict=True):
        assert r["windows"] == s["windows"]
        _same(r, {k: np.nan if v is None else v for k, v in s.items()})
    md = (out / "summary.md").read_text()
    lines = takes_under_floor(again)  # a tiny model: some take is under a floor
    per_take_md = (out / "per_take.md").read_text()
    assert lines and "**Takes under a floor**" in md
    assert all(f"- {x}\n" in per_take_md for x in lines)
    assert "| floor:repeat_hold |" in per_take_md
    counts = takes_under_floor_counts(again).set_index("row")
    for label in ("decoder_only seed 0", "decoder_only seed 1", "decoder_only:ensemble"):
        n = sum(x.startswith(f"{label}, take ") for x in lines)
        assert counts.loc[label, "takes"] == len(subjects) * 2  # 2 folds x 2 test takes
        assert counts.loc[label, METRICS].max() <= n <= counts.loc[label, METRICS].sum()


# --- the summary's takes under a floor ----------------------------------------------------------


def _per_take_table(**model_on_t1: float) -> pd.DataFrame:
    """Two takes of one subject, two floors and a model (seed 0) and its ensemble (seed -1):
    every metric 0.5 (RMSE 0.1 m) unless set; ``model_on_t1`` sets the model's metrics on t1."""
    base = dict.fromkeys(ALL, 0.5) | {"motion_rmse_m": 0.1}
    rows = []
    for take in ("s/t1", "s/t2"):
        rows.append({"model": "floor:repeat_hold", "seed": -1, **base, "a_next": 0.90})
        rows.append({"model": "floor:timing_hold", "seed": -1, **base, "a_next": 0.80,
                     "motion_rmse_m": 0.08})  # fmt: skip
        rows.append({"model": "m", "seed": 0, **base, "a_next": 0.95, "motion_rmse_m": 0.05,
                     **(model_on_t1 if take == "s/t1" else {})})  # fmt: skip
        rows.append({"model": "m:ensemble", "seed": -1, **base, "a_next": 0.95,
                     "motion_rmse_m": 0.05})  # fmt: skip
        rows[-4:] = [r | {"subject": "s", "take": take, "windows": 10} for r in rows[-4:]]
    return pd.DataFrame(rows)


def test_takes_under_a_floor_are_named_and_none_is_said_where_none_is(tmp_path):
    """A model under the best floor of a take by more than 0.01 is named with the take, the
    metric, its value, the floor and the floor's value; by 0.01 or less, or on a NaN, it is
    not; where none is, the summary says so. The pooled tables above are unchanged."""
    bad = _per_take_table(a_next=0.85, motion_rmse_m=0.095, o_next=float("nan"))
    assert takes_under_floor(bad) == [
        "m seed 0, take s/t1: a_{t+1} 0.850 vs floor repeat_hold 0.900; "
        "RMSE x (m) 0.095 vs floor timing_hold 0.080"
    ]
    edge = _per_take_table(a_next=0.891, motion_rmse_m=0.089)  # within 0.01 of both floors
    assert takes_under_floor(edge) == []
    assert takes_under_floor(bad[~bad["model"].str.startswith("floor:")]) is None
    rows = pd.DataFrame([{"model": "floor:repeat_hold", "subject": "s", "seed": -1,
                          **dict.fromkeys(METRICS, 0.5)},
                         {"model": "m", "subject": "s", "seed": 0,
                          **dict.fromkeys(METRICS, 0.6)}])  # fmt: skip
    plain = (write_results(rows, tmp_path / "plain", "T")["markdown"]).read_text()
    paths = write_results(rows, tmp_path / "bad", "T", per_take=bad)
    md = paths["markdown"].read_text()
    assert md.startswith(plain)  # the pooled part as before
    tail = md[len(plain) :]
    assert "**Takes under a floor**" in tail
    # the summary counts: m seed 0 is under a floor on 1 of its 2 takes on a_{t+1} and RMSE
    row = next(x for x in tail.splitlines() if x.startswith("| m seed 0 |"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells == ["m seed 0", *("1" if m in ("a_next", "motion_rmse_m") else "0"
                                   for m in METRICS), "2"]  # fmt: skip
    assert next(x for x in tail.splitlines() if x.startswith("| m:ensemble |")).count(" 0 |") == 7
    listed = paths["per_take_md"].read_text()
    assert "- m seed 0, take s/t1: a_{t+1} 0.850 vs floor repeat_hold 0.900" in listed
    assert "- m seed 0, take s/t2" not in listed and "- m:ensemble" not in listed
    assert pd.read_csv(paths["per_take_csv"]).shape == bad.shape
    good = write_results(rows, tmp_path / "good", "T", per_take=edge)["markdown"].read_text()
    assert "Takes under a floor" not in good
    assert "Every model is within 0.01 of the best floor on every take and metric." in good


def test_per_take_markdown_lists_each_take_s_floors_first():
    table = per_take_markdown(_per_take_table(a_next=0.85))
    lines = [x for x in table.splitlines() if x.startswith("| s/")]
    assert [x.split(" | ")[1] for x in lines] == ["floor:repeat_hold", "floor:timing_hold",
                                                 "m seed 0", "m:ensemble"] * 2  # fmt: skip
    assert lines[2].startswith("| s/t1 | m seed 0 | 10 | 85.0 |") and lines[2].endswith(
        "| 0.050 |")  # fmt: skip
    assert "take s/t1: a_{t+1} 0.850 vs floor repeat_hold 0.900" in table


# --- the real recordings ------------------------------------------------------------------------


def test_floors_per_take_on_a_real_held_out_subject(real_store):
    """zed/subject_3 held out: every floor has one row per test take, whose windows add up to
    the pooled count; the pooled rows are those of :func:`floor_rows`, and the takes spread
    around the pooled value (the floors are not equally hard on every take)."""
    subject = "zed/subject_3"
    _, test = loso_takes(real_store, subject)
    assert len(test) >= 2
    ds = GraphWindows(real_store, test, real_store.meta.normalisation["folds"][subject])
    scored = floor_scores(real_store, subjects=[subject])
    assert scored.rows == floor_rows(real_store, subjects=[subject])
    pt = pd.DataFrame(scored.per_take)
    ids = [real_store.meta.takes[k]["take_id"] for k in test]
    for kind in FLOORS:
        mine = pt[pt["model"] == f"floor:{kind}"]
        assert list(mine["take"]) == ids
        assert mine["windows"].sum() == len(ds)
        pooled = next(r for r in scored.rows if r["model"] == f"floor:{kind}")
        for m in ("a_next", "motion_rmse_m"):
            assert mine[m].min() <= pooled[m] <= mine[m].max()
        assert mine["motion_rmse_m"].max() > mine["motion_rmse_m"].min()


def test_cv_writes_the_validation_rows_a_choice_reads(tmp_path):
    """``validation.csv`` holds each run's selected epoch on its validation takes and every floor
    fitted on its fit takes and scored on the same validation takes, recomputed here from the
    takes the run names; ``validation.md`` compares them; no test score is among them."""
    shards = synth_shards(tmp_path, 2, 2, 5)
    store = read_store(shards)
    out = tmp_path / "cv"
    cfg = replace(TINY_CFG, epochs=2)
    cross_validate(store, ["decoder_only"], out, seeds=(0, 1), cfg=cfg,
                   model_overrides=TINY_MODEL)  # fmt: skip
    val = pd.read_csv(out / "validation.csv")
    subjects = store.meta.split["subjects"]
    assert len(val) == len(subjects) * 2 * (1 + len(FLOORS))  # folds x seeds x (run, floors)
    ids = {t["take_id"]: k for k, t in enumerate(store.meta.takes)}
    for subject in subjects:
        for seed in (0, 1):
            folder = run_dir(out, CVRun("decoder_only", subject, seed))
            done = orjson.loads((folder / "metrics.json").read_bytes())
            mine = val[(val["subject"] == subject) & (val["seed"] == seed)].set_index("model")
            picked = next(h for h in done["history"] if h["epoch"] == done["best_epoch"])
            assert mine.loc["decoder_only", "epoch"] == done["best_epoch"]
            _same(mine.loc["decoder_only"], picked["val"], METRICS)
            assert mine.loc["decoder_only", "a_future"] != done["test"]["a_future"] or (
                mine.loc["decoder_only", "motion_rmse_m"] != done["test"]["motion_rmse_m"])
            prov = orjson.loads((folder / "final" / "config.json").read_bytes())["provenance"]
            fit = np.array([ids[t] for t in prov["shards"]["take_ids"]])
            held = np.array([ids[t] for t in prov["shards"]["validation_take_ids"]])
            norm = store.meta.normalisation["folds"][subject]
            fit_ds, val_ds = GraphWindows(store, fit, norm), GraphWindows(store, held, norm)
            for kind in FLOORS:
                _same(mine.loc[f"floor:{kind}"], evaluate(Floor.for_fold(kind, fit_ds), val_ds),
                      METRICS)  # fmt: skip
    md = (out / "validation.md").read_text()
    assert "never the test rows" in md and "| floor:timing_hold |" in md
    assert "Choices of recipe read `validation.md`" in (out / "summary.md").read_text()


def test_the_summary_has_each_fold_beside_its_best_floor():
    """Per held-out person: each metric's best floor of that fold, each model's mean over its
    seeds and the ensemble as it is, cells not above the fold's best floor in italics."""
    from taskgraph_models.training.report import per_fold_markdown

    base = dict.fromkeys(METRICS, 0.5) | {"motion_rmse_m": 0.1}
    rows = pd.DataFrame([
        {"model": "floor:repeat_hold", "subject": "p/a", "seed": -1, **base},
        {"model": "floor:timing_hold", "subject": "p/a", "seed": -1, **base, "a_future": 0.8},
        {"model": "mpnn", "subject": "p/a", "seed": 0, **base, "a_future": 0.7, "a_next": 0.6},
        {"model": "mpnn", "subject": "p/a", "seed": 1, **base, "a_future": 0.9, "a_next": 0.6},
        {"model": "mpnn:ensemble", "subject": "p/a", "seed": -1, **base, "a_future": 0.95,
         "motion_rmse_m": 0.05},
        {"model": "floor:repeat_hold", "subject": "p/b", "seed": -1, **base},
        {"model": "mpnn", "subject": "p/b", "seed": 0, **base, "motion_rmse_m": 0.2},
    ])  # fmt: skip
    md = per_fold_markdown(rows)
    lines = [x for x in md.splitlines() if x.startswith("|")]
    cells = {(i, j): c.strip() for i, x in enumerate(lines) for j, c in enumerate(x.split("|"))}
    col = {m: 3 + k for k, m in enumerate(m for m in METRICS)}  # | held out | row | metrics
    assert cells[(2, 1)] == "p/a" and cells[(2, 2)] == "best floor"
    assert cells[(2, col["a_future"])] == "80.0"  # the fold's best floor, not the first
    assert cells[(3, 2)] == "mpnn (mean of 2 seeds)" and cells[(3, col["a_future"])] == "_80.0_"
    assert cells[(3, col["a_next"])] == "60.0"  # above the floors' 50.0
    assert cells[(4, 2)] == "mpnn:ensemble" and cells[(4, col["a_future"])] == "95.0"
    assert cells[(4, col["motion_rmse_m"])] == "0.050" and cells[(4, col["o_next"])] == "_50.0_"
    assert cells[(5, 1)] == "p/b" and cells[(6, col["motion_rmse_m"])] == "_0.200_"
    assert per_fold_markdown(rows[rows["subject"] == "p/a"]) == ""  # one fold: no section
