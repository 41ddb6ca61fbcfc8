"""Training, resume, reproducibility, checkpoints, finetuning, CV tables and the CLI."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import orjson
import pytest
import torch
from typer.testing import CliRunner

from bimacs_pipeline.config_io import to_dict
from bimacs_pipeline.graphs import GraphConfig, build_graphs, read_store
from bimacs_pipeline.vocab import Vocabulary
from bimacs_taskgraph_cli.taskgraph import app
from taskgraph_models.bundle import Bundle, BundleError
from taskgraph_models.data import GraphWindows, loso_takes
from taskgraph_models.models import MODELS, build_model
from taskgraph_models.training.cv import cross_validate
from taskgraph_models.training.finetune import finetune
from taskgraph_models.training.loss import TaskLoss, inverse_frequency
from taskgraph_models.training.metrics import skill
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
    heads = {f"{s}_{k}" for s in ("next", "future", "horizon") for k in ("action", "object")}
    assert set(terms.terms) == heads | {"motion_mse"}


def test_resume_equals_uninterrupted_and_seeds_reproduce(store, tmp_path):
    tr, te, norm = _fold(store)
    a = train_run(store, tr, te, "mpnn", tmp_path / "a", QUICK, norm, TINY)
    b1 = train_run(store, tr, te, "mpnn", tmp_path / "b", replace(QUICK, epochs=1), norm, TINY)
    assert b1.resumed_from is None
    b2 = train_run(store, tr, te, "mpnn", tmp_path / "b", QUICK, norm, TINY)
    assert b2.resumed_from == 1
    wa = Bundle.from_pretrained(tmp_path / "a" / "final").model.state_dict()
    wb = Bundle.from_pretrained(tmp_path / "b" / "final").model.state_dict()
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    assert a.metrics == b2.metrics
    assert [h["loss"] for h in a.history] == [h["loss"] for h in b2.history]
    for m in ("a_next", "o_horizon"):
        assert 0.0 <= a.metrics[m] <= 1.0
    assert a.metrics["motion_rmse_m"] > 0


def test_resume_with_dropout_and_scene_drop_equals_uninterrupted(store, tmp_path):
    """The model's own randomness is drawn from a (seed, epoch) stream: a resumed run with
    dropout and scene_drop gives the uninterrupted run's weights."""
    tr, te, norm = _fold(store)
    noisy = TINY | {"decoder": TINY["decoder"] | {"dropout": 0.2, "scene_drop": 0.5}}
    train_run(store, tr, te, "mpnn", tmp_path / "a", QUICK, norm, noisy)
    train_run(store, tr, te, "mpnn", tmp_path / "b", replace(QUICK, epochs=1), norm, noisy)
    assert train_run(store, tr, te, "mpnn", tmp_path / "b", QUICK, norm, noisy).resumed_from == 1
    wa = Bundle.from_pretrained(tmp_path / "a" / "last").model.state_dict()
    wb = Bundle.from_pretrained(tmp_path / "b" / "last").model.state_dict()
    assert all(torch.equal(wa[k], wb[k]) for k in wa)


def test_scene_drop_hides_the_scene_from_the_stage_classifiers(store):
    """scene_drop = 1: in training, stages 1 and 2 see a zero scene summary (their logits do
    not depend on the encoder); in evaluation they always see it."""
    tr, _, norm = _fold(store)
    b = GraphWindows(store, tr, norm).batch(np.arange(4))
    model = build_model("mpnn", window=store.meta.window,
                        **(TINY | {"decoder": TINY["decoder"] | {"scene_drop": 1.0}}))  # fmt: skip
    dec = model.decoder
    g1, g2 = torch.randn(4, 16), torch.randn(4, 16)
    heads = ("next_action", "future_object")
    dec.train()
    a, c = dec.stages(g1, b)[0], dec.stages(g2, b)[0]
    assert all(torch.equal(a[k], c[k]) for k in heads)
    dec.eval()
    a, c = dec.stages(g1, b)[0], dec.stages(g2, b)[0]
    assert not torch.allclose(a["next_action"], c["next_action"])


