"""Sources: folders and release archives seen as one flat list of member files.

A source is anything a ``bimacs ingest SOURCE`` argument names: an unpacked folder, a zip archive
(the KIT release; read in place, members on demand), a tar archive (``.tar``, ``.tar.xz``,
``.tar.gz``, ``.tar.bz2``: compressed tar has no random access, so it is read in one sequential
pass and its JSON/CSV members are held in memory), or a single JSON file (``cam_norm``).
Member names are POSIX paths relative to the source root. Sources are picklable: a worker process
reopens the archive itself.
"""

from __future__ import annotations

import gc
import os
import tarfile
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

from bimacs_pipeline.errors import IngestError

_WANTED_SUFFIXES = (".json", ".csv")
TAR_SUFFIXES = (".tar", ".tar.xz", ".txz", ".tar.gz", ".tgz", ".tar.bz2", ".tbz2")


@dataclass
class Source:
    """One ingest argument. Use :func:`open_source`."""

    path: Path
    kind: str  # "dir" | "zip" | "tar" | "file"
    _names: list[str] | None = field(default=None, repr=False)
    _blobs: dict[str, bytes] | None = field(default=None, repr=False)
    _zip: zipfile.ZipFile | None = field(default=None, repr=False)
    _tar_hints: dict[str, str] | None = field(default=None, repr=False)

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_zip"] = None  # reopened lazily in the worker
        if self.kind == "tar":
            state["_blobs"] = None  # a pickled tar source carries no bytes (workers fork instead)
        return state

    def names(self) -> list[str]:
        """All member files (JSON and CSV only) as POSIX paths relative to the root."""
        if self._names is None:
            self._names = self._list()
        return self._names

    def _list(self) -> list[str]:
        if self.kind == "dir":
            out: list[str] = []
            root = str(self.path)
            for dirpath, _, files in os.walk(root):
                rel = os.path.relpath(dirpath, root)
                prefix = "" if rel == "." else rel.replace(os.sep, "/") + "/"
                out.extend(prefix + f for f in files if f.endswith(_WANTED_SUFFIXES))
            return out
        if self.kind == "zip":
            return [n for n in self._zipfile().namelist() if n.endswith(_WANTED_SUFFIXES)]
        if self.kind == "tar":
            return list(self._tar_blobs())
        return [self.path.name]

    def _zipfile(self) -> zipfile.ZipFile:
        if self._zip is None:
            try:
                self._zip = zipfile.ZipFile(self.path)
            except (zipfile.BadZipFile, OSError) as e:
                raise IngestError(self.path, f"not a readable zip archive ({e})") from e
        return self._zip

    def _tar_blobs(self) -> dict[str, bytes]:
        if self._blobs is None:
            blobs: dict[str, bytes] = {}
            hints: dict[str, str] = {}
            gc_was = gc.isenabled()
            gc.disable()  # tens of thousands of TarInfo objects accumulate; none are cyclic
            try:
                with tarfile.open(self.path, "r:*") as tar:
                    raw = tar.fileobj  # members are read in archive order: seeks go forward
                    assert raw is not None
                    for member in tar:
                        if member.isfile() and member.name.endswith(_WANTED_SUFFIXES):
                            name = member.name.removeprefix("./")
                            raw.seek(member.offset_data)
                            blobs[name] = raw.read(member.size)
                            if len(blobs[name]) != member.size:
                                raise EOFError(f"member {name} is truncated")
                            hints[name] = f"tar:{member.size}:{member.mtime}:{member.chksum}"
            except (tarfile.TarError, EOFError, OSError) as e:
                raise IngestError(self.path, f"not a readable tar archive ({e})") from e
            finally:
                if gc_was:
                    gc.enable()
            self._blobs, self._tar_hints = blobs, hints
        return self._blobs

    def read(self, name: str) -> bytes:
        """The bytes of one member."""
        try:
            if self.kind == "dir":
                with open(f"{self.path}/{name}", "rb") as f:
                    return f.read()
            if self.kind == "zip":
                return self._zipfile().read(name)
            if self.kind == "tar":
                return self._tar_blobs()[name]
            return self.path.read_bytes()
        except (OSError, KeyError, zipfile.BadZipFile) as e:
            raise IngestError(f"{self.path}:{name}", f"cannot read member ({e})") from e

    def digest_hint(self, name: str) -> str:
        """A cheap fingerprint of a member that changes when its content does, without hashing it:
        the zip CRC and size, the tar header (size, mtime, checksum), a file's size and mtime."""
        if self.kind == "zip":
            info = self._zipfile().getinfo(name)
            return f"crc32:{info.CRC:08x}:{info.file_size}"
        if self.kind == "tar":
            self._tar_blobs()
            assert self._tar_hints is not None
            return self._tar_hints[name]
        if self.kind == "dir":
            st = os.stat(f"{self.path}/{name}")
            return f"stat:{st.st_size}:{st.st_mtime_ns}"
        st = self.path.stat()
        return f"stat:{st.st_size}:{st.st_mtime_ns}"

    def top_folders(self) -> list[str]:
        """The first path components (and the source's own name) for profile detection."""
        tops = {n.split("/", 1)[0] for n in self.names()}
        tops.add(self.path.name)
        return sorted(tops)

    def describe(self, name: str) -> str:
        """``archive.zip:member`` or the file path, for error messages."""
        if self.kind == "dir":
            return str(self.path / name)
        if self.kind == "file":
            return str(self.path)
        return f"{self.path}:{name}"


def open_source(path: str | Path) -> Source:
    """A :class:`Source` for a folder, zip, tar archive or single JSON file."""
    p = Path(path)
    if not p.exists():
        raise IngestError(p, "no such file or folder")
    if p.is_dir():
        return Source(p, "dir")
    lower = p.name.lower()
    if lower.endswith(".zip"):
        return Source(p, "zip")
    if lower.endswith(TAR_SUFFIXES):
        return Source(p, "tar")
    if lower.endswith(".json"):
        return Source(p, "file")
    raise IngestError(p, "unsupported source: expected a folder, .zip, .tar[.xz|.gz|.bz2] or .json")
