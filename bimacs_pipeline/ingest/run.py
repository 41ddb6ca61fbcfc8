"""``bimacs ingest``: sources -> canonical per-take tables and a dataset manifest.

Takes are independent: each is ingested in a worker process, written atomically, and reported.
Workers need nothing but their task's arguments: the take's files, and per source what
:meth:`~bimacs_pipeline.ingest.sources.Source.for_members` gives for the take's members (a tar
source read once by the parent sends the bytes of those members only), so any start method
works (``mp_context``, e.g. ``multiprocessing.get_context("spawn")``). A bad take is recorded and
skipped; ``strict`` stops at the first. A rerun compares each take's input fingerprint (zip
CRCs, file sizes and mtimes, or the header of a tar member) and options with its ``take.json``
and skips the take when both are unchanged.
"""

from __future__ import annotations

import hashlib
import multiprocessing as mp
import os
import traceback
from collections.abc import Callable, Iterable
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from multiprocessing.context import BaseContext
from pathlib import Path

import orjson

from bimacs_pipeline.errors import BimacsError, IngestError
from bimacs_pipeline.ingest.layout import Layout, Member, TakeFiles, discover
from bimacs_pipeline.ingest.manifest import write_manifest
from bimacs_pipeline.ingest.parse import loads
from bimacs_pipeline.ingest.profiles import PROFILES, SourceProfile, detect_profile
from bimacs_pipeline.ingest.sources import TAR_SUFFIXES, Source, open_source
from bimacs_pipeline.ingest.take import TakeOptions, ingest_take, take_dir


@dataclass
class TakeResult:
    take_id: str
    status: str  # "ingested" | "skipped" | "failed"
    n_frames: int = 0
    instances: int = 0
    fps: float = 0.0
    notes: list[str] = field(default_factory=list)
    error: str | None = None


@dataclass
class IngestResult:
    out: Path
    results: list[TakeResult]
    ignored_members: int = 0

    @property
    def failed(self) -> list[TakeResult]:
        return [r for r in self.results if r.status == "failed"]


def _run_take(
    tf: TakeFiles, sources: list[Source], out: Path, options: TakeOptions, fingerprint: str
) -> TakeResult:
    def read(m: Member) -> bytes:
        return sources[m[0]].read(m[1])

    def describe(m: Member) -> str:
        return sources[m[0]].describe(m[1])

    try:
        rec = ingest_take(
            tf, read, describe, [str(s.path) for s in sources], out, options, fingerprint
        )
    except IngestError as e:
        return TakeResult(tf.take_id, "failed", error=str(e))
    except Exception as e:  # a bug, or input nobody foresaw: report it with the take's name
        tb = traceback.format_exc(limit=3)
        return TakeResult(
            tf.take_id,
            "failed",
            error=f"take {tf.take_id}: unexpected {type(e).__name__}: {e}\n{tb}",
        )
    return TakeResult(
        tf.take_id, "ingested", rec["n_frames"], len(rec["instances"]), rec["fps"], rec["quirks"]
    )


def _fingerprint(tf: TakeFiles, sources: list[Source], options: TakeOptions) -> str:
    h = hashlib.sha256(f"{options.key()};{tf.profile.name}".encode())
    for si, name in tf.members():
        h.update(f"{name}\0{sources[si].digest_hint(name)}\n".encode())
    return h.hexdigest()


def _worker_sources(tf: TakeFiles, sources: list[Source]) -> list[Source]:
    """Per source, what a worker needs to read this take's members."""
    names: list[list[str]] = [[] for _ in sources]
    for si, name in tf.members():
        names[si].append(name)
    return [s.for_members(n) for s, n in zip(sources, names)]


def _done(tf: TakeFiles, out: Path, fingerprint: str) -> dict | None:
    p = take_dir(out, tf) / "take.json"
    try:
        rec = orjson.loads(p.read_bytes())
    except (OSError, orjson.JSONDecodeError):
        return None
    if rec.get("input_fingerprint") != fingerprint:
        return None
    if any(not (p.parent / f["path"]).exists() for f in rec.get("files", {}).values()):
        return None
    return rec


