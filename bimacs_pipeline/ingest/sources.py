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
import mmap
import os
import struct
import tarfile
import zipfile
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path

from bimacs_pipeline import input_rules as rules
from bimacs_pipeline.errors import IngestError
from bimacs_pipeline.ingest.zipformat import ZipEntries, ZipEntry, read_member, read_zip_directory

_WANTED_SUFFIXES = (".json", ".csv")
TAR_SUFFIXES = (".tar", ".tar.xz", ".txz", ".tar.gz", ".tgz", ".tar.bz2", ".tbz2")


@contextmanager
def gc_paused(freeze: bool = False) -> Iterator[None]:
    """The cyclic GC off while many small, acyclic objects are made (each pass would walk
    them all). ``freeze``: on the way out, what exists is moved to the permanent generation
    (:func:`gc.freeze`), so the first collection after the pause does not walk what was made
    in it either (0.11 s after the KIT release's layout; ``gc.unfreeze`` undoes it)."""
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if freeze:
            gc.freeze()
        if was:
            gc.enable()


class Source(ABC):
    """One ingest argument. Use :func:`open_source`."""

    #: whether :meth:`digest_hint` costs a worker's copy (:meth:`for_worker`) no more than the
    #: parent (a worker fingerprints its own takes then); not for tar archives, whose hints a
    #: copy would have to decompress the archive again for
    hints_in_worker: bool = True
    #: whether :meth:`held` can give bytes (a tar archive, decompressed by the parent)
    holds_bytes: bool = False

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

    def digest_hints(self, names: list[str]) -> list[str]:
        """:meth:`digest_hint` of each name (one call for a take's members)."""
        return [self.digest_hint(n) for n in names]

    def forget_reads(self) -> None:
        """Drop what reads kept for a fingerprint that was not asked for (a take whose
        fingerprint came with it, or that failed): :class:`_StatHints`."""
        return  # nothing kept by default

    def describe(self, name: str) -> str:
        """``archive.zip:member`` or the file path, for error messages."""
        return f"{self.path}:{name}"

    def top_folders(self) -> list[str]:
        """The first path components (and the source's own name) for profile detection."""
        tops = {n.partition("/")[0] for n in self.names()}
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


def _read_file(path: str | Path, too_big: Callable[[int], None]) -> tuple[bytes, str]:
    """A file's bytes in one read of its size (plus one byte: a file that grew meanwhile is
    read on, at most one byte past the limit), and its :func:`_stat_hint` as of the read (from
    the open file's ``fstat``). Not ``read(limit + 1)``, which allocates the 64 MiB limit for
    every few-kB frame file."""
    fd = os.open(path, os.O_RDONLY)
    try:
        st = os.fstat(fd)
        size, hint = st.st_size, f"stat:{st.st_size}:{st.st_mtime_ns}"
        if size > rules.MAX_MEMBER_BYTES:
            too_big(size)
        data = os.read(fd, size + 1)
        while len(data) > size and len(data) <= rules.MAX_MEMBER_BYTES:
            more = os.read(fd, rules.MAX_MEMBER_BYTES + 1 - len(data))
            if not more:
                break
            data += more
        return data, hint
    finally:
        os.close(fd)


def _stat_hint(path: str | Path) -> str:
    st = os.stat(path)
    return f"stat:{st.st_size}:{st.st_mtime_ns}"


class _StatHints:
    """The size and mtime of each file as it was read, kept until the take's fingerprint asks
    for them (:meth:`Source.digest_hint` pops them): a worker fingerprints a take after reading
    it, so a member costs one ``fstat`` rather than a ``stat`` more (a tenth of a ZED take's
    time), and the fingerprint describes the bytes that were read. A member not read (yet) is
    ``stat``-ed."""

    def __init__(self, path: Path) -> None:
        super().__init__(path)  # type: ignore[call-arg]
        self._read_hints: dict[str, str] = {}

    def __getstate__(self) -> dict:
        return {**super().__getstate__(), "_read_hints": {}}  # type: ignore[misc]

    def _hint(self, name: str, path: str | Path) -> str:
        hint = self._read_hints.pop(name, None)
        return hint if hint is not None else _stat_hint(path)

    def _keep(self, name: str, read: tuple[bytes, str]) -> bytes:
        self._read_hints[name] = read[1]
        return read[0]

    def forget_reads(self) -> None:
        self._read_hints.clear()


class FolderSource(_StatHints, Source):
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
        path = f"{self.path}/{name}"
        return self._keep(name, _read_file(path, lambda size: self._too_big(name, size)))

    def digest_hint(self, name: str) -> str:
        return self._hint(name, f"{self.path}/{name}")

    def describe(self, name: str) -> str:
        return str(self.path / name)


class FileSource(_StatHints, Source):
    """A single JSON file; its one member is its own name."""

    def _list(self) -> list[str]:
        return [self.path.name]

    def _read(self, name: str) -> bytes:
        return self._keep(name, _read_file(self.path, lambda size: self._too_big(name, size)))

    def digest_hint(self, name: str) -> str:
        return self._hint(name, self.path)

    def describe(self, name: str) -> str:
        return str(self.path)


