"""Infer the target object of every per-hand action segment from the boxes and action labels.

KIT's ground truth names per-hand actions only; the paper's models need an action-OBJECT pair per
hand and frame. :func:`infer_targets` assigns one target instance per hand SEGMENT (a maximal run
of frames with one action). Distances are box-to-box gaps (0 when overlapping) plus
``centre_weight`` x centre distance, averaged over frames where both boxes are valid; hands are
never targets. Rules, in the order they are evaluated:

1. lift, place, hold and any other non-tool action: the object nearest to the hand on average
   over the segment (in contact with it). A lift makes its object the hand's *held* object
   until the hand places, retreats or idles.
2. tool actions (:data:`TOOL_ACTIONS`): the tool is the held object (else the nearest one); the
   target is the object nearest to the tool, excluding the tool, the hands and what the other
   hand carries over most of the segment: the object acted upon (stir -> bowl, not the whisk).
3. hold: the object the other hand's tool acts upon meanwhile (the object it stabilises), else
   rule 1.
4. approach: the target of the next segment if that is a lift or hold (the grasp it leads to),
   else the object nearest over its last ``edge_frames``; retreat: the target of the previous
   segment if that is a place or hold, else the object nearest over its first ``edge_frames``.
5. idle and unlabelled (-1) segments: -1.

``chain=False`` drops the context (held object, rule 3, the links of rule 4): geometry only.
Agreement with the recorded variants, which name targets, is in ``docs/targets.md``:
``python -m bimacs_pipeline.targets DATASET_DIR [field=value ...]``.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass

import numpy as np
import orjson
from rich.console import Console
from rich.table import Table

from bimacs_pipeline.config_io import from_dict
from bimacs_pipeline.ingest.manifest import read_manifest
from bimacs_pipeline.ingest.takearrays import TakeArrays, load_take
from bimacs_pipeline.runs import runs
from bimacs_pipeline.vocab import ACTION_ID, ACTIONS

#: Actions whose labelled object is the one acted upon, not the tool in the hand.
TOOL_ACTIONS: tuple[str, ...] = ("pour", "cut", "hammer", "saw", "stir", "screw", "wipe")
_IDLE = ACTION_ID["idle"]


@dataclass(frozen=True)
class TargetConfig:
    """Parameters of the target heuristic (defaults: the best measured on the real takes)."""

    #: frames at the end of an approach / start of a retreat over which distances are averaged
    edge_frames: int = 5
    #: weight of the centre-to-centre distance added to the box-to-box distance, for the
    #: hand-to-object distances (OptiTrack's boxes have fixed sizes, so their gaps say little)
    centre_weight: float = 1.0
    #: the same for tool-to-object distances, small: it breaks ties between overlapping boxes
    tool_centre_weight: float = 0.1
    #: use the context rules (held object, hold -> other hand's target, approach / retreat
    #: linked to the grasp / release next to them); False: per-segment geometry only
    chain: bool = True
    #: actions resolved as tool actions (target = object nearest to the held object)
    tool_actions: tuple[str, ...] = TOOL_ACTIONS


def box_distances(boxes: np.ndarray) -> np.ndarray:
    """(T, N, 6) boxes -> (T, N, N) box-to-box distance, 0 when overlapping, NaN if invalid."""
    lo, hi = boxes[..., 0::2], boxes[..., 1::2]  # (T, N, 3)
    gap = np.maximum(lo[:, None] - hi[:, :, None], lo[:, :, None] - hi[:, None])  # (T, N, N, 3)
    return np.sqrt((np.maximum(gap, 0.0) ** 2).sum(-1))


def _window_means(d: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Mean of (T, ...) ``d`` over frames [a_s, b_s) per window, ignoring NaN (inf if none)."""
    ok = np.isfinite(d)
    csum = np.concatenate([np.zeros_like(d[:1]), np.cumsum(np.where(ok, d, 0.0), 0)])
    ccnt = np.concatenate([np.zeros_like(d[:1]), np.cumsum(ok, 0, dtype=np.float64)])
    n = ccnt[b] - ccnt[a]
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, (csum[b] - csum[a]) / np.maximum(n, 1), np.inf)


def _argmin(score: np.ndarray) -> int:
    return int(score.argmin()) if np.isfinite(score).any() else -1


