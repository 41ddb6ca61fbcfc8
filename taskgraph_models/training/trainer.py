"""A flat, readable training loop with validation, model selection, resume, seeds and devices.

``train_run`` trains one model on the fit takes of one fold, scores it every epoch on a
validation split drawn from the training subjects (:func:`taskgraph_models.data.
validation_takes`, never the held-out subject), keeps the best validation epoch, stops early
when validation stops improving, and evaluates the best epoch on the fold's test takes.

The run folder holds ``last/`` (a :class:`~taskgraph_models.bundle.Bundle` after every epoch,
with the optimizer state: a rerun resumes from it), ``best/`` (the best validation epoch so
far), ``metrics.json`` (per-epoch train and validation metrics, the validation floors, the test
metrics), ``curves.png`` and, when finished, ``final/`` (the best epoch's bundle, with the test
metrics). Epoch e shuffles with
``numpy.random.default_rng([seed, e])`` and the learning rate is a pure function of the global
step, so a resumed run sees exactly the batches and rates an uninterrupted one would.
"""

from __future__ import annotations

import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import orjson
import torch
from pydantic import Field

from bimacs_pipeline.config_io import to_dict
from bimacs_pipeline.errors import BimacsError, InputError
from bimacs_pipeline.graphs.config import WindowSpec
from bimacs_pipeline.graphs.store import GraphStore
from bimacs_pipeline.io import atomic_write_json
from bimacs_pipeline.vocab import Vocabulary
from taskgraph_models.bundle import CONFIG, Bundle, load_optimizer_state, read_config
from taskgraph_models.bundle_schema import MAX_PARAMETERS
from taskgraph_models.data import GraphWindows, validation_takes
from taskgraph_models.device import DEVICE_PATTERN, autocast, resolve_device, to_device
from taskgraph_models.models import build_model, make_config
from taskgraph_models.models.configuration import ModelConfig
from taskgraph_models.models.registry import count_parameters
from taskgraph_models.training.floors import (
    duration_survival,
    floor_metrics,
    successor_log_prior,
    successor_table,
)
from taskgraph_models.training.identity import EXECUTION_FIELDS, StaleRunError
from taskgraph_models.training.loss import TaskLoss
from taskgraph_models.training.metrics import (
    METRICS,
    MetricAccumulator,
    evaluate,
    evaluate_with_takes,
    skill,
    take_rows,
)
from taskgraph_models.training.schedule import lr_factor

#: what may pick the best validation epoch (TrainConfig.select_on)
SELECT_ON = ("loss", "skill", *METRICS)


class TrainingDivergedError(BimacsError, FloatingPointError):
    """The loss or the gradient became NaN or infinite: training stops at that step, before
    the optimizer applies it, so ``last/`` keeps the last finite epoch."""


