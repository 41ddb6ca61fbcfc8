"""Sources: folders and release archives seen as one flat list of member files.

A source is anything a ``bimacs ingest SOURCE`` argument names, one class per kind behind the
:class:`Source` interface: an unpacked folder, a zip archive (the KIT release; read in place,
members on demand), a tar archive (``.tar``, ``.tar.xz``, ``.tar.gz``, ``.tar.bz2``: compressed
tar has no random access, so it is read in one sequential pass and its JSON/CSV members are held
in memory), or a single JSON file (``cam_norm``). Member names are POSIX paths relative to the
source root.

A worker process starts from :meth:`Source.for_worker`, a copy without caches, open handles or
member bytes (what pickling keeps too), and reopens what it needs on first use: nothing is
shared with the parent, whatever the start method. The bytes a tar source holds in memory
(:meth:`Source.held`) travel with each take's task instead, so an archive is decompressed once,
by the parent.

Resource limits (:mod:`bimacs_pipeline.input_rules`) are checked from the headers before a member
is read: its size (the file's, the zip directory's, the tar header's) and, in a zip, its
expansion over the compressed size; reads stop one byte past the limit whatever a header says. A
member over a limit fails the take it belongs to, naming ``archive:member``; a tar archive whose
wanted members exceed the bytes it may hold fails as a whole. :meth:`Source.names` lists a name
as often as the source holds it, so that a duplicated archive member is seen (layout.py).
"""

from __future__ import annotations

import copy
import gc
import os
import tarfile
import zipfile
from abc import ABC, abstractmethod
from pathlib import Path

from bimacs_pipeline import input_rules as rules
from bimacs_pipeline.errors import IngestError

_WANTED_SUFFIXES = (".json", ".csv")
TAR_SUFFIXES = (".tar", ".tar.xz", ".txz", ".tar.gz", ".tgz", ".tar.bz2", ".tbz2")


