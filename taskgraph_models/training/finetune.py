"""Decoder-only finetuning and the paper's Table I protocol (section V-C).

Finetuning starts from a pretrained checkpoint, freezes the encoder (no gradient, unchanged
weights: a test checks it) and trains the decoder on a small target dataset, keeping the
checkpoint's normalisation statistics (the encoder was trained on them).

The protocol compares, on the same held-out target takes:

1. ``target only``: the model trained from scratch on the target training takes;
2. ``pretrained``: the pretrained checkpoint, not finetuned;
3. ``finetuned``: the pretrained checkpoint after decoder-only finetuning.

Target takes are split (:class:`TargetSplit`) leave-one-subject-out when the target has two or
more subjects (the first held-out subject), else by holding out a seeded fraction of its
recordings; or, to personalise a model to a new person, the first ``fit_takes`` recordings of
one ``subject`` finetune and its other recordings test (the checkpoint must not have trained on
that subject: refused).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from bimacs_pipeline.config_io import to_dict
from bimacs_pipeline.errors import InputError
from bimacs_pipeline.graphs.store import GraphStore
from bimacs_pipeline.vocab import Vocabulary
from taskgraph_models.bundle import Bundle
from taskgraph_models.data import GraphWindows
from taskgraph_models.models.base import TaskGraphModel
from taskgraph_models.training.floors import floor_metrics
from taskgraph_models.training.identity import check_job, job_record
from taskgraph_models.training.metrics import evaluate
from taskgraph_models.training.report import FLOOR_PREFIX, write_results
from taskgraph_models.training.trainer import RunResult, TrainConfig, finished, train_run


def decoder_only(model: TaskGraphModel) -> list[torch.nn.Parameter]:
    """The trainer's ``trainable`` hook for decoder-only finetuning: freeze the encoder."""
    model.freeze_encoder()
    return list(model.decoder_parameters())


@dataclass(frozen=True)
class TargetSplit:
    """Which target takes finetune and which test. Without ``subject``: the first held-out
    subject when the target has two or more, else a ``seed``-ed ``test_fraction`` of its
    recordings. With ``subject`` and ``fit_takes`` (personalisation): that subject's first
    ``fit_takes`` recordings in the shards' order, with their augmented copies, finetune; its
    other recordings test."""

    test_fraction: float = 0.3
    seed: int = 0
    subject: str | None = None
    fit_takes: int | None = None

    def __post_init__(self) -> None:
        if (self.subject is None) != (self.fit_takes is None):
            raise InputError("a personalisation split names both subject and fit_takes")
        if self.fit_takes is not None and self.fit_takes < 1:
            raise InputError(f"fit_takes must be at least 1, got {self.fit_takes}")

    def takes(self, store: GraphStore) -> tuple[np.ndarray, np.ndarray, str]:
        """(train takes incl. augmented copies, test recordings, description)."""
        subjects = store.meta.split["subjects"]
        keys = np.array([t["subject_key"] for t in store.meta.takes])
        aug = np.array([bool(t["augmentation"]) for t in store.meta.takes])
        source = np.array([t["source_take"] for t in store.meta.takes])
        if self.subject is not None:
            return self._personal(store, keys, aug, source)
        if len(subjects) >= 2:
            s = subjects[0]
            return np.flatnonzero(keys != s), np.flatnonzero((keys == s) & ~aug), f"held out {s}"
        recs = np.unique(source[~aug])
        rng = np.random.default_rng(self.seed)
        n_test = max(1, round(self.test_fraction * len(recs)))
        test_recs = set(rng.choice(recs, n_test, replace=False))
        is_test = np.array([s in test_recs for s in source])
        return (
            np.flatnonzero(~is_test),
            np.flatnonzero(is_test & ~aug),
            f"held out {n_test} of {len(recs)} recordings",
        )

    def _personal(self, store: GraphStore, keys: np.ndarray, aug: np.ndarray,
                  source: np.ndarray) -> tuple[np.ndarray, np.ndarray, str]:  # fmt: skip
        assert self.fit_takes is not None
        recs = list(dict.fromkeys(source[(keys == self.subject) & ~aug]))  # shards' order
        if not recs:
            raise InputError(f"no recordings of subject {self.subject!r} in these shards; "
                             f"subjects: {', '.join(store.meta.split['subjects'])}")  # fmt: skip
        if self.fit_takes >= len(recs):
            raise InputError(f"{self.subject} has {len(recs)} recordings: fit_takes must leave "
                             f"one to test, got {self.fit_takes}")  # fmt: skip
        fit = set(recs[: self.fit_takes])
        is_fit = np.array([s in fit for s in source])
        is_test = (keys == self.subject) & ~is_fit & ~aug
        how = (f"{self.subject}: fit on its first {self.fit_takes} of {len(recs)} recordings, "
               f"tested on the other {len(recs) - self.fit_takes}")  # fmt: skip
        return np.flatnonzero(is_fit), np.flatnonzero(is_test), how


