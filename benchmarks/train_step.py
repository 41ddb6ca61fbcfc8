"""Training samples/s per model at batch 128, and the MPNN's model-FLOP utilisation.

    python benchmarks/train_step.py [--batch 128] [--steps 5] [--threads N] [--models mpnn,...]
                                    [--variants eager,compile,bf16] [--repeat 2] [--breakdown]
                                    [--markdown FILE]

Batches are real: the real recordings are ingested and built into shards first. FLOPs of one
training step (forward + backward) are counted with ``torch.utils.flop_counter``; the peak is
the best float32 matmul rate measured in the same run (square matmuls, same thread count), so
MFU = step FLOPs x steps/s / matmul peak. Target: the MPNN step at >= 25% of that peak.

Variants (each model's variants are timed in turn, ``--repeat`` rounds, best of the rounds, so
a change of the host's speed between them shows in every variant alike):

* ``eager``: float32, the training loop's step (the tested default);
* ``compile``: the same model through ``torch.compile`` (inductor; the compile time is printed
  and not counted);
* ``bf16``: ``torch.autocast("cpu", torch.bfloat16)`` around the forward pass and the loss, as
  the loop does on CUDA. Its MFU column is against the bfloat16 matmul peak of the same run
  (printed too), not the float32 one.

``--breakdown`` profiles the eager steps of each model (``torch.profiler``) and prints the
share of the step's CPU time in matrix products (mm, addmm, bmm), in scaled-dot-product
attention, and in everything else (elementwise, copies, reductions, the optimizer); and times
the MPNN's temporal attention (sequences of H = 10 steps, 2 heads of 32, one per node and one
per edge of the batch) forward + backward with ``F.scaled_dot_product_attention`` (the model's
form) against the explicit ``softmax(q k^T / sqrt(d)) v``.
"""

from __future__ import annotations

import argparse
import contextlib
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
VARIANTS = ("eager", "compile", "bf16")


def matmul_peak(dtype: torch.dtype = torch.float32) -> float:
    """Best GFLOP/s over a few square sizes (the current thread count)."""
    best = 0.0
    for n in (512, 1024, 2048):
        a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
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


def make_step(model, loss_fn, variant: str) -> Callable[[dict], None]:
    """A training step: zero_grad, forward and loss (compiled or autocast per ``variant``),
    backward, AdamW."""
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    fwd = torch.compile(model) if variant == "compile" else model
    cast = (lambda: torch.autocast("cpu", dtype=torch.bfloat16)) if variant == "bf16" else (
        contextlib.nullcontext)  # fmt: skip

    def step(b: dict) -> None:
        opt.zero_grad(set_to_none=True)
        with cast():
            loss = loss_fn(fwd(b), b).total
        loss.backward()
        opt.step()

    return step


def time_steps(step: Callable[[dict], None], batches: list[dict], steps: int) -> float:
    t0 = time.perf_counter()
    for i in range(steps):
        step(batches[i % len(batches)])
    return (time.perf_counter() - t0) / steps


