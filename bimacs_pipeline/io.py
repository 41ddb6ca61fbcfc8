"""Atomic writes: a temporary file in the target folder, then ``os.replace``.

Temporary names carry the writer's process id (``.<name>.tmp-<pid>``, ``.building-<pid>``), so
that a later run can tell the leftovers of a killed process (:func:`remove_stale`) from the files
of one still running. :func:`inside` joins names read from files to an output folder and refuses
any result outside it.
"""

from __future__ import annotations

import hashlib
import os
import re
import shutil
from pathlib import Path

import orjson
import pyarrow as pa
import pyarrow.parquet as pq

from bimacs_pipeline.errors import BimacsError

_PID = re.compile(r"(?:\.tmp-|^\.building-|^\.old-)(\d+)")


def inside(root: str | Path, *parts: str) -> Path:
    """``root / parts...``, or a :class:`BimacsError` when a part is absolute, holds a NUL or
    the joined path leaves ``root`` (``..``, links)."""
    root = Path(root)
    for part in parts:
        if not part or "\0" in part or Path(part).is_absolute() or part in (".", ".."):
            raise BimacsError(f"{root}: the name {part!r} would lie outside the folder")
    path = root.joinpath(*parts)
    base = root.resolve()
    if not path.resolve().is_relative_to(base):
        raise BimacsError(f"{root}: {'/'.join(parts)!r} would lie outside the folder")
    return path


def pid_alive(pid: int) -> bool:
    """Whether a process of this id exists and runs (a reused id reads as alive: leftovers then
    wait). A zombie, killed but not yet reaped by its new parent (a killed run's workers are
    reparented to init, which may reap them late), is dead: it writes nothing any more."""
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:  # Linux: the state letter follows the ")" that closes the command name
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return True  # no /proc (or the process just ended): as alive, the safe side
    return stat[stat.rindex(")") + 2 :][:1] != "Z"


def remove_stale(paths: list[Path]) -> list[Path]:
    """Remove the temporary files and folders among ``paths`` whose writing process is dead."""
    removed = []
    for p in paths:
        m = _PID.search(p.name)
        if m is None or pid_alive(int(m.group(1))):
            continue
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p, ignore_errors=True)
        else:
            p.unlink(missing_ok=True)
        removed.append(p)
    return removed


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


#: indented for people, numpy values and non-string keys as the stdlib's ``json`` would write
#: them; NaN and infinity become ``null`` (strict JSON, which every reader accepts: the
#: project's own readers are orjson, which refuses the stdlib's ``NaN`` literal)
_JSON_OPTS = orjson.OPT_INDENT_2 | orjson.OPT_SERIALIZE_NUMPY | orjson.OPT_NON_STR_KEYS


def atomic_write_json(path: Path, obj: object) -> None:
    """``obj`` as indented JSON with a final newline. orjson, not the stdlib: with an indent
    the stdlib encodes in Python: 58 ms against 2 ms for a 360-take manifest."""
    atomic_write_bytes(path, orjson.dumps(obj, option=_JSON_OPTS) + b"\n")


def atomic_write_parquet(path: Path, table: pa.Table, **kwargs: object) -> tuple[int, str]:
    """Write ``table`` to ``path`` atomically; returns the file's size and sha256, taken from
    the bytes written (the table is encoded in memory, then written in one go). ``kwargs``
    go to :func:`pyarrow.parquet.write_table` (zstd unless ``compression`` says otherwise)."""
    path.parent.mkdir(parents=True, exist_ok=True)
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
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink, **opts)
    data = sink.getvalue()
    atomic_write_bytes(path, data)  # type: ignore[arg-type]
    return data.size, hashlib.sha256(data).hexdigest()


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
