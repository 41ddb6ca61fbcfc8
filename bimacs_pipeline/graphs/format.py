"""The graph shard format, declared once: path templates, table schemas, the metadata file.

A shard folder (format 3) holds the same content twice, for different readers:

* ``parquet/<table>/part-00000.parquet``: five tables (``takes``, ``frames``, ``nodes``,
  ``edges``, ``segments``), each **a dataset of its own** (a folder of part files that share
  one schema), one row group per take: pandas, pyarrow.dataset, polars, duckdb and Hugging
  Face ``datasets`` read a table's folder (or its ``*.parquet`` glob) directly;
* ``graphs.h5``: one HDF5 group per take (``/takes/<dataset>/<subject>/<task>/<take>[#aug]``)
  with the dense arrays of :data:`HDF5_ARRAYS`; the root's attributes describe the file
  (:func:`hdf5_root_attrs`): format version, groups, take ids, every array's dtype and shape;
* ``shards.json``: :class:`ShardMeta` (format version, vocabularies, config, split,
  normalisation statistics per fold, report with every file's bytes and sha256).

:class:`ShardLayout` turns the templates into the paths of one folder; every reader and the
writer go through it. Format 2 and older kept the five tables as files of one folder
(``graphs.parquet/<table>.parquet``), which no Parquet reader can read as one dataset (five
schemas); such folders are refused with the version found and the command that rebuilds them.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import orjson
import pyarrow as pa

from bimacs_pipeline.errors import FormatVersionError
from bimacs_pipeline.graphs.config import GraphConfig, WindowSpec, as_recorded
from bimacs_pipeline.io import atomic_write_bytes
from bimacs_pipeline.schema import schema_json

#: 3: one dataset folder per table (``parquet/<table>/part-NNNNN.parquet``, was
#: ``graphs.parquet/<table>.parquet``) and a self-describing HDF5 root;
#: 2: the window sizes are ``config["window"]`` (a WindowSpec), no longer flat H, S, P, n_past,
#: future_stride keys
SHARD_FORMAT_VERSION = 3
META_FILE = "shards.json"
#: the folder of the Parquet tables, one sub-folder (a dataset) per table
PARQUET_DIR = "parquet"
#: path templates, relative to the shard folder
PARQUET_TABLE_DIR = PARQUET_DIR + "/{table}"
PARQUET_PART = PARQUET_TABLE_DIR + "/part-{part:05d}.parquet"
PARQUET_PART_GLOB = "part-*.parquet"
HDF5_FILE = "graphs.h5"
HDF5_TAKE_GROUP = "takes/{take_id}"
#: what format 2 and older wrote instead of ``parquet/`` (found: the folder is refused)
LEGACY_PARQUET_DIR = "graphs.parquet"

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



@dataclass(frozen=True)
class ArraySpec:
    """One dataset of a take's HDF5 group: its dtype and its shape in the dimension letters of
    :data:`HDF5_DIMS`."""

    name: str
    dtype: str  # numpy dtype name; "str" for variable-length UTF-8 strings
    shape: tuple[str, ...]
    doc: str

    @property
    def shape_text(self) -> str:
        return ",".join(self.shape)


#: the dimension letters of :data:`HDF5_ARRAYS`' shapes
HDF5_DIMS = {
    "T": "frames of the take (shards.json takes[k].n_frames)",
    "N": "nodes of the take (instances, hands included)",
    "G": "action segments of the take, both hands, left hand first",
    "2": "hands (left, right)",
    "3": "x, y, z (canonical metres)",
}
_LABEL_DOC = "(T, 2) per-hand label, -1 = none/unlabelled"
#: every array of a take group ``/takes/<take_id>``, in writing order
HDF5_ARRAYS: tuple[ArraySpec, ...] = (
    ArraySpec("pos", "float32", ("T", "N", "3"), "box centre, canonical metres, 0 where invalid"),
    ArraySpec("valid", "bool", ("T", "N"), "the node is detected in the frame"),
    ArraySpec("edges", "uint16", ("T", "N", "N"), "relation mask per ordered pair (bit r = "
              "vocabulary relations[r]), subject first"),
    ArraySpec("action", "int16", ("T", "2"), "action id; " + _LABEL_DOC),
    ArraySpec("object", "int16", ("T", "2"), "target object id; " + _LABEL_DOC),
    ArraySpec("target", "int16", ("T", "2"), "target node index; " + _LABEL_DOC),
    ArraySpec("segment", "int32", ("T", "2"), "row of the take's seg_* arrays; " + _LABEL_DOC),
    ArraySpec("future_action", "int16", ("T", "2"), "a_F; " + _LABEL_DOC),
    ArraySpec("future_object", "int16", ("T", "2"), "o_F; " + _LABEL_DOC),
    ArraySpec("object_ids", "int16", ("N",), "object class id per node (vocabulary objects)"),
    ArraySpec("seg_hand", "int8", ("G",), "segment's hand (0 left, 1 right)"),
    ArraySpec("seg_start", "int32", ("G",), "first frame of the segment"),
    ArraySpec("seg_end", "int32", ("G",), "frame after the segment's last"),
    ArraySpec("seg_action", "int16", ("G",), "the segment's action id"),
    ArraySpec("seg_object", "int16", ("G",), "the segment's object id"),
    ArraySpec("instances", "str", ("N",), "instance name per node"),
)  # fmt: skip
#: the attributes of every take group
HDF5_TAKE_ATTRS = ("take_idx", "source_take", "augmentation", "dataset", "subject", "task", "fps")


def hdf5_root_attrs(take_ids: list[str]) -> dict[str, object]:
    """The attributes of ``graphs.h5``'s root group: enough to read the file without this
    toolkit or ``shards.json`` (``arrays``, ``dtypes``, ``shapes`` and ``docs`` are aligned
    lists)."""
    return {
        "format_version": SHARD_FORMAT_VERSION,
        "groups": ["takes"],
        "take_group": "/" + HDF5_TAKE_GROUP,
        "n_takes": len(take_ids),
        "take_ids": list(take_ids),
        "take_attrs": list(HDF5_TAKE_ATTRS),
        "arrays": [a.name for a in HDF5_ARRAYS],
        "dtypes": [a.dtype for a in HDF5_ARRAYS],
        "shapes": [a.shape_text for a in HDF5_ARRAYS],
        "docs": [a.doc for a in HDF5_ARRAYS],
        "dims": orjson.dumps(HDF5_DIMS).decode(),
    }


def rebuild_hint(folder: Path) -> str:
    """How to rebuild the shard folder ``folder`` (every refusal ends with it)."""
    return f"rebuild: `bimacs build-graphs DATASET_DIR --out {folder} --force`"


def refuse_legacy(folder: Path, found: object) -> FormatVersionError:
    """The error for a shard folder of another format version (``found``: the version read)."""
    legacy = (folder / LEGACY_PARQUET_DIR).is_dir()
    was = f" (its tables in the old {LEGACY_PARQUET_DIR}/ folder)" if legacy else ""
    return FormatVersionError(
        f"{folder / META_FILE}: graph shard format version {found}{was}, this toolkit reads "
        f"{SHARD_FORMAT_VERSION} (one dataset folder per table under {PARQUET_DIR}/); "
        + rebuild_hint(folder)
    )


@dataclass(frozen=True)
class ShardLayout:
    """The paths of one shard folder, from the templates above."""

    root: Path

    @property
    def meta(self) -> Path:
        return self.root / META_FILE

    @property
    def parquet(self) -> Path:
        return self.root / PARQUET_DIR

    @property
    def hdf5(self) -> Path:
        return self.root / HDF5_FILE

    def table_dir(self, table: str) -> Path:
        """The folder (a Parquet dataset) of one table."""
        return self.root / PARQUET_TABLE_DIR.format(table=table)

    def part(self, table: str, part: int = 0) -> Path:
        return self.root / PARQUET_PART.format(table=table, part=part)

    def parts(self, table: str) -> list[Path]:
        """The table's part files on disk, in part order (the writer writes ``part-00000``)."""
        return sorted(self.table_dir(table).glob(PARQUET_PART_GLOB))

    def rel(self, path: Path) -> str:
        """``path`` relative to the shard folder, as ``shards.json`` records it."""
        return path.relative_to(self.root).as_posix()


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
        return GraphConfig.from_dict(as_recorded(self.config))

    @property
    def window(self) -> WindowSpec:
        return self.graph_config.window

    def write(self, folder: Path) -> None:
        atomic_write_bytes(
            folder / META_FILE, orjson.dumps(dataclasses.asdict(self), option=orjson.OPT_INDENT_2)
        )

    @classmethod
    def read(cls, folder: str | Path) -> ShardMeta:
        folder = Path(folder)
        path = folder / META_FILE
        try:
            d = orjson.loads(path.read_bytes())
        except FileNotFoundError:
            if (folder / LEGACY_PARQUET_DIR).is_dir():
                raise refuse_legacy(folder, "unknown") from None
            raise FormatVersionError(
                f"{path}: no shard metadata; run `bimacs build-graphs`"
            ) from None
        except orjson.JSONDecodeError as e:
            raise FormatVersionError(f"{path}: not valid JSON ({e}); {rebuild_hint(folder)}"
                                     ) from None  # fmt: skip
        v = d.get("format_version") if isinstance(d, dict) else None
        if v != SHARD_FORMAT_VERSION:
            raise refuse_legacy(folder, v)
        try:
            meta = cls(**d)
            meta.graph_config  # noqa: B018 (validated here, so that a bad window names the file)
        except (TypeError, ValueError, KeyError) as e:
            raise FormatVersionError(
                f"{path}: not shard metadata ({e}); {rebuild_hint(folder)}"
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
