"""Where a model runs: the device named on the command line, and batches moved onto it.

Shared by training and planning (planning never imports training). CPU is the tested default;
on CUDA, batches are pinned and copied non-blocking, and the training step runs under bfloat16
autocast (:func:`autocast`).
"""

from __future__ import annotations

import contextlib

import torch
from torch import Tensor

from bimacs_pipeline.errors import InputError

#: the device names a config may give (resolve_device)
DEVICE_PATTERN = r"^(auto|cpu|cuda(:[0-9]+)?)$"


def resolve_device(name: str) -> torch.device:
    """``auto`` -> cuda where available, else cpu; refuses cuda where there is none."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise InputError(f"--device {name}: asked for, but torch sees no CUDA device")
    if name != "cpu" and not name.startswith("cuda"):
        raise InputError(f"--device {name}: use auto, cpu or cuda")
    return torch.device(name)


def to_device(batch: dict[str, Tensor], device: str | torch.device) -> dict[str, Tensor]:
    """The batch on ``device``: unchanged on the CPU, pinned and copied non-blocking elsewhere."""
    if torch.device(device).type == "cpu":
        return batch
    return {k: v.pin_memory().to(device, non_blocking=True) for k, v in batch.items()}


def autocast(device: str | torch.device,
             enabled: bool | None = None) -> contextlib.AbstractContextManager:  # fmt: skip
    """The mixed precision a training step on ``device`` runs under: bfloat16 autocast on CUDA
    (the float32 weights and optimizer stay; the losses are computed in float32 where autocast
    says), none on the CPU unless ``enabled`` asks for it (CPU bfloat16 is slower than float32 on
    most CPUs: ``benchmarks/train_step.py --variants bf16``)."""
    kind = torch.device(device).type
    if enabled is None:
        enabled = kind == "cuda"
    if not enabled:
        return contextlib.nullcontext()
    return torch.autocast(kind, dtype=torch.bfloat16)
