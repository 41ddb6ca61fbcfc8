"""The bundle: a trained model with everything needed to use it, saved and loaded as one value.

A :class:`Bundle` is what training writes (every epoch's ``last/``, the selected ``final/``),
what ``taskgraph export`` copies for deployment and what the planner and finetuning load. On
disk it is a folder:

* ``config.json``: format version, model name, model config (its ``window`` is the shards'
  :class:`~bimacs_pipeline.graphs.config.WindowSpec`), vocabulary, standardiser (the fold's
  statistics), graph config (how the training shards were built: relation settings,
  preprocessing; its window is the model's), code version (package metadata), test metrics
  where known, provenance (training config, epoch, history, training and validation take ids,
  what it was exported from);
* ``model.safetensors``: the weights;
* ``README.md``: a generated model card (written, never read);
* ``optimizer.safetensors``, training checkpoints only (``save_pretrained(path, optimizer)``):
  the optimizer's tensors, its parameter groups as JSON in the file's metadata. A training
  checkpoint is a bundle plus this file; export drops it.

Loading reads JSON and safetensors only (nothing is unpickled, no code runs) and refuses, with
the file and the problem named: a foreign format version, an unknown model or config key, a
vocabulary or window other than the caller expects (the data being evaluated), a graph config
whose window is not the model's, and weights that do not fit the model the config builds.
"""

from __future__ import annotations

import functools
import importlib.metadata
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import orjson
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file

from bimacs_pipeline.config_io import from_dict, to_dict
from bimacs_pipeline.errors import BimacsError
from bimacs_pipeline.graphs.config import GraphConfig, WindowSpec
from bimacs_pipeline.preprocess.standardise import Standardiser
from bimacs_pipeline.vocab import Vocabulary
from taskgraph_models import __version__
from taskgraph_models.models.base import TaskGraphModel
from taskgraph_models.models.configuration import ModelConfig, VocabSizes
from taskgraph_models.models.registry import build_model, count_parameters, get_spec, make_config

#: 2: one ``config.json`` (format 1 was ``checkpoint.json`` with a separate window entry)
BUNDLE_FORMAT_VERSION = 2
CONFIG, WEIGHTS, OPTIMIZER, CARD = (
    "config.json", "model.safetensors", "optimizer.safetensors", "README.md"
)  # fmt: skip


class BundleError(BimacsError):
    """A bundle that cannot be used as asked (version, vocabulary, window or shape mismatch)."""


@functools.cache
def code_version() -> str:
    """The installed distribution's version (package metadata), read once per process."""
    try:
        return importlib.metadata.version("bimacs-taskgraph")
    except importlib.metadata.PackageNotFoundError:
        return __version__


def read_config(path: Path) -> dict[str, Any]:
    """``config.json`` of the bundle at ``path``, its format version checked."""
    p = Path(path) / CONFIG
    try:
        d = orjson.loads(p.read_bytes())
    except FileNotFoundError:
        raise BundleError(f"{p}: no bundle here") from None
    if d.get("format_version") != BUNDLE_FORMAT_VERSION:
        raise BundleError(
            f"{p}: bundle format version {d.get('format_version')}, "
            f"this toolkit reads {BUNDLE_FORMAT_VERSION}"
        )
    return d


