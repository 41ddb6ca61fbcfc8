"""The graph shard format, declared once: file names, table schemas, the metadata file.

A shard folder holds the same content twice, for different readers:

* ``graphs.parquet/`` with five tables (``takes``, ``frames``, ``nodes``, ``edges``,
  ``segments``), one row group per take: pandas, pyarrow, polars, duckdb;
* ``graphs.h5``: one HDF5 group per take (``/takes/<dataset>/<subject>/<task>/<take>[#aug]``)
  with dense arrays: h5py;
* ``shards.json``: :class:`ShardMeta` (format version, vocabularies, config, split,
  normalisation statistics per fold, report).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import orjson
import pyarrow as pa

from bimacs_pipeline.errors import FormatVersionError
from bimacs_pipeline.graphs.config import GraphConfig, WindowSpec
from bimacs_pipeline.io import atomic_write_bytes
from bimacs_pipeline.schema import schema_json

#: 2: the window sizes are ``config["window"]`` (a WindowSpec), no longer flat H, S, P, n_past,
#: future_stride keys
SHARD_FORMAT_VERSION = 2
META_FILE = "shards.json"
PARQUET_DIR = "graphs.parquet"
HDF5_FILE = "graphs.h5"

_STR = pa.string()
TAKES = pa.schema([
    ("take_idx", pa.int32()), ("take_id", _STR), ("source_take", _STR), ("augmentation", _STR),
    ("dataset", _STR), ("subject", _STR), ("task", _STR), ("task_id", pa.int16()),
    ("fps", pa.float32()), ("n_frames", pa.int32()), ("n_nodes", pa.int16()),
    ("instances", pa.list_(_STR)), ("object_ids", pa.list_(pa.int16())),
])  # fmt: skip
_HANDED = ("action", "object", "target", "segment", "future_action", "future_object")
FRAMES = pa.schema(
    [("take_idx", pa.int32()), ("frame", pa.int32())]
    + [(f"{c}_{h}", pa.int32() if c == "segment" else pa.int16())
       for c in _HANDED for h in ("left", "right")]
)  # fmt: skip
NODES = pa.schema([
    ("take_idx", pa.int32()), ("frame", pa.int32()), ("node", pa.int16()),
    ("x", pa.float32()), ("y", pa.float32()), ("z", pa.float32()), ("valid", pa.bool_()),
])  # fmt: skip
EDGES = pa.schema([
    ("take_idx", pa.int32()), ("frame", pa.int32()), ("subject", pa.int16()),
    ("object", pa.int16()), ("relations", pa.uint16()),
])  # fmt: skip
SEGMENTS = pa.schema([
    ("take_idx", pa.int32()), ("segment", pa.int32()), ("hand", pa.int8()),
    ("start", pa.int32()), ("end", pa.int32()), ("action", pa.int16()), ("object", pa.int16()),
])  # fmt: skip
TABLES = {"takes": TAKES, "frames": FRAMES, "nodes": NODES, "edges": EDGES,
          "segments": SEGMENTS}  # fmt: skip

TABLE_DOCS = {
    "takes": "one row per (possibly augmented) take; take_idx is the key of every other table",
    "frames": "one row per take and frame: per-hand labels (-1 = none/unlabelled), segment = "
    "row in the take's segments, future_* = a_F, o_F",
    "nodes": "one row per take, frame and node: box centre (canonical metres, not "
    "standardised) and validity",
    "edges": "one row per take, frame and ordered node pair with a non-zero relation mask "
    "(bit r = vocabulary relations[r]); absent pairs have mask 0",
    "segments": "per take, both hands' action segments [start, end), left hand first",
}


@dataclass
class ShardMeta:
    """``shards.json``: what a consumer needs besides the arrays."""

    format_version: int
    vocabulary: dict[str, list[str]]
    config: dict  # GraphConfig.to_dict(); typed: graph_config, and its window
    takes: list[dict]  # take_idx order: take_id, source_take, augmentation, subject_key, ...
    #: leave-one-subject-out: subject keys ("<dataset>/<subject>") and per fold its train keys
    split: dict
    #: {"all": {"mean": [3], "std": [3]}, "folds": {subject_key: {...}}}: box-centre stats
    #: over the training takes (augmented copies included) of each fold
    normalisation: dict
    source: dict = field(default_factory=dict)  # the ingest manifest it was built from
    report: dict = field(default_factory=dict)
    formats: list[str] = field(default_factory=lambda: ["parquet", "hdf5"])

    @property
    def graph_config(self) -> GraphConfig:
        return GraphConfig.from_dict(self.config)

    @property
    def window(self) -> WindowSpec:
        return self.graph_config.window

    def write(self, folder: Path) -> None:
        atomic_write_bytes(
            folder / META_FILE, orjson.dumps(dataclasses.asdict(self), option=orjson.OPT_INDENT_2)
        )

    @classmethod
    def read(cls, folder: str | Path) -> ShardMeta:
        path = Path(folder) / META_FILE
        try:
            d = orjson.loads(path.read_bytes())
        except FileNotFoundError:
            raise FormatVersionError(
                f"{path}: no shard metadata; run `bimacs build-graphs`"
            ) from None
        except orjson.JSONDecodeError as e:
            raise FormatVersionError(
                f"{path}: not valid JSON ({e}); rebuild with `bimacs build-graphs --force`"
            ) from None
        v = d.get("format_version") if isinstance(d, dict) else None
        if v != SHARD_FORMAT_VERSION:
            raise FormatVersionError(
                f"{path}: graph shard format version {v}, this toolkit "
                f"reads {SHARD_FORMAT_VERSION}; rebuild with "
                "`bimacs build-graphs`"
            )
        try:
            meta = cls(**d)
            meta.graph_config  # noqa: B018 (validated here, so that a bad window names the file)
        except (TypeError, ValueError, KeyError) as e:
            raise FormatVersionError(
                f"{path}: not shard metadata ({e}); rebuild with `bimacs build-graphs --force`"
            ) from None
        return meta


def write_schema_files(folder: Path) -> list[Path]:
    """``schemas/graphs_<table>.schema.json`` for every shard table (with the table docs)."""
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for name, schema in TABLES.items():
        d = schema_json(schema.with_metadata({"doc": TABLE_DOCS[name]}))
        d["format_version"] = SHARD_FORMAT_VERSION
        p = folder / f"graphs_{name}.schema.json"
        p.write_text(orjson.dumps(d, option=orjson.OPT_INDENT_2).decode() + "\n")
        out.append(p)
    return out
