"""Atomic writes: a temporary file in the target folder, then ``os.replace``."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq


def _tmp(path: Path) -> Path:
    return path.with_name(f".{path.name}.tmp-{os.getpid()}")


def atomic_write_bytes(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp(path)
    try:
        with open(tmp, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def atomic_write_json(path: Path, obj: object) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=False) + "\n").encode())


def atomic_write_parquet(path: Path, table: pa.Table, **kwargs: object) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp(path)
    try:
        # dictionary pages only for dictionary (string) columns: plain float pages are both
        # smaller and faster to write here; statistics on the frame column for range pruning
        dict_cols = [f.name for f in table.schema if pa.types.is_dictionary(f.type)]
        stats = [c for c in ("frame",) if c in table.column_names]
        opts: dict = {
            "compression": "zstd",
            "use_dictionary": dict_cols or False,
            "write_statistics": stats or False,
        }
        opts.update(kwargs)
        pq.write_table(table, tmp, **opts)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def atomic_save_figure(fig: object, path: Path, dpi: int = 120) -> Path:
    """Save a matplotlib figure as PNG atomically and close it."""
    import matplotlib.pyplot as plt

    tmp = _tmp(path)
    try:
        fig.savefig(tmp, format="png", dpi=dpi)  # type: ignore[attr-defined]
        os.replace(tmp, path)
    finally:
        plt.close(fig)  # type: ignore[arg-type]
        tmp.unlink(missing_ok=True)
    return path


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()