class Source(ABC):
    """One ingest argument. Use :func:`open_source`."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._names: list[str] | None = None

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_names": None}

    def names(self) -> list[str]:
        """All member files (JSON and CSV only) as POSIX paths relative to the root."""
        if self._names is None:
            self._names = self._list()
        return self._names

    def read(self, name: str) -> bytes:
        """The bytes of one member (at most ``input_rules.MAX_MEMBER_BYTES``)."""
        try:
            data = self._read(name)
        except (OSError, KeyError, zipfile.BadZipFile, EOFError) as e:
            raise IngestError(self.describe(name), f"cannot read member ({e})") from e
        if len(data) > rules.MAX_MEMBER_BYTES:
            self._too_big(name, len(data))
        return data

    def _too_big(self, name: str, size: int) -> None:
        raise IngestError(
            self.describe(name),
            f"member of {size:,} bytes or more, above the limit of {rules.MAX_MEMBER_BYTES:,}",
        )

    @abstractmethod
    def digest_hint(self, name: str) -> str:
        """A cheap fingerprint of a member that changes when its content does, without hashing
        it: the zip CRC and size, the tar header (size, mtime, checksum), a file's size and
        mtime."""

    def describe(self, name: str) -> str:
        """``archive.zip:member`` or the file path, for error messages."""
        return f"{self.path}:{name}"

    def top_folders(self) -> list[str]:
        """The first path components (and the source's own name) for profile detection."""
        tops = {n.split("/", 1)[0] for n in self.names()}
        tops.add(self.path.name)
        return sorted(tops)

    def held(self, name: str) -> bytes | None:
        """The member's bytes where this source holds them in memory (tar), else None."""
        return None

    def for_worker(self) -> Source:
        """A copy for a worker process: without caches, open handles or member bytes."""
        return copy.copy(self)  # the state of __getstate__

    @abstractmethod
    def _list(self) -> list[str]: ...

    @abstractmethod
    def _read(self, name: str) -> bytes: ...


def _stat_hint(path: str | Path) -> str:
    st = os.stat(path)
    return f"stat:{st.st_size}:{st.st_mtime_ns}"


class FolderSource(Source):
    """An unpacked folder."""

    def _list(self) -> list[str]:
        out: list[str] = []
        root = str(self.path)
        for dirpath, _, files in os.walk(root):
            rel = os.path.relpath(dirpath, root)
            prefix = "" if rel == "." else rel.replace(os.sep, "/") + "/"
            out.extend(prefix + f for f in files if f.endswith(_WANTED_SUFFIXES))
        return out

    def _read(self, name: str) -> bytes:
        with open(f"{self.path}/{name}", "rb") as f:
            if os.fstat(f.fileno()).st_size > rules.MAX_MEMBER_BYTES:
                self._too_big(name, os.fstat(f.fileno()).st_size)
            return f.read(rules.MAX_MEMBER_BYTES + 1)

    def digest_hint(self, name: str) -> str:
        return _stat_hint(f"{self.path}/{name}")

    def describe(self, name: str) -> str:
        return str(self.path / name)


class FileSource(Source):
    """A single JSON file; its one member is its own name."""

    def _list(self) -> list[str]:
        return [self.path.name]

    def _read(self, name: str) -> bytes:
        with open(self.path, "rb") as f:
            return f.read(rules.MAX_MEMBER_BYTES + 1)

    def digest_hint(self, name: str) -> str:
        return _stat_hint(self.path)

    def describe(self, name: str) -> str:
        return str(self.path)


class ZipSource(Source):
    """A zip archive, read in place; the handle is opened on first use in each process."""

    def __init__(self, path: Path) -> None:
        super().__init__(path)
        self._zip: zipfile.ZipFile | None = None

    def __getstate__(self) -> dict:
        return {**super().__getstate__(), "_zip": None}  # never share a handle and its offset

    def _zipfile(self) -> zipfile.ZipFile:
        if self._zip is None:
            try:
                self._zip = zipfile.ZipFile(self.path)
            except (zipfile.BadZipFile, OSError) as e:
                raise IngestError(self.path, f"not a readable zip archive ({e})") from e
        return self._zip

    def _list(self) -> list[str]:
        return [n for n in self._zipfile().namelist() if n.endswith(_WANTED_SUFFIXES)]

    def _read(self, name: str) -> bytes:
        info = self._zipfile().getinfo(name)
        if info.file_size > rules.MAX_MEMBER_BYTES:
            self._too_big(name, info.file_size)
        if (
            info.file_size > rules.EXPANSION_MIN_BYTES
            and info.file_size > rules.MAX_EXPANSION * max(info.compress_size, 1)
        ):
            raise IngestError(
                self.describe(name),
                f"member expands {info.file_size / max(info.compress_size, 1):.0f} times "
                f"(limit {rules.MAX_EXPANSION})",
            )
        with self._zipfile().open(info) as f:
            return f.read(rules.MAX_MEMBER_BYTES + 1)

    def digest_hint(self, name: str) -> str:
        info = self._zipfile().getinfo(name)
        return f"crc32:{info.CRC:08x}:{info.file_size}"


class TarSource(Source):
    """A tar archive, read in one sequential pass; members (and header hints) held in memory."""

    def __init__(self, path: Path) -> None:
        super().__init__(path)
        self._members: tuple[dict[str, bytes], dict[str, str]] | None = None  # bytes, hints
        self._all: list[str] = []  # every wanted name, as often as the archive holds it
        self._oversize: dict[str, int] = {}  # member -> size, over the limit: never read

    def __getstate__(self) -> dict:
        return {**super().__getstate__(), "_members": None}  # bytes travel with the tasks

    def _load(self) -> tuple[dict[str, bytes], dict[str, str]]:
        if self._members is None:
            blobs: dict[str, bytes] = {}
            hints: dict[str, str] = {}
            held = 0
            gc_was = gc.isenabled()
            gc.disable()  # tens of thousands of TarInfo objects accumulate; none are cyclic
            try:
                with tarfile.open(self.path, "r:*") as tar:
                    raw = tar.fileobj  # members are read in archive order: seeks go forward
                    assert raw is not None
                    for member in tar:
                        if member.isfile() and member.name.endswith(_WANTED_SUFFIXES):
                            name = member.name.removeprefix("./")
                            self._all.append(name)
                            hints[name] = f"tar:{member.size}:{member.mtime}:{member.chksum}"
                            if member.size > rules.MAX_MEMBER_BYTES:  # from the header
                                self._oversize[name] = member.size
                                blobs[name] = b""
                                continue
                            held += member.size
                            if held > rules.MAX_HELD_BYTES:
                                raise EOFError(
                                    f"its members exceed {rules.MAX_HELD_BYTES:,} bytes "
                                    "(input_rules.MAX_HELD_BYTES)"
                                )
                            raw.seek(member.offset_data)
                            blobs[name] = raw.read(member.size)
                            if len(blobs[name]) != member.size:
                                raise EOFError(f"member {name} is truncated")
            except (tarfile.TarError, EOFError, OSError) as e:
                raise IngestError(self.path, f"not a readable tar archive ({e})") from e
            finally:
                if gc_was:
                    gc.enable()
            self._members = blobs, hints
        return self._members

    def _list(self) -> list[str]:
        self._load()
        return list(self._all)

    def _read(self, name: str) -> bytes:
        if name in self._oversize:
            self._too_big(name, self._oversize[name])
        return self._load()[0][name]

    def digest_hint(self, name: str) -> str:
        return self._load()[1][name]

    def held(self, name: str) -> bytes | None:
        return None if name in self._oversize else self._load()[0][name]


def open_source(path: str | Path) -> Source:
    """A :class:`Source` for a folder, zip, tar archive or single JSON file."""
    p = Path(path)
    if not p.exists():
        raise IngestError(p, "no such file or folder")
    if p.is_dir():
        return FolderSource(p)
    lower = p.name.lower()
    if lower.endswith(".zip"):
        return ZipSource(p)
    if lower.endswith(TAR_SUFFIXES):
        return TarSource(p)
    if lower.endswith(".json"):
        return FileSource(p)
    raise IngestError(p, "unsupported source: expected a folder, .zip, .tar[.xz|.gz|.bz2] or .json")
