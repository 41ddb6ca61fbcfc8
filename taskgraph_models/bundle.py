"""The bundle: a trained model with everything needed to use it, saved and loaded as one value.

A :class:`Bundle` is what training writes (every epoch's ``last/``, the selected ``final/``),
what ``taskgraph export`` copies for deployment and what the planner and finetuning load. On
disk it is a folder:

* ``config.json``: format version (3), model name, model config (its ``window`` is the shards'
  :class:`~bimacs_pipeline.graphs.config.WindowSpec`), vocabulary, standardiser (the fold's
  statistics), graph config (how the training shards were built: relation settings,
  preprocessing; its window is the model's), code version (package metadata), test metrics
  where known, provenance (training config, epoch, history, training and validation take ids,
  what it was exported from), the sha256 of the weight files (``sha256``);
* ``model.safetensors``: the weights;
* ``README.md``: a generated model card (written, never read);
* ``optimizer.safetensors``, training checkpoints only (``save_pretrained(path, optimizer)``):
  the optimizer's tensors, its parameter groups as JSON in the file's metadata. A training
  checkpoint is a bundle plus this file; export drops it.

Loading reads JSON and safetensors only (nothing is unpickled, no code runs) and refuses with
a :class:`BundleError` naming the file and the problem, before anything is allocated: a foreign
format version, any value of ``config.json`` outside its declared type and bounds
(:mod:`taskgraph_models.bundle_schema`), a vocabulary or window other than the caller expects
(the data being evaluated), a graph config whose window is not the model's, a model above
``MAX_PARAMETERS``; then a weight file whose checksum differs (truncated, bit-flipped: "re-export
the bundle"), weights that do not fit the model the config builds, and weights holding NaN or
infinity. Saving refuses non-finite weights (naming the tensor) and writes nothing.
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
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file, save_file

from bimacs_pipeline.config_io import to_dict
from bimacs_pipeline.graphs.config import GraphConfig, WindowSpec
from bimacs_pipeline.io import naming_target, sha256_file
from bimacs_pipeline.preprocess.standardise import Standardiser
from bimacs_pipeline.vocab import Vocabulary
from taskgraph_models import __version__
from taskgraph_models.bundle_schema import (
    BUNDLE_FORMAT_VERSION,
    CARD,
    CONFIG,
    MAX_PARAMETERS,
    OPTIMIZER,
    WEIGHTS,
    BundleError,
    read_raw,
    validate_config,
)
from taskgraph_models.models.base import TaskGraphModel
from taskgraph_models.models.configuration import ModelConfig, VocabSizes
from taskgraph_models.models.registry import build_model, count_parameters, make_config

__all__ = ["BUNDLE_FORMAT_VERSION", "CONFIG", "OPTIMIZER", "WEIGHTS", "Bundle", "BundleError"]



@functools.cache
def code_version() -> str:
    """The installed distribution's version (package metadata), read once per process."""
    try:
        return importlib.metadata.version("bimacs-taskgraph")
    except importlib.metadata.PackageNotFoundError:
        return __version__


def read_config(path: Path) -> dict[str, Any]:
    """``config.json`` of the bundle at ``path``, parsed, its format version checked (a cheap
    look: :meth:`Bundle.from_pretrained` validates every value)."""
    return read_raw(path)[1]


def _sha256(file: Path) -> str:
    try:
        return sha256_file(file)
    except OSError as e:
        raise BundleError(f"{file}: cannot be read: {e.strerror or e}") from None


def verify_checksums(path: Path, sha256: dict[str, str]) -> None:
    """Each weight file of the bundle at ``path`` against the checksum its ``config.json``
    records; a weight file present but not recorded (or recorded but absent) is refused too."""
    path = Path(path)
    for name in (WEIGHTS, OPTIMIZER):
        file, want = path / name, sha256.get(name)
        if want is None:
            if file.exists():
                raise BundleError(f"{file}: not listed in {CONFIG}'s sha256; the bundle is "
                                  "incomplete or was altered: re-export it")  # fmt: skip
            if name == WEIGHTS:
                raise BundleError(f"{path / CONFIG}: sha256 has no entry for {WEIGHTS}")
            continue
        if not file.exists():
            raise BundleError(f"{file}: missing (its checksum is in {CONFIG})")
        if _sha256(file) != want:
            raise BundleError(f"{file}: checksum mismatch, the file is corrupt or truncated; "
                              "re-export the bundle (or retrain the checkpoint)")  # fmt: skip


