"""Checkpoints and export bundles that load without executing code.

A checkpoint is a folder:

* ``model.safetensors``: the weights;
* ``checkpoint.json``: format version, model name and config, vocabulary, window spec (H, S,
  P, n_past, stride), normalisation statistics, code version, training state (epoch, step,
  seed, metrics);
* ``optimizer.pt`` (training checkpoints only): the optimizer's state dict, read back with
  ``torch.load(weights_only=True)`` (tensors and plain containers only).

Loading checks the format version, that the vocabulary and window spec match what the caller
expects (e.g. the shards being evaluated), and that every tensor's shape matches the model
built from the stored config, and refuses a mismatch with a message naming both sides.
"""

from __future__ import annotations

import functools
import importlib.metadata
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import orjson
import torch
from safetensors.torch import load_file, save_file

from bimacs_pipeline.config_io import from_dict, to_dict
from bimacs_pipeline.errors import BimacsError
from bimacs_pipeline.vocab import Vocabulary
from taskgraph_models import __version__

CHECKPOINT_FORMAT_VERSION = 1
WEIGHTS, META, OPTIMIZER = "model.safetensors", "checkpoint.json", "optimizer.pt"


class CheckpointError(BimacsError):
    """A checkpoint that cannot be used as asked (version, vocabulary or shape mismatch)."""


@functools.cache
def code_version() -> str:
    """The installed distribution's version (package metadata), read once per process."""
    try:
        return importlib.metadata.version("bimacs-taskgraph")
    except importlib.metadata.PackageNotFoundError:
        return __version__


@dataclass
class Checkpoint:
    path: Path
    meta: dict
    model: torch.nn.Module


def save_checkpoint(
    path: Path,
    model: torch.nn.Module,
    model_name: str,
    meta: dict,
    optimizer: torch.optim.Optimizer | None = None,
) -> Path:
    """Write a checkpoint folder atomically (temporary folder, then rename)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    state = {k: v.detach().contiguous() for k, v in model.state_dict().items()}
    save_file(state, tmp / WEIGHTS)
    full = {
        "format_version": CHECKPOINT_FORMAT_VERSION,
        "model": model_name,
        "model_config": to_dict(model.config),
        "code_version": code_version(),
        **meta,
    }
    (tmp / META).write_bytes(
        orjson.dumps(full, option=orjson.OPT_INDENT_2 | orjson.OPT_SERIALIZE_NUMPY)
    )
    if optimizer is not None:
        torch.save(optimizer.state_dict(), tmp / OPTIMIZER)
    if path.exists():
        old = path.with_name(f".{path.name}.old-{os.getpid()}")
        os.replace(path, old)
        os.replace(tmp, path)
        shutil.rmtree(old)
    else:
        os.replace(tmp, path)
    return path


def read_meta(path: Path) -> dict:
    p = Path(path) / META
    try:
        meta = orjson.loads(p.read_bytes())
    except FileNotFoundError:
        raise CheckpointError(f"{p}: no checkpoint here") from None
    if meta.get("format_version") != CHECKPOINT_FORMAT_VERSION:
        raise CheckpointError(
            f"{p}: checkpoint format version {meta.get('format_version')}, "
            f"this toolkit reads {CHECKPOINT_FORMAT_VERSION}"
        )
    return meta


def load_checkpoint(
    path: Path, expect_vocabulary: dict | None = None, expect_window: dict | None = None
) -> Checkpoint:
    """Rebuild the model from ``checkpoint.json`` and load the weights, checking everything."""
    from taskgraph_models.models.registry import build_model, get_spec

    path = Path(path)
    meta = read_meta(path)
    if expect_vocabulary is not None:
        diff = Vocabulary.from_dict(meta["vocabulary"]).mismatch(
            Vocabulary.from_dict(expect_vocabulary)
        )
        if diff:
            raise CheckpointError(f"{path}: vocabulary differs from the data's: {'; '.join(diff)}")
    if expect_window is not None and meta.get("window") != expect_window:
        raise CheckpointError(
            f"{path}: window {meta.get('window')} but the data has {expect_window}"
        )
    spec = get_spec(meta["model"])
    model = build_model(meta["model"], config=from_dict(spec.config_class, meta["model_config"]))
    state = load_file(path / WEIGHTS)
    own = model.state_dict()
    missing = sorted(set(own) - set(state))
    extra = sorted(set(state) - set(own))
    bad = [
        f"{k}: checkpoint {tuple(state[k].shape)} vs model {tuple(own[k].shape)}"
        for k in set(own) & set(state)
        if state[k].shape != own[k].shape
    ]
    if missing or extra or bad:
        raise CheckpointError(
            f"{path}: weights do not fit the model built from its config "
            f"(missing {missing[:3]}, unexpected {extra[:3]}, shapes {bad[:3]})"
        )
    model.load_state_dict(state)
    return Checkpoint(path, meta, model)


def load_optimizer_state(path: Path) -> dict | None:
    p = Path(path) / OPTIMIZER
    return torch.load(p, weights_only=True) if p.exists() else None
