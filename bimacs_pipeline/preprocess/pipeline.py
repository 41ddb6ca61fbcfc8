"""The preprocessing pipeline: the configured stages in order, and the augmentations.

Default order (why: ``docs/preprocessing.md``): background -> gaps -> smooth -> resample.
Augmentation (:func:`augment`: mirroring, speed) is applied afterwards and to training takes
only; standardisation (:class:`~bimacs_pipeline.preprocess.standardise.Standardiser`) is fitted
on the preprocessed training takes by the caller.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

from bimacs_pipeline.ingest.takearrays import TakeArrays
from bimacs_pipeline.preprocess.background import BackgroundConfig, background
from bimacs_pipeline.preprocess.gaps import GapConfig, fill_gaps
from bimacs_pipeline.preprocess.mirror import mirror as mirror_take
from bimacs_pipeline.preprocess.outliers import OutlierConfig, reject_outliers
from bimacs_pipeline.preprocess.resample import ResampleConfig, resample, resample_speed
from bimacs_pipeline.preprocess.smooth import SmoothConfig, smooth

#: Stage names, in the default order.
STAGES: tuple[str, ...] = ("background", "outliers", "gaps", "smooth", "resample")
#: Enabled by default: every stage but ``outliers`` (opt-in in this release, see its module).
DEFAULT_ENABLED: frozenset[str] = frozenset(STAGES) - {"outliers"}


@dataclass(frozen=True)
class PreprocessConfig:
    """Every stage's config, the order the stages run in and which of them are enabled."""

    background: BackgroundConfig = field(default_factory=BackgroundConfig)
    outliers: OutlierConfig = field(default_factory=OutlierConfig)
    gaps: GapConfig = field(default_factory=GapConfig)
    smooth: SmoothConfig = field(default_factory=SmoothConfig)
    resample: ResampleConfig = field(default_factory=ResampleConfig)
    order: tuple[str, ...] = STAGES
    enabled: frozenset[str] = DEFAULT_ENABLED

    def __post_init__(self) -> None:
        object.__setattr__(self, "order", tuple(self.order))
        object.__setattr__(self, "enabled", frozenset(self.enabled))
        unknown = sorted((set(self.order) | self.enabled) - set(STAGES))
        if unknown:
            raise ValueError(f"unknown preprocessing stages {unknown}; known: {list(STAGES)}")
        if len(set(self.order)) != len(self.order):
            raise ValueError(f"a stage appears twice in order {self.order}")

    def without(self, *stages: str) -> PreprocessConfig:
        """The same config with ``stages`` disabled."""
        return PreprocessConfig(
            background=self.background, outliers=self.outliers, gaps=self.gaps,
            smooth=self.smooth,
            resample=self.resample, order=self.order, enabled=self.enabled - set(stages),
        )  # fmt: skip

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable form, for build reports."""
        d = {name: asdict(getattr(self, name)) for name in STAGES}
        return {**d, "order": list(self.order), "enabled": sorted(self.enabled)}


def _runner(name: str, cfg: PreprocessConfig) -> Callable[[TakeArrays], TakeArrays]:
    if name == "background":
        return lambda t: background(t, cfg.background)
    if name == "outliers":
        return lambda t: reject_outliers(t, cfg.outliers)
    if name == "gaps":
        return lambda t: fill_gaps(t, cfg.gaps)
    if name == "smooth":
        return lambda t: smooth(t, cfg.smooth)
    return lambda t: resample(t, cfg.resample)


def preprocess(take: TakeArrays, cfg: PreprocessConfig = PreprocessConfig()) -> TakeArrays:
    """Run the enabled stages of ``cfg.order`` on ``take`` (never modified); each stage appends
    its note to ``history``."""
    out = take
    for name in cfg.order:
        if name in cfg.enabled:
            out = _runner(name, cfg)(out)
    return out


def augment(take: TakeArrays, mirror: bool = False, speed: float | None = None) -> TakeArrays:
    """An augmented copy: mirrored if ``mirror``, then played ``speed`` times as fast
    (None or 1: unchanged speed). With neither, a copy with the same arrays."""
    out = mirror_take(take) if mirror else take.copy()
    if speed is not None and speed != 1.0:
        out = resample_speed(out, speed)
    return out
