"""The GPU benchmark (``benchmarks/device_step.py``) in its dry form, and the mixed precision a
step runs under (``taskgraph_models.device.autocast``), both on the CPU the suite has."""

from __future__ import annotations

import subprocess
import sys
import warnings
from pathlib import Path

import pytest
import torch

from taskgraph_models.device import autocast

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "device_step.py"


def test_autocast_is_bfloat16_on_cuda_and_off_on_the_cpu():
    with warnings.catch_warnings():  # without a GPU torch warns that it would disable it
        warnings.simplefilter("ignore", UserWarning)
        on_cuda = autocast("cuda")
    assert isinstance(on_cuda, torch.autocast)
    assert (on_cuda.device, on_cuda.fast_dtype) == ("cuda", torch.bfloat16)
    a = torch.randn(4, 4)
    with autocast("cpu"):
        assert (a @ a).dtype == torch.float32
    with autocast("cpu", enabled=True):
        assert (a @ a).dtype == torch.bfloat16


def test_the_device_benchmark_runs_dry_on_the_cpu(tmp_path):
    """Every line of the script but the CUDA waits: a float32 and a bfloat16-autocast row per
    model, the same weights and batches, the first losses within bfloat16's precision."""
    md = tmp_path / "device.md"
    res = subprocess.run([sys.executable, str(SCRIPT), "--dry", "--models", "decoder_only",
                          "--markdown", str(md)], capture_output=True, text=True,
                         timeout=300)  # fmt: skip
    assert res.returncode == 0, res.stderr[-2000:]
    rows = [line for line in md.read_text().splitlines() if line.startswith("| decoder_only")]
    assert [r.split("|")[2].strip() for r in rows] == ["cpu float32", "cpu bf16 autocast"]
    cells = [[c.strip() for c in r.split("|")[1:-1]] for r in rows]
    assert cells[0][-2:] == ["1.00x", "0.0e+00"]  # the reference row
    assert 0 < float(cells[1][-1]) < 5e-2  # bfloat16 moves the loss, a little
    assert all(float(c[3].replace(",", "")) > 0 for c in cells)  # samples/s
    assert "MFU against the matmul peak" in md.read_text()


@pytest.mark.skipif(torch.cuda.is_available(), reason="a machine with a GPU runs it for real")
def test_the_device_benchmark_refuses_a_missing_gpu_clearly():
    res = subprocess.run([sys.executable, str(SCRIPT), "--models", "decoder_only"],
                         capture_output=True, text=True, timeout=120)  # fmt: skip
    assert res.returncode == 2 and "torch sees no CUDA device" in res.stderr
