"""Configuration of the synthetic dataset generator."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

#: Tasks the generator can script.
SUPPORTED_TASKS: tuple[str, ...] = ("task_1_k_cooking", "task_10_s_clear_up")


@dataclass(frozen=True)
class SynthConfig:
    """What to generate. The defaults make the embedded default dataset (24 takes)."""

    tasks: tuple[str, ...] = ("task_1_k_cooking", "task_10_s_clear_up")
    subjects: int = 3
    takes: int = 4  # per subject and task
    seed: int = 0
    fps_15_fraction: float = 0.15  # share of takes recorded at 15 fps
    dropout_rate: float = 0.01  # per object and frame, start of a short gap
    nan_rate: float = 0.001  # per listed object and frame, a NaN box
    clutter: bool = True  # cooking: untouched cup and cereals for odd-numbered subjects
    object_labels: bool = True  # also write the object-labelled ground truth
    zeta_mm: float = 5.0  # relation distance-equality threshold (mm)
    format: Literal["zip", "dir"] = "zip"

    def validate(self) -> None:
        """Raise ``ValueError`` on a setting the generator cannot honour."""
        unknown = [t for t in self.tasks if t not in SUPPORTED_TASKS]
        if unknown:
            raise ValueError(f"cannot script {unknown}; supported: {list(SUPPORTED_TASKS)}")
        if self.subjects < 1 or self.takes < 1:
            raise ValueError("subjects and takes must be >= 1")
        for name in ("fps_15_fraction", "dropout_rate", "nan_rate"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must lie in [0, 1]")
        if self.zeta_mm <= 0:
            raise ValueError("zeta_mm must be > 0")
        if self.format not in ("zip", "dir"):
            raise ValueError(f"format must be 'zip' or 'dir', got {self.format!r}")
