"""Training, resume, reproducibility, checkpoints, finetuning, CV tables and the CLI."""

from __future__ import annotations

import json

import numpy as np
import orjson
import pytest
import torch
from typer.testing import CliRunner

from bimacs_pipeline.graphs import GraphConfig, build_graphs, read_store
from bimacs_taskgraph_cli.taskgraph import app
from taskgraph_models.data import GraphWindows, loso_takes
from taskgraph_models.models import MODELS, build_model
from taskgraph_models.training.checkpoint import CheckpointError, load_checkpoint
from taskgraph_models.training.cv import cross_validate
from taskgraph_models.training.export import export_bundle, load_bundle
from taskgraph_models.training.finetune import finetune
from taskgraph_models.training.loss import TaskLoss, inverse_frequency
from taskgraph_models.training.trainer import TrainConfig, train_run
from tests._synth import synth_shards

TINY = {"d_mp": 16, "decoder": {"d_ff": 16, "mlp_hidden": 16, "motion_hidden": 8}}
QUICK = TrainConfig(epochs=2, batch_size=16, max_steps_per_epoch=2, seed=3)


@pytest.fixture(scope="module")
def tiny_shards(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny")
    return synth_shards(root, 2, 1, 5)


@pytest.fixture(scope="module")
def store(tiny_shards):
    return read_store(tiny_shards)


def _fold(store):
    subject = store.meta.split["subjects"][0]
    tr, te = loso_takes(store, subject)
    return tr, te, store.meta.normalisation["folds"][subject]


def _weights(model):
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


def test_inverse_frequency_weights():
    w = inverse_frequency(np.array([0, 0, 0, 1, -1]), 3)
    assert w[1] == pytest.approx(3 * w[0]) and w[2] == 1.0
    assert float(w[:2].mean()) == pytest.approx(1.0)


def test_loss_is_finite_and_weighted(store):
    tr, _, norm = _fold(store)
    ds = GraphWindows(store, tr, norm)
    b = ds.batch(np.arange(8))
    model = build_model("mpnn", window=ds.spec, **TINY)
    terms = TaskLoss.from_dataset(ds)(model(b), b)
    assert torch.isfinite(terms.total)
    assert set(terms.terms) == {
        "next_action",
        "future_action",
        "horizon_action",
        "next_object",
        "future_object",
        "horizon_object",
        "motion_mse",
    }


def test_resume_equals_uninterrupted_and_seeds_reproduce(store, tmp_path):
    tr, te, norm = _fold(store)
    a = train_run(store, tr, te, "mpnn", tmp_path / "a", QUICK, norm, TINY)
    b1 = train_run(
        store,
        tr,
        te,
        "mpnn",
        tmp_path / "b",
        QUICK.__class__(**{**QUICK.__dict__, "epochs": 1}),
        norm,
        TINY,
    )
    assert b1.resumed_from is None
    b2 = train_run(store, tr, te, "mpnn", tmp_path / "b", QUICK, norm, TINY)
    assert b2.resumed_from == 1
    wa = load_checkpoint(tmp_path / "a" / "final").model.state_dict()
    wb = load_checkpoint(tmp_path / "b" / "final").model.state_dict()
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    assert a.metrics == b2.metrics
    assert [h["loss"] for h in a.history] == [h["loss"] for h in b2.history]
    for m in ("a_next", "o_horizon"):
        assert 0.0 <= a.metrics[m] <= 1.0
    assert a.metrics["motion_rmse_m"] > 0


def test_checkpoint_refuses_mismatches(store, tmp_path):
    tr, te, norm = _fold(store)
    train_run(store, tr, te, "decoder_only", tmp_path / "r", QUICK, norm, TINY)
    ck = tmp_path / "r" / "final"
    meta = orjson.loads((ck / "checkpoint.json").read_bytes())
    assert meta["normalisation"] == norm and meta["vocabulary"] == store.meta.vocabulary
    assert meta["window"]["H"] == 4 and "graph_config" in meta
    bad_vocab = dict(store.meta.vocabulary, actions=store.meta.vocabulary["actions"][:-1])
    with pytest.raises(CheckpointError, match="vocabulary differs"):
        load_checkpoint(ck, expect_vocabulary=bad_vocab)
    with pytest.raises(CheckpointError, match="window"):
        load_checkpoint(ck, expect_window={**meta["window"], "H": 10})
    meta["model_config"]["d_mp"] = 32
    (ck / "checkpoint.json").write_bytes(orjson.dumps(meta))
    with pytest.raises(CheckpointError, match="do not fit"):
        load_checkpoint(ck)
    meta["format_version"] = 99
    (ck / "checkpoint.json").write_bytes(orjson.dumps(meta))
    with pytest.raises(CheckpointError, match="format version 99"):
        load_checkpoint(ck)


def test_finetune_trains_the_decoder_only(store, tmp_path):
    tr, te, norm = _fold(store)
    train_run(store, tr, te, "mpnn", tmp_path / "pre", QUICK, norm, TINY)
    pre = load_checkpoint(tmp_path / "pre" / "final").model
    res = finetune(tmp_path / "pre" / "final", store, te, tr, tmp_path / "ft", QUICK)
    post = load_checkpoint(tmp_path / "ft" / "final").model
    enc_before = {k: v for k, v in pre.encoder.state_dict().items()}
    assert all(torch.equal(v, post.encoder.state_dict()[k]) for k, v in enc_before.items())
    changed = [
        k
        for k, v in pre.decoder.state_dict().items()
        if not torch.equal(v, post.decoder.state_dict()[k])
    ]
    assert changed
    assert res.metrics


def test_export_bundle_loads_and_predicts_the_same(store, tmp_path):
    tr, te, norm = _fold(store)
    train_run(store, tr, te, "dreher", tmp_path / "r", QUICK, norm, TINY)
    bundle = export_bundle(tmp_path / "r" / "final", tmp_path / "bundle")
    assert not (bundle / "optimizer.pt").exists()
    ck, b = load_bundle(bundle), GraphWindows(store, te, norm).batch(np.arange(4))
    ref = load_checkpoint(tmp_path / "r" / "final").model.eval()
    with torch.no_grad():
        assert torch.equal(ck.model(b)["motion"], ref(b)["motion"])
    assert json.loads((bundle / "checkpoint.json").read_text())["kind"] == "bundle"


def test_cross_validation_tables_and_plot(store, tmp_path):
    df = cross_validate(
        store,
        ["mpnn", "decoder_only"],
        tmp_path / "cv",
        seeds=(0,),
        cfg=TrainConfig(epochs=1, batch_size=16, max_steps_per_epoch=1),
        model_overrides=TINY,
    )
    runs = df[~df.model.str.startswith("floor:")]
    assert len(runs) == 4  # 2 models x 2 held-out subjects x 1 seed
    floors = df[df.model.str.startswith("floor:")]
    assert sorted(floors.model.unique()) == ["floor:repeat_hold", "floor:successor_velocity"]
    assert len(floors) == 4 and (floors.seed == -1).all()
    for f in ("results.csv", "results.json", "summary.md", "results.png"):
        assert (tmp_path / "cv" / f).stat().st_size > 0
    md = (tmp_path / "cv" / "summary.md").read_text()
    assert "| mpnn |" in md and "| decoder_only |" in md and "| floor:repeat_hold |" in md
    assert "Balanced (macro) accuracy" in md and "floor" in md.split("Balanced")[1]
    again = cross_validate(
        store,
        ["mpnn"],
        tmp_path / "cv",
        seeds=(0,),
        cfg=TrainConfig(epochs=1, batch_size=16, max_steps_per_epoch=1),
        model_overrides=TINY,
    )
    keep = (df.model == "mpnn") | df.model.str.startswith("floor:")
    assert again.equals(df[keep].reset_index(drop=True))  # finished runs reused


@pytest.fixture(scope="module")
def real_shards(real_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("real_sh")
    build_graphs(real_dataset, out, GraphConfig(mirror=False))
    return out


@pytest.mark.parametrize("name", list(MODELS))
def test_every_model_forward_backward_on_a_real_batch(real_shards, name):
    st = read_store(real_shards)
    tr, _ = loso_takes(st, "zed/subject_3")
    ds = GraphWindows(st, tr, st.meta.normalisation["folds"]["zed/subject_3"])
    b = ds.batch(np.random.default_rng(0).choice(len(ds), 8, replace=False))
    torch.manual_seed(0)
    model = build_model(name)
    loss = TaskLoss.from_dataset(ds)(model(b), b).total
    loss.backward()
    assert torch.isfinite(loss)
    grads = [p.grad for p in model.parameters() if p.requires_grad]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)


def store_subjects(shards):
    return read_store(shards).meta.split["subjects"]


def test_cli_models_and_cv(tiny_shards, tmp_path):
    r = CliRunner().invoke(app, ["models"])
    assert r.exit_code == 0, r.output
    for name in MODELS:
        assert name in r.output
    r = CliRunner().invoke(
        app,
        [
            "cv",
            "--shards",
            str(tiny_shards),
            "--out",
            str(tmp_path / "c"),
            "--model",
            "decoder_only",
            "--seeds",
            "1",
            "--epochs",
            "1",
            "--batch",
            "16",
            "--max-steps",
            "1",
        ],
    )
    assert r.exit_code == 0, r.output
    assert (tmp_path / "c" / "results.png").exists()
    r = CliRunner().invoke(
        app, ["baselines", "--shards", str(tiny_shards), "--out", str(tmp_path / "b")]
    )
    assert r.exit_code == 0, r.output
    for s in store_subjects(tiny_shards):
        assert f"floor:repeat_hold @ {s}" in r.output
    assert (tmp_path / "b" / "results.csv").read_text().count("floor:") == 4
    r = CliRunner().invoke(
        app, ["cv", "--shards", str(tiny_shards), "--out", str(tmp_path / "x"), "--model", "nope"]
    )
    assert r.exit_code == 2 and "nope" in r.output


@pytest.fixture(scope="module")
def two_take_shards(tmp_path_factory):
    root = tmp_path_factory.mktemp("two")
    return read_store(synth_shards(root, 2, 2, 4))


def test_best_validation_epoch_is_final_and_early_stopping_ends_the_run(two_take_shards, tmp_path):
    st = two_take_shards
    tr, te, norm = _fold(st)
    cfg = TrainConfig(epochs=6, batch_size=16, max_steps_per_epoch=3, seed=1, lr=3e-2,
                      validation="take", patience=1)  # fmt: skip
    res = train_run(st, tr, te, "decoder_only", tmp_path / "r", cfg, norm, TINY)
    m = orjson.loads((tmp_path / "r" / "metrics.json").read_bytes())
    val_loss = [h["val"]["loss"] for h in m["history"]]
    assert res.best_epoch == int(np.argmin(val_loss)) == m["best_epoch"]
    assert len(val_loss) == min(6, res.best_epoch + 2)  # stopped 1 epoch after the last gain
    assert "validation takes" in m["validation"] and m["val_floors"]["repeat_hold"]
    meta = orjson.loads((tmp_path / "r" / "final" / "checkpoint.json").read_bytes())
    assert meta["train"]["epoch"] == res.best_epoch
    val_ids = set(meta["shards"]["validation_take_ids"])
    assert val_ids and not val_ids & set(meta["shards"]["take_ids"])
    assert (tmp_path / "r" / "curves.png").stat().st_size > 0
    assert not (tmp_path / "r" / "best").exists()