@dataclass(frozen=True)
class TrainConfig:
    """Training settings. ``paper`` marks the paper's values; every other default was chosen by
    measurement on the real recordings (docs/training.md names each departure). The named
    recipes (:mod:`taskgraph_models.recipes`) start from these values; the annotations bound
    what a config file or the command line may set."""

    #: epoch budget (every model gets the same; early stopping may end it sooner)
    epochs: Annotated[int, Field(ge=1, le=100_000)] = 8
    batch_size: Annotated[int, Field(ge=1, le=1_000_000)] = 128  # samples per step (paper)
    lr: Annotated[float, Field(gt=0.0, le=10.0)] = 1e-3  # AdamW peak rate (the paper's: silent)
    weight_decay: Annotated[float, Field(ge=0.0, le=10.0)] = 1e-2  # AdamW (the paper's: silent)
    beta_mse: Annotated[float, Field(ge=0.0)] = 1000.0  # paper: weight of the motion MSE
    #: the unit of the MSE that beta_MSE weighs: "metres" (m^2) or "standardised" coordinates
    mse_space: Literal["metres", "standardised"] = "metres"
    #: the motion loss: squared error (0, the paper's) or squared up to this Euclidean error and
    #: linear beyond (a Huber loss, in the unit of mse_space; training/loss.py)
    motion_huber: Annotated[float, Field(ge=0.0)] = 0.0
    grad_clip: Annotated[float, Field(ge=0.0)] = 1.0  # gradient norm clip (0: off)
    seed: Annotated[int, Field(ge=0)] = 0  # seeds the weights, the batches and the augmentations
    #: cap on the optimizer steps of an epoch (tests and smoke runs; None: the whole epoch)
    max_steps_per_epoch: Annotated[int, Field(ge=1)] | None = None
    #: class-frequency-weighted cross-entropy (the paper's; off by measurement, docs/training.md)
    class_weights: bool = False
    #: learning-rate schedule: linear warm-up then cosine decay, or constant after the warm-up
    schedule: Literal["cosine", "constant"] = "cosine"
    warmup: Annotated[float, Field(ge=0.0, lt=1.0)] = 0.05  # warm-up: fraction of all steps
    #: where validation takes come from (data.validation_takes): auto, a training subject, some
    #: takes of each, or none (then the last epoch is reported)
    validation: Literal["auto", "subject", "take", "none"] = "auto"
    #: nested LOSO: validate on the (seed mod n)-th subject of the largest training dataset
    #: instead of its last, so that a fold's seeds fit on different people (an ensemble of them
    #: has seen every training person; docs/training.md, "Rotating the validation person")
    validation_rotate: bool = False
    #: validation quantity that picks the best epoch: "loss", a metric, or "skill" (the mean
    #: skill against the validation floors over the 7 metrics, :func:`skill`)
    select_on: str = "loss"
    #: early stopping: epochs without validation improvement before stopping (0 or None: never)
    patience: Annotated[int, Field(ge=0)] | None = 2
    #: augmentation: std (metres) of a random translation of the whole scene per training
    #: sample, history and targets alike (0: off)
    translate_m: Annotated[float, Field(ge=0.0, le=10.0)] = 0.0
    #: augmentation: std of the log of a random scale of the whole scene per training sample,
    #: about its current centroid, history and targets alike (0: off; docs/training.md)
    scale_sigma: Annotated[float, Field(ge=0.0, le=5.0)] = 0.0
    #: where to train and score: auto (cuda where present, else cpu), cpu or cuda[:N]
    device: Annotated[str, Field(pattern=DEVICE_PATTERN)] = "auto"
    threads: Annotated[int, Field(ge=1)] | None = None  # torch CPU threads (None: torch's default)

    def __post_init__(self) -> None:
        if self.select_on not in SELECT_ON:
            raise ValueError(f"select_on {self.select_on!r}: one of {', '.join(SELECT_ON)}")

    @classmethod
    def paper(cls, **overrides) -> TrainConfig:
        """The paper's literal settings: weighted CE, beta_MSE on standardised coordinates (the
        unit is not stated), a constant rate, the last epoch."""
        base = {"class_weights": True, "mse_space": "standardised", "schedule": "constant",
                "warmup": 0.0, "validation": "none", "patience": None, "epochs": 20}  # fmt: skip
        return cls(**(base | overrides))


@dataclass
class RunResult:
    run_dir: Path
    metrics: dict[str, float]  # on the test takes (empty without test takes)
    history: list[dict] = field(default_factory=list)
    resumed_from: int | None = None
    best_epoch: int | None = None


def _seed_all(seed: int) -> None:
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)


def _same_run(a: dict, b: dict) -> bool:
    """Whether two training configs (dicts) describe the same run; a field that one of them
    lacks (a checkpoint written before the field existed) counts at its default."""
    default = to_dict(TrainConfig())
    a, b = default | a, default | b
    return {k: v for k, v in a.items() if k not in EXECUTION_FIELDS} == {
        k: v for k, v in b.items() if k not in EXECUTION_FIELDS
    }


def _score(entry: dict, select_on: str, floors: dict | None = None) -> float:
    """Lower is better: the validation loss, the RMSE, minus an accuracy, or minus the
    :func:`skill` against the validation floors (``select_on="skill"``)."""
    if select_on == "skill":
        return -skill(entry["val"], floors or {})
    v = entry["val"][select_on]
    return v if select_on in ("loss", "motion_rmse_m") else -v