@dataclass
class Bundle:
    """A model, its name, vocabulary, standardiser and graph config; ``config`` and ``window``
    are the model's own (``model.config``), never a copy."""

    name: str  # registry name (taskgraph_models.models.MODELS)
    model: TaskGraphModel
    vocabulary: Vocabulary
    standardiser: Standardiser
    graph_config: GraphConfig
    metrics: dict[str, float] = field(default_factory=dict)  # on the test takes, where known
    provenance: dict[str, Any] = field(default_factory=dict)
    code_version: str = field(default_factory=code_version)

    def __post_init__(self) -> None:
        if problems := self.mismatch():
            raise ValueError("; ".join(problems))

    @property
    def config(self) -> ModelConfig:
        return self.model.config

    @property
    def window(self) -> WindowSpec:
        return self.model.config.window

    def mismatch(self, vocabulary: Vocabulary | None = None,
                 window: WindowSpec | None = None) -> list[str]:  # fmt: skip
        """What does not fit: its own parts to each other, and to the data's ``vocabulary`` and
        ``window`` where given (empty when everything fits)."""
        out = []
        if VocabSizes.from_vocabulary(self.vocabulary) != self.config.vocab:
            out.append(f"model sized for {self.config.vocab}, vocabulary has {self.vocabulary}")
        if self.graph_config.window != self.window:
            out.append(f"graph config window {self.graph_config.window} but model {self.window}")
        if vocabulary is not None and (diff := self.vocabulary.mismatch(vocabulary)):
            out.append(f"vocabulary differs from the data's: {'; '.join(diff)}")
        if window is not None and window != self.window:
            out.append(f"window {self.window} but the data has {window}")
        return out

    # ------------------------------------------------------------------ save
    def save_pretrained(self, path: Path, optimizer: torch.optim.Optimizer | None = None) -> Path:
        """Write the folder atomically (a temporary folder, then a rename); with ``optimizer``
        a training checkpoint."""
        path = Path(path)
        tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        state = {k: v.detach().contiguous() for k, v in self.model.state_dict().items()}
        save_file(state, tmp / WEIGHTS)
        (tmp / CONFIG).write_bytes(
            orjson.dumps(self.to_dict(), option=orjson.OPT_INDENT_2 | orjson.OPT_SERIALIZE_NUMPY)
        )
        (tmp / CARD).write_text(model_card(self))
        if optimizer is not None:
            _save_optimizer(optimizer.state_dict(), tmp / OPTIMIZER)
        old = path.with_name(f".{path.name}.old-{os.getpid()}")
        if path.exists():
            os.replace(path, old)
        os.replace(tmp, path)
        shutil.rmtree(old, ignore_errors=True)
        return path

    def to_dict(self) -> dict[str, Any]:
        """``config.json``."""
        return {"format_version": BUNDLE_FORMAT_VERSION, "model": self.name,
                "model_config": to_dict(self.config), "vocabulary": self.vocabulary.to_dict(),
                "standardiser": self.standardiser.to_dict(),
                "graph_config": self.graph_config.to_dict(), "code_version": self.code_version,
                "metrics": self.metrics, "provenance": self.provenance}  # fmt: skip

    # ------------------------------------------------------------------ load
    @classmethod
    def from_pretrained(cls, path: Path, expect_vocabulary: Vocabulary | None = None,
                        expect_window: WindowSpec | None = None) -> Bundle:  # fmt: skip
        """Rebuild the model from ``config.json``, load the weights (eval mode), check it all."""
        path = Path(path)
        d = read_config(path)
        try:
            spec = get_spec(d["model"])
            model = build_model(d["model"], config=from_dict(spec.config_class, d["model_config"]))
            parts = {
                "vocabulary": Vocabulary.from_dict(d["vocabulary"]),
                "standardiser": Standardiser.from_dict(d["standardiser"]),
                "graph_config": GraphConfig.from_dict(d["graph_config"]),
            }
        except (KeyError, TypeError, ValueError) as e:
            raise BundleError(f"{path / CONFIG}: cannot be read: {e}") from None
        try:
            bundle = cls(d["model"], model, **parts, metrics=d.get("metrics", {}),
                         provenance=d.get("provenance", {}),
                         code_version=d.get("code_version", "unknown"))  # fmt: skip
        except ValueError as e:
            raise BundleError(f"{path / CONFIG}: {e}") from None
        if problems := bundle.mismatch(expect_vocabulary, expect_window):
            raise BundleError(f"{path / CONFIG}: {'; '.join(problems)}")
        state, own = load_file(path / WEIGHTS), model.state_dict()
        missing, extra = sorted(set(own) - set(state)), sorted(set(state) - set(own))
        bad = [f"{k}: file {tuple(state[k].shape)} vs model {tuple(own[k].shape)}"
               for k in set(own) & set(state) if state[k].shape != own[k].shape]  # fmt: skip
        if missing or extra or bad:
            raise BundleError(
                f"{path / WEIGHTS}: weights do not fit the model built from {CONFIG} "
                f"(missing {missing[:3]}, unexpected {extra[:3]}, shapes {bad[:3]})"
            )
        model.load_state_dict(state)
        model.eval()
        return bundle


