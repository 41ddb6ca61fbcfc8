"""``bimacs ingest``: sources -> canonical per-take tables and a dataset manifest.

Takes are independent: each is ingested in a worker process, written atomically, and reported.
A worker gets its sources and the takes to do once, as arguments (so a zip's directory is read
once, by the parent), then take numbers from a queue, each with the bytes of its members that
the parent holds in memory (those of tar sources, read once by the parent). Nothing is
inherited, so any start method works (``mp_context``, e.g.
``multiprocessing.get_context("spawn")``). A bad take is recorded and
skipped; ``strict`` stops at the first. A rerun compares each take's input fingerprint (zip
CRCs, file sizes and mtimes, or the header of a tar member) and options with its ``take.json``
and skips the take when both are unchanged and its tables still have the sha256 recorded in
``take.json`` (a changed table is re-ingested, and reported).

Crash safety (docs/reliability.md): a take's ``take.json`` is removed before its tables are
replaced and written after them, and before any listed take is re-ingested the manifest is
rewritten without it; so after a kill at any moment the manifest lists only takes whose tables
match it, and the next run re-ingests what was cut off. Temporary files of dead processes are
removed at the start of the next run.
"""

from __future__ import annotations

import gc
import hashlib
import multiprocessing as mp
import os
import traceback
from collections.abc import Callable, Iterable, Iterator
from contextlib import closing, suppress
from dataclasses import dataclass, field
from itertools import groupby, islice
from multiprocessing.context import BaseContext
from multiprocessing.process import BaseProcess
from multiprocessing.queues import Queue
from operator import itemgetter
from pathlib import Path
from queue import Empty

import orjson

from bimacs_pipeline.errors import BimacsError, IngestError
from bimacs_pipeline.ingest.layout import Layout, Member, TakeFiles, discover
from bimacs_pipeline.ingest.manifest import MANIFEST, write_manifest
from bimacs_pipeline.ingest.parse import loads
from bimacs_pipeline.ingest.profiles import PROFILES, SourceProfile, detect_profile
from bimacs_pipeline.ingest.sources import TAR_SUFFIXES, Source, gc_paused, open_source
from bimacs_pipeline.ingest.take import TakeOptions, ingest_take, take_dir
from bimacs_pipeline.input_rules import check_dataset_name
from bimacs_pipeline.io import remove_stale, sha256_file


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
    #: things the run changed about what was asked (``-j`` capped, leftovers removed)
    warnings: list[str] = field(default_factory=list)

    @property
    def failed(self) -> list[TakeResult]:
        return [r for r in self.results if r.status == "failed"]


