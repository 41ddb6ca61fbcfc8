"""The declared shape of a bundle's ``config.json``: every value it carries, checked before
anything is built or allocated.

A bundle is an input like any other: a user may hand ``taskgraph`` a folder that was edited,
truncated or written by someone else. :func:`validate_config` reads ``config.json`` and checks,
with `pydantic <https://docs.pydantic.dev>`_ in strict mode against the toolkit's own config
dataclasses (their annotations carry the bounds, ``models/configuration.py``):

* the JSON itself, the file's size (:data:`MAX_CONFIG_BYTES`) and the format version;
* the model name (one of the registry's);
* the model config: every field of the model's config class with its type (no ``"3"`` for 3,
  no 3.0 for an integer), no unknown or missing-but-required key, finite numbers, and the
  bounds declared beside the fields (``MAX_WIDTH``, ``MAX_DEPTH``, ``MAX_WINDOW``, ...);
* the vocabulary (lists of strings), the standardiser (three finite means within
  :data:`MAX_ABS_MEAN_M`, three stds in [:data:`~bimacs_pipeline.preprocess.standardise.MIN_STD`,
  :data:`MAX_STD_M`]), the graph config (the pipeline's :class:`GraphConfig`, strictly typed),
  the metrics (numbers or null), the checksums (64 hex digits per named file).

Pydantic rather than hand-written checks: the dataclasses already declare every field and type,
so the rules are the declarations plus a bound per field; pydantic is already installed with
typer and reports every violation with its location (``model_config.window.H``), which becomes
the error message: one line, naming the file, the field and the rule.

What a schema cannot see is checked by the bundle itself (``bundle.py``): the parts against
each other (vocabulary sizes, the two windows) and the size of the model the config builds
(:data:`MAX_PARAMETERS`, counted on torch's meta device, which allocates nothing).
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Annotated, Any, Literal

import orjson
from pydantic import BaseModel, ConfigDict, Field, ValidationError, create_model

from bimacs_pipeline.config_io import to_dict
from bimacs_pipeline.errors import BimacsError
from bimacs_pipeline.graphs.config import GraphConfig, as_recorded
from bimacs_pipeline.preprocess.standardise import MIN_STD
from bimacs_pipeline.vocab import Vocabulary
from taskgraph_models.models.registry import MODELS, get_spec

#: 3: ``sha256`` of the weight files in ``config.json``; 2: the same without checksums (read,
#: unverified); 1 (``checkpoint.json``) is refused
BUNDLE_FORMAT_VERSION = 3
READABLE_VERSIONS = (2, 3)
#: a config.json holds the provenance (take ids, per-epoch history): kilobytes to a few MB
MAX_CONFIG_BYTES = 64 << 20
#: the paper's models have about 0.45 M parameters; 100x that bounds a load's allocation
MAX_PARAMETERS = 50_000_000
MAX_ABS_MEAN_M = 1e4  # a standardiser's mean (metres): a tabletop, not a continent
MAX_STD_M = 1e3  # a standardiser's std (metres)
CONFIG, WEIGHTS, OPTIMIZER, CARD = (
    "config.json", "model.safetensors", "optimizer.safetensors", "README.md"
)  # fmt: skip

Mean = Annotated[float, Field(ge=-MAX_ABS_MEAN_M, le=MAX_ABS_MEAN_M)]
Std = Annotated[float, Field(ge=MIN_STD, le=MAX_STD_M)]
Sha256 = Annotated[str, Field(pattern=r"^[0-9a-f]{64}$")]

#: strict types, no unknown keys, no NaN or infinity anywhere a float is declared
STRICT = ConfigDict(strict=True, extra="forbid", allow_inf_nan=False, protected_namespaces=())


class BundleError(BimacsError):
    """A bundle that cannot be used as asked (corrupt, invalid, or not the data's)."""


class StandardiserStats(BaseModel):
    """``config.json["standardiser"]`` (the pipeline's ``Standardiser.to_dict()``)."""

    model_config = STRICT
    mean: tuple[Mean, Mean, Mean]
    std: tuple[Std, Std, Std]


class BundleFileBase(BaseModel):
    """What every bundle's ``config.json`` holds besides its model config."""

    model_config = STRICT
    format_version: int
    vocabulary: Vocabulary
    standardiser: StandardiserStats
    graph_config: GraphConfig
    code_version: str = "unknown"
    metrics: dict[str, float | None] = Field(default_factory=dict)  # NaN is written as null
    provenance: dict[str, Any] = Field(default_factory=dict)
    sha256: dict[Literal["model.safetensors", "optimizer.safetensors"], Sha256] = Field(
        default_factory=dict
    )


@functools.cache
def bundle_file_schema(name: str) -> type[BundleFileBase]:
    """The schema of a ``config.json`` of model ``name``: the base plus its config class."""
    spec = get_spec(name)
    return create_model(
        f"BundleFile_{name}",
        __base__=BundleFileBase,
        model=(Literal[name], ...),  # type: ignore[valid-type]
        model_config_=(spec.config_class, Field(alias="model_config")),
    )


#: pydantic's wording where the toolkit's is plainer
_MESSAGES = {"unexpected_keyword_argument": "unknown key", "extra_forbidden": "unknown key"}


def describe(e: ValidationError, limit: int = 3) -> str:
    """One line: ``field.path: rule (got value)`` for the first ``limit`` violations."""
    out = []
    for err in e.errors(include_url=False)[:limit]:
        loc = ".".join(str(x) for x in err["loc"]) or "(top level)"
        got = "" if err["type"] == "missing" else f" (got {_short(err.get('input'))})"
        msg = _MESSAGES.get(err["type"], err["msg"]).replace("\n", " ")
        out.append(f"{loc}: {msg}{got}")
    more = e.error_count() - limit
    return "; ".join(out) + (f"; and {more} more" if more > 0 else "")


def _short(v: Any, n: int = 40) -> str:
    s = repr(v)
    return s if len(s) <= n else s[: n - 3] + "..."


def read_raw(path: Path) -> tuple[bytes, dict[str, Any]]:
    """``config.json`` of the bundle folder ``path`` as bytes and parsed, its version checked."""
    p = Path(path) / CONFIG
    try:
        if p.stat().st_size > MAX_CONFIG_BYTES:
            raise BundleError(f"{p}: {p.stat().st_size} bytes, more than {MAX_CONFIG_BYTES}")
        raw = p.read_bytes()
    except FileNotFoundError:
        raise BundleError(f"{p}: no bundle here") from None
    except OSError as e:
        raise BundleError(f"{p}: cannot be read: {e.strerror or e}") from None
    try:
        d = orjson.loads(raw)
    except orjson.JSONDecodeError as e:
        raise BundleError(f"{p}: not valid JSON (truncated or corrupt; re-export): {e}") from None
    if not isinstance(d, dict):
        raise BundleError(f"{p}: not a bundle config (a JSON object expected)")
    if d.get("format_version") not in READABLE_VERSIONS:
        raise BundleError(
            f"{p}: bundle format version {_short(d.get('format_version'))}, this toolkit reads "
            f"{' and '.join(map(str, READABLE_VERSIONS))}"
        )
    return raw, d


def validate_config(path: Path) -> BundleFileBase:
    """``config.json`` of the bundle at ``path``, every value checked (see the module doc);
    the model config is ``.model_config_`` (an instance of the model's config class)."""
    raw, d = read_raw(path)
    p = Path(path) / CONFIG
    if not isinstance(d.get("model"), str) or d["model"] not in MODELS:
        raise BundleError(f"{p}: model: unknown model {_short(d.get('model'))}; "
                          f"known: {', '.join(MODELS)}")  # fmt: skip
    gc = d.get("graph_config")
    if isinstance(gc, dict) and (filled := as_recorded(gc)) != gc:  # written before a key existed
        raw = orjson.dumps({**d, "graph_config": filled})
    try:
        checked = bundle_file_schema(d["model"]).model_validate_json(raw)
    except ValidationError as e:
        raise BundleError(f"{p}: invalid: {describe(e)}") from None
    missing = sorted(_keys(to_dict(checked.model_config_)) - _keys(d.get("model_config", {})))
    if missing:  # refused, never defaulted: the bundle was trained with some value of each
        shown = ", ".join(f"model_config.{k}" for k in missing[:3])
        more = f" and {len(missing) - 3} more" if len(missing) > 3 else ""
        raise BundleError(f"{p}: invalid: {shown}{more}: missing (a bundle records every "
                          "field of its model config)")  # fmt: skip
    return checked


def _keys(d: Any, prefix: str = "") -> set[str]:
    """The dotted keys of a nested dict, down to its leaves."""
    if not isinstance(d, dict):
        return set()
    out: set[str] = set()
    for k, v in d.items():
        out |= _keys(v, f"{prefix}{k}.") if isinstance(v, dict) and v else {f"{prefix}{k}"}
    return out