def non_finite(state: dict[str, torch.Tensor]) -> list[str]:
    """Names of the floating-point tensors of ``state`` that hold NaN or infinity."""
    return [k for k, v in state.items() if v.is_floating_point() and not torch.isfinite(v).all()]


def _mismatch(config: ModelConfig, vocabulary: Vocabulary, graph_config: GraphConfig,
              expect_vocabulary: Vocabulary | None = None,
              expect_window: WindowSpec | None = None) -> list[str]:  # fmt: skip
    out = []
    if VocabSizes.from_vocabulary(vocabulary) != config.vocab:
        out.append(f"model sized for {config.vocab}, vocabulary has {vocabulary}")
    if graph_config.window != config.window:
        out.append(f"graph config window {graph_config.window} but model {config.window}")
    if expect_vocabulary is not None and (diff := vocabulary.mismatch(expect_vocabulary)):
        out.append(f"vocabulary differs from the data's: {'; '.join(diff)}")
    if expect_window is not None and expect_window != config.window:
        out.append(f"window {config.window} but the data has {expect_window}")
    return out



def _foreign_entries(path: Path) -> list[str]:
    """The entries of ``path`` that a bundle never holds (a file at ``path`` is one); empty for
    a missing or empty folder, or a bundle."""
    if not path.exists():
        return []
    if not path.is_dir():
        return [f"a file ({path.name})"]
    own = {CONFIG, WEIGHTS, OPTIMIZER, CARD}
    return sorted(e.name for e in path.iterdir() if e.name not in own)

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
        return _mismatch(self.config, self.vocabulary, self.graph_config, vocabulary, window)

    # ------------------------------------------------------------------ save
    def save_pretrained(self, path: Path, optimizer: torch.optim.Optimizer | None = None) -> Path:
        """Write the folder atomically (a temporary folder, then a rename); with ``optimizer``
        a training checkpoint. ``config.json`` records the weight files' sha256. Weights (or
        optimizer state) holding NaN or infinity are refused, and nothing is written. An
        existing ``path`` is replaced only where it is a bundle (every entry one of a bundle's
        files) or empty: a folder holding anything else is refused, never deleted."""
        path = Path(path)
        if foreign := _foreign_entries(path):
            raise BundleError(
                f"{path}: not replaced: it holds {', '.join(foreign[:3])}"
                f"{' ...' if len(foreign) > 3 else ''}, which no bundle writes; give a new "
                "folder (or an earlier bundle, which is replaced)"
            )
        state = {k: v.detach().contiguous() for k, v in self.model.state_dict().items()}
        opt_state = optimizer.state_dict() if optimizer is not None else None
        opt_tensors = _optimizer_tensors(opt_state) if opt_state is not None else {}
        if bad := non_finite(state) + [f"optimizer {k}" for k in non_finite(opt_tensors)]:
            raise BundleError(f"{path}: not written: non-finite values (NaN or inf) in tensor "
                              f"{', '.join(bad[:3])}{' ...' if len(bad) > 3 else ''}")  # fmt: skip
        tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
        old = path.with_name(f".{path.name}.old-{os.getpid()}")
        with naming_target(path, tmp, old):  # an error names the bundle, not the temporary
            shutil.rmtree(tmp, ignore_errors=True)
            tmp.mkdir(parents=True)
            save_file(state, tmp / WEIGHTS)
            sha256 = {WEIGHTS: sha256_file(tmp / WEIGHTS)}
            if opt_state is not None:
                groups = orjson.dumps(opt_state["param_groups"]).decode()
                save_file(opt_tensors, tmp / OPTIMIZER, metadata={"param_groups": groups})
                sha256[OPTIMIZER] = sha256_file(tmp / OPTIMIZER)
            opts = orjson.OPT_INDENT_2 | orjson.OPT_SERIALIZE_NUMPY
            config = orjson.dumps(self.to_dict() | {"sha256": sha256}, option=opts)
            (tmp / CONFIG).write_bytes(config)
            (tmp / CARD).write_text(model_card(self))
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
        """Validate ``config.json`` (every value, ``bundle_schema``), check its parts against
        each other and the data, bound the model's size, verify the weight files' checksums,
        then build the model and load the weights (eval mode). Anything wrong is a
        :class:`BundleError` naming the file and the problem."""
        path = Path(path)
        cfg = path / CONFIG
        f = validate_config(path)
        config = f.model_config_
        parts = {"vocabulary": f.vocabulary, "graph_config": f.graph_config,
                 "standardiser": Standardiser.from_dict(f.standardiser.model_dump())}  # fmt: skip
        if problems := _mismatch(config, f.vocabulary, f.graph_config, expect_vocabulary,
                                 expect_window):  # fmt: skip
            raise BundleError(f"{cfg}: {'; '.join(problems)}")
        try:  # nothing is allocated on the meta device: the size is checked first
            with torch.device("meta"):
                n = count_parameters(build_model(f.model, config=config))["total"]
        except (ValueError, TypeError) as e:
            raise BundleError(f"{cfg}: model_config builds no {f.model} model: {e}") from None
        if n > MAX_PARAMETERS:
            raise BundleError(f"{cfg}: model_config describes {n:,} parameters, more than "
                              f"{MAX_PARAMETERS:,}")  # fmt: skip
        if f.format_version >= 3:
            verify_checksums(path, f.sha256)
        model = build_model(f.model, config=config)
        state, own = _load_tensors(path / WEIGHTS), model.state_dict()
        missing, extra = sorted(set(own) - set(state)), sorted(set(state) - set(own))
        bad = [f"{k}: file {tuple(state[k].shape)} vs model {tuple(own[k].shape)}"
               for k in set(own) & set(state) if state[k].shape != own[k].shape]  # fmt: skip
        if missing or extra or bad:
            raise BundleError(
                f"{path / WEIGHTS}: weights do not fit the model built from {CONFIG} "
                f"(missing {missing[:3]}, unexpected {extra[:3]}, shapes {bad[:3]})"
            )
        if nan := non_finite(state):
            raise BundleError(f"{path / WEIGHTS}: non-finite values (NaN or inf) in tensor "
                              f"{', '.join(nan[:3])}")  # fmt: skip
        model.load_state_dict(state)
        model.eval()
        return cls(f.model, model, **parts, metrics=f.metrics, provenance=f.provenance,
                   code_version=f.code_version)  # fmt: skip


