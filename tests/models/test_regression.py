"""Pinned results: a fixed-seed short training run gives the same metrics to the last printed
digit, so that a refactor of the seams (batch, window, standardiser, bundle) that changes any
number fails here. Re-pin only for a change that is meant to change results, and say so."""

from __future__ import annotations

import pytest
import torch

from bimacs_pipeline.graphs import read_store
from taskgraph_models.data import loso_takes
from taskgraph_models.training.trainer import TrainConfig, train_run
from tests._synth import synth_shards

TINY = {"d_mp": 16, "decoder": {"d_ff": 16, "mlp_hidden": 16, "motion_hidden": 8}}

# pinned with the copy gate (DecoderConfig.copy_gate): every object prediction mixes in the
# current object. Against the pins without it, a_{t+1}, o_{t+1} and the horizon of this 20-step
# run held; a_F, o_F and the motion moved (stage 2 and the motion decoder see the gated
# predictions).
PINNED = {
    "mpnn": {
        "a_next": 0.938811,
        "a_next_bal": 0.903951,
        "a_future": 0.515734,
        "a_future_bal": 0.125,
        "a_horizon": 0.876038,
        "a_horizon_bal": 0.805795,
        "o_next": 0.960664,
        "o_next_bal": 0.939643,
        "o_future": 0.234266,
        "o_future_bal": 0.293481,
        "o_horizon": 0.920522,
        "o_horizon_bal": 0.874924,
        "motion_rmse_m": 0.0579111,
    },
    "decoder_only": {
        "a_next": 0.938811,
        "a_next_bal": 0.903951,
        "a_future": 0.215035,
        "a_future_bal": 0.14112,
        "a_horizon": 0.876038,
        "a_horizon_bal": 0.805795,
        "o_next": 0.960664,
        "o_next_bal": 0.939643,
        "o_future": 0.234266,
        "o_future_bal": 0.293481,
        "o_horizon": 0.920522,
        "o_horizon_bal": 0.874924,
        "motion_rmse_m": 0.0576978,
    },
}


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    root = tmp_path_factory.mktemp("pin")
    return read_store(synth_shards(root, 2, 1, 5))


@pytest.mark.parametrize("model", ["mpnn", "decoder_only"])
def test_fixed_seed_training_metrics_are_pinned(store, tmp_path, model):
    subject = store.meta.split["subjects"][0]
    tr, te = loso_takes(store, subject)
    threads = torch.get_num_threads()
    try:
        cfg = TrainConfig(
            epochs=2, batch_size=32, max_steps_per_epoch=10, seed=3, lr=3e-3, threads=1
        )
        res = train_run(store, tr, te, model, tmp_path / model, cfg,
                        store.meta.normalisation["folds"][subject], TINY)  # fmt: skip
    finally:
        torch.set_num_threads(threads)
    got = {k: float(f"{v:.6g}") for k, v in res.metrics.items()}
    assert got == PINNED[model]
