"""The sweep config file (TOML or YAML): read, validated, every error with its line.

A sweep is a list of experiments; each is one ``taskgraph cv`` (a shard set, a task set, models,
held-out subjects, seeds) with its training and model overrides. Values given at the top level
are the defaults of every experiment; an experiment's own ``train`` / ``model`` tables are
merged over them key by key. Paths (``out``, ``shards``) are relative to the config file.

.. code-block:: toml

    out = "../runs/sweep-synth"
    models = ["mpnn", "decoder_only"]
    seeds = 2
    max_failures = 2
    [train]
    epochs = 2
    [resources]
    cpus = 1
    [[experiment]]
    name = "cooking"
    shards = "../demo_out/shards"
    tasks = ["cooking"]

Validation is pydantic's (unknown keys are errors, so a typo cannot silently fall back to a
default); the training overrides are checked against :class:`~taskgraph_models.training.trainer.
TrainConfig`'s fields and types, the model overrides against the model's config class. An error
reads ``FILE:LINE: experiment[1].train.epochs: <problem>``.
"""

from __future__ import annotations

import copy
import dataclasses
import re
import tomllib
from pathlib import Path
from typing import Any, Literal

import pydantic
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from bimacs_pipeline.config_io import dotted, toml_lines
from bimacs_pipeline.errors import BimacsError
from bimacs_pipeline.vocab import resolve_task
from taskgraph_models.models import MODELS, make_config
from taskgraph_models.recipes import RECIPES
from taskgraph_models.training.trainer import TrainConfig

#: TrainConfig fields a sweep sets itself (the job's seed; threads from its CPUs)
JOB_FIELDS = ("seed", "threads")
_TRAIN_FIELDS = {f.name for f in dataclasses.fields(TrainConfig)} - set(JOB_FIELDS)
_TRAIN_ADAPTER = pydantic.TypeAdapter(TrainConfig)


class SweepConfigError(BimacsError, ValueError):
    """A sweep config that cannot be read or does not validate (the message names file and
    line)."""


class Resources(BaseModel):
    """What one job reserves on its executor (Ray schedules by it; torch gets ``cpus`` threads)."""

    model_config = ConfigDict(extra="forbid")
    cpus: int = Field(1, ge=1)
    gpus: float = Field(0.0, ge=0.0)


class _Common(BaseModel):
    """Keys an experiment inherits from the top level unless it sets them."""

    model_config = ConfigDict(extra="forbid")
    models: list[str] | None = None
    seeds: int | list[int] | None = None
    subjects: list[str] | None = None
    #: the named recipe the settings start from (taskgraph_models.recipes; default "default")
    recipe: str | None = None
    #: score each fold's seed ensemble beside its members (default: the recipe's)
    ensemble: bool | None = None
    train: dict[str, Any] = {}
    model: dict[str, Any] = {}
    resources: Resources | None = None

    @field_validator("models")
    @classmethod
    def _known_models(cls, v: list[str] | None) -> list[str] | None:
        if v is None:
            return v
        if not v:
            raise ValueError("give at least one model")
        names = list(MODELS) if "all" in v else v
        unknown = [m for m in names if m not in MODELS]
        if unknown:
            raise ValueError(f"unknown model(s) {unknown}; registered: {list(MODELS)} or 'all'")
        return list(dict.fromkeys(names))

    @field_validator("seeds")
    @classmethod
    def _seeds(cls, v: int | list[int] | None) -> int | list[int] | None:
        if isinstance(v, int) and not 1 <= v <= 1000:
            raise ValueError("seeds: a count between 1 and 1000, or a list of seeds")
        if isinstance(v, list) and (not v or len(set(v)) != len(v) or len(v) > 1000):
            raise ValueError("seeds: a non-empty list of at most 1000 seeds without repeats")
        return v

    @field_validator("subjects")
    @classmethod
    def _subjects(cls, v: list[str] | None) -> list[str] | None:
        if v is not None and len(set(v)) != len(v):
            raise ValueError("held-out subjects without repeats (each is one fold)")
        return v

    @field_validator("model")
    @classmethod
    def _decoder_table(cls, v: dict[str, Any]) -> dict[str, Any]:
        if "decoder" in v and not isinstance(v["decoder"], dict):
            raise ValueError(f"decoder: a table of decoder settings, not {v['decoder']!r}")
        return v

    @field_validator("recipe")
    @classmethod
    def _known_recipe(cls, v: str | None) -> str | None:
        if v is not None and v not in RECIPES:
            raise ValueError(f"unknown recipe {v!r}; known: {', '.join(RECIPES)}")
        return v

    @field_validator("train")
    @classmethod
    def _train(cls, v: dict[str, Any]) -> dict[str, Any]:
        bad = sorted(set(v) - _TRAIN_FIELDS)
        if bad:
            known = sorted(_TRAIN_FIELDS)
            raise ValueError(f"{bad[0]}: unknown training setting(s) {bad} (a sweep sets "
                             f"{list(JOB_FIELDS)} itself); known: {known}")  # fmt: skip
        try:  # types and values of TrainConfig's fields
            _TRAIN_ADAPTER.validate_python(v)
        except pydantic.ValidationError as e:
            raise ValueError("; ".join(f"{'.'.join(map(str, x['loc']))}: {x['msg']}"
                                       for x in e.errors())) from None  # fmt: skip
        return v


