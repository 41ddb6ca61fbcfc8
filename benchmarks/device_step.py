"""Training samples/s and model-FLOP utilisation on a GPU beside the CPU, in one call.

    python benchmarks/device_step.py [--device cuda] [--batch 128] [--steps 20]
                                     [--models mpnn,...] [--cpu-threads N] [--dry]
                                     [--markdown FILE]

Each model is built once (seed 0) and copied to every row's device, so every row trains the
same weights on the same batches: the CPU in float32 (the tested default), then the device in
float32 and in bfloat16 autocast (what ``taskgraph train --device cuda`` runs,
``taskgraph_models.device.autocast``). A step is what the training loop does: the batch copied
from pinned host memory (``device.to_device``), forward and loss, backward, gradient clipping,
AdamW; on CUDA the clock waits for the device (``torch.cuda.synchronize``). FLOPs of one step are
counted once with ``torch.utils.flop_counter`` (the same on every device); the peak of each row
is the best square-matmul rate of its device and dtype measured in the same run, so
MFU = step FLOPs x steps/s / that peak. ``vs CPU`` is the row's samples/s over the CPU row's, and
``loss vs CPU`` the relative difference of the first step's loss from the CPU's (a device or
precision bug shows there first).

``--dry`` runs every line of the script on the CPU alone, on a small generated set (two people,
one cooking take each), with the bfloat16 row autocast on the CPU: the form the test suite runs
(``tests/test_device_benchmark.py``), so the script is known to work before a GPU is at hand.
Without ``--dry`` the batches are the real recordings' (``../shared/data/real``) and a missing
CUDA device is an error.
"""

from __future__ import annotations

import argparse
import copy
import shutil
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from rich.console import Console
from rich.table import Table
from torch.utils.flop_counter import FlopCounterMode

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
REAL = REPO.parent / "shared" / "data" / "real"


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def matmul_peak(device: torch.device, dtype: torch.dtype, sizes: tuple[int, ...]) -> float:
    """Best GFLOP/s of square matmuls on ``device`` in ``dtype`` (the CPU: its thread count)."""
    best = 0.0
    for n in sizes:
        a = torch.randn(n, n, device=device).to(dtype)
        b = torch.randn(n, n, device=device).to(dtype)
        a @ b
        sync(device)
        reps = max(2, int((2e9 if device.type == "cpu" else 5e12) / (2 * n**3)))
        t0 = time.perf_counter()
        for _ in range(reps):
            a @ b
        sync(device)
        best = max(best, 2 * n**3 * reps / (time.perf_counter() - t0) / 1e9)
    return best


def step_flops(model: torch.nn.Module, loss_fn: torch.nn.Module, batch: dict) -> float:
    with FlopCounterMode(display=False) as fc:
        loss_fn(model(batch), batch).total.backward()
    model.zero_grad(set_to_none=True)
    return float(fc.get_total_flops())


def make_step(model: torch.nn.Module, loss_fn: torch.nn.Module, device: torch.device,
              mixed: bool) -> Callable[[dict], float]:  # fmt: skip
    """The training loop's step on ``device`` (``mixed``: bfloat16 autocast); returns the loss."""
    from taskgraph_models.device import autocast, to_device

    model, loss_fn = model.to(device), loss_fn.to(device)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)

    def step(host_batch: dict) -> float:
        b = to_device(host_batch, device)
        with autocast(device, enabled=mixed):
            loss = loss_fn(model(b), b).total
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        return float(loss.detach())

    return step


def time_steps(step: Callable[[dict], float], batches: list[dict], steps: int,
               device: torch.device) -> float:  # fmt: skip
    """Seconds per step, the device waited for."""
    sync(device)
    t0 = time.perf_counter()
    for i in range(steps):
        step(batches[i % len(batches)])
    sync(device)
    return (time.perf_counter() - t0) / steps


def shards(tmp: Path, dry: bool) -> Path:
    """The real recordings (or, dry, a generated two-person set) ingested and built."""
    from bimacs_pipeline.graphs import GraphConfig, WindowSpec, build_graphs
    from bimacs_pipeline.ingest.run import ingest

    if dry:
        from bimacs_pipeline.synth import SynthConfig, generate

        generate(tmp / "rel", SynthConfig(subjects=2, takes=1, tasks=("task_1_k_cooking",),
                                          fps_15_fraction=0.0, seed=0))  # fmt: skip
        ingest([tmp / "rel"], tmp / "ds", name="synth", jobs=1)
        cfg = GraphConfig(WindowSpec(H=4, S=5, P=3, n_past=4), mirror=False)
    else:
        ingest(sorted(REAL.glob("*.tar.xz")), tmp / "ds")
        cfg = GraphConfig()
    build_graphs(tmp / "ds", tmp / "sh", cfg)
    return tmp / "sh"


