"""scripts/motion_probe.py scores on the entries and with the error of the toolkit's metric."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from bimacs_pipeline.preprocess.standardise import Standardiser
from taskgraph_models.bundle import Bundle
from taskgraph_models.data import GraphWindows, loso_takes
from taskgraph_models.training.floors import Floor
from taskgraph_models.training.metrics import evaluate
from taskgraph_models.training.trainer import TrainConfig, train_run
from tests._tiny_bundle import TINY

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "motion_probe.py"


def _probe():
    spec = importlib.util.spec_from_file_location("motion_probe", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _rmse(mod, store, takes: np.ndarray, pred=None) -> list[float]:
    """The probe's (hold, constant velocity[, pred]) RMSE in metres over ``takes``."""
    parts = [mod.cues(store, int(k)) for k in takes]
    y = np.concatenate([p[1][0] for p in parts])  # (R, P, 3)
    cv = np.concatenate([p[1][1] for p in parts])
    m = np.concatenate([p[2] for p in parts])  # (R, P)
    preds = [np.zeros_like(y), cv] + ([] if pred is None else [pred])
    return [float(np.sqrt(((y - q) ** 2).sum(-1)[m].mean())) for q in preds]


def test_hold_and_constant_velocity_match_the_floors_on_the_real_shards(real_store):
    mod = _probe()
    subject = sorted({t["subject_key"] for t in real_store.meta.takes})[0]
    train, test = loso_takes(real_store, subject)
    assert real_store.valid[np.isin(real_store.take_of_frame, test)].all()  # no untracked node
    norm = Standardiser(mean=(0.1, -0.2, -0.8), std=(0.2, 0.1, 0.15)).to_dict()
    test_ds, train_ds = GraphWindows(real_store, test, norm), GraphWindows(real_store, train, norm)
    hold, vel = _rmse(mod, real_store, test)
    floors = {k: evaluate(Floor.for_fold(k, train_ds), test_ds)["motion_rmse_m"]
              for k in ("repeat_hold", "successor_velocity")}  # fmt: skip
    assert hold == pytest.approx(floors["repeat_hold"], rel=1e-6)
    assert vel == pytest.approx(floors["successor_velocity"], rel=1e-6)
    assert vel > hold  # a different predictor: the comparison could fail
    X, _, mask = mod.cues(real_store, int(test[0]))
    assert X.shape[0] == mask.shape[0] and np.isfinite(X).all()


def test_a_bundles_displacement_scores_as_the_metric_does(real_store, tmp_path):
    """On real takes whose nodes are not in object-id order (the probe sorts them)."""
    mod = _probe()
    subject = sorted({t["subject_key"] for t in real_store.meta.takes})[0]
    train, test = loso_takes(real_store, subject)
    cfg = TrainConfig(epochs=1, batch_size=16, max_steps_per_epoch=3, validation="none")
    train_run(real_store, train, test, "mpnn", tmp_path / "run", cfg, None, TINY)
    bundle = Bundle.from_pretrained(tmp_path / "run" / "final")
    ids = real_store.object_ids
    # two takes whose nodes are not in object-id order (any takes: this checks the alignment)
    takes = [k for k in range(real_store.n_takes) if (np.diff(ids[k]) < 0).any()][:2]
    assert takes and real_store.valid[np.isin(real_store.take_of_frame, takes)].all()
    pred = mod.model_displacement(real_store, [str(tmp_path / "run" / "final")], takes)
    *_, model = _rmse(mod, real_store, np.array(takes), pred)
    ds = GraphWindows(real_store, np.array(takes), bundle.standardiser.to_dict())
    assert model == pytest.approx(evaluate(bundle.model, ds)["motion_rmse_m"], rel=1e-4)
    hold = evaluate(Floor.for_fold("repeat_hold", ds), ds)["motion_rmse_m"]
    assert abs(model - hold) > 1e-3 * hold  # the bundle's is not the hold error