class Experiment(_Common):
    """One cross-validation (``kind = "cv"``): a shard set (a dataset or a mix of datasets) and a
    task set; or the finetuning protocol (``kind = "finetune"``, Table I): a pretrained
    ``checkpoint`` and the target shards, rows target only / pretrained / finetuned per seed."""

    name: str = Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
    shards: str
    tasks: list[str] | None = None  # None: every task in the shards (multi-task)
    kind: Literal["cv", "finetune"] = "cv"
    checkpoint: str | None = None  # finetune: the pretrained bundle (relative to the file)

    @model_validator(mode="after")
    def _finetune_keys(self) -> Experiment:
        if self.kind == "finetune":
            if self.checkpoint is None:
                raise ValueError("checkpoint: a finetune experiment needs the pretrained bundle")
            given = [k for k in ("tasks", "models", "subjects") if getattr(self, k) is not None]
            if given:
                raise ValueError(f"{given[0]}: not a key of a finetune experiment (its model is "
                                 "the checkpoint's, its split the protocol's)")  # fmt: skip
        elif self.checkpoint is not None:
            raise ValueError('checkpoint: only a kind = "finetune" experiment takes one')
        return self

    @field_validator("tasks")
    @classmethod
    def _known_tasks(cls, v: list[str] | None) -> list[str] | None:
        for t in v or ():
            try:
                resolve_task(t)
            except KeyError as e:
                raise ValueError(e.args[0]) from None
        return v


#: the most experiments of a sweep (each reads its shards when the sweep is planned)
MAX_EXPERIMENTS = 100
#: the most runs a sweep plans per held-out subject: over its experiments, models x seeds x the
#: listed subjects (where the experiment lists them; else every subject of its shards)
MAX_RUNS = 10_000


class SweepConfig(_Common):
    """The whole file: defaults for every experiment, then ``[[experiment]]`` tables."""

    out: str | None = None
    max_failures: int = Field(2, ge=0)  # retries of a job before it counts as failed
    experiment: list[Experiment] = Field(min_length=1, max_length=MAX_EXPERIMENTS)

    @model_validator(mode="after")
    def _unique_names_and_models(self) -> SweepConfig:
        names = [e.name for e in self.experiment]
        if len(set(names)) != len(names):
            raise ValueError(f"experiment names repeat: {names}")
        for i, e in enumerate(self.experiment):
            for model in resolved(self, e).models if e.kind == "cv" else ():
                try:  # unknown model fields are the model config's own error
                    make_config(model, **copy.deepcopy(self.model | e.model))
                except (TypeError, ValueError) as err:
                    raise ValueError(f"experiment[{i}].model: {err}") from None
        runs = 0
        for e in self.experiment:
            r = resolved(self, e)
            if e.kind == "cv":
                runs += len(r.models) * len(r.seeds) * max(len(r.subjects or ()), 1)
            else:  # finetune: target only and finetuned per seed
                runs += 2 * len(r.seeds)
        if runs > MAX_RUNS:
            raise ValueError(f"{runs} runs (models x seeds x listed subjects, over the "
                             f"experiments), more than a sweep's {MAX_RUNS}")  # fmt: skip
        return self


