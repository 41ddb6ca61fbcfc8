"""Learning-rate schedules as pure functions of the global optimizer step.

A function of the step, not a stateful scheduler object, so that a resumed run sets exactly the
rate an uninterrupted one would (the step is ``epoch * steps_per_epoch + step``).
"""

from __future__ import annotations

import math

SCHEDULES = ("cosine", "constant")


def lr_factor(step: int, total: int, schedule: str = "cosine", warmup: float = 0.05,
              floor: float = 0.05) -> float:  # fmt: skip
    """Multiplier of the base rate at ``step`` of ``total``: linear warm-up over the first
    ``warmup`` fraction, then ``cosine`` decay to ``floor`` (or ``constant``)."""
    if schedule not in SCHEDULES:
        raise ValueError(f"unknown schedule {schedule!r}; known: {', '.join(SCHEDULES)}")
    n_warm = max(1, round(warmup * total)) if warmup > 0 else 0
    if step < n_warm:
        return (step + 1) / n_warm
    if schedule == "constant":
        return 1.0
    progress = min(1.0, (step - n_warm) / max(1, total - n_warm))
    return floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * progress))