def main(argv: list[str] | None = None) -> None:
    from bimacs_pipeline.graphs import read_store
    from bimacs_pipeline.vocab import Vocabulary
    from taskgraph_models.data import GraphWindows, loso_takes
    from taskgraph_models.models import MODELS, build_model, make_config
    from taskgraph_models.training.loss import TaskLoss

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--device", default="cuda", help="the accelerator row(s): cuda or cuda:N")
    ap.add_argument("--batch", type=int, default=128)
    ap.add_argument("--steps", type=int, default=20, help="timed steps per row")
    ap.add_argument("--models", default=",".join(MODELS))
    ap.add_argument("--cpu-threads", type=int, default=torch.get_num_threads())
    ap.add_argument("--dry", action="store_true",
                    help="CPU only, a small generated set, few steps (the test suite's form)")
    ap.add_argument("--markdown", type=Path, help="also write the table as Markdown")
    args = ap.parse_args(argv)
    if args.dry:
        args.batch, args.steps = min(args.batch, 16), min(args.steps, 2)
        accel = None
    else:
        if not torch.cuda.is_available():
            ap.error(f"--device {args.device}: torch sees no CUDA device (use --dry on a CPU)")
        accel = torch.device(args.device)
    torch.set_num_threads(args.cpu_threads)
    tmp = Path(tempfile.mkdtemp(prefix="bench_device_"))
    try:
        store = read_store(shards(tmp, args.dry))
        train, _ = loso_takes(store, store.meta.split["subjects"][0])
        ds = GraphWindows(store, train, store.meta.normalisation["all"])
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    rng = np.random.default_rng(0)
    size = min(args.batch, len(ds))
    batches = [ds.batch(rng.choice(len(ds), size, replace=False)) for _ in range(3)]
    cpu = torch.device("cpu")
    # rows: (label, device, mixed precision); dry: the bfloat16 row autocasts on the CPU
    rows = [("cpu float32", cpu, False)]
    rows += ([("cpu bf16 autocast", cpu, True)] if accel is None else
             [(f"{accel} float32", accel, False), (f"{accel} bf16 autocast", accel, True)])
    sizes = (256,) if args.dry else (1024, 2048, 4096)
    peaks = {(d.type, m): matmul_peak(d, torch.bfloat16 if m else torch.float32,
                                      sizes if d.type == "cpu" else (4096, 8192))
             for _, d, m in rows}  # fmt: skip
    title = (f"training step, batch {size}, CPU {args.cpu_threads} thread(s)"
             + (f", {torch.cuda.get_device_name(accel)}" if accel is not None else ", dry")
             + f" (N={batches[0]['node_object'].shape[1]})")  # fmt: skip
    table = Table(title=title)
    for col in ("model", "row", "s/step", "samples/s", "GFLOP/step", "GFLOP/s", "peak GFLOP/s",
                "MFU", "vs CPU", "loss vs CPU"):  # fmt: skip
        table.add_column(col, justify="right")
    for name in args.models.split(","):
        torch.manual_seed(0)
        vocab = Vocabulary.from_dict(store.meta.vocabulary)
        base = build_model(name, config=make_config(name, vocab, window=store.meta.window))
        loss_fn = TaskLoss.from_dataset(ds)
        flops = step_flops(copy.deepcopy(base), loss_fn, batches[0])
        ref_rate = ref_loss = None
        for label, device, mixed in rows:
            step = make_step(copy.deepcopy(base), copy.deepcopy(loss_fn), device, mixed)
            loss0 = step(batches[0])  # the first step (and warm-up: kernels, allocator)
            dt = time_steps(step, batches, args.steps, device)
            rate = size / dt
            ref_rate = ref_rate or rate
            ref_loss = loss0 if ref_loss is None else ref_loss
            gflops = flops / dt / 1e9
            peak = peaks[(device.type, mixed)]
            table.add_row(name, label, f"{dt:.4f}", f"{rate:,.0f}", f"{flops / 1e9:.2f}",
                          f"{gflops:,.1f}", f"{peak:,.0f}", f"{100 * gflops / peak:.1f}%",
                          f"{rate / ref_rate:.2f}x",
                          f"{abs(loss0 - ref_loss) / max(abs(ref_loss), 1e-12):.1e}")  # fmt: skip
    console = Console(width=None if sys.stdout.isatty() else 160)
    console.print(table)
    note = ("MFU against the matmul peak of the row's device and dtype, measured in this run; "
            "vs CPU: samples/s over the CPU float32 row of the same model")  # fmt: skip
    console.print(note)
    if args.markdown is not None:
        from _markdown import write_markdown

        write_markdown(args.markdown, [table, note])


if __name__ == "__main__":
    main()
