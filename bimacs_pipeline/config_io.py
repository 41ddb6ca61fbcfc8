"""Config dataclasses to and from plain JSON-able dicts (nested dataclasses, tuples, sets)."""

from __future__ import annotations

import dataclasses
import re
import typing
from typing import Any, TypeVar

C = TypeVar("C")


def _plain(v: Any) -> Any:
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return {f.name: _plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
    if isinstance(v, (set, frozenset)):
        return sorted(_plain(x) for x in v)
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    return v


def to_dict(cfg: object) -> dict[str, Any]:
    """A JSON-serialisable dict of a (nested) config dataclass."""
    return _plain(cfg)


def from_dict(cls: type[C], d: dict[str, Any]) -> C:
    """Build ``cls`` from ``d`` (a partial dict keeps the other defaults); unknown keys are an
    error naming them."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = set(d) - names
    if unknown:
        raise ValueError(f"{cls.__name__}: unknown config keys {sorted(unknown)}")
    kwargs = {}
    for key, value in d.items():
        hint = hints[key]
        origin = typing.get_origin(hint) or hint
        if dataclasses.is_dataclass(hint) and isinstance(value, dict):
            value = from_dict(hint, value)  # type: ignore[arg-type]
        elif origin is tuple and isinstance(value, list):
            value = tuple(tuple(v) if isinstance(v, list) else v for v in value)
        elif origin in (frozenset, set) and isinstance(value, list):
            value = frozenset(value)
        kwargs[key] = value
    return cls(**kwargs)


# --- the line of each key of a config file ---------------------------------------------------

_HEADER = re.compile(r"^\s*(\[\[?)\s*([^\]]+?)\s*\]\]?\s*(#.*)?$")
_KEY = re.compile(r"^\s*([A-Za-z0-9_\-.\"' ]+?)\s*=")


def toml_lines(text: str) -> dict[tuple, int]:
    """Where each table and key of a TOML file starts: path -> 1-based line (tomllib keeps no
    positions), for errors that name the line. Array-of-tables headers count their index, like
    the parsed data; a sub-table of an array of tables belongs to its latest element."""
    where: dict[tuple, int] = {}
    counts: dict[tuple, int] = {}
    current: tuple = ()
    for n, line in enumerate(text.splitlines(), 1):
        if m := _HEADER.match(line):
            parts = tuple(p.strip().strip("\"'") for p in m[2].split("."))
            # a sub-table of an array of tables belongs to its latest element
            path: tuple = ()
            for p in parts[:-1]:
                path += (p,)
                if path in counts:
                    path += (counts[path] - 1,)
            path += (parts[-1],)
            if m[1] == "[[":
                counts[path] = counts.get(path, 0) + 1
                where.setdefault(path, n)
                path += (counts[path] - 1,)
            current = path
            where.setdefault(current, n)
        elif m := _KEY.match(line):
            keys = tuple(k.strip().strip("\"'") for k in m[1].split("."))
            where.setdefault(current + keys, n)
    return where


def dotted(loc: tuple) -> str:
    """A key path as written in errors: ``experiment[0].train.lr``; ``(top level)`` for ()."""
    out = ""
    for p in loc:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else str(p))
    return out or "(top level)"