def breakdown(step: Callable[[dict], None], batches: list[dict], steps: int) -> dict[str, float]:
    """Share of the profiled steps' self CPU time: matmul, attention, the rest."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        time_steps(step, batches, steps)
    parts = {"matmul": 0.0, "attention": 0.0, "rest": 0.0}
    for ev in prof.key_averages():
        key = "rest"
        if ev.key in ("aten::mm", "aten::addmm", "aten::bmm", "aten::baddbmm"):
            key = "matmul"
        elif "scaled_dot_product" in ev.key:
            key = "attention"
        parts[key] += ev.self_cpu_time_total
    total = sum(parts.values()) or 1.0
    return {k: v / total for k, v in parts.items()}


def _sdpa(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, mask: torch.Tensor) -> None:
    torch.nn.functional.scaled_dot_product_attention(q, k, v, attn_mask=mask).sum().backward()


def _explicit(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, mask: torch.Tensor) -> None:
    s = (q @ k.transpose(-1, -2) / q.shape[-1] ** 0.5).masked_fill(~mask, float("-inf"))
    (s.softmax(-1) @ v).sum().backward()


def attention_forms(batch: int, n: int, steps: int) -> list[tuple[str, float, float]]:
    """(sequences, SDPA ms, explicit softmax ms) forward + backward, for the MPNN's node and
    edge attention at this batch and N (2 heads of 32, H = 10, a random key mask)."""
    rows = []
    for what, m in (("nodes", batch * n), ("edges", batch * n * n)):
        q, k, v = (torch.randn(m, 2, 10, 32, requires_grad=True) for _ in range(3))
        mask = torch.rand(m, 1, 1, 10) > 0.2
        mask[..., 0] = True
        times = []
        for fn in (_sdpa, _explicit):
            fn(q, k, v, mask)
            t0 = time.perf_counter()
            for _ in range(steps):
                fn(q, k, v, mask)
            times.append((time.perf_counter() - t0) / steps * 1e3)
        rows.append((f"{what} ({m:,} sequences)", *times))
    return rows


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
    ap.add_argument("--variants", default="eager", help=f"comma-separated of {VARIANTS}")
    ap.add_argument("--repeat", type=int, default=2, help="rounds over the variants; best of")
    ap.add_argument("--breakdown", action="store_true", help="profile the eager steps too")
    ap.add_argument("--markdown", type=Path, help="also write the table(s) as Markdown")
    args = ap.parse_args()
    variants = args.variants.split(",")
    if bad := set(variants) - set(VARIANTS):
        ap.error(f"unknown variant(s) {sorted(bad)}; choose from {VARIANTS}")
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
    fp32 = matmul_peak()
    peak = {"eager": fp32, "compile": fp32}
    if "bf16" in variants:
        peak["bf16"] = matmul_peak(torch.bfloat16)
    console = Console(width=None if sys.stdout.isatty() else 140)  # a log keeps every column
    table = Table(
        title=f"training step, batch {args.batch}, {args.threads} thread(s), "
        f"real batches (N={batches[0]['node_object'].shape[1]}, H=10, P=10)"
    )
    cols = ("model", "variant", "parameters", "s/step", "samples/s", "GFLOP/step", "GFLOP/s",
            "MFU", "set-up s")  # fmt: skip
    for col in cols:
        table.add_column(col, justify="right")
    shares = Table(title="where the eager step's CPU time goes (torch.profiler, self time)")
    for col in ("model", "matmul", "attention", "rest"):
        shares.add_column(col, justify="right")
    for name in args.models.split(","):
        torch.manual_seed(0)
        model = build_model(name)
        flops = step_flops(model, loss_fn, batches[0])
        n_params = sum(p.numel() for p in model.parameters())
        steps, setup, best = {}, {}, {}
        for v in variants:
            torch.manual_seed(0)
            fresh = build_model(name)
            t0 = time.perf_counter()
            steps[v] = make_step(fresh, loss_fn, v)
            steps[v](batches[0])  # warm-up (and, compiled, the compilation)
            setup[v] = time.perf_counter() - t0
        for _ in range(args.repeat):
            for v in variants:
                dt = time_steps(steps[v], batches, args.steps)
                best[v] = min(best.get(v, dt), dt)
        for v in variants:
            rate = flops / best[v] / 1e9
            table.add_row(name, v, f"{n_params:,}", f"{best[v]:.3f}",
                          f"{args.batch / best[v]:,.0f}", f"{flops / 1e9:.2f}", f"{rate:.1f}",
                          f"{100 * rate / peak[v]:.1f}%", f"{setup[v]:.1f}")  # fmt: skip
        if args.breakdown and "eager" in steps:
            s = breakdown(steps["eager"], batches, args.steps)
            shares.add_row(name, *(f"{100 * s[k]:.0f}%" for k in ("matmul", "attention", "rest")))
    parts: list[Table | str] = [table]
    parts.append(f"float32 matmul peak measured in this run: {peak['eager']:.1f} GFLOP/s")
    if "bf16" in variants:
        parts.append(f"bfloat16 matmul peak measured in this run: {peak['bf16']:.1f} GFLOP/s")
    if args.breakdown:
        parts.append(shares)
        forms = Table(title="temporal attention, forward + backward, ms per call")
        for col in ("attention over", "scaled_dot_product_attention", "explicit softmax"):
            forms.add_column(col, justify="right")
        n = batches[0]["node_object"].shape[1]
        for what, a, b in attention_forms(args.batch, n, 4 * args.steps):
            forms.add_row(what, f"{a:.1f}", f"{b:.1f}")
        parts.append(forms)
    for part in parts:
        console.print(part)
    if args.markdown is not None:
        from _markdown import write_markdown

        write_markdown(args.markdown, parts)


if __name__ == "__main__":
    main()
