"""A tiny trained bundle and training checkpoint, for the tests that tamper with them."""

from __future__ import annotations

from pathlib import Path

from bimacs_pipeline.graphs import read_store
from taskgraph_models.data import loso_takes
from taskgraph_models.training.trainer import TrainConfig, train_run
from tests._synth import synth_shards

TINY = {"d_mp": 16, "decoder": {"d_ff": 16, "mlp_hidden": 16, "motion_hidden": 8}}


def tiny_run(root: Path, model: str = "mpnn") -> tuple[Path, Path]:
    """(shard folder, run folder) of a 1-epoch, 3-step run of a tiny ``model`` on 2 synthetic
    subjects; the run holds ``final/`` (a bundle) and ``last/`` (a training checkpoint)."""
    shards = synth_shards(root, 2, 1, 5)
    st = read_store(shards)
    tr, te = loso_takes(st, st.meta.split["subjects"][0])
    cfg = TrainConfig(epochs=1, batch_size=16, max_steps_per_epoch=3)
    train_run(st, tr, te, model, root / "run", cfg, None, TINY)
    return shards, root / "run"
