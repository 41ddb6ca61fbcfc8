"""Named recipes: every setting of a run in one declared, versioned place.

A :class:`Settings` is everything that decides what a command computes: the training
(:class:`TrainConfig`), the decoder fields set over each model's own default decoder
(:class:`DecoderConfig`), other model fields, the planner (:class:`PlannerConfig`) and how
results are reported (seeds per fold, seed ensembles). A :class:`Recipe` is a named, versioned
:class:`Settings` with its evidence. The command lines start from a recipe (``default`` unless
``--recipe`` names another), then a ``--config`` file, then ``--set key=value`` overrides, then
the explicit options; :func:`resolve` is that order, and every layer is checked here, so an
unknown or out-of-range key is one error naming it.

Two recipes are declared:

* ``default``: the best recipe measured on the shared real recordings (``docs/recipes.md``,
  "The evidence for default"): the measured training defaults with a 0.05 m scene translation,
  decoder dropout 0.1, scene drop 0.5, the timing prior and the successor prior, four seeds per
  fold reported as their seed ensemble beside the members.
* ``paper``: the paper read literally (section V-A and IV-D): class-weighted cross-entropy,
  beta_MSE on standardised coordinates, a constant rate, 20 epochs, the last epoch, no
  validation; the paper's decoder (no copy skip or gate, absolute motion targets, gradient
  through the stages); the paper's planner (no idle-deadlock rule); four seeds averaged.

The dataclasses' own defaults are the base both start from (``TrainConfig()``,
``DecoderConfig()``, ``PlannerConfig()``); a recipe names only what it changes.
"""

from __future__ import annotations

import dataclasses
import json
import tomllib
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import pydantic

from bimacs_pipeline.config_io import to_dict
from bimacs_pipeline.errors import BimacsError
from taskgraph_models.models.configuration import DecoderConfig, ModelConfig
from taskgraph_models.planning.planner import PlannerConfig
from taskgraph_models.training.trainer import TrainConfig

#: the sections of a settings file and of a ``--set`` key, and the dataclass behind each
SECTIONS: dict[str, type] = {
    "train": TrainConfig,
    "decoder": DecoderConfig,
    "planner": PlannerConfig,
}
#: model fields a recipe or ``--set model.X`` may change (the vocabulary and the window come
#: from the shards, the decoder has its own section)
MODEL_FIELDS = tuple(f.name for f in dataclasses.fields(ModelConfig)
                     if f.name not in ("vocab", "window", "decoder"))  # fmt: skip
#: top-level keys: how results are reported
REPORT_KEYS = ("seeds", "ensemble")


class SettingsError(BimacsError, ValueError):
    """A recipe name, settings file or override that cannot be used; the message names it."""


@dataclass(frozen=True)
class Settings:
    """What a command computes with (see the module docstring)."""

    recipe: str = "default"
    train: TrainConfig = field(default_factory=TrainConfig)
    #: DecoderConfig fields over each model's default decoder (Dreher's keeps its absolute
    #: motion target unless this names ``motion_residual``)
    decoder: Mapping[str, Any] = field(default_factory=dict)
    #: other ModelConfig fields (``d_mp``, ``rope_base``) for every model
    model: Mapping[str, Any] = field(default_factory=dict)
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    seeds: int = 4  # seeds per fold (cv, finetune)
    ensemble: bool = True  # cv: score each fold's seed ensemble beside its members

    def model_overrides(self) -> dict[str, Any] | None:
        """The overrides ``build_model`` takes (None: the model's own config)."""
        out: dict[str, Any] = dict(self.model)
        if self.decoder:
            out["decoder"] = dict(self.decoder)
        return out or None

    def to_dict(self) -> dict[str, Any]:
        """JSON-able; :func:`settings_from_dict` inverts it."""
        return {"recipe": self.recipe, "train": to_dict(self.train),
                "decoder": dict(self.decoder), "model": dict(self.model),
                "planner": to_dict(self.planner), "seeds": self.seeds,
                "ensemble": self.ensemble}  # fmt: skip


@dataclass(frozen=True)
class Recipe:
    """A named, versioned :class:`Settings` and where its evidence is."""

    name: str
    version: int  # bumped whenever a value changes
    summary: str
    evidence: str  # the document and section that measured it
    settings: Settings


