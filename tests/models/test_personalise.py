"""Personalisation: decoder-only finetuning on a new person's first takes, tested on the others
(``TargetSplit(subject=..., fit_takes=...)``, ``taskgraph finetune --subject --fit-takes``)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from bimacs_pipeline.graphs import read_store
from bimacs_taskgraph_cli.taskgraph import app
from taskgraph_models.bundle import Bundle
from taskgraph_models.data import GraphWindows, loso_takes
from taskgraph_models.training.finetune import TargetSplit
from taskgraph_models.training.metrics import evaluate
from taskgraph_models.training.trainer import TrainConfig, train_run
from tests._synth import synth_shards

TINY = {"d_mp": 16, "decoder": {"d_ff": 16, "mlp_hidden": 16, "motion_hidden": 8}}
QUICK = TrainConfig(epochs=1, batch_size=16, max_steps_per_epoch=2, seed=1, validation="none")


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    """Two synthetic subjects of three takes each, with mirrored copies."""
    return synth_shards(tmp_path_factory.mktemp("pers"), 2, 3, 11, mirror=True)


@pytest.fixture(scope="module")
def store(shards):
    return read_store(shards)


@pytest.fixture(scope="module")
def folds(store, tmp_path_factory):
    """Per subject, a tiny MPNN of the fold that held that subject out."""
    root = tmp_path_factory.mktemp("pers_runs")
    out = {}
    for s in store.meta.split["subjects"]:
        tr, te = loso_takes(store, s)
        norm = store.meta.normalisation["folds"][s]
        train_run(store, tr, te, "mpnn", root / s.replace("/", "_"), QUICK, norm, TINY)
        out[s] = root / s.replace("/", "_") / "final"
    return out


def test_the_split_fits_on_the_first_takes_and_tests_on_the_others(store):
    s = store.meta.split["subjects"][1]
    takes = store.meta.takes
    fit, test, how = TargetSplit(subject=s, fit_takes=1).takes(store)
    recs = list(dict.fromkeys(t["source_take"] for t in takes if t["subject_key"] == s))
    assert len(recs) == 3
    assert {takes[i]["source_take"] for i in fit} == {recs[0]}
    assert sorted(bool(takes[i]["augmentation"]) for i in fit) == [False, True]  # and its mirror
    assert [takes[i]["take_id"] for i in test] == recs[1:]  # unaugmented, in the shards' order
    assert "first 1 of 3 recordings" in how
    two = TargetSplit(subject=s, fit_takes=2).takes(store)
    assert len(two[0]) == 4 and len(two[1]) == 1
    with pytest.raises(ValueError, match="has 3 recordings"):
        TargetSplit(subject=s, fit_takes=3).takes(store)
    with pytest.raises(ValueError, match="no recordings of subject 'nobody/x'"):
        TargetSplit(subject="nobody/x", fit_takes=1).takes(store)
    with pytest.raises(ValueError, match="both subject and fit_takes"):
        TargetSplit(subject=s)


def test_finetune_personalises_a_held_out_checkpoint_and_refuses_one_that_saw_the_person(
    store, shards, folds, tmp_path
):
    s, other = store.meta.split["subjects"][1], store.meta.split["subjects"][0]
    run = CliRunner().invoke(app, [
        "finetune", "--checkpoint", str(folds[s]), "--shards", str(shards), "--out",
        str(tmp_path / "ft"), "--subject", s, "--fit-takes", "2", "--epochs", "2",
        "--max-steps", "2", "--batch", "16", "--validation", "take", "--select-on",
        "motion_rmse_m", "-q",
    ])  # fmt: skip
    assert run.exit_code == 0, run.output
    rows = json.loads((tmp_path / "ft" / "results.json").read_text())
    by = {r["model"]: r for r in rows}
    assert {"target only", "pretrained", "finetuned"} <= set(by)
    assert f"{s}: fit on its first 2 of 3" in (tmp_path / "ft" / "summary.md").read_text()
    # the finetuning validated on one of the two fit takes, selecting on the motion
    prov = Bundle.from_pretrained(tmp_path / "ft" / "finetuned" / "seed0" / "final").provenance
    fit, test, _ = TargetSplit(subject=s, fit_takes=2).takes(store)
    fit_recs = {store.meta.takes[i]["source_take"] for i in fit}
    assert prov["train"]["selected_on"] == "motion_rmse_m"
    assert len(prov["shards"]["validation_take_ids"]) == 1
    assert {t.split("#")[0] for t in prov["shards"]["validation_take_ids"]} < fit_recs
    # the pretrained row is the checkpoint scored on the subject's last take only
    ck = Bundle.from_pretrained(folds[s])
    ref = evaluate(ck.model, GraphWindows(store, test, ck.standardiser.to_dict()))
    assert by["pretrained"]["motion_rmse_m"] == pytest.approx(ref["motion_rmse_m"], rel=1e-6)
    assert np.isfinite(by["finetuned"]["motion_rmse_m"])
    assert by["finetuned"]["motion_rmse_m"] != by["pretrained"]["motion_rmse_m"]
    # the other fold's checkpoint trained on this person: refused before any training
    bad = CliRunner().invoke(app, [
        "finetune", "--checkpoint", str(folds[other]), "--shards", str(shards), "--out",
        str(tmp_path / "leak"), "--subject", s, "--fit-takes", "1", "--epochs", "1", "-q",
    ])  # fmt: skip
    assert bad.exit_code == 2
    assert "trained or validated on" in bad.output and s in bad.output
    assert not (tmp_path / "leak" / "finetuned").exists()