def _save_optimizer(state: dict[str, Any], file: Path) -> None:
    """The tensors as ``<param index>.<name>``, the parameter groups as JSON metadata."""
    tensors = {f"{i}.{k}": v.detach().contiguous()
               for i, s in state["state"].items() for k, v in s.items()}  # fmt: skip
    groups = orjson.dumps(state["param_groups"]).decode()
    save_file(tensors, file, metadata={"param_groups": groups})


def load_optimizer_state(path: Path) -> dict[str, Any] | None:
    """The optimizer state dict of a training checkpoint, or None for a plain bundle."""
    file = Path(path) / OPTIMIZER
    if not file.exists():
        return None
    state: dict[int, dict[str, torch.Tensor]] = {}
    with safe_open(file, "pt") as f:
        for key in f.keys():  # noqa: SIM118 (safe_open is not a mapping)
            i, name = key.split(".", 1)
            state.setdefault(int(i), {})[name] = f.get_tensor(key)
        groups = orjson.loads(f.metadata()["param_groups"])
    return {"state": state, "param_groups": groups}


def model_card(b: Bundle) -> str:
    """``README.md``: the model, where its settings depart from the paper's, data, metrics."""
    n = count_parameters(b.model)
    rows = _flat_diff(to_dict(b.config), to_dict(make_config(b.name, b.vocabulary)))
    train = b.provenance.get("train", {})
    paper_train = _flat_diff(train.get("config", {}), train.get("paper_config", {}))
    rows += [(f"train.{k}", v, p) for k, v, p in paper_train]
    takes = b.provenance.get("shards", {}).get("take_ids", [])
    subjects = sorted({"/".join(t.split("/")[:2]) for t in takes})
    lines = [
        f"# {b.name} task-graph model", "",
        f"{n['total']:,} parameters (encoder {n['encoder']:,}, decoder {n['decoder']:,}); "
        f"bimacs-taskgraph {b.code_version}. Load with "
        "`taskgraph_models.bundle.Bundle.from_pretrained(<this folder>)`; `config.json` holds "
        "the model config, window, vocabulary, standardiser and graph config.", "",
        "## Settings that depart from the paper's", "",
        "The paper's value, or the toolkit's default where the paper is silent "
        "(docs/models.md, docs/training.md).", "",
        "| setting | this model | paper |", "|---|---|---|",
        *(f"| {k} | {v} | {p} |" for k, v, p in rows), "",
        "## Training data", "",
        f"{len(takes)} training takes (augmented copies included) of {len(subjects)} subjects: "
        f"{', '.join(subjects) or 'not recorded'}; best epoch {train.get('epoch', 'n/a')}, "
        f"validation: {train.get('validation', 'n/a')}.", "",
        "## Test metrics", "",
        *(f"- {k}: {v:.4g}" for k, v in b.metrics.items()),
        *(["not measured"] if not b.metrics else []), "",
    ]  # fmt: skip
    return "\n".join(lines)


def _flat_diff(a: dict, b: dict, prefix: str = "") -> list[tuple[str, Any, Any]]:
    """(dotted key, a's value, b's value) wherever the nested dicts differ (b: only its keys)."""
    out = []
    for k, v in b.items():
        w = a.get(k)
        if isinstance(v, dict) and isinstance(w, dict):
            out += _flat_diff(w, v, f"{prefix}{k}.")
        elif w != v:
            out.append((f"{prefix}{k}", w, v))
    return out