#: the paper's decoder, where the defaults depart from it (docs/training.md, "The reference
#: configuration and every departure from it")
PAPER_DECODER = {"copy_skip": False, "copy_gate": False, "motion_residual": False,
                 "detach_stages": False, "dropout": 0.0, "stage_dropout": 0.0,
                 "scene_drop": 0.0, "successor_prior": False, "timing_prior": False,
                 "teacher_forcing": False, "stage2_input": "softmax"}  # fmt: skip

RECIPES: dict[str, Recipe] = {
    r.name: r
    for r in (
        Recipe(
            "default", 2,
            "the best measured recipe: scene translation 0.05 m, decoder dropout 0.1, scene "
            "drop 0.5, timing prior, successor prior; four seeds per fold scored as their "
            "ensemble",
            "docs/recipes.md, 'The evidence for default' (validation people of the mixed real "
            "LOSO); docs/results.md, 'The default recipe' (its test rows)",
            Settings(recipe="default", train=TrainConfig(translate_m=0.05),
                     decoder={"dropout": 0.1, "scene_drop": 0.5, "timing_prior": True,
                              "successor_prior": True},
                     seeds=4, ensemble=True),
        ),
        Recipe(
            "paper", 1,
            "the paper read literally: its training, its decoder, its planner; four seeds "
            "averaged, no ensemble",
            "../shared/seed/paper.tex sections IV-C, IV-D, V-A; docs/training.md",
            Settings(recipe="paper", train=TrainConfig.paper(), decoder=PAPER_DECODER,
                     planner=PlannerConfig(break_idle_deadlock=False), seeds=4,
                     ensemble=False),
        ),
    )
}  # fmt: skip


def recipe(name: str) -> Recipe:
    """The declared recipe ``name``; an unknown name is an error listing the known ones."""
    if name not in RECIPES:
        raise SettingsError(f"--recipe {name!r}: unknown recipe; known: {', '.join(RECIPES)}")
    return RECIPES[name]


# --- checking and overriding -------------------------------------------------------------------


def _field_types(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls, include_extras=True)


def _problem(e: pydantic.ValidationError) -> str:
    return "; ".join(x["msg"] for x in e.errors())


def check_value(section: str, key: str, value: Any, where: str) -> Any:
    """``value`` checked (and coerced: ``"0.3"`` -> 0.3, ``"none"`` -> None) against the
    annotation of field ``key`` of ``section``; ``where`` names the source in the error."""
    cls = SECTIONS.get(section, ModelConfig)
    names = MODEL_FIELDS if section == "model" else [f.name for f in dataclasses.fields(cls)]
    if key not in names:
        raise SettingsError(f"{where}: unknown key {section}.{key}; {section} keys: "
                            f"{', '.join(names)}")  # fmt: skip
    hint = _field_types(cls)[key]
    if isinstance(value, str) and value.strip().lower() in ("none", "null"):
        value = None
    try:
        return pydantic.TypeAdapter(hint).validate_python(value, strict=False)
    except pydantic.ValidationError as e:
        raise SettingsError(f"{where}: {section}.{key} = {value!r}: {_problem(e)}") from None


def _checked_dataclass(cls: type, values: dict[str, Any], where: str) -> Any:
    try:
        return cls(**values)
    except (TypeError, ValueError) as e:  # __post_init__ checks (PlannerConfig, TrainConfig)
        raise SettingsError(f"{where}: {' '.join(str(e).split())}") from None


