"""Preprocessing of ingested takes (paper Sec. IV-A): one module per stage.

Every stage is ``stage(take: TakeArrays, cfg) -> TakeArrays``: it never modifies its input and
appends a one-line note to ``history``. See ``docs/preprocessing.md``.
"""

from bimacs_pipeline.preprocess.background import (
    BackgroundConfig,
    background,
    background_report,
    drop_nodes,
    drop_reasons,
)
from bimacs_pipeline.preprocess.gaps import GapConfig, fill_gaps
from bimacs_pipeline.preprocess.mirror import mirror, mirror_boxes
from bimacs_pipeline.preprocess.pipeline import STAGES, PreprocessConfig, augment, preprocess
from bimacs_pipeline.preprocess.resample import ResampleConfig, resample, resample_speed
from bimacs_pipeline.preprocess.smooth import SmoothConfig, smooth
from bimacs_pipeline.preprocess.standardise import Moments, Standardiser

__all__ = [
    "STAGES",
    "BackgroundConfig",
    "GapConfig",
    "Moments",
    "PreprocessConfig",
    "ResampleConfig",
    "SmoothConfig",
    "Standardiser",
    "augment",
    "background",
    "background_report",
    "drop_nodes",
    "drop_reasons",
    "fill_gaps",
    "mirror",
    "mirror_boxes",
    "preprocess",
    "resample",
    "resample_speed",
    "smooth",
]
