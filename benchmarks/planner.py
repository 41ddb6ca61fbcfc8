"""Latency of one planner query (both hands, k = 4) next to one model forward, same run.

    python benchmarks/planner.py [--model mpnn] [--repeat 30] [--threads N] [--markdown FILE]

The scene is a simulated clear-up table; the model has the paper's size (untrained weights:
latency does not depend on them); the ProMP library is learnt from robot demonstrations.
Also timed: the online graph update of one frame (``Planner.observe``: the frame's boxes into
the history, its relations computed), and the update followed by the query, what a control loop
runs per decision. Targets: the query within 30 ms and under 3x one forward (a 30 fps camera);
the update and the query together within 10 ms on one core and under 2x one forward (a 100 Hz
control loop).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch
from rich.console import Console
from rich.table import Table

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def main() -> None:
    from bimacs_pipeline.graphs import GraphConfig
    from bimacs_pipeline.preprocess.standardise import Standardiser
    from bimacs_pipeline.relations import RelationConfig
    from bimacs_pipeline.vocab import DEFAULT_VOCABULARY, TASK_ID
    from tabletop_sim import TabletopScene, get_task
    from taskgraph_models.bundle import Bundle
    from taskgraph_models.models import build_model
    from taskgraph_models.planning.evaluate import build_library
    from taskgraph_models.planning.planner import Planner, PlannerConfig

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", default="mpnn")
    ap.add_argument("--repeat", type=int, default=30)
    ap.add_argument("--threads", type=int, default=torch.get_num_threads())
    ap.add_argument("--markdown", type=Path, help="also write the table(s) as Markdown")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    lib = build_library(["cooking", "clear_up"], 10, seed=0)
    task = get_task("clear_up")
    state = task.reset(np.random.default_rng(0))
    model = build_model(args.model)  # the paper's window, as GraphConfig()'s
    norm = Standardiser(mean=(0.0, -0.6, -1.2), std=(0.3, 0.1, 0.2))
    planner = Planner(
        Bundle(args.model, model, DEFAULT_VOCABULARY, norm, GraphConfig()),
        lib,
        state.object_ids(),
        TASK_ID[task.name],
        RelationConfig(zeta=0.005, past_offset=10),
        PlannerConfig(k=4),
    )
    for _ in range(100):  # fill the history (10 model calls)
        planner.observe(state.boxes())
    scene = TabletopScene(state)
    hands = [state.node_index(a.instance) for a in state.arms]
    batch = planner.builder.batch(planner.history)
    fwd, qry = [], []
    with torch.no_grad():
        for _ in range(5):
            model(batch)
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            model(batch)
            fwd.append(time.perf_counter() - t0)
    pairs = [(0, hands[0]), (1, hands[1])]
    upd, both = [], []
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        planner.query_hands(scene, pairs)
        qry.append(time.perf_counter() - t0)
        boxes = state.boxes()
        t0 = time.perf_counter()
        planner.observe(boxes)
        upd.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        planner.observe(boxes)
        planner.query_hands(scene, pairs)
        both.append(time.perf_counter() - t0)
    f, q = statistics.median(fwd) * 1e3, statistics.median(qry) * 1e3
    u, b = statistics.median(upd) * 1e3, statistics.median(both) * 1e3
    table = Table(
        title=f"planner latency, {args.model}, {args.threads} thread(s), "
        f"N={len(state.instances)} nodes, H=P=10"
    )
    table.add_column("what")
    table.add_column("median ms", justify="right")
    table.add_row("one model forward (B=1)", f"{f:.1f}")
    table.add_row(
        "one query, both hands, k=4 (1 encoder + 1 batched decoder forward, ProMP scoring)",
        f"{q:.1f}",
    )
    table.add_row("query / forward", f"{q / f:.2f}x")
    table.add_row("one online graph update (observe one frame: history, relations)", f"{u:.2f}")
    table.add_row("update + query, both hands", f"{b:.1f}")
    table.add_row("(update + query) / forward", f"{b / f:.2f}x")
    Console().print(table)
    if args.markdown is not None:
        from _markdown import write_markdown

        write_markdown(args.markdown, [table])


if __name__ == "__main__":
    main()
