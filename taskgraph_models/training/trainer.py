"""A flat, readable training loop with resume, seeds and evaluation.

``train_run`` trains one model on the training takes of one fold and evaluates it on the
fold's test takes. The run folder holds ``last/`` (a checkpoint after every epoch, with the
optimizer state: a rerun resumes from it), ``metrics.json`` and, when finished, ``final/``.
Epoch e shuffles with ``numpy.random.default_rng([seed, e])``, so a resumed run sees exactly the
batches an uninterrupted one would.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import orjson
import torch

from bimacs_pipeline.config_io import to_dict
from bimacs_pipeline.graphs.store import GraphStore
from bimacs_pipeline.io import atomic_write_json
from taskgraph_models.data import GraphWindows, WindowSpec
from taskgraph_models.training.checkpoint import (
    load_checkpoint,
    load_optimizer_state,
    read_meta,
    save_checkpoint,
)
from taskgraph_models.training.loss import TaskLoss
from taskgraph_models.training.metrics import MetricAccumulator


@dataclass(frozen=True)
class TrainConfig:
    epochs: int = 20  # the paper does not say; every model is compared at the same epoch
    batch_size: int = 128  # paper
    lr: float = 1e-3
    weight_decay: float = 1e-2  # AdamW (paper); decay value not given
    beta_mse: float = 1000.0  # paper
    grad_clip: float = 1.0
    seed: int = 0
    max_steps_per_epoch: int | None = None  # tests and smoke runs
    class_weights: bool = True  # class-frequency-weighted CE (paper)
    threads: int | None = None  # torch CPU threads (None: torch's default)


@dataclass
class RunResult:
    run_dir: Path
    metrics: dict[str, float]  # on the test takes (empty without test takes)
    history: list[dict] = field(default_factory=list)
    resumed_from: int | None = None


@torch.no_grad()
def evaluate(model: torch.nn.Module, ds: GraphWindows, batch_size: int = 256) -> dict[str, float]:
    """The paper's metrics over every sample of ``ds``."""
    model.eval()
    acc = MetricAccumulator(torch.as_tensor(ds.std))
    for b in ds.iter_batches(batch_size, shuffle=False):
        acc.add(model(b), b)
    return acc.result()


def window_overrides(spec: WindowSpec, overrides: dict | None = None) -> dict:
    """Model config overrides that make the model's H, S, P, n_past and stride the data's."""
    out = dict(overrides or {})
    out["H"], out["S"] = spec.H, spec.S
    dec = dict(out.get("decoder") or {})
    dec.update(P=spec.P, n_past=spec.n_past, stride=spec.stride)
    out["decoder"] = dec
    return out


def _seed_all(seed: int) -> None:
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)


def train_run(
    store: GraphStore,
    train_takes: np.ndarray,
    test_takes: np.ndarray,
    model_name: str,
    run_dir: Path,
    cfg: TrainConfig = TrainConfig(),
    normalisation: dict | None = None,
    model_overrides: dict | None = None,
    trainable: Callable[[torch.nn.Module], list] | None = None,
    init_from: Path | None = None,
    on_step: Callable[[int, int, float], None] | None = None,
) -> RunResult:
    """Train (or resume) one run. ``trainable(model)`` selects the parameters to optimise
    (default all: decoder-only finetuning passes the decoder's); ``init_from`` starts from a
    checkpoint's weights."""
    from taskgraph_models.models import build_model

    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    norm = normalisation or store.meta.normalisation["all"]
    train_ds = GraphWindows(store, train_takes, norm)
    test_ds = GraphWindows(store, test_takes, norm) if len(test_takes) else None
    vocab = store.meta.vocabulary
    window = to_dict(WindowSpec.from_config(store.meta.config))
    _seed_all(cfg.seed)
    start_epoch, history, resumed = 0, [], None
    last = run_dir / "last"
    if (last / "checkpoint.json").exists():
        ck = load_checkpoint(last, expect_vocabulary=vocab, expect_window=window)
        same = {k: v for k, v in ck.meta["train"]["config"].items() if k != "epochs"} == {
            k: v for k, v in to_dict(cfg).items() if k != "epochs"
        }
        if not same or ck.meta["model"] != model_name:
            raise ValueError(
                f"{last}: a different run lives here (model or training config "
                "differ); use another --out"
            )
        model = ck.model
        start_epoch = resumed = int(ck.meta["train"]["epoch"]) + 1
        history = ck.meta["train"]["history"]
    elif init_from is not None:
        model = load_checkpoint(init_from, expect_vocabulary=vocab, expect_window=window).model
    else:
        from bimacs_pipeline.vocab import Vocabulary

        model = build_model(
            model_name,
            Vocabulary.from_dict(vocab),
            **window_overrides(WindowSpec.from_config(store.meta.config), model_overrides),
        )
    params = trainable(model) if trainable else [p for p in model.parameters()]
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    if resumed is not None and (state := load_optimizer_state(last)) is not None:
        opt.load_state_dict(state)
    loss_fn = (
        TaskLoss.from_dataset(train_ds, cfg.beta_mse)
        if cfg.class_weights
        else TaskLoss.uniform(train_ds, cfg.beta_mse)
    )
    steps_per_epoch = -(-len(train_ds) // cfg.batch_size)
    if cfg.max_steps_per_epoch:
        steps_per_epoch = min(steps_per_epoch, cfg.max_steps_per_epoch)
    meta_common = {
        "vocabulary": vocab,
        "window": window,
        "normalisation": norm,
        "graph_config": store.meta.config,
        "shards": {"take_ids": [store.meta.takes[k]["take_id"] for k in train_takes]},
    }
    for epoch in range(start_epoch, cfg.epochs):
        model.train()
        rng = np.random.default_rng([cfg.seed, epoch])
        t0, total, n = time.perf_counter(), 0.0, 0
        for step, batch in enumerate(train_ds.iter_batches(cfg.batch_size, generator=rng)):
            if step >= steps_per_epoch:
                break
            loss = loss_fn(model(batch), batch).total
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if cfg.grad_clip:
                torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
            opt.step()
            value = loss.item()
            total += value
            n += 1
            if on_step:
                on_step(epoch, step, value)
        history.append(
            {
                "epoch": epoch,
                "loss": total / max(n, 1),
                "steps": n,
                "seconds": time.perf_counter() - t0,
            }
        )
        save_checkpoint(
            last,
            model,
            model_name,
            {**meta_common, "train": {"config": to_dict(cfg), "epoch": epoch, "history": history}},
            optimizer=opt,
        )
    metrics = evaluate(model, test_ds) if test_ds is not None else {}
    save_checkpoint(
        run_dir / "final",
        model,
        model_name,
        {
            **meta_common,
            "train": {"config": to_dict(cfg), "epoch": cfg.epochs - 1, "history": history},
            "test_metrics": metrics,
        },
    )
    atomic_write_json(
        run_dir / "metrics.json",
        {
            "model": model_name,
            "test": metrics,
            "history": history,
            "test_takes": [store.meta.takes[k]["take_id"] for k in test_takes],
        },
    )
    return RunResult(run_dir, metrics, history, resumed)


def finished(run_dir: Path) -> dict | None:
    """The metrics of a finished run, or None."""
    p = Path(run_dir) / "metrics.json"
    if not p.exists() or not (Path(run_dir) / "final" / "checkpoint.json").exists():
        return None
    read_meta(Path(run_dir) / "final")
    return orjson.loads(p.read_bytes())
