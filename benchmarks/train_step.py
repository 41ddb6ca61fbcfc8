"""Training samples/s per model at batch 128, and the MPNN's model-FLOP utilisation.

    python benchmarks/train_step.py [--batch 128] [--steps 5] [--threads N]

Batches are real: the real recordings are ingested and built into shards first. FLOPs of one
training step (forward + backward) are counted with ``torch.utils.flop_counter``; the peak is
the best float32 matmul rate measured in the same run (square matmuls, same thread count), so
MFU = step FLOPs x steps/s / matmul peak. Target: the MPNN step at >= 25% of that peak.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from rich.console import Console
from rich.table import Table
from torch.utils.flop_counter import FlopCounterMode

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
REAL = REPO.parent / "shared" / "data" / "real"


def matmul_peak(threads: int) -> float:
    """Best float32 GFLOP/s over a few square sizes."""
    best = 0.0
    for n in (512, 1024, 2048):
        a, b = torch.randn(n, n), torch.randn(n, n)
        a @ b
        reps = max(2, int(2e9 / (2 * n**3)))
        t0 = time.perf_counter()
        for _ in range(reps):
            a @ b
        best = max(best, 2 * n**3 * reps / (time.perf_counter() - t0) / 1e9)
    return best


def step_flops(model, loss_fn, batch) -> float:
    with FlopCounterMode(display=False) as fc:
        loss_fn(model(batch), batch).total.backward()
    model.zero_grad(set_to_none=True)
    return float(fc.get_total_flops())


def time_steps(model, loss_fn, batches, steps: int) -> float:
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    for b in batches[:1]:  # warm-up
        loss_fn(model(b), b).total.backward()
    t0 = time.perf_counter()
    for i in range(steps):
        b = batches[i % len(batches)]
        opt.zero_grad(set_to_none=True)
        loss_fn(model(b), b).total.backward()
        opt.step()
    return (time.perf_counter() - t0) / steps


def main() -> None:
    from bimacs_pipeline.graphs import GraphConfig, build_graphs, read_store
    from bimacs_pipeline.ingest.run import ingest
    from taskgraph_models.data import GraphWindows, loso_takes
    from taskgraph_models.models import MODELS, build_model
    from taskgraph_models.training.loss import TaskLoss

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--batch", type=int, default=128)
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--threads", type=int, default=torch.get_num_threads())
    ap.add_argument("--models", default=",".join(MODELS))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    tmp = Path(tempfile.mkdtemp(prefix="bench_train_"))
    try:
        ingest(sorted(REAL.glob("*.tar.xz")), tmp / "ds")
        build_graphs(tmp / "ds", tmp / "sh", GraphConfig())
        store = read_store(tmp / "sh")
    finally:
        shutil.rmtree(tmp)
    train, _ = loso_takes(store, store.meta.split["subjects"][0])
    ds = GraphWindows(store, train, store.meta.normalisation["all"])
    rng = np.random.default_rng(0)
    batches = [ds.batch(rng.choice(len(ds), args.batch, replace=False)) for _ in range(3)]
    loss_fn = TaskLoss.from_dataset(ds)
    peak = matmul_peak(args.threads)
    table = Table(
        title=f"training step, batch {args.batch}, {args.threads} thread(s), "
        f"real batches (N={batches[0]['node_object'].shape[1]}, H=10, P=10)"
    )
    for col in ("model", "parameters", "s/step", "samples/s", "GFLOP/step", "GFLOP/s", "MFU"):
        table.add_column(col, justify="right")
    for name in args.models.split(","):
        torch.manual_seed(0)
        model = build_model(name)
        flops = step_flops(model, loss_fn, batches[0])
        dt = time_steps(model, loss_fn, batches, args.steps)
        rate = flops / dt / 1e9
        table.add_row(
            name,
            f"{sum(p.numel() for p in model.parameters()):,}",
            f"{dt:.3f}",
            f"{args.batch / dt:,.0f}",
            f"{flops / 1e9:.2f}",
            f"{rate:.1f}",
            f"{100 * rate / peak:.1f}%",
        )
    Console().print(table)
    Console().print(f"float32 matmul peak measured in this run: {peak:.1f} GFLOP/s")


if __name__ == "__main__":
    main()
