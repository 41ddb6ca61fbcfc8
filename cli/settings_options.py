"""The command-line options of every settings field, declared once: by the config dataclasses.

:func:`settings_options` adds to a command one option per field of :class:`TrainConfig`,
:class:`DecoderConfig` and (for the planner) :class:`PlannerConfig`, plus ``--recipe``,
``--config FILE`` and ``--set KEY=VALUE``; the command receives the resolved
:class:`~taskgraph_models.recipes.Settings` (:func:`taskgraph_models.recipes.resolve`: recipe,
then file, then ``--set``, then the options given). An option's name is its field's
(``--translate-m``; decoder fields ``--decoder-<field>``, e.g. ``--decoder-scene-drop``; a few
short aliases kept from earlier releases, :data:`ALIASES`), its help is the field's comment in
the dataclass source and its default is shown as the default recipe's value. Values are checked
against the field's annotation where the settings are resolved, so an out-of-range value is one
error naming the option. Nothing here declares a default of its own.
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import re
import typing
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

import typer

from taskgraph_models.recipes import RECIPES, SECTIONS, Settings, resolve

#: option names kept beside the field-derived ones: dotted key -> extra names
ALIASES: dict[str, tuple[str, ...]] = {
    "train.batch_size": ("--batch",),
    "train.max_steps_per_epoch": ("--max-steps",),
    "decoder.scene_drop": ("--scene-drop",),
    "decoder.successor_prior": ("--successor-prior",),
    "decoder.timing_prior": ("--timing-prior",),
}
#: the option prefix of each section's fields (the planner's is ``planner-`` on a command that
#: also takes training's)
PREFIX = {"train": "", "decoder": "decoder-", "planner": ""}
_FIELD = re.compile(r"^\s+(\w+)\s*:")


@dataclass(frozen=True)
class FieldOption:
    """One settings field as a command-line option."""

    key: str  # dotted: "train.lr", "decoder.scene_drop", "seeds"
    param: str  # the Python parameter name typer passes it under
    names: tuple[str, ...]  # "--lr", ...
    is_bool: bool
    help: str
    metavar: str

    @property
    def flag(self) -> str:
        return self.names[0].split("/")[0]


def field_docs(cls: type) -> dict[str, str]:
    """Each field's comment in the class source: the ``#:`` lines above it, else the comment
    at the end of its line."""
    lines = inspect.getsource(cls).splitlines()
    docs: dict[str, str] = {}
    above: list[str] = []
    for line in lines:
        stripped = line.strip()
        if stripped.startswith("#:"):
            above.append(stripped[2:].strip())
            continue
        if (m := _FIELD.match(line)) and "=" in line and not stripped.startswith("def "):
            trailing = line.split("#", 1)[1].strip() if "#" in line else ""
            trailing = re.sub(r"^(noqa|fmt)\S*\s*", "", trailing)
            docs.setdefault(m[1], " ".join(above) or trailing)
        above = []
    return docs


def _first_sentence(doc: str) -> str:
    """The help line of a field: its comment up to the first full stop (the source keeps the
    rest)."""
    m = re.search(r"[.;] (?=[A-Z\"(])", doc)
    return doc[: m.start() + 1] if m else doc


def _metavar(hint: Any) -> str:
    args = typing.get_args(hint)
    if typing.get_origin(hint) is Annotated:
        return _metavar(args[0])
    if typing.get_origin(hint) is Literal:
        return "|".join(map(str, args))
    if type(None) in args:  # X | None
        (inner,) = [a for a in args if a is not type(None)]
        return f"{_metavar(inner)}|none"
    return {int: "INT", float: "FLOAT", str: "TEXT"}.get(hint, "VALUE")


def _is_bool(hint: Any) -> bool:
    if typing.get_origin(hint) is Annotated:
        return _is_bool(typing.get_args(hint)[0])
    return hint is bool


def _shown(v: Any) -> str:
    return "none" if v is None else str(v).lower() if isinstance(v, bool) else str(v)


def field_options(sections: Iterable[str], exclude: Iterable[str] = ()) -> list[FieldOption]:
    """The options of every field of ``sections`` but the dotted keys in ``exclude``."""
    default = RECIPES["default"].settings
    sections = list(sections)
    out = []
    for section in sections:
        # the planner's fields are plain options on plan-eval, prefixed beside training's
        prefix = "planner-" if section == "planner" and "train" in sections else PREFIX[section]
        cls = SECTIONS[section]
        hints = typing.get_type_hints(cls, include_extras=True)
        docs = field_docs(cls)
        base = getattr(default, section) if section != "decoder" else None
        for f in dataclasses.fields(cls):
            key = f"{section}.{f.name}"
            if key in exclude:
                continue
            name = "--" + prefix + f.name.replace("_", "-")
            names = (name, *ALIASES.get(key, ()))
            is_bool = _is_bool(hints[f.name])
            if is_bool:
                names = tuple(f"{n}/--no-{n[2:]}" for n in names)
            value = (default.decoder.get(f.name, f.default) if section == "decoder"
                     else getattr(base, f.name))  # fmt: skip
            help_ = f"{_first_sentence(docs.get(f.name, ''))} ({section}.{f.name}; default " \
                    f"{_shown(value)})"
            out.append(FieldOption(key, f"{section}__{f.name}", names, is_bool, help_.strip(),
                                   "" if is_bool else _metavar(hints[f.name])))  # fmt: skip
    return out


def _report_options(keys: Iterable[str]) -> list[FieldOption]:
    default = RECIPES["default"].settings
    known = {
        "seeds": FieldOption("seeds", "report__seeds", ("--seeds",), False,
                             f"seeds per fold (seeds; default {default.seeds})", "INT"),
        "ensemble": FieldOption("ensemble", "report__ensemble", ("--ensemble/--no-ensemble",),
                                True, "also score each fold's seed ensemble (rows "
                                f"<model>:ensemble; ensemble; default "
                                f"{_shown(default.ensemble)})", ""),
    }  # fmt: skip
    return [known[k] for k in keys]


@dataclass(frozen=True)
class SettingsArgs:
    """What the user gave: the recipe, the file, the ``--set`` pairs and the options (dotted
    keys, only those given); :meth:`resolve` makes the :class:`Settings`."""

    recipe: str | None
    config: Path | None
    sets: tuple[str, ...]
    options: dict[str, Any]
    flags: dict[str, str]  # dotted key -> the option that gave it (for the error)

    def resolve(self) -> Settings:
        s = resolve(self.recipe, self.config, self.sets)
        from taskgraph_models.recipes import override

        for key, value in self.options.items():
            s = override(s, {key: value}, f"{self.flags[key]} {_shown(value)}")
        return s

    def given(self) -> dict[str, Any]:
        """The ``--set`` pairs and options as dotted keys (a sweep merges them into every
        experiment)."""
        from taskgraph_models.recipes import parse_assignment

        return dict(parse_assignment(t) for t in self.sets) | self.options


def settings_options(
    sections: Iterable[str] = ("train", "decoder"),
    exclude: Iterable[str] = (),
    report: Iterable[str] = (),
    config_file: bool = True,
    pass_args: bool = False,
) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """Add the settings options to a command whose function takes ``settings`` (a resolved
    :class:`Settings`) or, with ``pass_args``, ``settings_args`` (:class:`SettingsArgs`)."""
    fields = [*field_options(sections, exclude), *_report_options(report)]
    taken = [n.split("/")[0] for f in fields for n in f.names]
    if len(set(taken)) != len(taken):
        raise RuntimeError(f"two settings fields share an option name: {sorted(taken)}")

    def decorate(fn: Callable[..., Any]) -> Callable[..., Any]:
        sig = inspect.signature(fn, eval_str=True)
        target = "settings_args" if pass_args else "settings"
        own = [p.replace(kind=inspect.Parameter.KEYWORD_ONLY)
               for p in sig.parameters.values() if p.name != target]  # fmt: skip
        kw = inspect.Parameter.KEYWORD_ONLY
        extra = [inspect.Parameter("recipe", kw, default=None, annotation=Annotated[
            str | None, typer.Option(help=f"the named recipe the settings start from: "
                                     f"{', '.join(RECIPES)} (default: default)")])]  # fmt: skip
        if config_file:
            extra.append(inspect.Parameter("config", kw, default=None, annotation=Annotated[
                Path | None, typer.Option(help="settings file (TOML or JSON: recipe, seeds, "
                                          "ensemble and the tables train, decoder, model, "
                                          "planner; or a run's job.json, which reruns "
                                          "it)")]))  # fmt: skip
        extra.append(inspect.Parameter("set_", kw, default=None, annotation=Annotated[
            list[str] | None, typer.Option("--set", metavar="KEY=VALUE", help=(
                "override one setting by its dotted key (train.lr=3e-4, "
                "decoder.scene_drop=0.3, planner.k=4, model.d_mp=64, seeds=2); "
                "repeatable"))]))  # fmt: skip
        for f in fields:
            hint = bool | None if f.is_bool else str | None
            opt = typer.Option(*f.names, help=f.help, metavar=f.metavar or None,
                               show_default=False)  # fmt: skip
            extra.append(inspect.Parameter(f.param, kw, default=None,
                                           annotation=Annotated[hint, opt]))  # fmt: skip
        by_param = {f.param: f for f in fields}

        @functools.wraps(fn)
        def run(**kwargs: Any) -> Any:
            options = {by_param[p].key: kwargs.pop(p) for p in list(kwargs) if p in by_param}
            config = kwargs.pop("config") if config_file else None
            args = SettingsArgs(kwargs.pop("recipe"), config,
                                tuple(kwargs.pop("set_") or ()),
                                {k: v for k, v in options.items() if v is not None},
                                {f.key: f.flag for f in fields})  # fmt: skip
            return fn(**kwargs, **{target: args if pass_args else args.resolve()})

        run.__signature__ = sig.replace(parameters=[*own, *extra])  # type: ignore[attr-defined]
        run.__annotations__ = {p.name: p.annotation for p in [*own, *extra]}
        return run

    return decorate
