"""``bimacs build-graphs``: ingested takes -> preprocessed, augmented per-frame graph shards.

Per take: load the ingest tables, preprocess (background filter, gap filling, smoothing,
resampling to the common rate), infer target objects where the ground truth names none, then
write the recording and its augmented copies (mirror, speed factors) as take graphs. After all
takes: the leave-one-subject-out split and, per fold, the normalisation statistics of its
training takes (augmented copies included), then ``shards.json``.

Verified before use: every ingest table must have the sha256 the manifest records (a changed
table is an error naming it: re-ingest), and an up-to-date shard folder is reused only when its
files still have the sha256 its ``shards.json`` records (else it is rebuilt). ``shards.json`` is
removed before new files are moved into place, so a kill leaves no metadata that describes
other files; stale ``.building-<pid>`` folders are removed by the next build.
"""

from __future__ import annotations

import hashlib
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import orjson

from bimacs_pipeline.errors import BimacsError, InputError
from bimacs_pipeline.graphs.config import GraphConfig
from bimacs_pipeline.graphs.format import META_FILE, SHARD_FORMAT_VERSION, ShardMeta
from bimacs_pipeline.graphs.store import shard_problems
from bimacs_pipeline.graphs.take_graph import take_graph
from bimacs_pipeline.graphs.writer import ShardWriter
from bimacs_pipeline.ingest.manifest import Manifest, read_manifest
from bimacs_pipeline.ingest.takearrays import TakeArrays, load_take
from bimacs_pipeline.io import remove_stale, sha256_file
from bimacs_pipeline.preprocess import Moments, Standardiser, augment, preprocess
from bimacs_pipeline.targets import apply_inferred_targets
from bimacs_pipeline.vocab import DEFAULT_VOCABULARY, TASK_ID


@dataclass
class BuildResult:
    out: Path
    skipped: bool
    meta: ShardMeta
    #: what the build found and repaired (changed shards rebuilt, leftovers removed)
    notes: list[str] = field(default_factory=list)


def verify_inputs(manifest: Manifest) -> None:
    """Every table the manifest lists, present with its recorded sha256; else a
    :class:`BimacsError` naming the file."""
    for t in manifest.takes:
        for table, f in t["files"].items():
            path = manifest.take_path(t, table)
            if not path.is_file():
                raise BimacsError(f"{path}: missing; re-ingest the dataset (`bimacs ingest`)")
            if sha256_file(path) != f.get("sha256"):
                raise BimacsError(
                    f"{path}: sha256 differs from the manifest's; the table changed after "
                    "ingest: re-ingest the dataset (`bimacs ingest`)"
                )


def _needs_targets(take: TakeArrays) -> bool:
    labelled = take.action > 0  # non-idle labelled frames
    return bool(labelled.any() and (take.object_[labelled] < 0).all())


def _variants(take: TakeArrays, cfg: GraphConfig) -> list[tuple[str, TakeArrays]]:
    """The recording and its augmented copies: (augmentation name, take)."""
    out = [("", take)]
    speeds = [s for s in cfg.speeds if s != 1.0]
    for speed in [None, *speeds]:
        for mirror in [False, True] if cfg.mirror else [False]:
            if speed is None and not mirror:
                continue
            name = "+".join(([f"speed{speed:g}"] if speed else []) + (["mirror"] if mirror else []))
            out.append((name, augment(take, mirror=mirror, speed=speed)))
    return out


def split_and_normalisation(
    summaries: list[dict], moments_by_take: dict[str, Moments]
) -> tuple[dict, dict]:
    """LOSO folds over subject keys and per-fold statistics pooled from per-take moments."""
    subjects = sorted({t["subject_key"] for t in summaries})
    folds = {s: {"test": s, "train": [x for x in subjects if x != s]} for s in subjects}

    def pooled(keys: set[str]) -> dict[str, list[float]]:
        parts = [moments_by_take[t["take_id"]] for t in summaries if t["subject_key"] in keys]
        if not sum(p.n for p in parts):
            return Standardiser().to_dict()  # identity: no valid node to fit on
        return Standardiser.pooled(parts).to_dict()

    norm = {
        "all": pooled(set(subjects)),
        "folds": {s: pooled(set(f["train"])) for s, f in folds.items() if f["train"]},
    }
    return {"subjects": subjects, "folds": list(folds.values())}, norm


def _fingerprint(manifest_data: dict, cfg: GraphConfig) -> str:
    h = hashlib.sha256(orjson.dumps(cfg.to_dict(), option=orjson.OPT_SORT_KEYS))
    h.update(str(SHARD_FORMAT_VERSION).encode())
    for t in manifest_data["takes"]:
        h.update(t["take_id"].encode())
        for f in t["files"].values():
            h.update(f["sha256"].encode())
    return h.hexdigest()


