"""``bimacs stats``: what a dataset or shard folder holds, per take and in total.

Per take: frames and seconds (from the take's fps), objects (instances that are not hands),
action segments per hand, the labelled share of frames and the quirks (found at ingest, or the
build's per-stage notes for shards). In total: per subject and task, per action (segments and
their durations in seconds), per object class (the share of frames in which an instance of the
class is detected) and per relation (the share of (frame, ordered pair) entries that carry it).

A segment is a maximal run of one (action, object) pair of one hand (:func:`bimacs_pipeline.runs.
runs`, as in the graph labels), so "approach bowl" followed by "approach whisk" is two segments;
unlabelled frames (-1) are not segments. Shard folders hold mirrored copies as takes of their own
(the model trains on them), so their totals count every take graph; the ``augmentation`` column
tells them apart.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bimacs_pipeline.inspect.source import FolderKind, TakeView, open_folder
from bimacs_pipeline.runs import runs
from bimacs_pipeline.vocab import ACTIONS, HANDS, OBJECT_ID, OBJECTS, RELATIONS

_HAND_IDS = (OBJECT_ID["left_hand"], OBJECT_ID["right_hand"])


@dataclass
class TakeStats:
    """One take's row of the stats table."""

    take_id: str
    subject_key: str
    task: str
    augmentation: str
    fps: float
    frames: int
    instances: list[str]
    objects: int  # instances that are not hands
    segments: tuple[int, int]  # labelled (action, object) segments per hand (left, right)
    labelled: float  # share of (frame, hand) entries with an action label
    quirks: list[str]
    #: (A,) segments of each action and their total seconds, both hands
    action_counts: np.ndarray = field(default_factory=lambda: np.zeros(len(ACTIONS), np.int64))
    action_seconds: np.ndarray = field(default_factory=lambda: np.zeros(len(ACTIONS)))

    @property
    def seconds(self) -> float:
        return self.frames / self.fps if self.fps else float("nan")


@dataclass
class Stats:
    """Everything ``bimacs stats`` reports; see the module docstring."""

    root: Path
    kind: FolderKind
    takes: list[TakeStats]
    #: per action name: durations (seconds) of its segments, both hands
    durations: dict[str, np.ndarray]
    #: per action name: segments per hand (left, right)
    action_segments: dict[str, tuple[int, int]]
    #: (takes, object classes) share of frames with a detected instance of the class
    presence: np.ndarray
    presence_objects: list[str]
    #: (R,) entries carrying each relation; the number of (frame, ordered pair) entries
    relation_counts: np.ndarray
    pair_frames: int
    notes: list[str] = field(default_factory=list)

    def by_subject_task(self) -> list[dict]:
        """Per (subject key, task): takes, frames, seconds, segments per hand."""
        groups: dict[tuple[str, str], dict] = {}
        for t in self.takes:
            g = groups.setdefault(
                (t.subject_key, t.task),
                {
                    "subject": t.subject_key,
                    "task": t.task,
                    "takes": 0,
                    "frames": 0,
                    "seconds": 0.0,
                    "segments_left": 0,
                    "segments_right": 0,
                },
            )
            g["takes"] += 1
            g["frames"] += t.frames
            g["seconds"] += t.seconds
            g["segments_left"] += t.segments[0]
            g["segments_right"] += t.segments[1]
            g["action_counts"] = g.get("action_counts", 0) + t.action_counts
            g["action_seconds"] = g.get("action_seconds", 0) + t.action_seconds
        return [groups[k] for k in sorted(groups)]