@dataclasses.dataclass(frozen=True)
class Resolved:
    """An experiment with the top level's defaults filled in."""

    models: list[str]
    seeds: list[int]
    subjects: list[str] | None
    recipe: str
    train: dict[str, Any]
    model: dict[str, Any]
    resources: Resources
    ensemble: bool = True


def model_dict(recipe_name: str, overrides: dict[str, Any]) -> dict[str, Any]:
    """The model overrides of an experiment: the recipe's decoder and model fields, then the
    config's ``model`` table (its ``decoder`` merged key by key)."""
    base = RECIPES[recipe_name].settings.model_overrides() or {}
    out = base | {k: v for k, v in overrides.items() if k != "decoder"}
    if "decoder" in base or "decoder" in overrides:
        out["decoder"] = dict(base.get("decoder", {})) | dict(overrides.get("decoder", {}))
    return out


def resolved(cfg: SweepConfig, e: Experiment) -> Resolved:
    """The experiment's keys, else the top level's, else its recipe's (seeds, ensemble, the
    decoder and model fields; the training fields are merged over the recipe's when the jobs
    are planned)."""
    name = e.recipe or cfg.recipe or "default"
    base = RECIPES[name].settings
    seeds = e.seeds if e.seeds is not None else cfg.seeds if cfg.seeds is not None else base.seeds
    ensemble = next((v for v in (e.ensemble, cfg.ensemble) if v is not None), base.ensemble)
    return Resolved(
        models=e.models or cfg.models or ["mpnn"],
        seeds=list(range(seeds)) if isinstance(seeds, int) else list(seeds),
        subjects=e.subjects if e.subjects is not None else cfg.subjects,
        recipe=name,
        train=cfg.train | e.train,
        model=model_dict(name, cfg.model | e.model),
        resources=e.resources or cfg.resources or Resources(),
        ensemble=ensemble,
    )


# --- reading, with line numbers ------------------------------------------------------------

def _yaml_lines(text: str) -> dict[tuple, int]:
    import yaml

    where: dict[tuple, int] = {}

    def walk(node: Any, path: tuple) -> None:
        where.setdefault(path, node.start_mark.line + 1)
        if isinstance(node, yaml.MappingNode):
            for k, v in node.value:
                where.setdefault((*path, k.value), k.start_mark.line + 1)
                walk(v, (*path, k.value))
        elif isinstance(node, yaml.SequenceNode):
            for i, v in enumerate(node.value):
                walk(v, (*path, i))

    if (root := yaml.compose(text)) is not None:
        walk(root, ())
    return where


def _line(where: dict[tuple, int], loc: tuple) -> int | None:
    """The line of ``loc`` or of its nearest enclosing key that the file has."""
    for k in range(len(loc), -1, -1):
        if loc[:k] in where:
            return where[loc[:k]]
    return 1


def _parse(path: Path, text: str) -> tuple[Any, dict[tuple, int]]:
    if path.suffix == ".toml":
        try:
            return tomllib.loads(text), toml_lines(text)
        except tomllib.TOMLDecodeError as e:
            raise SweepConfigError(f"{path}: not valid TOML: {e}") from None
    if path.suffix in (".yaml", ".yml"):
        import yaml

        try:
            # an alias repeats a node without its bytes (nested, a few lines expand to
            # gigabytes): refused before anything is built
            events = yaml.parse(text)
            alias = next((e for e in events if isinstance(e, yaml.AliasEvent)), None)
            if alias is not None:
                at = f"{path}:{alias.start_mark.line + 1}"
                raise SweepConfigError(f"{at}: a YAML alias (*name): write every value out")
            data = yaml.safe_load(text)
        except yaml.YAMLError as e:
            mark = getattr(e, "problem_mark", None)
            at = f"{path}:{mark.line + 1}" if mark is not None else str(path)
            problem = getattr(e, "problem", None) or e
            raise SweepConfigError(f"{at}: not valid YAML: {problem}") from None
        return data, _yaml_lines(text)
    raise SweepConfigError(f"{path}: a sweep config is .toml, .yaml or .yml")


