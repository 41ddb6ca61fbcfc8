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
import zlib
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import NamedTuple

import numpy as np

from bimacs_pipeline import input_rules as rules
from bimacs_pipeline.errors import IngestError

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


class _ZipEntry(NamedTuple):
    """One central-directory record: what reading the member needs."""

    offset: int  # of the local header
    csize: int
    size: int
    crc: int
    method: int
    flags: int
    raw_name: bytes  # as stored, to check against the local header


try:  # libdeflate (optional, the `fast` extra): about 1.7x zlib's inflate
    from deflate import DeflateError as _DeflateError
    from deflate import deflate_decompress as _libdeflate
except ImportError:  # pragma: no cover - without the extra
    _libdeflate = None


def _inflate(data: memoryview, size: int) -> bytes:
    """A raw DEFLATE stream inflated to at most ``size`` bytes, as
    ``zlib.decompressobj(-15).decompress(data, size)`` does. libdeflate first, where installed:
    it decodes a valid stream to the same bytes, and refuses one that is corrupt or inflates to
    more than ``size`` bytes, which then goes to zlib, for zlib's answer of before."""
    if _libdeflate is not None:
        try:
            return bytes(_libdeflate(data, size))
        except _DeflateError:
            pass
    return zlib.decompressobj(-15).decompress(data, size)


_CENTRAL = struct.Struct("<4s4xHH4xLLLHHH8xL")  # 46 bytes; see read_zip_directory
_LOCAL = struct.Struct("<4s22xHH")  # 30 bytes: signature ... name length, extra length
_ZIP64 = 0xFFFFFFFF


def _zip64(extra: bytes, csize: int, size: int, offset: int) -> tuple[int, int, int]:
    """Sizes and offset from the Zip64 extra field (id 1) where the record holds 0xFFFFFFFF."""
    i = 0
    while i + 4 <= len(extra):
        tag, n = struct.unpack_from("<HH", extra, i)
        if tag == 1:
            vals = iter(struct.unpack_from(f"<{n // 8}Q", extra, i + 4))
            size = next(vals) if size == _ZIP64 else size
            csize = next(vals) if csize == _ZIP64 else csize
            offset = next(vals) if offset == _ZIP64 else offset
            return csize, size, offset
        i += 4 + n
    raise zipfile.BadZipFile("corrupt Zip64 extra field")


def read_zip_directory(path: Path) -> tuple[list[str], Mapping[str, _ZipEntry]]:
    """The central directory of a zip in one read: every name in archive order (duplicates
    kept) and, per name, its last record (the one ``zipfile.ZipFile.getinfo`` returns).

    Names are decoded as :mod:`zipfile` does (UTF-8 when flag bit 11 is set, else cp437; cut at
    the first NUL), so both readers see the same members. A record is a tuple, not a
    ``ZipInfo``: the directory of the KIT release holds hundreds of thousands of members.
    """
    with open(path, "rb") as f:
        end = zipfile._EndRecData(f)  # the standard library's end-record reader (zip64 too)
        if not end:
            raise zipfile.BadZipFile("File is not a zip file")
        size_cd, offset_cd = end[zipfile._ECD_SIZE], end[zipfile._ECD_OFFSET]
        concat = end[zipfile._ECD_LOCATION] - size_cd - offset_cd
        if end[zipfile._ECD_SIGNATURE] == zipfile.stringEndArchive64:
            concat -= zipfile.sizeEndCentDir64 + zipfile.sizeEndCentDir64Locator
        if offset_cd + concat < 0:
            raise zipfile.BadZipFile("Bad offset for central directory")
        f.seek(offset_cd + concat)
        cd = f.read(size_cd)
    if len(cd) != size_cd:
        raise zipfile.BadZipFile("Truncated central directory")
    with gc_paused():  # hundreds of thousands of tuples, none cyclic
        fast = _directory_vectorised(cd, concat)
        return fast if fast is not None else _directory_records(cd, concat)