class ZipSource(Source):
    """A zip archive, read in place (the format: :mod:`bimacs_pipeline.ingest.zipformat`). The
    parent reads the central directory once (:func:`read_zip_directory`) and the workers get it
    with their copy; each process maps the archive on first use and inflates members straight
    from the mapping (stored and deflated members; any other method, or an encrypted member,
    goes through :mod:`zipfile`). The CRC-32 of every member is checked, as :mod:`zipfile`
    does."""

    def __init__(self, path: Path) -> None:
        super().__init__(path)
        self._dir: tuple[list[str], Mapping[str, ZipEntry]] | None = None
        self._map: mmap.mmap | None = None
        self._zip: zipfile.ZipFile | None = None

    def __getstate__(self) -> dict:
        # never share a handle or a mapping; the directory travels (read once, by the parent)
        return {**super().__getstate__(), "_map": None, "_zip": None}

    def _directory(self) -> tuple[list[str], Mapping[str, ZipEntry]]:
        if self._dir is None:
            try:
                with gc_paused():  # hundreds of thousands of names and ints, none cyclic
                    self._dir = read_zip_directory(self.path)
            except (zipfile.BadZipFile, OSError, UnicodeDecodeError, struct.error) as e:
                raise IngestError(self.path, f"not a readable zip archive ({e})") from e
        return self._dir

    def _mapping(self) -> mmap.mmap:
        if self._map is None:
            with open(self.path, "rb") as f:
                self._map = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
        return self._map

    def _zipfile(self) -> zipfile.ZipFile:
        if self._zip is None:
            try:
                self._zip = zipfile.ZipFile(self.path)
            except (zipfile.BadZipFile, OSError) as e:
                raise IngestError(self.path, f"not a readable zip archive ({e})") from e
        return self._zip

    def _list(self) -> list[str]:
        return [n for n in self._directory()[0] if n.endswith(_WANTED_SUFFIXES)]

    def _read(self, name: str) -> bytes:
        entry = self._directory()[1][name]
        _, csize, size, _, method, flags, _ = entry
        if size > rules.MAX_MEMBER_BYTES:
            self._too_big(name, size)
        if size > rules.EXPANSION_MIN_BYTES and size > rules.MAX_EXPANSION * max(csize, 1):
            raise IngestError(
                self.describe(name),
                f"member expands {size / max(csize, 1):.0f} times (limit {rules.MAX_EXPANSION})",
            )
        if flags & 0x1:
            raise IngestError(self.describe(name), "an encrypted zip member: give the release "
                              "unencrypted")  # fmt: skip
        if method not in _ZIP_METHODS:
            raise IngestError(self.describe(name), f"zip compression method {method} is not "
                              "supported (stored, deflate, bzip2 and lzma are)")  # fmt: skip
        if method not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
            with self._zipfile().open(name) as f:  # bzip2, lzma: the standard library's reader
                return f.read(rules.MAX_MEMBER_BYTES + 1)
        return read_member(self._mapping(), entry, name)

    def digest_hint(self, name: str) -> str:
        _, _, size, crc, *_ = self._directory()[1][name]
        return f"crc32:{crc:08x}:{size}"

    def digest_hints(self, names: list[str]) -> list[str]:
        entries = self._directory()[1]
        if isinstance(entries, ZipEntries):
            return entries.hints(names)
        return super().digest_hints(names)


#: the zip compression methods a member may use (Python's zipfile reads these)
_ZIP_METHODS = (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED, zipfile.ZIP_BZIP2, zipfile.ZIP_LZMA)


class TarSource(Source):
    """A tar archive, read in one sequential pass; members (and header hints) held in memory."""

    hints_in_worker = False
    holds_bytes = True

    def __init__(self, path: Path) -> None:
        super().__init__(path)
        self._members: tuple[dict[str, bytes], dict[str, str]] | None = None  # bytes, hints
        self._all: list[str] = []  # every wanted name, as often as the archive holds it
        self._oversize: dict[str, int] = {}  # member -> size, over the limit: never read
        self._links: dict[str, str] = {}  # member -> what the link points at: never followed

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
                        if (member.issym() or member.islnk()) and member.name.endswith(
                                _WANTED_SUFFIXES):  # listed, so its take names it; never read
                            name = member.name.removeprefix("./")
                            self._all.append(name)
                            self._links[name] = member.linkname
                            hints[name], blobs[name] = f"tar-link:{member.linkname}", b""
                            continue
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
        self._load()
        if name in self._links:
            to = self._links[name]
            raise IngestError(self.describe(name), f"a link in the archive (to {to!r}), not a "
                              "file: archive the file itself")  # fmt: skip
        return self._load()[0][name]

    def digest_hint(self, name: str) -> str:
        return self._load()[1][name]

    def held(self, name: str) -> bytes | None:
        self._load()
        return None if name in self._oversize or name in self._links else self._members[0][name]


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