def expand_release_folders(paths: Iterable[str | Path]) -> list[Path]:
    """A folder holding release archives (and no take folders) stands for those archives."""
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            archives = sorted(
                f
                for f in p.iterdir()
                if f.is_file()
                and (f.name.lower().endswith((".zip", *TAR_SUFFIXES)) or f.name.endswith(".json"))
            )
            if any(f.name.lower().endswith((".zip", *TAR_SUFFIXES)) for f in archives) and not any(
                d.is_dir() for d in p.iterdir()
            ):
                out.extend(archives)
                continue
        out.append(p)
    return out


def resolve_sources(
    paths: Iterable[str | Path], source: str = "auto"
) -> tuple[list[Source], list[SourceProfile]]:
    """Open every source and pick its profile (``auto``: from the folder names)."""
    sources, profiles = [], []
    for p in expand_release_folders(paths):
        src = open_source(p)
        if source != "auto":
            if source not in PROFILES:
                raise BimacsError(f"unknown source profile {source!r}; known: {sorted(PROFILES)}")
            prof = PROFILES[source]
        else:
            prof = detect_profile(src.top_folders())
            if prof is None:
                raise IngestError(
                    src.path,
                    "cannot tell the source profile from its folder names "
                    f"{src.top_folders()[:5]}; pass --source kit|zed|optitrack",
                )
        sources.append(src)
        profiles.append(prof)
    return sources, profiles


def ingest(
    paths: list[str | Path],
    out: str | Path,
    source: str = "auto",
    name: str | None = None,
    options: TakeOptions = TakeOptions(),
    strict: bool = False,
    jobs: int | None = None,
    on_progress: Callable[[str, int, int], None] | None = None,
    mp_context: BaseContext | None = None,
) -> IngestResult:
    """Ingest ``paths`` into ``out``. ``name`` names the dataset (default: the profile's name).

    ``on_progress(kind, done, total)`` is called with kind ``"total"`` once, then ``"take"``.
    ``mp_context`` starts the workers (default: the platform's start method).
    """
    out = Path(out)
    sources, profiles = resolve_sources(paths, source)
    names = [s.names() for s in sources]  # reads tar sources once, in the parent
    datasets = [name or p.name for p in profiles]
    layout: Layout = discover(names, profiles, datasets)
    if not layout.takes:
        raise IngestError(
            ", ".join(str(s.path) for s in sources),
            "no takes found (expected <subject>/<task>/<take>/3d_objects/frame_<i>.json)",
        )
    results: dict[str, TakeResult] = {}
    todo: list[tuple[TakeFiles, str]] = []
    for tf in layout.takes.values():
        fp = _fingerprint(tf, sources, options)
        rec = _done(tf, out, fp)
        if rec is not None:
            results[tf.take_id] = TakeResult(
                tf.take_id, "skipped", rec["n_frames"], len(rec["instances"]), rec["fps"]
            )
        else:
            todo.append((tf, fp))
    total = len(layout.takes)
    if on_progress:
        on_progress("total", len(results), total)
    jobs = max(1, min(jobs or os.cpu_count() or 1, len(todo) or 1))
    if jobs == 1:
        for tf, fp in todo:
            r = _run_take(tf, sources, out, options, fp)
            results[tf.take_id] = r
            if on_progress:
                on_progress("take", len(results), total)
            if strict and r.status == "failed":
                break
    else:
        with ProcessPoolExecutor(jobs, mp_context=mp_context or mp.get_context()) as pool:
            pending: dict[Future, str] = {
                pool.submit(
                    _run_take, tf, _worker_sources(tf, sources), out, options, fp
                ): tf.take_id
                for tf, fp in todo
            }
            stop = False
            while pending and not stop:
                finished, _ = wait(pending, return_when=FIRST_COMPLETED)
                for fut in finished:
                    r = fut.result()
                    results[pending.pop(fut)] = r
                    if on_progress:
                        on_progress("take", len(results), total)
                    if strict and r.status == "failed":
                        stop = True
            for fut in pending:
                fut.cancel()
    ordered = [results[k] for k in layout.takes if k in results]
    write_manifest(
        out,
        {r.take_id: r.error for r in ordered if r.status == "failed"},
        cam_norm=[
            (sources[si].describe(n), loads(sources[si].read(n), sources[si].describe(n)))
            for si, n in layout.cam_norm
        ],
    )
    return IngestResult(out, ordered, layout.ignored)
