"""The decoder's successor prior: a_F logits over the current pair, started at the fit takes'
successor frequencies (``DecoderConfig.successor_prior``, docs/training.md)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from taskgraph_models.bundle import Bundle
from taskgraph_models.data import GraphWindows
from taskgraph_models.models import build_model
from taskgraph_models.training.floors import floor_metrics, successor_log_prior, transition_counts
from taskgraph_models.training.metrics import evaluate
from taskgraph_models.training.trainer import TrainConfig, train_run
from tests._folds import fold
from tests._tiny_bundle import TINY

PRIOR = {**TINY, "decoder": {**TINY["decoder"], "successor_prior": True}}


def test_log_prior_is_a_distribution_that_follows_the_counts(real_store):
    *_, train, _ = fold(real_store)
    lp = successor_log_prior(train)
    counts = transition_counts(train)
    A, O1 = counts.shape[:2]
    assert lp.shape == (A, O1, A) and lp.dtype == np.float32
    np.testing.assert_allclose(np.exp(lp).sum(-1), 1.0, rtol=1e-5)
    by_pair = counts.reshape(A, O1, A, O1).sum(-1)  # (A, O1, A) a_F counts per current pair
    seen = by_pair.sum(-1) > 0
    assert seen.sum() >= 5  # the real recordings have several transitions
    # where a pair was seen, the prior's favourite successor is its most frequent one
    top = by_pair[seen].max(-1, keepdims=True)
    favourite = lp[seen].argmax(-1)
    assert (np.take_along_axis(by_pair[seen], favourite[:, None], -1) == top).all()
    # an action never seen at all backs off to uniform
    never = by_pair.sum((1, 2)) == 0
    if never.any():
        np.testing.assert_allclose(lp[never], -np.log(A), rtol=1e-5)


def test_an_untrained_model_with_the_prior_scores_the_successor_floor(real_store):
    *_, train, test = fold(real_store)
    torch.manual_seed(0)
    model = build_model("mpnn", window=train.spec, **PRIOR).eval()
    model.decoder.init_successor_prior(torch.as_tensor(successor_log_prior(train)))
    floor = floor_metrics(train, test)["successor_velocity"]["a_future"]
    with_prior = evaluate(model, test)["a_future"]
    torch.manual_seed(0)
    bare = evaluate(build_model("mpnn", window=train.spec, **TINY).eval(), test)["a_future"]
    assert with_prior == pytest.approx(floor, abs=0.03)  # the prior alone is the floor
    assert with_prior > bare + 0.2  # and an untrained decoder without it is far below


def test_the_prior_refuses_a_wrong_vocabulary_or_a_decoder_without_it(real_store):
    *_, train, _ = fold(real_store)
    model = build_model("mpnn", window=train.spec, **PRIOR)
    lp = torch.as_tensor(successor_log_prior(train))
    with pytest.raises(ValueError, match="vocabulary needs"):
        model.decoder.init_successor_prior(lp[:, :-1])
    with pytest.raises(ValueError, match="no successor prior"):
        build_model("mpnn", window=train.spec, **TINY).decoder.init_successor_prior(lp)


def test_training_starts_from_the_fit_takes_prior_and_the_bundle_keeps_it(real_store, tmp_path):
    tr, te, norm, *_ = fold(real_store)
    cfg = TrainConfig(epochs=1, batch_size=16, max_steps_per_epoch=2, seed=1, lr=0.0,
                      validation="none")  # fmt: skip
    train_run(real_store, tr, te, "mpnn", tmp_path / "run", cfg, norm, PRIOR)
    saved = Bundle.from_pretrained(tmp_path / "run" / "final").model
    assert saved.decoder.cfg.successor_prior
    expect = successor_log_prior(GraphWindows(real_store, tr, norm))  # no validation split
    np.testing.assert_allclose(saved.decoder.successor_logits.detach().numpy(), expect, rtol=1e-6)
    # with a learning rate the table is a parameter like any other
    train_run(real_store, tr, te, "mpnn", tmp_path / "lr", replace(cfg, lr=1e-2), norm, PRIOR)
    moved = Bundle.from_pretrained(tmp_path / "lr" / "final").model.decoder.successor_logits
    assert not np.allclose(moved.detach().numpy(), expect)
