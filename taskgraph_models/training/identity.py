"""A run's identity: what decides its result, recorded in its folder and compared on reuse.

Every command that skips a finished run or resumes an unfinished one (``taskgraph train``,
``taskgraph cv`` on either executor, ``taskgraph sweep``, the finetuning arms) writes
``job.json`` into the run folder before training and, when the folder already holds a run,
compares the whole job first: the kind, model, model overrides, training config, recipe, held
out subject, seed, task set, the shards' fingerprint (their content, not their path) and
:data:`RESULTS_VERSION`. Execution settings (epochs are a budget a finished run may be extended
by; device, threads, reserved CPUs and GPUs, the folder's own path) are not part of it. A
difference is refused with one line naming every key that differs; a folder that holds a run
but no ``job.json`` (written before these records) is refused too, since what it ran with
cannot be compared. This is the one implementation; the sweep's jobs are these records.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import orjson

from bimacs_pipeline.errors import BimacsError
from bimacs_pipeline.graphs.store import GraphStore
from bimacs_pipeline.io import atomic_write_bytes

JOB_FILE = "job.json"
#: bumped whenever the training or scoring code changes what a run computes with the same
#: settings (a run recorded under another version is refused, not silently reused)
RESULTS_VERSION = 1
#: TrainConfig fields that say where and how fast a run executes, not what it computes
EXECUTION_FIELDS = ("epochs", "device", "threads")
#: job keys that are not its identity: resources, the folder itself, the shards' path (their
#: fingerprint is the identity), the full settings (their training and model parts are keys of
#: their own; the rest says how results are reported)
_NOT_IDENTITY = ("cpus", "gpus", "run_dir", "shards", "settings")


class StaleRunError(BimacsError, ValueError):
    """A run folder holds another job than the one asked for (the message names the keys)."""


def shards_fingerprint(store: GraphStore) -> str:
    """The shards' content fingerprint (``shards.json``'s ``source.fingerprint``: the graph
    config and every ingested table's sha256); shards without one (built by hand) fall back to
    their take ids."""
    fp = store.meta.source.get("fingerprint")
    if fp:
        return str(fp)
    return "takes:" + ",".join(t["take_id"] for t in store.meta.takes)


def identity(job: Mapping[str, Any]) -> dict[str, Any]:
    """The keys of a job record that decide its result (see the module docstring)."""
    train = {k: v for k, v in job.get("train", {}).items() if k not in EXECUTION_FIELDS}
    return {k: v for k, v in job.items() if k not in (*_NOT_IDENTITY, "train")} | {"train": train}


def differences(old: Mapping[str, Any], new: Mapping[str, Any]) -> list[str]:
    """Dotted keys whose values differ between two identities, with both values."""
    out = []
    for k in sorted(set(old) | set(new)):
        a, b = old.get(k, "<absent>"), new.get(k, "<absent>")
        if a == b:
            continue
        if isinstance(a, Mapping) and isinstance(b, Mapping):
            out += [f"{k}.{d}" for d in differences(a, b)]
        else:
            out.append(f"{k} ({_short(a)} there, {_short(b)} asked)")
    return out


def _short(v: Any) -> str:
    s = orjson.dumps(v).decode() if not isinstance(v, str) else v
    return s if len(s) <= 60 else s[:57] + "..."


def _holds_a_run(folder: Path) -> bool:
    return any((folder / p).exists() for p in ("metrics.json", "last", "final"))


def check_job(folder: Path, job: Mapping[str, Any], resume: bool = True) -> None:
    """Record ``job`` in ``folder/job.json``, or compare it with the record there: the same
    job may resume (with ``resume``) and is re-recorded; another job is refused naming what
    differs; a run folder without a record is refused."""
    folder = Path(folder)
    path = folder / JOB_FILE
    if path.exists():
        try:
            old = orjson.loads(path.read_bytes())
        except orjson.JSONDecodeError as e:
            raise StaleRunError(f"{path}: not valid JSON ({e}); delete {folder} to rerun "
                                "it") from None  # fmt: skip
        if not isinstance(old, dict):
            raise StaleRunError(f"{path}: not a job record; delete {folder} to rerun it")
        diff = differences(identity(old), identity(job))
        if diff:
            raise StaleRunError(f"{folder}: holds another run (differs in {'; '.join(diff)}); "
                                "use another --out or delete the folder")  # fmt: skip
        if not resume:
            raise StaleRunError(f"{path}: the job has run here before; pass --resume to skip "
                                "it when finished and resume it otherwise")  # fmt: skip
    elif _holds_a_run(folder):
        raise StaleRunError(f"{folder}: holds a run without a {JOB_FILE} (written by an older "
                            "version), whose settings cannot be compared; use another --out "
                            "or delete the folder")  # fmt: skip
    folder.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, orjson.dumps(dict(job), option=orjson.OPT_INDENT_2))


def job_record(
    *,
    store: GraphStore,
    shards: Path | str,
    model: str,
    subject: str | None,
    seed: int,
    train: Mapping[str, Any],
    model_overrides: Mapping[str, Any] | None,
    tasks: list[str] | None = None,
    recipe: str = "default",
    settings: Mapping[str, Any] | None = None,
    kind: str = "cv",
    experiment: str = "",
    checkpoint: str | None = None,
    run_dir: Path | str | None = None,
    cpus: int = 1,
    gpus: float = 0.0,
    extra: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """A job record: the sweep's :class:`~taskgraph_models.sweep.jobs.Job` fields and the
    identity keys above. ``settings`` (a :meth:`~taskgraph_models.recipes.Settings.to_dict`)
    lets ``taskgraph train --config RUN/job.json`` rerun it exactly."""
    return {
        "experiment": experiment,
        "shards": str(Path(shards).resolve()),
        "tasks": list(tasks) if tasks else None,
        "model": model,
        "subject": subject or "",
        "seed": int(seed),
        "train": dict(train),
        "model_overrides": dict(model_overrides or {}),
        "cpus": cpus,
        "gpus": gpus,
        "run_dir": str(Path(run_dir).resolve()) if run_dir is not None else "",
        "kind": kind,
        "checkpoint": str(Path(checkpoint).resolve()) if checkpoint is not None else None,
        "recipe": recipe,
        "shards_fingerprint": shards_fingerprint(store),
        "results_version": RESULTS_VERSION,
        "settings": dict(settings) if settings is not None else None,
        "checkpoint_digest": checkpoint_digest(checkpoint),
    } | dict(extra or {})


def checkpoint_digest(checkpoint: Path | str | None) -> str:
    """The sha256 of a pretrained bundle's ``config.json`` (its provenance: a retrained
    bundle at the same path has another), or "" without one."""
    if checkpoint is None or not (Path(checkpoint) / "config.json").is_file():
        return ""
    return hashlib.sha256((Path(checkpoint) / "config.json").read_bytes()).hexdigest()


def read_job(path: Path) -> dict[str, Any]:
    """A run's ``job.json`` (``taskgraph train --config RUN/job.json`` reruns it)."""
    path = Path(path)
    try:
        job = orjson.loads(path.read_bytes())
    except orjson.JSONDecodeError as e:
        raise StaleRunError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(job, dict) or not {"model", "subject", "shards", "kind"} <= set(job):
        raise StaleRunError(f"{path}: not a run's job record (model, subject, shards, kind)")
    return job