def _directory_records(cd: bytes, concat: int) -> tuple[list[str], dict[str, _ZipEntry]]:
    """The central directory record by record (see :func:`read_zip_directory`)."""
    size_cd = len(cd)
    names: list[str] = []
    entries: dict[str, _ZipEntry] = {}
    unpack, pos = _CENTRAL.unpack_from, 0
    while pos < size_cd:
        if pos + 46 > size_cd:
            raise zipfile.BadZipFile("Truncated central directory")
        sig, flags, method, crc, csize, size, n, m, k, offset = unpack(cd, pos)
        if sig != zipfile.stringCentralDir:
            raise zipfile.BadZipFile("Bad magic number for central directory")
        raw = cd[pos + 46 : pos + 46 + n]
        name = raw.decode("utf-8" if flags & 0x800 else "cp437")
        if "\0" in name:
            name = name[: name.index("\0")]
        if _ZIP64 in (csize, size, offset):
            extra = cd[pos + 46 + n : pos + 46 + n + m]
            csize, size, offset = _zip64(extra, csize, size, offset)
        pos += 46 + n + m + k
        names.append(name)
        entries[name] = (offset + concat, csize, size, crc, method, flags, raw)  # a _ZipEntry
    return names, entries  # type: ignore[return-value]


class _Entries(Mapping[str, _ZipEntry]):
    """A zip directory's records by name, kept as columns (one list per field) and made into
    a record when a member is read: the KIT release's directories hold hundreds of thousands of
    members, and a tuple each was a third of the parent's directory reading. Only for
    directories whose names are all plain ASCII (:func:`_directory_vectorised`), so a name's
    stored bytes are its ASCII encoding."""

    def __init__(self, index: dict[str, int], columns: list[list[int]]) -> None:
        self._index = index  # name -> the position of its last record
        self._columns = columns  # offset, csize, size, crc, method, flags

    def __getitem__(self, name: str) -> _ZipEntry:
        i = self._index[name]
        offset, csize, size, crc, method, flags = self._columns
        raw = name.encode("ascii")
        return (offset[i], csize[i], size[i], crc[i], method[i], flags[i], raw)  # type: ignore[return-value]

    def __iter__(self) -> Iterator[str]:
        return iter(self._index)

    def __len__(self) -> int:
        return len(self._index)

    def __contains__(self, name: object) -> bool:
        return name in self._index

    def hints(self, names: list[str]) -> list[str]:
        """:meth:`ZipSource.digest_hint` of each name, without a record per name."""
        size, crc = self._columns[2], self._columns[3]
        return [f"crc32:{crc[i]:08x}:{size[i]}" for i in map(self._index.__getitem__, names)]


#: the fields of a central-directory record (``_CENTRAL``) as a numpy record
_CENTRAL_DTYPE = np.dtype(
    {
        "names": ["sig", "flags", "method", "crc", "csize", "size", "n", "m", "k", "offset"],
        "formats": ["<u4", "<u2", "<u2", "<u4", "<u4", "<u4", "<u2", "<u2", "<u2", "<u4"],
        "offsets": [0, 8, 10, 16, 20, 24, 28, 30, 32, 42],
        "itemsize": 46,
    }
)
_CENTRAL_SIG = int.from_bytes(zipfile.stringCentralDir, "little")