def _load_tensors(file: Path) -> dict[str, torch.Tensor]:
    """A safetensors file, any failure to read it a :class:`BundleError` naming it."""
    try:
        return load_file(file)
    except FileNotFoundError:
        raise BundleError(f"{file}: missing") from None
    except (SafetensorError, OSError, ValueError, RuntimeError) as e:
        raise BundleError(f"{file}: not a readable safetensors file (corrupt or truncated; "
                          f"re-export): {e}") from None  # fmt: skip


def _optimizer_tensors(state: dict[str, Any]) -> dict[str, torch.Tensor]:
    """The optimizer's tensors as ``<param index>.<name>`` (its groups go to the metadata)."""
    return {f"{i}.{k}": v.detach().contiguous()
            for i, s in state["state"].items() for k, v in s.items()}  # fmt: skip


def load_optimizer_state(path: Path) -> dict[str, Any] | None:
    """The optimizer state dict of a training checkpoint, or None for a plain bundle (its
    checksum is verified by :meth:`Bundle.from_pretrained`, which a resume calls first)."""
    file = Path(path) / OPTIMIZER
    if not file.exists():
        return None
    state: dict[int, dict[str, torch.Tensor]] = {}
    try:
        with safe_open(file, "pt") as f:
            for key in f.keys():  # noqa: SIM118 (safe_open is not a mapping)
                i, name = key.split(".", 1)
                state.setdefault(int(i), {})[name] = f.get_tensor(key)
            groups = orjson.loads(f.metadata()["param_groups"])
    except (SafetensorError, OSError, ValueError, KeyError, TypeError) as e:
        raise BundleError(f"{file}: not a readable optimizer state (corrupt; delete the "
                          f"checkpoint to restart the run): {e}") from None  # fmt: skip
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