def override(settings: Settings, values: Mapping[str, Any], where: str) -> Settings:
    """``settings`` with dotted keys replaced (``train.lr``, ``decoder.scene_drop``,
    ``planner.k``, ``model.d_mp``, ``seeds``, ``ensemble``, ``recipe``); each key and value is
    checked, and the error names ``where`` (a file, ``--set``, an option)."""
    if not values:
        return settings
    sections: dict[str, dict[str, Any]] = {"train": {}, "decoder": {}, "planner": {},
                                           "model": {}}  # fmt: skip
    top: dict[str, Any] = {}
    for dotted, value in values.items():
        section, _, key = dotted.partition(".")
        if not key:
            if section == "recipe":
                continue  # a recipe is chosen before the overrides (resolve)
            if section not in REPORT_KEYS:
                known = ", ".join([*REPORT_KEYS, *(f"{s}.KEY" for s in sections)])
                raise SettingsError(f"{where}: unknown key {dotted!r}; known: {known}")
            hint = {"seeds": int, "ensemble": bool}[section]
            try:
                top[section] = pydantic.TypeAdapter(hint).validate_python(value)
            except pydantic.ValidationError as e:
                raise SettingsError(f"{where}: {dotted} = {value!r}: {_problem(e)}") from None
            if section == "seeds" and not 1 <= top[section] <= 1000:
                raise SettingsError(f"{where}: seeds = {value!r}: between 1 and 1000")
            continue
        if section not in sections:
            raise SettingsError(f"{where}: unknown section in {dotted!r}; known: "
                                f"{', '.join(sections)}, {', '.join(REPORT_KEYS)}")  # fmt: skip
        sections[section][key] = check_value(section, key, value, where)
    train = settings.train
    if sections["train"]:
        train = _checked_dataclass(TrainConfig, to_dict(train) | sections["train"], where)
    planner = settings.planner
    if sections["planner"]:
        planner = _checked_dataclass(PlannerConfig, to_dict(planner) | sections["planner"], where)
    return replace(settings, train=train, planner=planner,
                   decoder=dict(settings.decoder) | sections["decoder"],
                   model=dict(settings.model) | sections["model"], **top)  # fmt: skip


def flatten(data: Mapping[str, Any], where: str) -> dict[str, Any]:
    """A settings file's nested tables as dotted keys (``{"train": {"lr": 1}}`` ->
    ``{"train.lr": 1}``)."""
    out: dict[str, Any] = {}
    for k, v in data.items():
        if k in (*SECTIONS, "model"):
            if not isinstance(v, Mapping):
                raise SettingsError(f"{where}: [{k}] must be a table of keys, not {v!r}")
            out |= {f"{k}.{kk}": vv for kk, vv in v.items()}
        else:
            out[k] = v
    return out


def read_settings_file(path: Path) -> dict[str, Any]:
    """A settings file (TOML or JSON: ``recipe``, ``seeds``, ``ensemble`` and ``[train]``,
    ``[decoder]``, ``[model]``, ``[planner]`` tables) as dotted keys. A run's ``job.json``
    (:mod:`taskgraph_models.jobs`) reads as the settings it ran with."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise SettingsError(f"{path}: not a text file") from None
    try:
        data = tomllib.loads(text) if path.suffix == ".toml" else json.loads(text)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as e:
        kind = "TOML" if path.suffix == ".toml" else "JSON"
        raise SettingsError(f"{path}: not valid {kind}: {e}") from None
    if not isinstance(data, dict):
        raise SettingsError(f"{path}: a settings file is a table of keys")
    if "settings" in data and "kind" in data:  # a job record: the settings it ran with
        data = data["settings"]
    return flatten(data, str(path))


def parse_assignment(text: str) -> tuple[str, str]:
    """``"decoder.scene_drop=0.3"`` -> ``("decoder.scene_drop", "0.3")``."""
    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise SettingsError(f"--set {text!r}: give KEY=VALUE (e.g. decoder.scene_drop=0.3)")
    return key.strip(), value.strip()


def resolve(
    recipe_name: str | None = None,
    config: Path | None = None,
    sets: list[str] | tuple[str, ...] = (),
    options: Mapping[str, Any] | None = None,
) -> Settings:
    """The settings of a command: the recipe (``recipe_name``, else the config file's
    ``recipe``, else ``default``), then the config file, then ``--set`` overrides, then the
    explicit ``options`` (dotted keys; only those the user gave)."""
    from_file = read_settings_file(config) if config is not None else {}
    name = recipe_name or from_file.get("recipe") or "default"
    if not isinstance(name, str):
        raise SettingsError(f"{config}: recipe = {name!r}: a recipe name")
    s = recipe(name).settings
    s = override(s, from_file, str(config))
    pairs = [parse_assignment(t) for t in sets]
    for key, value in pairs:
        s = override(s, {key: value}, f"--set {key}={value}")
    return override(s, dict(options or {}), "options")


def settings_from_dict(d: Mapping[str, Any]) -> Settings:
    """Invert :meth:`Settings.to_dict` (a saved run's record), checking every key."""
    base = recipe(str(d.get("recipe", "default"))).settings
    dotted = flatten({k: v for k, v in d.items() if k != "recipe"}, "settings")
    return override(replace(base, decoder={}, model={}), dotted, "settings")