def _directory_vectorised(
    cd: bytes, concat: int
) -> tuple[list[str], Mapping[str, _ZipEntry]] | None:
    """:func:`_directory_records`'s answer with numpy instead of a loop per record, or None
    where it cannot be sure of giving the same: every signature in ``cd`` must be a record's,
    the records must follow each other to the end, and every name must be plain ASCII without
    NUL (cp437 and UTF-8 read it alike) and no size Zip64 (else the loop, which also says
    what is wrong)."""
    buf = np.frombuffer(cd, np.uint8)
    if len(buf) < 46:
        return None
    # every position of the signature: four aligned 32-bit compares (shifts 0..3)
    hit = np.zeros(len(buf), dtype=bool)
    for shift in range(4):
        words = np.frombuffer(cd, "<u4", count=(len(buf) - shift) // 4, offset=shift)
        hit[shift : shift + 4 * len(words) : 4] = words == _CENTRAL_SIG
    starts = np.flatnonzero(hit[: len(buf) - 45])  # a record needs its 46 bytes
    if not len(starts) or starts[0] != 0:
        return None
    windows = np.lib.stride_tricks.sliding_window_view(buf, 46)
    rec = windows[starts].copy().view(_CENTRAL_DTYPE)[:, 0]
    n = rec["n"].astype(np.int64)
    ends = starts + 46 + n + rec["m"] + rec["k"]
    if not (np.array_equal(ends[:-1], starts[1:]) and ends[-1] == len(buf)):
        return None  # a signature inside a name or field, or a truncated directory
    # (every start is a signature by construction: rec["sig"] needs no check)
    if np.any((rec["csize"] == _ZIP64) | (rec["size"] == _ZIP64) | (rec["offset"] == _ZIP64)):
        return None
    # every name with the byte after it, that byte made a NUL: the names joined by NULs, cut
    # out in one selection (records are at least 46 bytes apart, so the spans never overlap)
    name_at = starts + 46
    padded = np.concatenate([buf, np.zeros(1, np.uint8)])
    padded[name_at + n] = 0
    spans = np.empty(2 * len(n) + 1, np.int64)  # (gap, name + NUL) per record, then the rest
    spans[0:-1:2] = np.diff(name_at, prepend=0) - np.concatenate([[0], n[:-1] + 1])
    spans[1::2] = n + 1
    spans[-1] = len(padded) - (name_at[-1] + n[-1] + 1)
    inside = np.repeat(np.resize(np.array([False, True]), len(spans)), spans)
    joined = padded[inside].tobytes()
    if not joined.isascii() or joined.count(b"\0") != len(starts):
        return None  # a name that is not plain ASCII, or holds a NUL: the loop decides
    names = joined[:-1].decode("ascii").split("\0")
    columns = [
        (rec["offset"].astype(np.int64) + concat).tolist(),
        *(rec[f].tolist() for f in ("csize", "size", "crc", "method", "flags")),
    ]
    return names, _Entries(dict(zip(names, range(len(names)))), columns)


class ZipSource(Source):
    """A zip archive, read in place. The parent reads the central directory once
    (:func:`read_zip_directory`) and the workers get it with their copy; each process maps the
    archive on first use and inflates members straight from the mapping (stored and deflated
    members; any other method, or an encrypted member, goes through :mod:`zipfile`). The CRC-32
    of every member is checked, as :mod:`zipfile` does."""

    def __init__(self, path: Path) -> None:
        super().__init__(path)
        self._dir: tuple[list[str], Mapping[str, _ZipEntry]] | None = None
        self._map: mmap.mmap | None = None
        self._zip: zipfile.ZipFile | None = None

    def __getstate__(self) -> dict:
        # never share a handle or a mapping; the directory travels (read once, by the parent)
        return {**super().__getstate__(), "_map": None, "_zip": None}

    def _directory(self) -> tuple[list[str], Mapping[str, _ZipEntry]]:
        if self._dir is None:
            try:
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
        offset, csize, size, crc, method, flags, raw_name = self._directory()[1][name]
        if size > rules.MAX_MEMBER_BYTES:
            self._too_big(name, size)
        if size > rules.EXPANSION_MIN_BYTES and size > rules.MAX_EXPANSION * max(csize, 1):
            raise IngestError(
                self.describe(name),
                f"member expands {size / max(csize, 1):.0f} times (limit {rules.MAX_EXPANSION})",
            )
        if method not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED) or flags & 0x1:
            with self._zipfile().open(name) as f:  # bzip2, lzma, encrypted: the slow reader
                return f.read(rules.MAX_MEMBER_BYTES + 1)
        m = self._mapping()
        sig, n, k = _LOCAL.unpack_from(m, offset)
        if sig != zipfile.stringFileHeader:
            raise zipfile.BadZipFile("Bad magic number for file header")
        if m[offset + 30 : offset + 30 + n] != raw_name:
            raise zipfile.BadZipFile(f"File name in directory {name!r} and header differ.")
        start = offset + 30 + n + k
        if start + csize > len(m):
            raise EOFError("the archive ends inside the member")
        view = memoryview(m)[start : start + csize]
        try:
            if method == zipfile.ZIP_DEFLATED:
                # at most the size the directory gives, as zipfile reads: a lying header
                # cannot make this inflate more
                data = _inflate(view, size)
            else:
                data = bytes(view[:size])
        except zlib.error as err:
            raise zipfile.BadZipFile(f"corrupt deflate data ({err})") from None
        finally:
            view.release()
        if zlib.crc32(data) != crc:
            raise zipfile.BadZipFile(f"Bad CRC-32 for file {name!r}")
        return data

    def digest_hint(self, name: str) -> str:
        _, _, size, crc, *_ = self._directory()[1][name]
        return f"crc32:{crc:08x}:{size}"

    def digest_hints(self, names: list[str]) -> list[str]:
        entries = self._directory()[1]
        if isinstance(entries, _Entries):
            return entries.hints(names)
        return super().digest_hints(names)


class TarSource(Source):
    """A tar archive, read in one sequential pass; members (and header hints) held in memory."""

    hints_in_worker = False
    holds_bytes = True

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