def hand_segments(view: TakeView) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per hand: (action id, length in frames) of each labelled (action, object) segment."""
    out = []
    for h in range(2):
        a, o = view.action[:, h], view.object_[:, h]
        starts, ends, _ = runs(np.stack([a, o], 1))
        keep = a[starts] >= 0
        out.append((a[starts][keep], (ends - starts)[keep]))
    return out


def relation_counts(relations: np.ndarray) -> np.ndarray:
    """(T, N, N) uint16 masks -> (R,) number of entries with bit r set."""
    bits = np.arange(len(RELATIONS), dtype=np.uint16)
    return ((relations.reshape(-1, 1) >> bits) & 1).sum(axis=0).astype(np.int64)


def presence_by_class(view: TakeView, classes: list[int]) -> np.ndarray:
    """(C,) share of frames in which some instance of each class is valid; NaN when the take
    has no instance of the class."""
    onehot = view.object_ids[None, :] == np.asarray(classes)[:, None]  # (C, N)
    any_valid = (view.valid[:, None, :] & onehot[None]).any(axis=2)  # (T, C)
    share = any_valid.mean(axis=0) if view.n_frames else np.zeros(len(classes))
    return np.where(onehot.any(axis=1), share, np.nan)


def _take_stats(v: TakeView, segs: list[tuple[np.ndarray, np.ndarray]]) -> TakeStats:
    return TakeStats(
        take_id=v.take_id,
        subject_key=v.subject_key,
        task=v.task,
        augmentation=v.augmentation,
        fps=v.fps,
        frames=v.n_frames,
        instances=v.instances,
        objects=int(np.sum(~np.isin(v.object_ids, _HAND_IDS))),
        segments=(len(segs[0][0]), len(segs[1][0])),
        labelled=float(np.mean(v.action >= 0)) if v.n_frames else 0.0,
        quirks=v.quirks,
        action_counts=sum(np.bincount(a, minlength=len(ACTIONS)) for a, _ in segs),
        action_seconds=sum(np.bincount(a, n, minlength=len(ACTIONS)) for a, n in segs) / v.fps,
    )


def compute_stats(folder: str | Path) -> Stats:
    """Read every take of a dataset or shard folder and summarise it."""
    reader = open_folder(folder)
    views: Iterable[TakeView] = (reader.load(t) for t in reader.take_ids)
    takes: list[TakeStats] = []
    durations: dict[int, list[np.ndarray]] = {a: [] for a in range(len(ACTIONS))}
    counts = np.zeros((len(ACTIONS), 2), np.int64)
    presence_rows, rel, pair_frames = [], np.zeros(len(RELATIONS), np.int64), 0
    classes = list(range(len(OBJECTS)))
    for v in views:  # a loop over takes; everything inside is per-take arrays
        segs = hand_segments(v)
        takes.append(_take_stats(v, segs))
        for h, (act, length) in enumerate(segs):
            counts[:, h] += np.bincount(act, minlength=len(ACTIONS))
            sec = length / v.fps
            for a in np.unique(act):
                durations[int(a)].append(sec[act == a])
        presence_rows.append(presence_by_class(v, classes))
        rel += relation_counts(v.relations)
        pair_frames += v.n_frames * v.n_nodes * max(v.n_nodes - 1, 0)
    presence = np.array(presence_rows).reshape(len(takes), len(classes))
    seen = ~np.all(np.isnan(presence), axis=0)
    return Stats(
        root=Path(folder),
        kind=reader.kind,
        takes=takes,
        durations={
            ACTIONS[a]: np.concatenate(d) if d else np.zeros(0) for a, d in durations.items()
        },
        action_segments={
            ACTIONS[a]: (int(counts[a, 0]), int(counts[a, 1])) for a in range(len(ACTIONS))
        },
        presence=presence[:, seen],
        presence_objects=[OBJECTS[c] for c in np.flatnonzero(seen)],
        relation_counts=rel,
        pair_frames=pair_frames,
    )


# --- tables: one list of rows per table, rendered as markdown here and by the CLI with rich --


def take_rows(stats: Stats) -> tuple[list[str], list[list[str]]]:
    head = [
        "take",
        "aug",
        "fps",
        "frames",
        "seconds",
        "objects",
        "segments L/R",
        "labelled",
        "quirks",
    ]
    rows = [
        [
            t.take_id,
            t.augmentation or "-",
            f"{t.fps:g}",
            str(t.frames),
            f"{t.seconds:.1f}",
            str(t.objects),
            f"{t.segments[0]}/{t.segments[1]}",
            f"{100 * t.labelled:.0f}%",
            "; ".join(t.quirks) or "-",
        ]
        for t in stats.takes
    ]
    return head, rows


def group_rows(stats: Stats) -> tuple[list[str], list[list[str]]]:
    head = ["subject", "task", "takes", "frames", "seconds", "segments L/R"]
    rows = [
        [
            g["subject"],
            g["task"],
            str(g["takes"]),
            str(g["frames"]),
            f"{g['seconds']:.1f}",
            f"{g['segments_left']}/{g['segments_right']}",
        ]
        for g in stats.by_subject_task()
    ]
    return head, rows


def action_rows(stats: Stats) -> tuple[list[str], list[list[str]]]:
    head = ["action", "segments L/R", "total s", "mean s", "median s", "min s", "max s"]
    rows = []
    for name, d in stats.durations.items():
        left, right = stats.action_segments[name]
        if not len(d):
            continue
        rows.append(
            [
                name,
                f"{left}/{right}",
                f"{d.sum():.1f}",
                f"{d.mean():.2f}",
                f"{np.median(d):.2f}",
                f"{d.min():.2f}",
                f"{d.max():.2f}",
            ]
        )
    return head, rows


def presence_rows(stats: Stats) -> tuple[list[str], list[list[str]]]:
    head = ["object", "takes with it", "frames detected (mean over those takes)", "lowest take"]
    rows = []
    for j, name in enumerate(stats.presence_objects):
        col = stats.presence[:, j]
        have = ~np.isnan(col)
        low = int(np.nanargmin(col))
        rows.append(
            [
                name,
                f"{int(have.sum())}/{len(col)}",
                f"{100 * np.nanmean(col):.1f}%",
                f"{100 * col[low]:.1f}% ({stats.takes[low].take_id})",
            ]
        )
    return head, rows


def relation_rows(stats: Stats) -> tuple[list[str], list[list[str]]]:
    head = ["relation", "entries", "share of (frame, pair) entries"]
    total = max(stats.pair_frames, 1)
    rows = [
        [name, str(int(c)), f"{100 * c / total:.2f}%"]
        for name, c in zip(RELATIONS, stats.relation_counts)
    ]
    return head, rows


def group_action_rows(stats: Stats) -> tuple[list[str], list[list[str]]]:
    """Per (subject, task): each action's segments (both hands) and their mean duration."""
    groups = stats.by_subject_task()
    total = sum((g["action_counts"] for g in groups), np.zeros(len(ACTIONS), np.int64))
    present = np.flatnonzero(total)
    head = ["subject", "task", *[f"{ACTIONS[a]} n (mean s)" for a in present]]
    rows = []
    for g in groups:
        n, sec = g["action_counts"], g["action_seconds"]
        cells = [f"{n[a]} ({sec[a] / n[a]:.2f})" if n[a] else "0" for a in present]
        rows.append([g["subject"], g["task"], *cells])
    return head, rows


TABLES = {
    "takes": take_rows,
    "subjects and tasks": group_rows,
    "actions (segment durations)": action_rows,
    "actions per subject and task": group_action_rows,
    "object presence": presence_rows,
    "relations": relation_rows,
}


def markdown_table(head: list[str], rows: list[list[str]]) -> str:
    def cell(s: str) -> str:
        return s.replace("|", "\\|").replace("\n", " ")

    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(cell(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def markdown(stats: Stats) -> str:
    """The whole report as markdown: a heading per table."""
    n_frames = sum(t.frames for t in stats.takes)
    parts = [
        f"# Stats of {stats.root} ({stats.kind})",
        f"{len(stats.takes)} takes, {n_frames} frames, "
        f"{sum(t.seconds for t in stats.takes):.1f} s; hands: {', '.join(HANDS)}.",
    ]
    for title, rows_of in TABLES.items():
        parts += [f"## {title}", markdown_table(*rows_of(stats))]
    return "\n\n".join(parts) + "\n"
