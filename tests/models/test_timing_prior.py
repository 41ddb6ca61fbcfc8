"""The decoder's timing prior: the timing floor's rule on the horizon logits, from the fit
takes' segment durations (``DecoderConfig.timing_prior``, docs/training.md)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from taskgraph_models.batch import IGNORE
from taskgraph_models.bundle import Bundle
from taskgraph_models.data import GraphWindows
from taskgraph_models.models import build_model
from taskgraph_models.training.floors import Floor, duration_survival, successor_table
from taskgraph_models.training.trainer import TrainConfig, train_run
from tests._folds import fold
from tests._tiny_bundle import TINY

PRIOR = {**TINY, "decoder": {**TINY["decoder"], "timing_prior": True}}


def _tables(train: GraphWindows) -> tuple[torch.Tensor, torch.Tensor]:
    return torch.as_tensor(duration_survival(train)), torch.as_tensor(successor_table(train))


def test_a_model_dominated_by_the_prior_predicts_the_timing_rule(real_store):
    """With the prior's gain far above every other logit, the horizon's actions are the timing
    floor's with a successor share of 1 (switch once P(ended) > 1/2), step by step."""
    *_, train, test = fold(real_store)
    torch.manual_seed(0)
    model = build_model("mpnn", window=train.spec, **PRIOR).eval()
    model.decoder.init_timing_prior(*_tables(train))
    with torch.no_grad():
        model.decoder.timing_gain.fill_(1e4)
        model.decoder.copy_gain.zero_()
    b = test.batch(np.arange(0, len(test), 7))
    with torch.no_grad():
        out = model(b)
        got = out["horizon_action"].argmax(-1)  # (B, 2, P)
        model.decoder.timing_gain.zero_()
        without = model(b)
    # stage 1 (a_{t+1}, o_{t+1}), which stage 2 reads, does not see the prior
    for key in ("next_action", "next_object", "future_action"):
        torch.testing.assert_close(out[key], without[key])
    assert not torch.equal(out["horizon_action"], without["horizon_action"])
    A = len(real_store.meta.vocabulary["actions"])
    floor = Floor("timing_hold", A, test.n_objects, test.spec, successor_table(train),
                  duration_survival(train), np.ones((A, test.n_objects + 1)))  # fmt: skip
    want = floor(b)["horizon_action"].argmax(-1)
    labelled = (b["action"] >= 0)[..., None].expand_as(got) & (b["horizon_action"] != IGNORE)
    assert labelled.sum() > 100
    agree = (got == want)[labelled].float().mean()
    assert agree > 0.99  # (ties at P(ended) = 1/2 exactly may go either way)
    assert (want[labelled] != b["action"][..., None].expand_as(want)[labelled]).any()  # switches


def test_the_prior_refuses_a_wrong_vocabulary_or_a_decoder_without_it(real_store):
    *_, train, _ = fold(real_store)
    surv, succ = _tables(train)
    model = build_model("mpnn", window=train.spec, **PRIOR)
    with pytest.raises(ValueError, match="vocabulary needs"):
        model.decoder.init_timing_prior(surv, succ[:, :-1])
    with pytest.raises(ValueError, match="no timing prior"):
        build_model("mpnn", window=train.spec, **TINY).decoder.init_timing_prior(surv, succ)
    # a table longer than timing_frames is cut, and its last column says "ended"
    cut = {**TINY, "decoder": {**PRIOR["decoder"], "timing_frames": 10}}
    short = build_model("mpnn", window=train.spec, **cut)
    short.decoder.init_timing_prior(surv, succ)
    table = short.decoder.timing_survival
    assert table.shape[1] == 12 and (table[:, -1] == 0).all()
    np.testing.assert_array_equal(table[:, :11].numpy(), surv[:, :11].numpy())


def test_training_starts_from_the_fit_takes_tables_and_the_bundle_keeps_them(
    real_store, tmp_path
):
    tr, te, norm, *_ = fold(real_store)
    cfg = TrainConfig(epochs=1, batch_size=16, max_steps_per_epoch=2, seed=1, validation="none")
    train_run(real_store, tr, te, "mpnn", tmp_path / "run", cfg, norm, PRIOR)
    saved = Bundle.from_pretrained(tmp_path / "run" / "final").model.decoder
    assert saved.cfg.timing_prior
    surv, succ = _tables(GraphWindows(real_store, tr, norm))  # no validation split
    n = surv.shape[1]
    np.testing.assert_array_equal(saved.timing_survival[:, :n].numpy(), surv.numpy())
    np.testing.assert_array_equal(saved.timing_successor.numpy(), succ.numpy())
    assert not torch.allclose(saved.timing_gain, torch.full_like(saved.timing_gain, 4.0))