def test_bundle_refuses_mismatches(store, tmp_path):
    tr, te, norm = _fold(store)
    train_run(store, tr, te, "decoder_only", tmp_path / "r", QUICK, norm, TINY)
    ck = tmp_path / "r" / "final"
    d = orjson.loads((ck / "config.json").read_bytes())
    assert d["standardiser"] == norm and d["vocabulary"] == store.meta.vocabulary
    assert d["model_config"]["window"] == d["graph_config"]["window"]
    assert d["model_config"]["window"] == to_dict(store.meta.window)
    vocab = Vocabulary.from_dict(store.meta.vocabulary)
    with pytest.raises(BundleError, match=r"config\.json: vocabulary differs"):
        Bundle.from_pretrained(ck, expect_vocabulary=replace(vocab, actions=vocab.actions[:-1]))
    with pytest.raises(BundleError, match=r"config\.json: window"):
        Bundle.from_pretrained(ck, expect_window=replace(store.meta.window, H=10))

    def refused(edit, match: str) -> None:
        (ck / "config.json").write_bytes(orjson.dumps(edit(orjson.loads(orjson.dumps(d)))))
        with pytest.raises(BundleError, match=match):
            Bundle.from_pretrained(ck)

    refused(lambda e: e["graph_config"]["window"].update(H=9) or e, "graph config window")
    refused(lambda e: e["model_config"].update(d_mp=32) or e, r"model\.safetensors: weights do not")
    refused(lambda e: e["model_config"].update(K=3) or e, r"model_config\.K: unknown key")
    refused(lambda e: e | {"format_version": 99}, r"config\.json: bundle format version 99")


def test_finetune_trains_the_decoder_only(store, tmp_path):
    tr, te, norm = _fold(store)
    train_run(store, tr, te, "mpnn", tmp_path / "pre", QUICK, norm, TINY)
    pre = Bundle.from_pretrained(tmp_path / "pre" / "final").model
    res = finetune(tmp_path / "pre" / "final", store, te, tr, tmp_path / "ft", QUICK)
    post = Bundle.from_pretrained(tmp_path / "ft" / "final").model
    enc_before = {k: v for k, v in pre.encoder.state_dict().items()}
    assert all(torch.equal(v, post.encoder.state_dict()[k]) for k, v in enc_before.items())
    changed = [
        k
        for k, v in pre.decoder.state_dict().items()
        if not torch.equal(v, post.decoder.state_dict()[k])
    ]
    assert changed
    assert res.metrics


def test_bundle_round_trip_gives_identical_outputs(store, tmp_path):
    tr, te, norm = _fold(store)
    train_run(store, tr, te, "dreher", tmp_path / "r", QUICK, norm, TINY)
    assert (tmp_path / "r" / "last" / "optimizer.safetensors").exists()  # a training checkpoint
    a = Bundle.from_pretrained(tmp_path / "r" / "final")
    path = a.save_pretrained(tmp_path / "bundle")
    assert not (path / "optimizer.safetensors").exists()
    assert "# dreher" in (path / "README.md").read_text()
    b = Bundle.from_pretrained(path)
    assert (b.name, b.vocabulary, b.window, b.standardiser, b.graph_config, b.config) == (
        a.name,
        a.vocabulary,
        a.window,
        a.standardiser,
        a.graph_config,
        a.config,
    )
    assert b.metrics == a.metrics and b.provenance == a.provenance and b.metrics
    assert b.window == store.meta.window and not b.config.decoder.motion_residual  # Dreher's
    batch = GraphWindows(store, te, norm).batch(np.arange(4))
    with torch.no_grad():
        out_a, out_b = a.model(batch), b.model(batch)
    assert all(torch.equal(out_a[k], out_b[k]) for k in out_a)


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
    assert sorted(floors.model.unique()) == [
        "floor:repeat_hold", "floor:successor_velocity", "floor:timing_hold"
    ]  # fmt: skip
    assert len(floors) == 6 and (floors.seed == -1).all()  # 3 floors x 2 held-out subjects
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
    r = CliRunner().invoke(app, ["cv", "--shards", str(tiny_shards), "--out", str(tmp_path / "c"),
                                 "--model", "decoder_only", "--seeds", "1", "--epochs", "1",
                                 "--batch", "16", "--max-steps", "1"])  # fmt: skip
    assert r.exit_code == 0, r.output
    assert (tmp_path / "c" / "results.png").exists()
    r = CliRunner().invoke(
        app, ["baselines", "--shards", str(tiny_shards), "--out", str(tmp_path / "b")]
    )
    assert r.exit_code == 0, r.output
    for s in store_subjects(tiny_shards):
        assert f"floor:repeat_hold @ {s}" in r.output
    assert (tmp_path / "b" / "results.csv").read_text().count("floor:") == 6  # 3 x 2 subjects
    r = CliRunner().invoke(
        app, ["cv", "--shards", str(tiny_shards), "--out", str(tmp_path / "x"), "--model", "nope"]
    )
    assert r.exit_code == 2 and "nope" in r.output


