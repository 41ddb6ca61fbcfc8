"""Wall time of one 8-job sweep on 1 and on 2 Ray workers, and the speedup.

    python benchmarks/sweep.py [--steps 30] [--epochs 2] [--model mpnn] [--local]

The sweep is ``taskgraph cv``'s grid on a synthetic shard set (3 subjects x 2 cooking takes,
generated, ingested and built first): 2 held-out subjects x 4 seeds = 8 jobs, each with one
CPU and one torch thread. It runs on a local Ray cluster of 1 CPU (one job at a time) and of 2
CPUs (two at once), each into a fresh folder; the wall time is what a user waits for
``taskgraph sweep --executor ray``, Ray's start and shutdown included. ``--local`` adds the
local executor as a reference (no Ray at all). The test metrics of the two Ray runs are
compared: same seeds, same numbers. Target: a speedup of 1.7x or more on two idle cores.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
os.environ.setdefault("OMP_NUM_THREADS", "1")


def shards(root: Path) -> Path:
    from bimacs_pipeline.graphs import build_graphs
    from bimacs_pipeline.ingest.run import ingest
    from bimacs_pipeline.synth import SynthConfig, generate

    generate(root / "rel", SynthConfig(subjects=3, takes=2, tasks=("task_1_k_cooking",),
                                       fps_15_fraction=0.0, seed=0))  # fmt: skip
    ingest([root / "rel"], root / "ds", name="synth", jobs=1)
    build_graphs(root / "ds", root / "sh")
    return root / "sh"


def one_sweep(sh: Path, out: Path, args: argparse.Namespace, executor: str,
              cpus: int | None) -> tuple[float, object]:  # fmt: skip
    import pandas as pd

    from bimacs_pipeline.graphs import read_store
    from taskgraph_models.sweep.jobs import cv_sweep
    from taskgraph_models.sweep.monitor import Monitor
    from taskgraph_models.sweep.run import run_sweep
    from taskgraph_models.training.trainer import TrainConfig

    subjects = read_store(sh).meta.split["subjects"][:2]
    cfg = TrainConfig(epochs=args.epochs, max_steps_per_epoch=args.steps, patience=None)
    plan = cv_sweep(sh, out, [args.model], range(4), cfg, subjects=subjects, cpus=1)
    assert len(plan.jobs) == 8, len(plan.jobs)
    mon = Monitor([j.id for j in plan.jobs], live=False)
    mon.console.quiet = True
    t0 = time.perf_counter()
    report = run_sweep(plan, executor, num_cpus=cpus, monitor=mon)
    wall = time.perf_counter() - t0
    assert not report.failed, report.outcomes
    rows = pd.read_csv(out / "results.csv").sort_values(["model", "subject", "seed"])
    return wall, rows.reset_index(drop=True)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=30, help="training steps per epoch (batch 128)")
    p.add_argument("--epochs", type=int, default=2)
    p.add_argument("--model", default="mpnn")
    p.add_argument("--local", action="store_true", help="also time the local executor")
    args = p.parse_args()
    import pandas as pd

    tmp = Path(tempfile.mkdtemp(prefix="bench_sweep_"))
    try:
        sh = shards(tmp)
        times = {}
        if args.local:
            times["local executor"], _ = one_sweep(sh, tmp / "local", args, "local", None)
        times["ray, 1 worker"], one = one_sweep(sh, tmp / "ray1", args, "ray", 1)
        times["ray, 2 workers"], two = one_sweep(sh, tmp / "ray2", args, "ray", 2)
        pd.testing.assert_frame_equal(one, two, check_exact=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(f"8 jobs ({args.model}, {args.epochs} epochs x {args.steps} steps, batch 128, "
          "1 torch thread each)")  # fmt: skip
    for k, v in times.items():
        print(f"{k:16s} {v:7.1f} s")
    print(f"speedup 2 vs 1 Ray workers: {times['ray, 1 worker'] / times['ray, 2 workers']:.2f}x"
          " (same metrics on both: yes)")  # fmt: skip


if __name__ == "__main__":
    main()