def _pretrained(checkpoint: Path, store: GraphStore, split: TargetSplit = TargetSplit()) -> Bundle:
    """The pretrained bundle, refused unless its vocabulary and window are the target's and,
    for a personalisation split, unless it was trained without the subject's takes."""
    vocab = Vocabulary.from_dict(store.meta.vocabulary)
    ck = Bundle.from_pretrained(checkpoint, vocab, store.meta.window)
    if split.subject is not None:
        shards = ck.provenance.get("shards", {})
        seen = [t for t in (*shards.get("take_ids", ()), *shards.get("validation_take_ids", ()))
                if t.startswith(f"{split.subject}/")]  # fmt: skip
        if seen:
            raise InputError(f"{checkpoint}: trained or validated on {len(seen)} takes of "
                             f"{split.subject} (e.g. {seen[0]}); personalise a checkpoint of the "
                             f"fold that held {split.subject} out")  # fmt: skip
    return ck


def finetune(
    checkpoint: Path,
    store: GraphStore,
    train_takes: np.ndarray,
    test_takes: np.ndarray,
    run_dir: Path,
    cfg: TrainConfig = TrainConfig(),
    on_step: Callable[[int, int, float], None] | None = None,
    on_epoch: Callable[[dict], None] | None = None,
    split: TargetSplit = TargetSplit(),
) -> RunResult:
    """Decoder-only finetuning of ``checkpoint`` on ``train_takes``; returns the RunResult. A
    personalisation ``split`` refuses a checkpoint that saw its subject, before any training."""
    ck = _pretrained(checkpoint, store, split)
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
    split: TargetSplit = TargetSplit(),
    on_step: Callable[[int, int, float], None] | None = None,
    on_epoch: Callable[[dict], None] | None = None,
    shards: Path | None = None,
    recipe: str = "default",
) -> dict[str, float]:
    """One trained row of Table I at ``cfg.seed`` in ``folder`` (a finished run's metrics are
    read back): ``target_only`` from scratch, ``finetuned`` from the checkpoint (shared with
    :mod:`taskgraph_models.sweep`). Given ``shards`` (the folder ``store`` was read from), the
    run folder's job record is checked first (:mod:`.identity`; a sweep checks its own)."""
    if shards is not None:
        check_job(folder, job_record(
            store=store, shards=shards, model=arm, subject=split.subject, seed=cfg.seed,
            train=to_dict(cfg), model_overrides=None, recipe=recipe, kind="finetune",
            checkpoint=str(checkpoint), run_dir=folder,
            extra={"fit_takes": split.fit_takes}))  # fmt: skip
    done = finished(folder)
    if done is not None:
        return done["test"]
    train, test, _ = split.takes(store)
    if arm == "finetuned":
        return finetune(checkpoint, store, train, test, folder, cfg, on_step, on_epoch,
                        split).metrics  # fmt: skip
    if arm != "target_only":
        raise ValueError(f"unknown Table I row {arm!r}; {list(ARMS)}")
    name = _pretrained(checkpoint, store, split).name
    return train_run(store, train, test, name, folder, cfg, on_step=on_step,
                     on_epoch=on_epoch).metrics  # fmt: skip


def table_one_rows(
    checkpoint: Path,
    store: GraphStore,
    results: dict[tuple[str, int], dict[str, float]],
    seeds: Sequence[int],
    out: Path,
    split: TargetSplit = TargetSplit(),
    missing: Sequence[str] = (),
) -> pd.DataFrame:
    """Table I from the trained rows' metrics (``(arm, seed) -> metrics``): per seed target only,
    pretrained (not finetuned), finetuned, then the floors; writes the tables and the plot."""
    train, test, how = split.takes(store)
    ck = _pretrained(checkpoint, store, split)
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
    split: TargetSplit = TargetSplit(),
    on_step: Callable[[int, int, float], None] | None = None,
    shards: Path | None = None,
    recipe: str = "default",
) -> pd.DataFrame:
    """The three rows of Table I on the target shards; writes the tables and the plot
    (``shards``, ``recipe``: recorded in each run folder's job, :func:`run_arm`)."""
    results = {}
    for seed in seeds:
        for arm in ARMS:
            folder = out / arm / f"seed{seed}"
            c = replace(cfg, seed=seed)
            results[(arm, seed)] = run_arm(checkpoint, store, arm, folder, c, split, on_step,
                                           shards=shards, recipe=recipe)  # fmt: skip
    return table_one_rows(checkpoint, store, results, seeds, out, split)