def test_cli_decoder_options_reach_the_checkpoint(tiny_shards, tmp_path):
    """`--scene-drop`, `--decoder-dropout` and `--successor-prior` on train and cv become the
    model's decoder config (recorded in the bundle); no option gives the default recipe's
    decoder, `--recipe paper` the paper's."""
    base = ["--shards", str(tiny_shards), "--model", "decoder_only", "--epochs", "1",
            "--batch", "16", "--max-steps", "1", "-q"]  # fmt: skip
    r = CliRunner().invoke(app, ["train", *base, "--out", str(tmp_path / "t"),
                                 "--scene-drop", "0.5", "--decoder-dropout", "0.1"])  # fmt: skip
    assert r.exit_code == 0, r.output
    dec = orjson.loads((tmp_path / "t" / "final" / "config.json").read_bytes())
    assert dec["model_config"]["decoder"]["scene_drop"] == 0.5
    assert dec["model_config"]["decoder"]["dropout"] == 0.1
    r = CliRunner().invoke(app, ["cv", *base, "--out", str(tmp_path / "c"), "--seeds", "1",
                                 "--scene-drop", "0.25", "--successor-prior",
                                 "--timing-prior"])  # fmt: skip
    assert r.exit_code == 0, r.output
    cfgs = sorted((tmp_path / "c").glob("decoder_only/*/seed0/final"))
    assert cfgs
    for cfg in cfgs:
        dec = orjson.loads((cfg / "config.json").read_bytes())["model_config"]["decoder"]
        assert dec["scene_drop"] == 0.25 and dec["successor_prior"] is True
        assert dec["timing_prior"] is True
        decoder = Bundle.from_pretrained(cfg).model.decoder
        assert decoder.successor_logits.abs().sum() > 0
        assert decoder.timing_survival.sum() > 0
    r = CliRunner().invoke(app, ["train", *base, "--out", str(tmp_path / "p")])
    dec = orjson.loads((tmp_path / "p" / "final" / "config.json").read_bytes())
    assert dec["model_config"]["decoder"]["scene_drop"] == 0.5  # the default recipe
    assert dec["model_config"]["decoder"]["dropout"] == 0.1
    assert dec["model_config"]["decoder"]["successor_prior"] is True  # recipe version 2
    assert dec["model_config"]["decoder"]["timing_prior"] is True
    r = CliRunner().invoke(app, ["train", *base, "--out", str(tmp_path / "q"), "--recipe",
                                 "paper"])  # fmt: skip
    assert r.exit_code == 0, r.output
    dec = orjson.loads((tmp_path / "q" / "final" / "config.json").read_bytes())["model_config"]
    assert dec["decoder"]["scene_drop"] == 0.0 and dec["decoder"]["timing_prior"] is False
    assert dec["decoder"]["copy_gate"] is False and dec["decoder"]["motion_residual"] is False
    r = CliRunner().invoke(app, ["train", *base, "--out", str(tmp_path / "x"),
                                 "--scene-drop", "1.5"])  # fmt: skip
    assert r.exit_code == 2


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
    prov = Bundle.from_pretrained(tmp_path / "r" / "final").provenance
    assert prov["train"]["epoch"] == res.best_epoch
    val_ids = set(prov["shards"]["validation_take_ids"])
    assert val_ids and not val_ids & set(prov["shards"]["take_ids"])
    assert (tmp_path / "r" / "curves.png").stat().st_size > 0
    assert not (tmp_path / "r" / "best").exists()


def test_select_on_skill_picks_the_epoch_most_above_the_floors(two_take_shards, tmp_path):
    st = two_take_shards
    tr, te, norm = _fold(st)
    cfg = TrainConfig(epochs=4, batch_size=16, max_steps_per_epoch=3, seed=1, lr=3e-2,
                      validation="take", patience=None, select_on="skill")  # fmt: skip
    res = train_run(st, tr, te, "decoder_only", tmp_path / "r", cfg, norm, TINY)
    m = orjson.loads((tmp_path / "r" / "metrics.json").read_bytes())
    scores = [skill(h["val"], m["val_floors"]) for h in m["history"]]
    assert len(scores) == 4 and len(set(scores)) > 1
    assert res.best_epoch == int(np.argmax(scores)) == m["best_epoch"]
    prov = Bundle.from_pretrained(tmp_path / "r" / "final").provenance
    assert prov["train"]["selected_on"] == "skill" and prov["train"]["epoch"] == res.best_epoch


