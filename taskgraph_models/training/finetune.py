"""Decoder-only finetuning and the paper's Table I protocol (section V-C).

Finetuning starts from a pretrained checkpoint, freezes the encoder (no gradient, unchanged
weights: a test checks it) and trains the decoder on a small target dataset, keeping the
checkpoint's normalisation statistics (the encoder was trained on them).

The protocol compares, on the same held-out target takes:

1. ``target only``: the model trained from scratch on the target training takes;
2. ``pretrained``: the pretrained checkpoint, not finetuned;
3. ``finetuned``: the pretrained checkpoint after decoder-only finetuning.

Target takes are split leave-one-subject-out when the target has two or more subjects (the
first held-out subject), else by holding out a seeded fraction of its recordings.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from bimacs_pipeline.graphs.store import GraphStore
from bimacs_pipeline.vocab import Vocabulary
from taskgraph_models.bundle import Bundle
from taskgraph_models.data import GraphWindows
from taskgraph_models.models.base import TaskGraphModel
from taskgraph_models.training.floors import floor_metrics
from taskgraph_models.training.metrics import evaluate
from taskgraph_models.training.report import FLOOR_PREFIX, write_results
from taskgraph_models.training.trainer import RunResult, TrainConfig, finished, train_run


def decoder_only(model: TaskGraphModel) -> list[torch.nn.Parameter]:
    """The trainer's ``trainable`` hook for decoder-only finetuning: freeze the encoder."""
    model.freeze_encoder()
    return list(model.decoder_parameters())


def target_split(
    store: GraphStore, test_fraction: float = 0.3, seed: int = 0
) -> tuple[np.ndarray, np.ndarray, str]:
    """(train takes incl. augmented copies, test recordings, description)."""
    subjects = store.meta.split["subjects"]
    keys = np.array([t["subject_key"] for t in store.meta.takes])
    aug = np.array([bool(t["augmentation"]) for t in store.meta.takes])
    source = np.array([t["source_take"] for t in store.meta.takes])
    if len(subjects) >= 2:
        s = subjects[0]
        return np.flatnonzero(keys != s), np.flatnonzero((keys == s) & ~aug), f"held out {s}"
    recs = np.unique(source[~aug])
    rng = np.random.default_rng(seed)
    n_test = max(1, round(test_fraction * len(recs)))
    test_recs = set(rng.choice(recs, n_test, replace=False))
    is_test = np.array([s in test_recs for s in source])
    return (
        np.flatnonzero(~is_test),
        np.flatnonzero(is_test & ~aug),
        f"held out {n_test} of {len(recs)} recordings",
    )


def _pretrained(checkpoint: Path, store: GraphStore) -> Bundle:
    """The pretrained bundle, refused unless its vocabulary and window are the target's."""
    vocab = Vocabulary.from_dict(store.meta.vocabulary)
    return Bundle.from_pretrained(checkpoint, vocab, store.meta.window)


def finetune(
    checkpoint: Path,
    store: GraphStore,
    train_takes: np.ndarray,
    test_takes: np.ndarray,
    run_dir: Path,
    cfg: TrainConfig = TrainConfig(),
    on_step: Callable[[int, int, float], None] | None = None,
    on_epoch: Callable[[dict], None] | None = None,
) -> RunResult:
    """Decoder-only finetuning of ``checkpoint`` on ``train_takes``; returns the RunResult."""
    ck = _pretrained(checkpoint, store)
    return train_run(
        store,
        train_takes,
        test_takes,
        ck.name,
        run_dir,
        cfg,
        normalisation=ck.standardiser.to_dict(),
        trainable=decoder_only,
        init_from=checkpoint,
        on_step=on_step,
        on_epoch=on_epoch,
    )


#: Table I's trained rows: run folder ``OUT/<arm>/seed<k>`` -> row name
ARMS = {"target_only": "target only", "finetuned": "finetuned"}


def run_arm(
    checkpoint: Path,
    store: GraphStore,
    arm: str,
    folder: Path,
    cfg: TrainConfig = TrainConfig(),
    test_fraction: float = 0.3,
    on_step: Callable[[int, int, float], None] | None = None,
    on_epoch: Callable[[dict], None] | None = None,
) -> dict[str, float]:
    """One trained row of Table I at ``cfg.seed`` in ``folder`` (a finished run's metrics are
    read back): ``target_only`` from scratch, ``finetuned`` from the checkpoint (shared with
    :mod:`taskgraph_models.sweep`)."""
    done = finished(folder)
    if done is not None:
        return done["test"]
    train, test, _ = target_split(store, test_fraction)
    if arm == "finetuned":
        return finetune(checkpoint, store, train, test, folder, cfg, on_step, on_epoch).metrics
    if arm != "target_only":
        raise ValueError(f"unknown Table I row {arm!r}; {list(ARMS)}")
    name = _pretrained(checkpoint, store).name
    return train_run(store, train, test, name, folder, cfg, on_step=on_step,
                     on_epoch=on_epoch).metrics  # fmt: skip


def table_one_rows(
    checkpoint: Path,
    store: GraphStore,
    results: dict[tuple[str, int], dict[str, float]],
    seeds: Sequence[int],
    out: Path,
    test_fraction: float = 0.3,
    missing: Sequence[str] = (),
) -> pd.DataFrame:
    """Table I from the trained rows' metrics (``(arm, seed) -> metrics``): per seed target only,
    pretrained (not finetuned), finetuned, then the floors; writes the tables and the plot."""
    train, test, how = target_split(store, test_fraction)
    ck = _pretrained(checkpoint, store)
    norm = ck.standardiser.to_dict()
    pre = evaluate(ck.model, GraphWindows(store, test, norm))
    rows = []
    for seed in seeds:
        for arm in ("target_only", None, "finetuned"):
            if arm is None:
                rows.append({"model": "pretrained", "seed": seed, **pre})
            elif (arm, seed) in results:
                rows.append({"model": ARMS[arm], "seed": seed, **results[(arm, seed)]})
    floors = floor_metrics(GraphWindows(store, train, norm), GraphWindows(store, test, norm))
    rows += [{"model": f"{FLOOR_PREFIX}{k}", "seed": -1, **m} for k, m in floors.items()]
    df = pd.DataFrame(rows)
    write_results(df, out, f"Table I protocol: {ck.name} ({how})", missing)
    return df


def table_one(
    checkpoint: Path,
    store: GraphStore,
    out: Path,
    cfg: TrainConfig = TrainConfig(),
    seeds: tuple[int, ...] = (0,),
    test_fraction: float = 0.3,
    on_step: Callable[[int, int, float], None] | None = None,
) -> pd.DataFrame:
    """The three rows of Table I on the target shards; writes the tables and the plot."""
    results = {}
    for seed in seeds:
        for arm in ARMS:
            folder = out / arm / f"seed{seed}"
            c = replace(cfg, seed=seed)
            results[(arm, seed)] = run_arm(checkpoint, store, arm, folder, c, test_fraction,
                                           on_step)  # fmt: skip
    return table_one_rows(checkpoint, store, results, seeds, out, test_fraction)
