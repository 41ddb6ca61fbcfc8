"""Subject styles: how one synthetic demonstrator moves and how well the sensor sees them.

A style is drawn once per subject from its own child generator, so a subject behaves the same in
every task and take while each take still draws its own placements and timings.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SubjectStyle:
    """Per-subject motion and sensing parameters."""

    subject: int  # 1-based subject number
    speed: float  # >1: faster; every action duration is divided by it
    amplitude: float  # scales lift heights, arcs, stirring radius and pouring tilt
    noise_mm: float  # standard deviation of the Gaussian noise on each box corner
    tremor_mm: float  # amplitude of the slow hand sway added to every hand trajectory
    stir_hz: float  # stirring frequency
    right_bias_mm: float  # clear-up: a right-hand preference, as a distance advantage
    clutter: bool  # cooking: a cup and a cereals box stand on the table, never touched
    rest_x_mm: float  # |x| of the hands' rest poses
    rest_z_mm: float  # z of the hands' rest poses (near the demonstrator)


def draw_style(seed: int, subject: int, clutter: bool) -> SubjectStyle:
    """The style of ``subject`` (1-based) under ``seed``; clutter goes to odd-numbered subjects."""
    rng = np.random.default_rng([seed, 7919, subject])
    return SubjectStyle(
        subject=subject,
        speed=float(rng.uniform(0.85, 1.2)),
        amplitude=float(rng.uniform(0.8, 1.25)),
        noise_mm=float(rng.uniform(0.6, 2.0)),
        tremor_mm=float(rng.uniform(1.0, 4.0)),
        stir_hz=float(rng.uniform(0.9, 1.6)),
        right_bias_mm=float(rng.uniform(-60.0, 120.0)),
        clutter=clutter and subject % 2 == 1,
        rest_x_mm=float(rng.uniform(230.0, 300.0)),
        rest_z_mm=float(rng.uniform(-1480.0, -1420.0)),
    )
