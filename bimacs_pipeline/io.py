"""Atomic writes: a temporary file in the target folder, then ``os.replace``.

Temporary names carry the writer's process id (``.<name>.tmp-<pid>``, ``.building-<pid>``), so
that a later run can tell the leftovers of a killed process (:func:`remove_stale`) from the files
of one still running. :func:`inside` joins names read from files to an output folder and refuses
any result outside it.

Errors name what the user knows: a write that fails (:func:`naming_target`) names the file it
was to produce, never the temporary name; a read that fails (:func:`reading`) names the file.
"""

from __future__ import annotations

import errno
import hashlib
import os
import re
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import orjson
import pyarrow as pa
import pyarrow.parquet as pq

from bimacs_pipeline.errors import BimacsError, InputError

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


def _swap(name: object, target: Path, temps: tuple[Path, ...]) -> Path | None:
    """``name`` (a path an error names) moved from below one of ``temps`` to below ``target``,
    or None when it lies below none of them."""
    if name is None:
        return None
    p = Path(os.fsdecode(name))  # type: ignore[arg-type]
    for t in temps:
        if p == t or p.is_relative_to(t):
            return target / p.relative_to(t)
    return None


@contextmanager
def naming_target(target: Path, *temps: Path) -> Iterator[None]:
    """Re-raise an ``OSError`` about one of ``temps`` (a temporary file or folder of an atomic
    write, or a file inside one) as the same error about ``target`` (or the file at the same
    place inside it): the temporary name means nothing to the user and is removed anyway."""
    try:
        yield
    except OSError as e:
        first, second = _swap(e.filename, target, temps), _swap(e.filename2, target, temps)
        text = str(e)
        named = [t for t in temps if str(t) in text] if e.filename is None else []
        if first is None and second is None and not named:
            raise
        strerror = e.strerror
        if strerror is None:  # no errno (pyarrow's): the message names the path itself
            for t in named:
                text = text.replace(str(t), str(target))
            strerror = text
        name = first or (target if e.filename is None else os.fsdecode(e.filename))
        name2 = second or (None if e.filename2 is None else os.fsdecode(e.filename2))
        raise OSError(e.errno, strerror, str(name), None, name2 and str(name2)) from e


#: the errno of the path errors some readers (pyarrow) raise with neither errno nor file name
_PATH_ERRNO: dict[type[OSError], int] = {
    FileNotFoundError: errno.ENOENT, PermissionError: errno.EACCES,
    IsADirectoryError: errno.EISDIR, NotADirectoryError: errno.ENOTDIR,
}  # fmt: skip


@contextmanager
def reading(path: Path, what: str, hint: str = "") -> Iterator[None]:
    """A reader's failure on ``path`` as an error naming it: a path error that lacks the name
    (pyarrow's) gets it; a file that is no readable ``what`` (pyarrow's ``ArrowInvalid`` and
    kin: truncated, corrupt, another format) becomes an :class:`InputError`, with ``hint``."""
    try:
        yield
    except BimacsError:
        raise
    except (OSError, pa.ArrowException) as e:
        if isinstance(e, OSError) and e.filename is not None:
            raise
        code = next((c for k, c in _PATH_ERRNO.items() if isinstance(e, k)), None)
        if code is not None:
            raise OSError(code, os.strerror(code), str(path)) from e
        reason = " ".join(str(e).split()).split(f"{path}': ", 1)[-1]
        raise InputError(f"{path}: not a readable {what} ({reason or type(e).__name__})"
                         + (f"; {hint}" if hint else "")) from e  # fmt: skip


def atomic_write_bytes(path: Path, data: bytes) -> None:
    tmp = _tmp(path)
    with naming_target(path, tmp):
        path.parent.mkdir(parents=True, exist_ok=True)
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
    with naming_target(path, tmp):  # the cleanup's error too (a parent that is a file)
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