def build_graphs(
    dataset: str | Path,
    out: str | Path,
    cfg: GraphConfig = GraphConfig(),
    formats: tuple[str, ...] = ("parquet", "hdf5"),
    force: bool = False,
    on_progress: Callable[[int, int, str], None] | None = None,
) -> BuildResult:
    """Build shards for every take of an ingested dataset (see the module docstring)."""
    out = Path(out)
    manifest = read_manifest(dataset)
    if not manifest.takes:
        raise BimacsError(f"{dataset}: the manifest lists no takes")
    verify_inputs(manifest)
    fp = _fingerprint(manifest.data, cfg)
    # what killed builds left (their process is gone): .building-<pid>, .old-<pid>-*
    stale = remove_stale([*out.glob(".building-*"), *out.glob(".old-*")]) if out.is_dir() else []
    notes = [f"removed {p.name}, left by a killed build" for p in stale]
    if not force and (out / META_FILE).exists():
        try:
            old = ShardMeta.read(out)
            if old.source.get("fingerprint") == fp and set(formats) <= set(old.formats):
                changed = shard_problems(out, old)
                if not changed:
                    return BuildResult(out, True, old, notes)
                notes.append(f"rebuilt: {changed[0]}")
        except BimacsError:
            pass  # unreadable or another version: rebuild
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    writer = ShardWriter(out, formats)
    summaries: list[dict] = []
    moments_by_take: dict[str, Moments] = {}
    report_takes = []
    try:
        for i, rec in enumerate(manifest.takes):
            take = load_take(manifest, rec)
            n_in = take.n_nodes
            if n_in == 0:  # ingest refuses such a take; a dataset from before it may hold one
                raise InputError(f"{manifest.root / rec['path']}: no object instance in the "
                                 "take: re-ingest it (ingest refuses it) or remove it")  # fmt: skip
            take = preprocess(take, cfg.preprocess)
            inferred = False
            if cfg.infer_targets and _needs_targets(take):
                take = apply_inferred_targets(take, cfg.targets)
                inferred = True
            for aug, variant in _variants(take, cfg):
                g = take_graph(variant, cfg, augmentation=aug, source_take=take.take_id)
                k = writer.add(g)
                samples = int(np.sum((g.action >= 0).any(axis=1)))
                summaries.append({
                    "take_idx": k, "take_id": g.take_id, "source_take": g.source_take,
                    "augmentation": aug, "dataset": g.dataset, "subject": g.subject,
                    "subject_key": g.subject_key, "task": g.task, "task_id": TASK_ID[g.task],
                    "fps": g.fps, "n_frames": g.n_frames, "n_nodes": g.n_nodes,
                    "instances": g.instances, "object_ids": g.object_ids.tolist(),
                    "samples": samples,
                })  # fmt: skip
                moments_by_take[g.take_id] = Moments.of(g.pos[g.valid])
            report_takes.append({
                "take_id": take.take_id, "nodes_in": n_in, "nodes_kept": take.n_nodes,
                "instances": take.instances, "frames": take.n_frames, "fps": take.fps,
                "targets_inferred": inferred, "history": take.history,
            })  # fmt: skip
            if on_progress:
                on_progress(i + 1, len(manifest.takes), rec["take_id"])
    except BaseException:
        writer.close(commit=False)
        raise
    (out / META_FILE).unlink(missing_ok=True)  # the old metadata never describes new files
    written = writer.close()
    split, norm = split_and_normalisation(summaries, moments_by_take)
    sizes = {
        p.name: (
            sum(f.stat().st_size for f in p.rglob("*") if f.is_file())
            if p.is_dir()
            else p.stat().st_size
        )
        for p in written
    }
    # every written file's sha256, so that `bimacs validate` can tell a changed shard
    checksums = {
        f.relative_to(out).as_posix(): sha256_file(f)
        for p in written
        for f in (sorted(x for x in p.rglob("*") if x.is_file()) if p.is_dir() else [p])
    }
    n_samples = sum(s["samples"] for s in summaries)
    report = {
        "takes": report_takes,
        "take_graphs": len(summaries),
        "frames": sum(s["n_frames"] for s in summaries),
        "samples": n_samples,
        "samples_unaugmented": sum(s["samples"] for s in summaries if not s["augmentation"]),
        "bytes": sizes,
        "bytes_per_sample": {k: v / max(n_samples, 1) for k, v in sizes.items()},
        "seconds": time.perf_counter() - t0,
        "sha256": checksums,
    }
    meta = ShardMeta(
        format_version=SHARD_FORMAT_VERSION,
        vocabulary=DEFAULT_VOCABULARY.to_dict(),
        config=cfg.to_dict(),
        takes=summaries,
        split=split,
        normalisation=norm,
        source={
            "dataset": str(dataset),
            "fingerprint": fp,
            "manifest_format_version": manifest.data["format_version"],
        },
        report=report,
        formats=list(formats),
    )
    meta.write(out)
    return BuildResult(out, False, meta, notes)