def infer_targets(
    take: TakeArrays, cfg: TargetConfig = TargetConfig()
) -> tuple[np.ndarray, np.ndarray]:
    """(object ids (T, 2), target instance indices (T, 2)) inferred per hand segment; -1 = none."""
    T, N = take.n_frames, take.n_nodes
    A, tool = ACTION_ID, {ACTION_ID[a] for a in cfg.tool_actions}
    hands = take.hand_nodes()
    boxes = np.where(take.valid[..., None], take.boxes, np.nan)
    c = 0.5 * (boxes[..., 0::2] + boxes[..., 1::2])  # (T, N, 3)
    B, C = box_distances(boxes), np.linalg.norm(c[:, :, None] - c[:, None], axis=-1)  # (T, N, N)
    candidate = np.ones(N, dtype=bool)
    candidate[hands[hands >= 0]] = False
    segs = [runs(take.action[:, h])[:2] for h in range(2)]
    acts = [take.action[s0, h] for h, (s0, _) in enumerate(segs)]
    picks = [np.full(len(s0), -1) for s0, _ in segs]
    tools = [np.full(len(s0), -1) for s0, _ in segs]
    carried, acted = np.full((T, 2), -1), np.full((T, 2), -1)  # per frame: in the hand, acted on
    edges: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    live = [h for h in range(2) if hands[h] >= 0 and candidate.any()]
    for h in live:  # pass 1: contact (lift, place, hold), the tool of tool actions
        (s0, s1), act, pick = segs[h], acts[h], picks[h]
        Dh = np.where(candidate, B[:, hands[h]] + cfg.centre_weight * C[:, hands[h]], np.inf)
        mean = _window_means(Dh, s0, s1)  # (S, N)
        edges[h] = (_window_means(Dh, s0, np.minimum(s0 + cfg.edge_frames, s1)),
                    _window_means(Dh, np.maximum(s1 - cfg.edge_frames, s0), s1))  # fmt: skip
        held = -1  # the object lifted last and not yet put down
        for i, a in enumerate(act):
            contact = _argmin(mean[i])
            if a in tool:
                tools[h][i] = held if cfg.chain and held >= 0 else contact
                carried[s0[i] : s1[i], h] = tools[h][i]
            elif a > _IDLE:
                pick[i] = contact  # approach and retreat are redone in pass 3
            if a == A["lift"]:
                held = carried[s0[i] : s1[i], h] = pick[i]
            elif a in (_IDLE, A["place"], A["retreat"]):
                held = -1
    Dt = (B + cfg.tool_centre_weight * C).reshape(T, N * N)
    for h in live:  # pass 2: tool actions -> the object nearest to the tool
        (s0, s1), idx = segs[h], np.flatnonzero(tools[h] >= 0)
        pair = _window_means(Dt, s0[idx], s1[idx]).reshape(-1, N, N)  # (S', N, N)
        for j, i in enumerate(idx):
            other = carried[s0[i] : s1[i], 1 - h]
            busy = np.bincount(other[other >= 0], minlength=N) * 2 > s1[i] - s0[i]
            ok = candidate & ~busy & (np.arange(N) != tools[h][i])
            picks[h][i] = _argmin(np.where(ok, pair[j, tools[h][i]], np.inf))
            acted[s0[i] : s1[i], h] = picks[h][i]
    targets = np.full((T, 2), -1)
    for h in live:  # pass 3: hold -> what the other hand acts upon; approach, retreat
        (s0, s1), act, pick = segs[h], acts[h], picks[h]
        for i in np.flatnonzero(act == A["hold"]) if cfg.chain else ():
            other = acted[s0[i] : s1[i], 1 - h]
            if (other >= 0).any():
                pick[i] = np.bincount(other[other >= 0]).argmax()
        head, tail = edges[h]
        for i, a in enumerate(act):
            nxt = act[i + 1] if i + 1 < len(act) else -1
            prv = act[i - 1] if i > 0 else -1
            if a == A["approach"]:
                grasp = cfg.chain and nxt in (A["lift"], A["hold"]) and pick[i + 1] >= 0
                pick[i] = pick[i + 1] if grasp else _argmin(tail[i])
            elif a == A["retreat"]:
                release = cfg.chain and prv in (A["place"], A["hold"]) and pick[i - 1] >= 0
                pick[i] = pick[i - 1] if release else _argmin(head[i])
        targets[:, h] = np.repeat(pick, s1 - s0)
    objects = np.where(targets >= 0, take.object_ids[np.maximum(targets, 0)], -1)
    return objects, targets


_COUNTS = ("frames", "frame_object", "frame_instance", "segments", "segment_object",
           "segment_instance")  # fmt: skip
_ROWS = (*ACTIONS[1:], "all")


