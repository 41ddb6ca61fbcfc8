"""``bimacs ingest``: sources -> canonical per-take tables and a dataset manifest.

Takes are independent: each is ingested in a worker process, written atomically, and reported.
A worker gets its sources once, as arguments (so a zip's directory is read once per worker),
then takes from a queue, each with the bytes of its members that the parent holds in memory
(those of tar sources, read once by the parent). Nothing is inherited, so any start method works
(``mp_context``, e.g. ``multiprocessing.get_context("spawn")``). A bad take is recorded and
skipped; ``strict`` stops at the first. A rerun compares each take's input fingerprint (zip
CRCs, file sizes and mtimes, or the header of a tar member) and options with its ``take.json``
and skips the take when both are unchanged.
"""

from __future__ import annotations

import hashlib
import multiprocessing as mp
import os
import traceback
from collections.abc import Callable, Iterable, Iterator
from contextlib import closing, suppress
from dataclasses import dataclass, field
from itertools import islice
from multiprocessing.context import BaseContext
from multiprocessing.process import BaseProcess
from multiprocessing.queues import Queue
from pathlib import Path
from queue import Empty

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
    tf: TakeFiles,
    sources: list[Source],
    held: dict[Member, bytes],
    out: Path,
    options: TakeOptions,
    fingerprint: str,
) -> TakeResult:
    def read(m: Member) -> bytes:
        return held[m] if m in held else sources[m[0]].read(m[1])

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


def _worker(
    sources: list[Source], out: Path, options: TakeOptions, tasks: Queue, done: Queue
) -> None:
    """One worker process: ingest (take, fingerprint, held bytes) tasks until a None."""
    for tf, fp, held in iter(tasks.get, None):
        done.put(_run_take(tf, sources, held, out, options, fp))


def _held(tf: TakeFiles, sources: list[Source]) -> dict[Member, bytes]:
    return {m: b for m in tf.members() if (b := sources[m[0]].held(m[1])) is not None}


def _next_result(done: Queue, workers: list[BaseProcess]) -> TakeResult:
    while True:
        with suppress(Empty):
            return done.get(timeout=1.0)
        if any(w.exitcode for w in workers):  # killed (out of memory?) or crashed
            raise BimacsError("an ingest worker process died")


def _take_results(
    todo: list[tuple[TakeFiles, str]],
    sources: list[Source],
    out: Path,
    options: TakeOptions,
    jobs: int,
    ctx: BaseContext,
) -> Iterator[TakeResult]:
    """The takes' results as they finish: here (``jobs == 1``) or in ``jobs`` workers, at most
    one task queued ahead per worker; closing the iterator lets the running takes finish."""
    if jobs == 1:
        yield from (_run_take(tf, sources, {}, out, options, fp) for tf, fp in todo)
        return
    tasks, done = ctx.Queue(), ctx.Queue()
    own = [s.for_worker() for s in sources]
    workers = [ctx.Process(target=_worker, args=(own, out, options, tasks, done), daemon=True)
               for _ in range(jobs)]  # fmt: skip
    for w in workers:
        w.start()
    waiting = iter(todo)
    try:
        for tf, fp in islice(waiting, 2 * jobs):
            tasks.put((tf, fp, _held(tf, sources)))
        for _ in todo:
            r = _next_result(done, workers)
            for tf, fp in islice(waiting, 1):
                tasks.put((tf, fp, _held(tf, sources)))
            yield r
    finally:
        for _ in workers:
            tasks.put(None)
        while any(w.is_alive() for w in workers):  # drain, so no worker blocks on a full pipe
            with suppress(Empty):
                done.get(timeout=0.1)


def _fingerprint(tf: TakeFiles, sources: list[Source], options: TakeOptions) -> str:
    h = hashlib.sha256(f"{options.key()};{tf.profile.name}".encode())
    for si, name in tf.members():
        h.update(f"{name}\0{sources[si].digest_hint(name)}\n".encode())
    return h.hexdigest()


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
    finished = _take_results(todo, sources, out, options, jobs, mp_context or mp.get_context())
    with closing(finished):
        for r in finished:
            results[r.take_id] = r
            if on_progress:
                on_progress("take", len(results), total)
            if strict and r.status == "failed":
                break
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
