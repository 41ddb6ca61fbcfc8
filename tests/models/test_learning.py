"""Learning itself: a short MPNN run on a tiny synthetic set must beat the trivial floors.

A change that breaks learning (a loss that drowns the classifiers, a target the decoder cannot
reach, a mask that hides the labels) fails here in seconds instead of in a converged run. The
floors and the model are scored by the same metric code on the same held-out subject.
"""

from __future__ import annotations

import pytest

from bimacs_pipeline.graphs import read_store
from taskgraph_models.data import GraphWindows, loso_takes
from taskgraph_models.training.floors import floor_metrics
from taskgraph_models.training.trainer import TrainConfig, train_run
from tests._synth import synth_shards

EPOCHS, STEPS = 3, 40  # 120 optimizer steps
SMALL = {"d_mp": 32, "decoder": {"d_ff": 32, "mlp_hidden": 32, "motion_hidden": 16}}


@pytest.fixture(scope="module")
def synth_store(tmp_path_factory):
    root = tmp_path_factory.mktemp("learn")
    return read_store(synth_shards(root, 3, 2, 2))


def test_a_short_mpnn_run_beats_repeat_current_and_hold_position(synth_store, tmp_path):
    st = synth_store
    subject = st.meta.split["subjects"][0]
    tr, te = loso_takes(st, subject)
    norm = st.meta.normalisation["folds"][subject]
    cfg = TrainConfig(epochs=EPOCHS, batch_size=64, lr=3e-3, seed=0, validation="none",
                      patience=None, max_steps_per_epoch=STEPS)  # fmt: skip
    res = train_run(st, tr, te, "mpnn", tmp_path / "run", cfg, norm, SMALL)
    floors = floor_metrics(GraphWindows(st, tr, norm), GraphWindows(st, te, norm))
    rep = floors["repeat_hold"]
    m = res.metrics
    shown = {k: (round(m[k], 3), round(rep[k], 3)) for k in rep if not k.endswith("_bal")}
    # where repeating is what a short run can reach, never below it ...
    for k in ("a_next", "a_horizon", "o_next", "o_horizon"):
        assert m[k] >= rep[k], shown
    # ... and clearly above it where the current label is the wrong answer, and for motion
    assert m["a_future"] > rep["a_future"] + 0.3, shown
    assert m["o_future"] > rep["o_future"] + 0.3, shown
    assert m["motion_rmse_m"] < 0.9 * rep["motion_rmse_m"], shown
