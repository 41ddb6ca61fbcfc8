"""Throughput of the vectorised relation engine on the real recordings.

Run ``python benchmarks/relations.py``. Times :func:`compute_relations` over every real take
(best of 3) and, in the same run, a straightforward per-pair pure-Python reading of the
heuristic on a subset of frames; prints frame-pairs/s (frames x ordered pairs, T*N*(N-1) summed
over takes with N the take's padded width) and the ratio.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np
from rich.console import Console
from rich.table import Table

from bimacs_pipeline.relations import RelationConfig, compute_relations
from tests._raw_bimacs import REAL_DIR, RawTake, read_real, reference_frame


def _pairs(take: RawTake, n_frames: int | None = None) -> int:
    t, n = take.valid.shape
    return (t if n_frames is None else n_frames) * n * (n - 1)


def time_vectorised(takes: list[RawTake], config: RelationConfig, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        for take in takes:
            compute_relations(take.boxes, take.past_boxes, take.valid, config)
        best = min(best, time.perf_counter() - start)
    return best


def time_reference(takes: list[RawTake], stride: int, zeta: float) -> tuple[float, int]:
    """Seconds and frame-pairs for the per-pair Python loop on every ``stride``-th frame."""

    def rows(arr: np.ndarray, valid: np.ndarray) -> list[list[float] | None]:
        return [b if v else None for b, v in zip(arr.tolist(), valid.tolist(), strict=True)]

    frames = [
        (rows(take.boxes[t], take.valid[t]), rows(take.past_boxes[t], take.valid[t]))
        for take in takes
        for t in range(0, take.valid.shape[0], stride)
    ]
    pairs = sum(_pairs(take, len(range(0, take.valid.shape[0], stride))) for take in takes)
    start = time.perf_counter()
    for boxes, past in frames:
        reference_frame(boxes, past, zeta)
    return time.perf_counter() - start, pairs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--stride", type=int, default=10, help="reference: every k-th frame")
    args = parser.parse_args()
    console = Console()
    if not REAL_DIR.exists():
        console.print(f"[red]real recordings not found under {REAL_DIR}")
        raise SystemExit(1)
    start = time.perf_counter()
    takes = read_real()
    load_s = time.perf_counter() - start
    config = RelationConfig()
    frames = sum(t.valid.shape[0] for t in takes)
    pairs = sum(_pairs(t) for t in takes)
    vec_s = time_vectorised(takes, config, args.repeats)
    ref_s, ref_pairs = time_reference(takes, args.stride, config.zeta)
    vec_rate, ref_rate = pairs / vec_s, ref_pairs / ref_s

    table = Table(title=f"compute_relations on {len(takes)} real takes ({frames} frames)")
    for col in ("implementation", "frame-pairs", "seconds", "frame-pairs/s", "speed-up"):
        table.add_column(col, justify="left" if col == "implementation" else "right")
    table.add_row(
        f"numpy, best of {args.repeats}", f"{pairs:,}", f"{vec_s:.3f}", f"{vec_rate:,.0f}",
        f"{vec_rate / ref_rate:,.1f}x",
    )  # fmt: skip
    table.add_row(
        f"pure Python per pair, 1 frame in {args.stride}", f"{ref_pairs:,}", f"{ref_s:.3f}",
        f"{ref_rate:,.0f}", "1.0x",
    )  # fmt: skip
    console.print(table)
    both_valid = sum(
        int((t.valid[:, :, None] & t.valid[:, None, :]).sum() - t.valid.sum()) for t in takes
    )
    console.print(
        f"{both_valid:,} of the {pairs:,} frame-pairs have both members listed (the rest is "
        f"padding, which the Python loop skips at once); archives parsed in {load_s:.1f} s; "
        f"numpy {np.__version__}"
    )


if __name__ == "__main__":
    main()
