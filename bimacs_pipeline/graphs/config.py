"""Configuration of the graph build: the window, relations, augmentation.

Defaults reproduce the paper (section IV-A and V: H = S = P = 10, n_past = 20). Where the paper
is silent the choice is commented and explained in ``docs/graphs.md``.

:class:`WindowSpec` is the toolkit's one declaration of the window: the shards store it (in
``shards.json``, as part of the :class:`GraphConfig`), the data windows and the online graph
builder slice with it, and every model config holds it (``ModelConfig.window``), so a model,
its bundle and the shards it is evaluated on are compared as one value.
"""

from __future__ import annotations

import copy
import numbers
from dataclasses import dataclass, field
from typing import Any, Literal

from bimacs_pipeline.config_io import from_dict, to_dict
from bimacs_pipeline.preprocess import PreprocessConfig
from bimacs_pipeline.relations import RelationConfig
from bimacs_pipeline.targets import TargetConfig

#: the relations the writer of the ZED and OptiTrack recordings' files never emits
NOT_IN_REAL_FILES: tuple[str, ...] = ("contact", "inside", "surround")


@dataclass(frozen=True)
class RelationSettings:
    """How relations are computed where they are recomputed (canonical metres).

    The per-profile defaults reproduce the published files: ZED zeta 0.5 m and OptiTrack
    0.5 mm with the previous frame as the past, and KIT-style sources (including the synthetic
    release) 5 mm with the box a third of a second earlier. The real recordings' writer never
    emits contact, inside or surround (``../shared/docs/bimacs-formats.md``, section 3), so a
    recomputed ZED or OptiTrack take omits them too: otherwise a take whose relations were
    recomputed (the outlier stage, a speed copy) would carry relations no file of its source has.
    """

    mode: Literal["compatible", "corrected"] = "compatible"
    zeta_m: dict[str, float] = field(
        default_factory=lambda: {"kit": 0.005, "zed": 0.5, "optitrack": 0.0005}
    )
    past_s: dict[str, float] = field(
        default_factory=lambda: {"kit": 1 / 3, "zed": 1 / 30, "optitrack": 1 / 30}
    )
    #: per profile, the relations its files never carry (computed, then not written)
    omit: dict[str, list[str]] = field(
        default_factory=lambda: {p: list(NOT_IN_REAL_FILES) for p in ("zed", "optitrack")}
    )
    default_zeta_m: float = 0.005
    default_past_s: float = 1 / 3

    def zeta(self, profile: str) -> float:
        return self.zeta_m.get(profile, self.default_zeta_m)

    def past_offset(self, profile: str, fps: float) -> int:
        return max(1, round(self.past_s.get(profile, self.default_past_s) * fps))

    def engine_config(self, profile: str, fps: float) -> RelationConfig:
        """The relation engine's config for a source profile at ``fps`` (canonical metres)."""
        return RelationConfig(
            zeta=self.zeta(profile), mode=self.mode, past_offset=self.past_offset(profile, fps),
            omit=tuple(self.omit.get(profile, ())),
        )


#: the largest H, S, P, n_past or stride a window may have (a window from a file sizes
#: allocations: shards.json, a bundle's config.json)
MAX_WINDOW = 1000


@dataclass(frozen=True)
class WindowSpec:
    """The graph window of a sample at frame t: H history frames ``t - (H-1)S, ..., t``, P
    prediction steps ``t + stride, ..., t + P stride`` and per hand the n_past most recent
    action-object pairs (docs/graphs.md)."""

    H: int = 10  # history frames
    S: int = 10  # history sample rate: every S-th frame
    P: int = 10  # prediction horizon (steps)
    n_past: int = 20  # most recent action-object pairs per hand in the decoder queries
    #: frames between prediction steps; None (the default) becomes S: the paper samples history
    #: every S-th frame and is silent about the future; one rate keeps both on one time grid
    stride: int | None = None

    def __post_init__(self) -> None:
        if self.stride is None:
            object.__setattr__(self, "stride", self.S)
        bad = {k: v for k, v in to_dict(self).items()
               if not (isinstance(v, int) and not isinstance(v, bool) and 0 < v <= MAX_WINDOW)}
        if bad:
            raise ValueError(f"window sizes must be integers in 1..{MAX_WINDOW}, got {bad}")


#: the speed factors accepted (a copy played at s holds n_frames / s frames)
SPEED_RANGE = (0.25, 4.0)


@dataclass(frozen=True)
class GraphConfig:
    """Everything that decides the content of a graph shard."""

    window: WindowSpec = field(default_factory=WindowSpec)
    #: "files": use the relations read from the files where the geometry is unchanged;
    #: "recompute": always recompute. Speed-augmented copies are always recomputed (their
    #: dynamics change); mirrored copies map the masks exactly (left of <-> right of).
    relations: Literal["files", "recompute"] = "files"
    relation_settings: RelationSettings = field(default_factory=RelationSettings)
    #: augmentation, applied to copies of the takes (training folds use them, tests never)
    mirror: bool = True
    speeds: tuple[float, ...] = ()
    #: preprocessing stages and their order (docs/preprocessing.md)
    preprocess: PreprocessConfig = field(default_factory=PreprocessConfig)
    #: infer target objects where the ground truth names none (KIT): see docs/targets.md
    infer_targets: bool = True
    targets: TargetConfig = field(default_factory=TargetConfig)

    def __post_init__(self) -> None:
        lo, hi = SPEED_RANGE
        bad = [s for s in self.speeds if isinstance(s, bool)
               or not isinstance(s, numbers.Real) or not lo <= s <= hi]  # fmt: skip
        if bad or len(self.speeds) > 8:  # refused here, before a build resamples anything
            raise ValueError(f"speed factors must be at most 8 numbers from {lo:g} to {hi:g} (a "
                             f"copy at speed s holds 1/s times the frames), got "
                             f"{list(self.speeds)}")  # fmt: skip

    def to_dict(self) -> dict:
        return to_dict(self)

    @classmethod
    def from_dict(cls, d: dict) -> GraphConfig:
        return from_dict(cls, d)


#: keys a GraphConfig recorded before the key existed lacks (``shards.json``, a bundle's
#: ``config.json``), with the value that describes what that build did: before
#: ``preprocess.by_profile`` every source was preprocessed alike, and before
#: ``relation_settings.omit`` a recomputed take kept every relation the engine found
LEGACY_VALUES: dict[tuple[str, ...], Any] = {
    ("preprocess", "by_profile"): {},
    ("relation_settings", "omit"): {},  # recomputed relations kept every bit
}


def as_recorded(d: dict[str, Any]) -> dict[str, Any]:
    """A recorded GraphConfig dict with :data:`LEGACY_VALUES` filled in where it lacks them (a
    partial dict from a user's config file keeps the defaults instead: read it with
    :meth:`GraphConfig.from_dict`)."""
    out = copy.deepcopy(d)
    for path, value in LEGACY_VALUES.items():
        node = out
        for key in path[:-1]:
            node = node.setdefault(key, {}) if isinstance(node, dict) else None
        if isinstance(node, dict):
            node.setdefault(path[-1], copy.deepcopy(value))
    return out