#: the largest sweep config read (a grid of every task, dataset and model is a few kB)
MAX_CONFIG_BYTES = 1_000_000


def load_config(path: Path) -> SweepConfig:
    """Read and validate ``path``; :class:`SweepConfigError` lists every problem with its line."""
    path = Path(path)
    if path.is_file() and path.stat().st_size > MAX_CONFIG_BYTES:
        raise SweepConfigError(f"{path}: {path.stat().st_size} bytes, more than a sweep config's "
                               f"{MAX_CONFIG_BYTES}")  # fmt: skip
    data, where = _parse(path, path.read_text(encoding="utf-8"))
    if not isinstance(data, dict):
        kind = type(data).__name__
        raise SweepConfigError(f"{path}: a sweep config is a table of keys, not {kind}")
    try:
        return SweepConfig.model_validate(data)
    except pydantic.ValidationError as e:
        problems = []
        for err in e.errors():
            loc = tuple(err["loc"])
            # a model-level check names its place in its message ("experiment[1].model: ...")
            if not loc and (m := re.search(r"experiment\[(\d+)\]\.(\w+)", err["msg"])):
                loc = ("experiment", int(m[1]), m[2])
            msg = err["msg"].removeprefix("Value error, ")
            # a check of a whole table names the key at fault first ("epochs: ..."); a key
            # that is missing gets the line of its table
            if m := re.match(r"([a-z_][a-z0-9_]*): ", msg):
                loc += (m[1],)
                msg = msg[m.end():]
            line = _line(where, loc)
            problems.append(f"{path}:{line or '?'}: {dotted(loc)}: {msg}")
        raise SweepConfigError("; ".join(problems)) from None


def with_overrides(cfg: SweepConfig, given: dict[str, Any], recipe: str | None,
                   where: str = "--set") -> SweepConfig:  # fmt: skip
    """``cfg`` with command-line settings over every experiment's own: dotted ``train.X``,
    ``decoder.X``, ``model.X``, ``seeds``, ``ensemble`` (each checked against its field) and
    the recipe."""
    from taskgraph_models.recipes import SettingsError, check_value
    from taskgraph_models.recipes import recipe as named

    if recipe is not None:
        named(recipe)  # an unknown name is the recipe's own error
    train, model, decoder, top = {}, {}, {}, {}
    for name, value in given.items():
        section, _, key = name.partition(".")
        if section in ("train", "decoder", "model") and key:
            v = check_value(section, key, value, f"{where} {name}={value}")
            {"train": train, "decoder": decoder, "model": model}[section][key] = v
        elif name in ("seeds", "ensemble"):
            top[name] = value
        else:
            raise SettingsError(f"{where} {name}={value}: a sweep takes train.KEY, "
                                "decoder.KEY, model.KEY, seeds and ensemble")  # fmt: skip
    bad = sorted(set(train) & set(JOB_FIELDS))
    if bad:
        raise SettingsError(f"{where} train.{bad[0]}: a sweep sets {list(JOB_FIELDS)} itself")
    exps = []
    for e in cfg.experiment:
        m = e.model | model
        if decoder:
            m = m | {"decoder": dict(e.model.get("decoder", cfg.model.get("decoder", {})))
                     | decoder}  # fmt: skip
        upd: dict[str, Any] = {"train": e.train | train, "model": m,
                               "recipe": recipe or e.recipe}  # fmt: skip
        upd |= {k: v for k, v in top.items() if e.kind == "cv" or k == "seeds"}
        exps.append(e.model_copy(update=upd))
    top_upd: dict[str, Any] = {"train": cfg.train | train, "model": cfg.model | model,
                               "experiment": exps, "recipe": recipe or cfg.recipe}  # fmt: skip
    try:
        return SweepConfig.model_validate(cfg.model_copy(update=top_upd | top).model_dump())
    except pydantic.ValidationError as e:
        raise SettingsError(f"{where}: {'; '.join(x['msg'] for x in e.errors())}") from None
