"""Graph shard build throughput, bytes per sample, and data-loader vs training-step rate.

    python benchmarks/build_graphs.py [--batch 128] [--steps 20]

On the real recordings (ingested first into a temporary folder): the build's frames/s (best of
3), bytes per sample on disk (Parquet, HDF5) and in memory (the loaded store, and one sample's
tensors in a batch), the loader's samples/s assembling batch-128 windows, and, measured in the
same run, the MPNN's training samples/s at the same batch size. Target: loader >= 10x training.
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

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
REAL = REPO.parent / "shared" / "data" / "real"


def main() -> None:
    from bimacs_pipeline.graphs import GraphConfig, build_graphs, read_store
    from bimacs_pipeline.ingest.run import ingest
    from taskgraph_models.data import GraphWindows, loso_takes

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--batch", type=int, default=128)
    ap.add_argument("--steps", type=int, default=20)
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench_graphs_"))
    try:
        ingest(sorted(REAL.glob("*.tar.xz")), tmp / "ds")
        times = []
        for i in range(3):
            t0 = time.perf_counter()
            res = build_graphs(tmp / "ds", tmp / f"sh{i}", GraphConfig())
            times.append(time.perf_counter() - t0)
        rep = res.meta.report
        store = read_store(tmp / "sh0")
        train, _ = loso_takes(store, store.meta.split["subjects"][0])
        ds = GraphWindows(store, train, store.meta.normalisation["all"])
        rng = np.random.default_rng(0)
        n, t0 = 0, time.perf_counter()
        for b in ds.iter_batches(args.batch, generator=rng):
            n += len(b["t"])
        load_rate = n / (time.perf_counter() - t0)
        batch = ds.batch(np.arange(args.batch))
        per_sample = sum(v.element_size() * v.nelement() for v in batch.values()) / args.batch
        train_rate = training_rate(ds, args.batch, args.steps)
    finally:
        shutil.rmtree(tmp)
    table = Table(title="graph shards, real recordings")
    table.add_column("measure")
    table.add_column("value", justify="right")
    table.add_row(
        "build (preprocess, 1 mirror copy, both formats)",
        f"{rep['frames'] / min(times):,.0f} frames/s ({min(times):.2f} s)",
    )
    for name, b in rep["bytes_per_sample"].items():
        table.add_row(f"disk: {name}", f"{b:.0f} B/sample")
    table.add_row("memory: loaded store", f"{store.nbytes() / rep['samples']:.0f} B/sample")
    table.add_row("memory: one sample's batch tensors (H=10)", f"{per_sample:,.0f} B")
    table.add_row(f"loader, batch {args.batch}", f"{load_rate:,.0f} samples/s")
    table.add_row(f"MPNN training step, batch {args.batch}", f"{train_rate:,.0f} samples/s")
    table.add_row("loader / training", f"{load_rate / train_rate:.1f}x")
    Console().print(table)


def training_rate(ds, batch_size: int, steps: int) -> float:
    from taskgraph_models.models import build_model
    from taskgraph_models.training.loss import TaskLoss

    model = build_model("mpnn")
    loss_fn = TaskLoss.uniform(ds)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    batches = [ds.batch(np.arange(i * batch_size, (i + 1) * batch_size)) for i in range(3)]
    for b in batches:  # warm-up
        loss_fn(model(b), b).total.backward()
    t0 = time.perf_counter()
    for i in range(steps):
        b = batches[i % 3]
        opt.zero_grad(set_to_none=True)
        loss_fn(model(b), b).total.backward()
        opt.step()
    return steps * batch_size / (time.perf_counter() - t0)


if __name__ == "__main__":
    main()
