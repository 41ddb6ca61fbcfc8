"""The zip format, as ingest reads it: the central directory in one pass and a member's bytes
from a mapping of the archive.

:func:`read_zip_directory` gives every name and, per name, what reading the member needs (a
:class:`ZipEntry`), as :mod:`zipfile` would see them (same name decoding, Zip64, the last record
of a duplicated name); plain-ASCII directories, every KIT release's, are read with numpy
(:func:`_directory_vectorised`) and kept as columns (:class:`ZipEntries`), any other record by
record. :func:`read_member` checks the local header against the directory, inflates (libdeflate
where the optional ``deflate`` package is installed, else zlib) and checks the CRC-32. Stored
and deflated members only: the other methods and encryption are :mod:`zipfile`'s
(:class:`~bimacs_pipeline.ingest.sources.ZipSource` decides). The resource limits are the
source's, not this module's.
"""

from __future__ import annotations

import mmap
import struct
import zipfile
import zlib
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import NamedTuple

import numpy as np


class ZipEntry(NamedTuple):
    """One central-directory record: what reading the member needs."""

    offset: int  # of the local header
    csize: int
    size: int
    crc: int
    method: int
    flags: int
    raw_name: bytes  # as stored, to check against the local header


try:  # libdeflate (optional, the `fast` extra): about 1.7x zlib's inflate, 4x its CRC-32
    from deflate import DeflateError as _DeflateError
    from deflate import crc32 as _crc32
    from deflate import deflate_decompress as _libdeflate
except ImportError:  # pragma: no cover - without the extra
    _libdeflate = None
    _crc32 = zlib.crc32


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


def read_zip_directory(path: Path) -> tuple[list[str], Mapping[str, ZipEntry]]:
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
    fast = _directory_vectorised(cd, concat)
    return fast if fast is not None else _directory_records(cd, concat)


def _directory_records(cd: bytes, concat: int) -> tuple[list[str], dict[str, ZipEntry]]:
    """The central directory record by record (see :func:`read_zip_directory`)."""
    size_cd = len(cd)
    names: list[str] = []
    entries: dict[str, ZipEntry] = {}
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
        entries[name] = (offset + concat, csize, size, crc, method, flags, raw)  # a ZipEntry
    return names, entries  # type: ignore[return-value]


class ZipEntries(Mapping[str, ZipEntry]):
    """A zip directory's records by name, kept as columns (one list per field) and made into
    a record when a member is read: the KIT release's directories hold hundreds of thousands of
    members, and a tuple each was a third of the parent's directory reading. Only for
    directories whose names are all plain ASCII (:func:`_directory_vectorised`), so a name's
    stored bytes are its ASCII encoding."""

    def __init__(self, index: dict[str, int], columns: list[list[int]]) -> None:
        self._index = index  # name -> the position of its last record
        self._columns = columns  # offset, csize, size, crc, method, flags

    def __getitem__(self, name: str) -> ZipEntry:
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
) -> tuple[list[str], Mapping[str, ZipEntry]] | None:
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
    return names, ZipEntries(dict(zip(names, range(len(names)))), columns)


def read_member(m: mmap.mmap, entry: ZipEntry, name: str) -> bytes:
    """Member ``name``'s bytes from the mapped archive ``m``, stored or deflated, at most the
    size its directory record gives; raises :class:`zipfile.BadZipFile` (or EOFError) where the
    local header, the stream or the CRC-32 disagree with the record."""
    offset, csize, size, crc, method, _, raw_name = entry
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
    if _crc32(data) != crc:  # libdeflate's where installed (the same CRC-32, 4x zlib's speed)
        raise zipfile.BadZipFile(f"Bad CRC-32 for file {name!r}")
    return data