def translated(batch: dict[str, torch.Tensor], sigma: np.ndarray,
               rng: np.random.Generator) -> dict[str, torch.Tensor]:  # fmt: skip
    """The batch with every sample's scene shifted by one random offset ~ N(0, sigma^2) per
    axis (standardised units, (3,)): the history positions and the motion targets alike, so a
    displacement target is unchanged and only where the scene lies moves."""
    B = batch["pos"].shape[0]
    d = torch.from_numpy((rng.standard_normal((B, 1, 1, 3)) * sigma).astype(np.float32))
    return batch | {"pos": batch["pos"] + d, "motion": batch["motion"] + d}  # (B, 1, 1, 3)


def scaled(batch: dict[str, torch.Tensor], sigma: float,
           rng: np.random.Generator) -> dict[str, torch.Tensor]:  # fmt: skip
    """The batch with every sample's scene scaled by one random factor exp(N(0, sigma^2))
    about the centroid of its nodes detected at the current step: the history positions and the
    motion targets alike, so displacements scale with the scene (a taller or shorter reach).
    An isotropic scale commutes with the per-axis standardisation, so it is applied in
    standardised units. Undetected entries keep their values; the relation masks are not
    recomputed (the ordering relations, left of, above ..., do not change under a positive
    scale; contact and the distance thresholds of the dynamic ones shift by the factor)."""
    pos, motion = batch["pos"], batch["motion"]  # (B, N, H, 3), (B, N, P, 3)
    B = pos.shape[0]
    seen = (batch["pos_valid"][:, :, -1] & batch["node_mask"]).to(pos.dtype)[..., None]  # (B, N, 1)
    c = (pos[:, :, -1] * seen).sum(1) / seen.sum(1).clamp_min(1.0)  # (B, 3)
    c = c[:, None, None]  # (B, 1, 1, 3)
    f = torch.from_numpy(np.exp(rng.standard_normal((B, 1, 1, 1)) * sigma).astype(np.float32))
    pos_s = torch.where(batch["pos_valid"][..., None], c + f * (pos - c), pos)
    motion_s = torch.where(batch["motion_mask"][..., None], c + f * (motion - c), motion)
    return batch | {"pos": pos_s, "motion": motion_s}