def _run_take(
    tf: TakeFiles,
    sources: list[Source],
    held: dict[Member, bytes],
    out: Path,
    options: TakeOptions,
    fingerprint: str | None,
) -> TakeResult:
    """Ingest one take; ``fingerprint`` None: taken here, once its members are read (see
    :func:`ingest`)."""

    def read(m: Member) -> bytes:
        return held[m] if m in held else sources[m[0]].read(m[1])

    def describe(m: Member) -> str:
        return sources[m[0]].describe(m[1])

    try:
        rec = ingest_take(
            tf,
            read,
            describe,
            [str(s.path) for s in sources],
            out,
            options,
            # taken after the take's members were read (a folder's hints come from those reads)
            fingerprint if fingerprint is not None else lambda: _fingerprint(tf, sources, options),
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
    finally:
        for src in sources:
            src.forget_reads()
    return TakeResult(
        tf.take_id, "ingested", rec["n_frames"], len(rec["instances"]), rec["fps"], rec["quirks"]
    )


def _tasks_until_orphaned(tasks: Queue, parent: int) -> Iterator[tuple]:
    """Tasks until a None, or until the parent is gone (killed: no None will ever come)."""
    while True:
        try:
            task = tasks.get(timeout=1.0)
        except Empty:
            if os.getppid() != parent:
                return
            continue
        if task is None:
            return
        yield task


def _worker(
    sources: list[Source],
    takes: list[TakeFiles],
    out: Path,
    options: TakeOptions,
    tasks: Queue,
    done: Queue,
    parent: int,
) -> None:
    """One worker process: ingest (take's index in ``takes``, fingerprint or None, held bytes)
    tasks until a None. ``takes`` comes with the worker's arguments, once (a forked worker
    shares the parent's pages): a task is a few bytes, not a pickled take of a thousand
    members, whose pickling in the parent took CPU time from the workers on two cores."""
    for i, fp, held in _tasks_until_orphaned(tasks, parent):
        done.put(_run_take(takes[i], sources, held, out, options, fp))


def _held(tf: TakeFiles, sources: list[Source]) -> dict[Member, bytes]:
    if not any(s.holds_bytes for s in sources):
        return {}
    return {m: b for m in tf.members() if (b := sources[m[0]].held(m[1])) is not None}


def _next_result(done: Queue, workers: list[BaseProcess]) -> TakeResult:
    while True:
        with suppress(Empty):
            return done.get(timeout=1.0)
        if any(w.exitcode for w in workers):  # killed (out of memory?) or crashed
            raise BimacsError("an ingest worker process died")


def _take_results(
    todo: list[tuple[TakeFiles, str | None]],
    sources: list[Source],
    out: Path,
    options: TakeOptions,
    jobs: int,
    ctx: BaseContext,
    stop: Callable[[], bool] = lambda: False,
) -> Iterator[TakeResult]:
    """The takes' results as they finish: here (``jobs == 1``) or in ``jobs`` workers, at most
    one task queued ahead per worker. Once ``stop()`` is true no further take is started, but
    the results of every take already handed to a worker still come (they write their tables:
    a result left out would be a take in the manifest that the run did not report)."""
    if jobs == 1:
        for tf, fp in todo:
            yield _run_take(tf, sources, {}, out, options, fp)
            if stop():
                return
        return
    # the longest takes first (by frame files): the last take to finish is a short one, so
    # the workers end together (longest-processing-time-first scheduling)
    todo = sorted(todo, key=lambda item: -len(item[0].objects))
    takes = [tf for tf, _ in todo]
    tasks, done = ctx.Queue(), ctx.Queue()
    own = [s.for_worker() for s in sources]
    args = (own, takes, out, options, tasks, done, os.getpid())
    workers = [ctx.Process(target=_worker, args=args, daemon=True) for _ in range(jobs)]
    # what a forked worker inherits (directories, layout: hundreds of thousands of objects) is
    # frozen first, so that its garbage collector never walks, and so never copies, those pages
    gc.freeze()
    try:
        for w in workers:
            w.start()
    finally:
        gc.unfreeze()
    waiting = iter(enumerate(todo))
    try:
        handed = 0
        for i, (tf, fp) in islice(waiting, 2 * jobs):
            tasks.put((i, fp, _held(tf, sources)))
            handed += 1
        while handed:
            r = _next_result(done, workers)
            handed -= 1
            yield r  # the caller sees it before deciding whether to stop
            if not stop():
                for i, (tf, fp) in islice(waiting, 1):
                    tasks.put((i, fp, _held(tf, sources)))
                    handed += 1
    finally:
        for _ in workers:
            tasks.put(None)
        while any(w.is_alive() for w in workers):  # drain, so no worker blocks on a full pipe
            with suppress(Empty):
                done.get(timeout=0.1)


def _fingerprint(tf: TakeFiles, sources: list[Source], options: TakeOptions) -> str:
    h = hashlib.sha256(f"{options.key()};{tf.profile.name}".encode())
    members = tf.members()
    hints: list[str] = []
    for si, run in groupby(members, itemgetter(0)):  # a source's members: one call
        hints += sources[si].digest_hints([n for _, n in run])
    # one update of the joined lines: the same bytes, so the same digest, as one per member
    h.update("".join(f"{n}\0{hint}\n" for (_, n), hint in zip(members, hints)).encode())
    return h.hexdigest()


def _done(tf: TakeFiles, out: Path, fingerprint: str) -> tuple[dict | None, str | None]:
    """The take's record when it can be reused: same fingerprint, and every table present with
    the sha256 it was written with. Else (None, why it is re-ingested, or None when new)."""
    p = take_dir(out, tf) / "take.json"
    try:
        rec = orjson.loads(p.read_bytes())
    except (OSError, orjson.JSONDecodeError):
        return None, None
    if rec.get("input_fingerprint") != fingerprint:
        return None, None
    for f in rec.get("files", {}).values():
        table = p.parent / f["path"]
        if not table.exists():
            return None, f"{table.name} was missing; re-ingested"
        if sha256_file(table) != f.get("sha256"):
            return None, f"{table.name} changed since it was written (sha256); re-ingested"
    return rec, None


def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def _remove_leftovers(out: Path) -> list[str]:
    """Temporary files of killed ingest runs (``.<name>.tmp-<pid>``) under ``out``."""
    cands = [*out.glob(".*.tmp-*"), *(out / "takes").glob("*/*/*/*/.*.tmp-*")]
    return [f"removed {p.relative_to(out)}, left by a killed run" for p in remove_stale(cands)]


def _set_aside(out: Path, redo: list[str]) -> None:
    """Before takes listed in the manifest are re-ingested: the manifest without them."""
    try:
        listed = {t["take_id"] for t in orjson.loads((out / MANIFEST).read_bytes())["takes"]}
    except (OSError, orjson.JSONDecodeError, KeyError, TypeError):
        return
    pending = sorted(set(redo) & listed)
    if pending:
        why = "being re-ingested (a run was interrupted if this stays here)"
        write_manifest(out, dict.fromkeys(pending, why), cam_norm=[])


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
    if name is not None:
        check_dataset_name(name)
    # hundreds of thousands of names, tuples and dicts, none cyclic: never walked by the GC
    with gc_paused(freeze=True):
        sources, profiles = resolve_sources(paths, source)
        names = [s.names() for s in sources]  # reads tar sources once, in the parent
        datasets = [name or p.name for p in profiles]
        layout: Layout = discover(names, profiles, datasets)
    if not layout.takes:
        raise IngestError(
            ", ".join(str(s.path) for s in sources),
            "no takes found (expected <subject>/<task>/<take>/3d_objects/frame_<i>.json)",
        )
    warnings = _remove_leftovers(out) if out.is_dir() else []
    results: dict[str, TakeResult] = {}
    todo: list[tuple[TakeFiles, str | None]] = []
    why_redo: dict[str, str] = {}
    # a take with no take.json has nothing to compare its fingerprint with: the worker that
    # ingests it takes it (in parallel; the parent's work before the workers start is serial)
    hints_in_worker = all(s.hints_in_worker for s in sources)
    for tf in layout.takes.values():
        record = None if tf.problems else take_dir(out, tf) / "take.json"
        fp = (
            None
            if hints_in_worker and (record is None or not record.exists())
            else _fingerprint(tf, sources, options)
        )
        rec, why = (None, None) if record is None or fp is None else _done(tf, out, fp)
        if rec is not None:
            results[tf.take_id] = TakeResult(
                tf.take_id, "skipped", rec["n_frames"], len(rec["instances"]), rec["fps"]
            )
        else:
            todo.append((tf, fp))
            if why:
                why_redo[tf.take_id] = why
    total = len(layout.takes)
    if on_progress:
        on_progress("total", len(results), total)
    _set_aside(out, [tf.take_id for tf, _ in todo if not tf.problems])
    cores = _cores()
    if jobs is not None and jobs > cores:
        warnings.append(f"-j {jobs} capped at the {cores} cores this process may use")
    jobs = max(1, min(jobs or cores, cores, len(todo) or 1))
    failed_once = False
    finished = _take_results(
        todo, sources, out, options, jobs, mp_context or mp.get_context(),
        stop=lambda: strict and failed_once,
    )  # fmt: skip
    with closing(finished):
        for r in finished:
            if r.take_id in why_redo:
                r.notes.insert(0, why_redo[r.take_id])
            results[r.take_id] = r
            failed_once = failed_once or r.status == "failed"
            if on_progress:
                on_progress("take", len(results), total)
    ordered = [results[k] for k in layout.takes if k in results]
    cam_norm = []
    for si, n in layout.cam_norm:  # a bad cam_norm file is reported; the manifest is written
        try:
            cam_norm.append(
                (sources[si].describe(n), loads(sources[si].read(n), sources[si].describe(n)))
            )
        except IngestError as e:
            warnings.append(f"{e}; left out of the manifest's cam_norm")
    write_manifest(
        out, {r.take_id: r.error for r in ordered if r.status == "failed"}, cam_norm=cam_norm
    )
    gc.unfreeze()  # what the layout froze is the GC's again (on an error it stays frozen: harmless)
    return IngestResult(out, ordered, layout.ignored, warnings)