def test_cli_refuses_an_unknown_select_on(tiny_shards, tmp_path):
    r = CliRunner().invoke(app, ["train", "--shards", str(tiny_shards), "--out", str(tmp_path),
                                 "--select-on", "bogus", "--quiet"])  # fmt: skip
    assert r.exit_code == 2 and "bogus" in r.output and "skill" in r.output


def test_huber_motion_loss_is_the_mse_below_delta_and_linear_beyond(store):
    """``TrainConfig.motion_huber``: entries off by less than delta (metres) cost what the MSE
    charges; a jump of J metres costs 2 delta J - delta^2 and pulls with a gradient bounded by
    delta, where the MSE's grows with J."""
    tr, _, norm = _fold(store)
    ds = GraphWindows(store, tr, norm)
    b = ds.batch(np.arange(8))
    model = build_model("mpnn", window=ds.spec, **TINY)
    out = {k: v.detach() for k, v in model(b).items()}
    assert b["motion_mask"].any()
    mse, hub = TaskLoss.uniform(ds, 1.0, ds.std), TaskLoss.uniform(ds, 1.0, ds.std, huber=0.1)
    near = out | {"motion": b["motion"] + 0.01 / torch.as_tensor(ds.std)}  # 1 cm per axis
    assert float(hub(near, b).terms["motion_mse"]) == pytest.approx(
        float(mse(near, b).terms["motion_mse"]), rel=1e-5)  # fmt: skip
    J = 2.0  # metres along x on every valid entry
    jump = torch.zeros_like(b["motion"])
    jump[..., 0] = J / float(ds.std[0])
    pred = (b["motion"] + jump).requires_grad_(True)
    far = out | {"motion": pred}
    got = hub(far, b).terms["motion_mse"]
    assert got.item() == pytest.approx((2 * 0.1 * J - 0.1**2) / 3, rel=1e-4)  # mean over axes
    (g_h,) = torch.autograd.grad(got, pred)
    (g_m,) = torch.autograd.grad(mse(far, b).terms["motion_mse"], pred)
    assert float(g_m.abs().max()) / float(g_h.abs().max()) == pytest.approx(J / 0.1, rel=1e-3)
    assert torch.isfinite(hub(out | {"motion": b["motion"]}, b).total)  # zero error
    with pytest.raises(ValueError, match="huber"):
        TaskLoss.uniform(ds, 1.0, ds.std, huber=-1.0)


def test_cli_motion_huber_reaches_the_run_config(tiny_shards, tmp_path):
    r = CliRunner().invoke(app, ["train", "--shards", str(tiny_shards), "--out",
                                 str(tmp_path / "h"), "--epochs", "1", "--batch", "16",
                                 "--max-steps", "1", "-q", "--motion-huber", "0.1"])  # fmt: skip
    assert r.exit_code == 0, r.output
    prov = orjson.loads((tmp_path / "h" / "final" / "config.json").read_bytes())["provenance"]
    assert prov["train"]["config"]["motion_huber"] == 0.1
    r = CliRunner().invoke(app, ["train", "--shards", str(tiny_shards), "--out",
                                 str(tmp_path / "x"), "--motion-huber", "-1"])  # fmt: skip
    assert r.exit_code == 2


def test_cli_validation_rotate_reaches_the_split(real_shards, tmp_path):
    """`--validation-rotate`: seed 0 of a fold holding out zed/subject_3 validates on the first
    OptiTrack person, where the default validates on the last; the bundle records the split."""
    base = ["train", "--shards", str(real_shards), "--test-subject", "zed/subject_3",
            "--model", "decoder_only", "--epochs", "1", "--batch", "16", "--max-steps", "1",
            "-q"]  # fmt: skip
    seen = {}
    for name, extra in (("rot", ["--validation-rotate"]), ("last", [])):
        r = CliRunner().invoke(app, [*base, "--out", str(tmp_path / name), *extra])
        assert r.exit_code == 0, r.output
        seen[name] = orjson.loads((tmp_path / name / "metrics.json").read_bytes())["validation"]
        prov = orjson.loads((tmp_path / name / "final" / "config.json").read_bytes())
        assert prov["provenance"]["train"]["config"]["validation_rotate"] is bool(extra)
    assert seen == {"rot": "validation subject optitrack/subject_0",
                    "last": "validation subject optitrack/subject_1"}  # fmt: skip