def _agreement_counts(
    take: TakeArrays, inferred_object: np.ndarray, inferred_target: np.ndarray
) -> np.ndarray:
    """(len(_ROWS), len(_COUNTS)) counts of frames / segments and of agreeing ones."""
    out = np.zeros((len(_ROWS), len(_COUNTS)), dtype=np.int64)
    for h in range(2):
        a, o, t = take.action[:, h], take.object_[:, h], take.target[:, h]
        for s, e in zip(*runs(np.stack([a, o, t], 1))[:2]):  # (action, object, instance) runs
            if a[s] <= _IDLE or o[s] < 0:
                continue
            hit_o = int((inferred_object[s:e, h] == o[s]).sum())
            hit_t = int((inferred_target[s:e, h] == t[s]).sum())
            row = [e - s, hit_o, hit_t, 1, 2 * hit_o > e - s, 2 * hit_t > e - s]
            out[[a[s] - 1, -1]] += np.array(row, dtype=np.int64)
    return out


def _rates(counts: np.ndarray) -> dict[str, dict[str, float]]:
    out: dict[str, dict[str, float]] = {}
    for name, (f, fo, fi, s, so, si) in zip(_ROWS, counts.tolist()):
        if f:
            out[name] = {"frames": f, "segments": s, "frame_object": fo / f,
                         "frame_instance": fi / f, "segment_object": so / s,
                         "segment_instance": si / s}  # fmt: skip
    return out


def target_agreement(
    take: TakeArrays, inferred_object: np.ndarray, inferred_target: np.ndarray
) -> dict[str, dict[str, float]]:
    """Agreement of inferred targets with the take's ground truth, per action name and "all".

    Only frames with a non-idle action and a ground-truth object count (rows without such frames
    are left out). Each row: ``frames``, ``segments`` (counts) and the agreeing fractions
    ``frame_object``, ``frame_instance``, ``segment_object``, ``segment_instance``. A
    ground-truth segment is a maximal run of one (action, object, instance) of one hand; it
    agrees when the inferred value equals the truth on more than half of its frames.
    """
    return _rates(_agreement_counts(take, inferred_object, inferred_target))


def pooled_agreement(
    takes: list[TakeArrays], cfg: TargetConfig = TargetConfig()
) -> dict[str, dict[str, dict[str, float]]]:
    """:func:`target_agreement` of the inferred targets pooled over takes, per dataset and "all"."""
    counts: dict[str, np.ndarray] = {}
    for take in takes:
        c = _agreement_counts(take, *infer_targets(take, cfg))
        for ds in (take.dataset, "all"):
            counts[ds] = counts.get(ds, 0) + c
    return {ds: _rates(counts[ds]) for ds in sorted(counts, key=lambda d: (d == "all", d))}


def apply_inferred_targets(take: TakeArrays, cfg: TargetConfig = TargetConfig()) -> TakeArrays:
    """A copy of ``take`` with inferred targets where its ground truth names none.

    Only hand-frames with a non-idle action and ``object_ == -1`` change (both ``object_`` and
    ``target``), so a take whose ground truth names its targets (ZED, OptiTrack) keeps them and a
    KIT take gets the heuristic's on every labelled non-idle frame; idle and unlabelled frames
    keep -1. The change is noted in ``history``.
    """
    obj, tgt = infer_targets(take, cfg)
    fill = (take.action > _IDLE) & (take.object_ < 0)
    out = take.copy(object_=np.where(fill, obj, take.object_),
                    target=np.where(fill, tgt, take.target))  # fmt: skip
    out.history.append(f"targets: inferred on {int(fill.sum())} hand-frames")
    return out


def main(argv: list[str]) -> None:
    """``DATASET_DIR [field=value ...]``: print the agreement table with rich.

    Each ``field=value`` overrides a :class:`TargetConfig` field, the value in JSON
    (``chain=false``, ``centre_weight=0``, ``tool_actions='["stir","cut"]'``).
    """
    pairs = dict(arg.split("=", 1) for arg in argv[1:])
    cfg = from_dict(TargetConfig, {k: orjson.loads(v) for k, v in pairs.items()})
    m = read_manifest(argv[0])
    result = pooled_agreement([load_take(m, t) for t in m.takes], cfg)
    table = Table(title=f"target agreement: {len(m.takes)} takes of {argv[0]}")
    for col in ("action", "dataset", "frames", "frame obj", "frame inst", "segments", "seg obj",
                "seg inst"):  # fmt: skip
        table.add_column(col, justify="left" if col in ("action", "dataset") else "right")
    for name in _ROWS:
        for ds, rates in result.items():
            if (r := rates.get(name)) is not None:
                cells = [
                    f"{r[k]}" if k in ("frames", "segments") else f"{r[k]:.3f}" for k in _COUNTS
                ]
                table.add_row(name, ds, *cells)
        table.add_section()
    Console(width=120).print(cfg, table)


if __name__ == "__main__":
    main(sys.argv[1:])
