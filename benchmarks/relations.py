"""The vectorised relation engine against a per-frame loop in the style of the lab's script.

    python benchmarks/relations.py [--repeats 3] [--stride 1] [--markdown FILE]

The reference is a re-implementation, written for this benchmark, of the algorithm of the lab's
public ``generate_relations.py`` (the ZED recordings' writer): per frame, a list of detected
objects, each with its box and past box as named tuples; an N x N matrix of relation-flag
records; three loops over the pairs i < j (contact; the static relations; the dynamic ones,
with the centre distances now and in the past), each setting the flags of (i, j) and (j, i);
then the matrix read out pair by pair. Here it reads out a 16-bit mask per ordered pair, so
that its output can be compared with :func:`compute_relations` bit for bit; the lab's script
builds JSON dicts instead, which would only make the reference slower.

Both sides get the real recordings in list order (index i of frame t is the i-th entry of
``3d_objects/frame_t.json``) and are counted per *listed* ordered pair, sum over frames of
n_t (n_t - 1) with n_t the frame's entries, not the padded width; the reference runs on every
``--stride``-th frame, and the masks of those frames must be identical to the engine's (the
benchmark stops otherwise).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path
from typing import NamedTuple

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np
from rich.console import Console
from rich.table import Table

from bimacs_pipeline.relations import RelationConfig, compute_relations
from bimacs_pipeline.vocab import RELATION_ID
from tests._raw_bimacs import REAL_DIR, RawTake, read_real


class Box(NamedTuple):
    x0: float
    x1: float
    y0: float
    y1: float
    z0: float
    z1: float


class Detected(NamedTuple):
    box: Box
    past: Box


class Flags:
    """The relations of one ordered pair, one attribute each (as the lab's script keeps them)."""

    __slots__ = tuple(n.replace(" ", "_") for n in RELATION_ID if n != "temporal")

    def __init__(self) -> None:
        for name in self.__slots__:
            setattr(self, name, False)


_BIT = {n.replace(" ", "_"): np.uint16(1 << i) for n, i in RELATION_ID.items()}


def _touch(a: Box, b: Box) -> bool:
    return a.x0 <= b.x1 and a.x1 >= b.x0 and a.y0 <= b.y1 and a.y1 >= b.y0 and a.z0 <= b.z1 and (
        a.z1 >= b.z0
    )


def _gap(a: Box, b: Box) -> float:
    dx = (a.x0 + a.x1) / 2 - (b.x0 + b.x1) / 2
    dy = (a.y0 + a.y1) / 2 - (b.y0 + b.y1) / 2
    dz = (a.z0 + a.z1) / 2 - (b.z0 + b.z1) / 2
    return math.sqrt(dx * dx + dy * dy + dz * dz)


def reference_masks(objects: list[Detected], zeta: float) -> np.ndarray:
    """One frame, the lab script's way: (n, n) uint16 masks."""
    n = len(objects)
    m = [[Flags() for _ in range(n)] for _ in range(n)]
    for i in range(n):  # contact
        for j in range(i + 1, n):
            if _touch(objects[i].box, objects[j].box):
                m[i][j].contact = m[j][i].contact = True
    for i in range(n):  # static
        for j in range(i + 1, n):
            s, o = objects[i].box, objects[j].box
            if s.x1 < o.x0:
                m[i][j].left_of = m[j][i].right_of = True
            elif s.x0 > o.x1:
                m[i][j].right_of = m[j][i].left_of = True
            if s.y1 < o.y0:
                m[i][j].below = m[j][i].above = True
            elif s.y0 > o.y1:
                m[i][j].above = m[j][i].below = True
            if s.z1 < o.z0:
                m[i][j].behind_of = m[j][i].in_front_of = True
            elif s.z0 > o.z1:
                m[i][j].in_front_of = m[j][i].behind_of = True
            if o.x0 < s.x0 and s.x1 < o.x1 and o.z0 < s.z0 and s.z1 < o.z1 and (
                o.y0 < s.y0 <= o.y1
            ):
                m[i][j].inside = m[j][i].surround = True
            elif o.x0 > s.x0 and s.x1 > o.x1 and o.z0 > s.z0 and s.z1 > o.z1 and (
                o.y0 > s.y1 >= o.y1  # (the script's surround branch: it can never hold)
            ):
                m[i][j].surround = m[j][i].inside = True
    for i in range(n):  # dynamic
        for j in range(i + 1, n):
            a, b = objects[i], objects[j]
            d_now, d_past = _gap(a.box, b.box), _gap(a.past, b.past)
            now, before = _touch(a.box, b.box), _touch(a.past, b.past)
            if now and before:
                still_a = _gap(a.box, a.past) < zeta / 2
                still_b = _gap(b.box, b.past) < zeta / 2
                if still_a and still_b:
                    m[i][j].moving_together = m[j][i].moving_together = True
                elif not still_a and not still_b:
                    m[i][j].halting_together = m[j][i].halting_together = True
                else:
                    m[i][j].fixed_moving_together = m[j][i].fixed_moving_together = True
            elif not now and not before:
                if d_now - d_past < -zeta:
                    m[i][j].getting_close = m[j][i].getting_close = True
                elif d_now - d_past > zeta:
                    m[i][j].moving_apart = m[j][i].moving_apart = True
                else:
                    m[i][j].stable = m[j][i].stable = True
    out = np.zeros((n, n), dtype=np.uint16)
    for i in range(n):
        for j in range(n):
            if i != j:
                f = m[i][j]
                out[i, j] = sum(_BIT[k] for k in Flags.__slots__ if getattr(f, k))
    return out


def _frames(take: RawTake, stride: int) -> list[tuple[int, list[Detected]]]:
    """Every ``stride``-th frame as the script's object lists (all boxes finite)."""
    out = []
    for t in range(0, take.valid.shape[0], stride):
        n = int(take.valid[t].sum())
        assert take.valid[t, :n].all() and np.isfinite(take.boxes[t, :n]).all()
        objs = [
            Detected(Box(*b), Box(*p))
            for b, p in zip(take.boxes[t, :n].tolist(), take.past_boxes[t, :n].tolist())
        ]
        out.append((t, objs))
    return out


def listed_pairs(take: RawTake, frames: range | None = None) -> int:
    n = take.valid.sum(axis=1)[frames if frames is not None else slice(None)]
    return int(np.sum(n * (n - 1)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--stride", type=int, default=1, help="reference: every k-th frame")
    parser.add_argument("--markdown", type=Path, help="also write the table(s) as Markdown")
    args = parser.parse_args()
    console = Console()
    if not REAL_DIR.exists():
        console.print(f"[red]real recordings not found under {REAL_DIR}")
        raise SystemExit(1)
    takes = read_real()
    config = RelationConfig()
    frames = {t.name: _frames(t, args.stride) for t in takes}
    pairs = sum(listed_pairs(t) for t in takes)
    ref_pairs = sum(listed_pairs(t, range(0, t.valid.shape[0], args.stride)) for t in takes)
    from bimacs_pipeline.relations import _numba_kernel

    engines = ["numpy", *(["numba"] if _numba_kernel() is not None else [])]
    if "numba" in engines:  # compiled (or loaded from its cache) before the clock starts
        compute_relations(takes[0].boxes, takes[0].past_boxes, takes[0].valid, engine="numba")
    best = dict.fromkeys([*engines, "reference"], float("inf"))
    masks: dict[str, dict[str, np.ndarray]] = {e: {} for e in engines}
    for _ in range(args.repeats):  # interleaved: every side sees the same load
        for e in engines:
            start = time.perf_counter()
            for take in takes:
                masks[e][take.name] = compute_relations(
                    take.boxes, take.past_boxes, take.valid, config, engine=e
                )
            best[e] = min(best[e], time.perf_counter() - start)
        start = time.perf_counter()
        ref = {
            k: [(t, reference_masks(objs, config.zeta)) for t, objs in v]
            for k, v in frames.items()
        }
        best["reference"] = min(best["reference"], time.perf_counter() - start)
    for e in engines[1:]:
        if any(not np.array_equal(masks[e][k], masks["numpy"][k]) for k in masks[e]):
            raise SystemExit(f"the {e} engine's masks differ from the numpy engine's")
    for name, per_frame in ref.items():
        for t, m in per_frame:
            n = len(m)
            got = masks["numpy"][name]
            if not np.array_equal(got[t, :n, :n], m) or got[t, n:].any() or got[t, :, n:].any():
                raise SystemExit(f"masks differ: {name} frame {t}")
    ref_rate = ref_pairs / best["reference"]
    n_frames = sum(t.valid.shape[0] for t in takes)
    table = Table(title=f"relations on {len(takes)} real takes ({n_frames:,} frames)")
    for col in ("implementation", "listed pairs", "seconds", "pairs/s", "speed-up"):
        table.add_column(col, justify="left" if col == "implementation" else "right")
    for e in engines:
        rate = pairs / best[e]
        table.add_row(
            f"compute_relations, {e} engine, best of {args.repeats}", f"{pairs:,}",
            f"{best[e]:.3f}", f"{rate:,.0f}", f"{rate / ref_rate:,.1f}x",
        )  # fmt: skip
    stride = "every frame" if args.stride == 1 else f"1 frame in {args.stride}"
    table.add_row(
        f"per-frame loop, lab script style ({stride})", f"{ref_pairs:,}",
        f"{best['reference']:.3f}", f"{ref_rate:,.0f}", "1.0x",
    )  # fmt: skip
    note = (
        f"masks identical on all {sum(len(v) for v in ref.values()):,} reference frames "
        f"(and between the engines on every frame); "
        f"pairs = sum over frames of n (n - 1), n the entries listed; numpy {np.__version__}"
    )
    console.print(table)
    console.print(note)
    if args.markdown is not None:
        from _markdown import write_markdown

        write_markdown(args.markdown, [table, note])


if __name__ == "__main__":
    main()
