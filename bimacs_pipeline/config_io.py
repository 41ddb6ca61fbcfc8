"""Config dataclasses to and from plain JSON-able dicts (nested dataclasses, tuples, sets)."""

from __future__ import annotations

import dataclasses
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