def sized_config(model_name: str, vocab: Vocabulary, window: WindowSpec,
                 overrides: dict | None) -> ModelConfig:
    """The model's config with ``overrides``, refused (naming them) when it would build more
    parameters than a bundle loads (``MAX_PARAMETERS``, counted on the meta device, which
    allocates nothing): a width inside its own bound can still make a model of gigabytes."""
    config = make_config(model_name, vocab, window=window, **(overrides or {}))
    with torch.device("meta"):
        n = count_parameters(build_model(model_name, config=config))["total"]
    if n > MAX_PARAMETERS:
        raise InputError(f"model {model_name} with {overrides or {}}: {n:,} parameters, more "
                         f"than the {MAX_PARAMETERS:,} a bundle loads")  # fmt: skip
    return config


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
    on_epoch: Callable[[dict], None] | None = None,
) -> RunResult:
    """Train (or resume) one run. ``trainable(model)`` selects the parameters to optimise
    (default all: decoder-only finetuning passes the decoder's); ``init_from`` starts from a
    checkpoint's weights; ``on_epoch(entry)`` is called with each epoch's history entry once
    ``last/`` holds that epoch (a sweep reports it, with ``last/`` as its checkpoint)."""
    from taskgraph_models.training.report import curve_plot

    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    device = resolve_device(cfg.device)
    norm = normalisation or store.meta.normalisation["all"]
    fit_takes, val_takes, val_how = validation_takes(
        store, train_takes, cfg.validation, cfg.seed if cfg.validation_rotate else None,
        test_takes
    )
    train_ds = GraphWindows(store, fit_takes, norm)
    val_ds = GraphWindows(store, val_takes, norm) if len(val_takes) else None
    test_ds = GraphWindows(store, test_takes, norm) if len(test_takes) else None
    vocab, window = Vocabulary.from_dict(store.meta.vocabulary), store.meta.window
    _seed_all(cfg.seed)
    start_epoch, history, resumed = 0, [], None
    last, best_dir = run_dir / "last", run_dir / "best"
    if (last / CONFIG).exists():
        ck = Bundle.from_pretrained(last, expect_vocabulary=vocab, expect_window=window)
        state = ck.provenance["train"]
        differs = [what for what, same in (
            ("model", ck.name == model_name),
            ("training config", _same_run(state["config"], to_dict(cfg))),
            ("model config", init_from is not None or ck.name != model_name
             or ck.model.config == make_config(model_name, vocab, window=window,
                                               **(model_overrides or {}))),
        ) if not same]  # fmt: skip
        if differs:
            raise StaleRunError(f"{last}: a different run lives here ({', '.join(differs)} "
                                "differ); use another --out")  # fmt: skip
        model = ck.model
        start_epoch = resumed = int(state["epoch"]) + 1
        history = state["history"]
    elif init_from is not None:
        model = Bundle.from_pretrained(init_from, vocab, window).model
    else:
        model = build_model(model_name, config=sized_config(model_name, vocab, window,
                                                             model_overrides))  # fmt: skip
        if model.decoder.cfg.successor_prior:  # from the fit takes only, never validation
            model.decoder.init_successor_prior(torch.as_tensor(successor_log_prior(train_ds)))
        if model.decoder.cfg.timing_prior:  # the same: the fit takes' durations and successors
            model.decoder.init_timing_prior(torch.as_tensor(duration_survival(train_ds)),
                                            torch.as_tensor(successor_table(train_ds)))  # fmt: skip
    model.to(device)
    params = trainable(model) if trainable else [p for p in model.parameters()]
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    if resumed is not None and (state := load_optimizer_state(last)) is not None:
        opt.load_state_dict(state)
    weighted = TaskLoss.from_dataset if cfg.class_weights else TaskLoss.uniform
    scale = train_ds.std if cfg.mse_space == "metres" else None
    loss_fn = weighted(train_ds, cfg.beta_mse, scale, cfg.motion_huber).to(device)
    steps_per_epoch = -(-len(train_ds) // cfg.batch_size)
    if cfg.max_steps_per_epoch:
        steps_per_epoch = min(steps_per_epoch, cfg.max_steps_per_epoch)
    total_steps = steps_per_epoch * cfg.epochs
    val_floors = floor_metrics(train_ds, val_ds) if val_ds is not None else {}
    mixed = autocast(device)  # bfloat16 on CUDA, none on the CPU
    shards = {
        "take_ids": [store.meta.takes[k]["take_id"] for k in fit_takes],
        "validation_take_ids": [store.meta.takes[k]["take_id"] for k in val_takes],
    }
    paper = to_dict(TrainConfig.paper())

    def bundle(train: dict, metrics: dict | None = None) -> Bundle:
        """The model as a bundle with the run's provenance (a checkpoint adds the optimizer)."""
        provenance = {"train": {"config": to_dict(cfg), "paper_config": paper, **train},
                      "shards": shards}  # fmt: skip
        return Bundle(model_name, model, vocab, train_ds.standardiser, store.meta.graph_config,
                      metrics or {}, provenance)  # fmt: skip

    scored = [h for h in history if "val" in h]
    best = min(scored, key=lambda h: _score(h, cfg.select_on, val_floors)) if scored else None
    for epoch in range(start_epoch, cfg.epochs):
        if best is not None and cfg.patience and epoch - best["epoch"] > cfg.patience:
            break
        model.train()
        rng = np.random.default_rng([cfg.seed, epoch])
        # the model's own randomness (dropout, scene_drop) from a stream of (seed, epoch) too,
        # so a resumed run draws what an uninterrupted one would
        torch.manual_seed(int(np.random.SeedSequence([cfg.seed, epoch, 1]).generate_state(1)[0]))
        t0, total, n = time.perf_counter(), 0.0, 0
        fit_acc = MetricAccumulator(torch.as_tensor(train_ds.std))
        for step, batch in enumerate(train_ds.iter_batches(cfg.batch_size, generator=rng)):
            if step >= steps_per_epoch:
                break
            for g in opt.param_groups:
                g["lr"] = cfg.lr * lr_factor(
                    epoch * steps_per_epoch + step, total_steps, cfg.schedule, cfg.warmup
                )
            if cfg.scale_sigma:
                batch = scaled(batch, cfg.scale_sigma, rng)
            if cfg.translate_m:
                batch = translated(batch, cfg.translate_m / train_ds.std, rng)
            batch = to_device(batch, device)
            with mixed:
                out = model(batch)
                loss = loss_fn(out, batch).total
            value = loss.item()
            if not np.isfinite(value):
                raise TrainingDivergedError(f"{run_dir}: training loss is {value} at epoch "
                                            f"{epoch} step {step}; stopped before applying it "
                                            f"({last} holds the last finite epoch)")  # fmt: skip
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if cfg.grad_clip:
                norm = torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
                if not torch.isfinite(norm):
                    raise TrainingDivergedError(f"{run_dir}: gradient norm is {norm.item()} at "
                                                f"epoch {epoch} step {step}; stopped before "
                                                "applying it")  # fmt: skip
            opt.step()
            fit_acc.add({k: v.detach() for k, v in out.items()}, batch)
            total += value
            n += 1
            if on_step:
                on_step(epoch, step, value)
        seconds = time.perf_counter() - t0
        entry = {
            "epoch": epoch,
            "loss": total / max(n, 1),
            "steps": n,
            "seconds": seconds,
            "samples_per_s": n * cfg.batch_size / max(seconds, 1e-9),
            "lr": opt.param_groups[0]["lr"],
            "train": fit_acc.result(),
        }
        if val_ds is not None:
            entry["val"] = evaluate(model, val_ds, device=device, loss_fn=loss_fn)
        history.append(entry)
        epoch_bundle = bundle({"epoch": epoch, "history": history})
        if val_ds is not None and (
            best is None
            or _score(entry, cfg.select_on, val_floors) < _score(best, cfg.select_on, val_floors)
        ):
            best = entry
            epoch_bundle.save_pretrained(best_dir)
        epoch_bundle.save_pretrained(last, optimizer=opt)
        if on_epoch:
            on_epoch(entry)
    if best is not None:
        # a rerun of a finished run finds best/ removed: final/ holds the same epoch
        src = best_dir if (best_dir / CONFIG).exists() else run_dir / "final"
        model = Bundle.from_pretrained(src, vocab, window).model
        model.to(device)
    best_epoch = best["epoch"] if best is not None else (history[-1]["epoch"] if history else None)
    metrics, per_take = {}, []  # pooled and per test take, from one pass
    if test_ds is not None:
        metrics, by_take = evaluate_with_takes(model, test_ds, device=device)
        per_take = take_rows(test_ds, by_take)
    train = {"epoch": best_epoch, "history": history, "validation": val_how,
             "selected_on": cfg.select_on}  # fmt: skip
    bundle(train, metrics).save_pretrained(run_dir / "final")
    summary = {
        "model": model_name,
        "test": metrics,
        "test_per_take": per_take,  # [{take, windows, **metrics}], one per test take
        "best_epoch": best_epoch,
        "validation": val_how,
        "val_floors": val_floors,
        "history": history,
        "test_takes": [store.meta.takes[k]["take_id"] for k in test_takes],
    }
    atomic_write_json(run_dir / "metrics.json", summary)
    curve_plot(history, val_floors, best_epoch, run_dir / "curves.png", f"{model_name}: {val_how}")
    shutil.rmtree(best_dir, ignore_errors=True)
    return RunResult(run_dir, metrics, history, resumed, best_epoch)


def finished(run_dir: Path) -> dict | None:
    """The metrics of a finished run, or None."""
    p = Path(run_dir) / "metrics.json"
    if not p.exists() or not (Path(run_dir) / "final" / CONFIG).exists():
        return None
    read_config(Path(run_dir) / "final")  # refuses a foreign format version
    try:
        out = orjson.loads(p.read_bytes())
    except orjson.JSONDecodeError as e:  # written atomically: an edited or damaged file
        raise BimacsError(f"{p}: not valid JSON ({e}); delete {run_dir} to rerun it") from None
    if not isinstance(out, dict) or not isinstance(out.get("test"), dict):
        raise BimacsError(f"{p}: not a run's metrics (no 'test' object); delete {run_dir} to "
                          "rerun it")  # fmt: skip
    return out
