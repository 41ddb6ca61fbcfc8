"""The preprocessing pipeline: the configured stages in order, and the augmentations.

Default order (why: ``docs/preprocessing.md``): background -> gaps -> smooth -> resample, and
for ZED takes background -> outliers (2 s median) -> gaps -> smooth -> resample
(:data:`DEFAULT_BY_PROFILE`; :meth:`PreprocessConfig.for_profile`).
Augmentation (:func:`augment`: mirroring, speed) is applied afterwards and to training takes
only; standardisation (:class:`~bimacs_pipeline.preprocess.standardise.Standardiser`) is fitted
on the preprocessed training takes by the caller.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields, replace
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
#: Enabled by default for every source: every stage but ``outliers``.
DEFAULT_ENABLED: frozenset[str] = frozenset(STAGES) - {"outliers"}
#: What changes per source profile (``PreprocessConfig.by_profile``). ZED's stereo depth has
#: spikes and bursts of up to ~40 frames (the zed/subject_2 left hand 1-2 m off for single
#: frames); a 2 s running median removes them and changes 13 of the 14 OptiTrack takes not at
#: all, so it is on for ZED only (docs/preprocessing.md, "Per-source defaults").
DEFAULT_BY_PROFILE: dict[str, dict[str, Any]] = {
    "zed": {"enable": ["outliers"], "outliers": {"window_s": 2.0}},
}
#: the keys of one profile's entry: stages added to or removed from ``enabled``, and per stage
#: the fields that replace that stage's settings
PROFILE_KEYS: tuple[str, ...] = ("enable", "disable", *STAGES)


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
    #: per source profile (a take's ``profile``: "zed", "optitrack", "kit"), what changes for its
    #: takes: ``{"enable": [stage, ...], "disable": [...], "<stage>": {field: value}}``; ``{}``
    #: runs every source alike (as every build before this key existed did)
    by_profile: dict[str, dict[str, Any]] = field(
        default_factory=lambda: copy.deepcopy(DEFAULT_BY_PROFILE)
    )

    def __post_init__(self) -> None:
        object.__setattr__(self, "order", tuple(self.order))
        object.__setattr__(self, "enabled", frozenset(self.enabled))
        unknown = sorted((set(self.order) | self.enabled) - set(STAGES))
        if unknown:
            raise ValueError(f"unknown preprocessing stages {unknown}; known: {list(STAGES)}")
        if len(set(self.order)) != len(self.order):
            raise ValueError(f"a stage appears twice in order {self.order}")
        for profile in self.by_profile:
            self.for_profile(profile)  # every entry checked now, not at the first take it meets

    def for_profile(self, profile: str) -> PreprocessConfig:
        """The config a take of source ``profile`` is preprocessed with: ``by_profile[profile]``
        applied (``enable``/``disable`` change ``enabled``; a stage's entry replaces its fields),
        with no per-profile entries left."""
        over = self.by_profile.get(profile, {})
        where = f"preprocess.by_profile[{profile!r}]"
        if not isinstance(over, dict):
            raise ValueError(f"{where}: a mapping expected, got {over!r}")
        if unknown := sorted(set(over) - set(PROFILE_KEYS)):
            raise ValueError(f"{where}: unknown keys {unknown}; known: {list(PROFILE_KEYS)}")
        stages: dict[str, Any] = {}
        for name in STAGES:
            if name in over:
                cur = getattr(self, name)
                known = {f.name for f in fields(cur)}
                if not isinstance(over[name], dict) or set(over[name]) - known:
                    raise ValueError(
                        f"{where}.{name}: a mapping of {sorted(known)} expected, got {over[name]!r}"
                    )
                stages[name] = replace(cur, **over[name])
        for k in ("enable", "disable"):
            names = over.get(k, ())
            if not isinstance(names, list | tuple) or not all(isinstance(x, str) for x in names):
                raise ValueError(f"{where}.{k}: a list of stage names expected, got {names!r}")
        switch = {k: set(over.get(k, ())) for k in ("enable", "disable")}
        if unknown := sorted((switch["enable"] | switch["disable"]) - set(STAGES)):
            raise ValueError(f"{where}: unknown stages {unknown}; known: {list(STAGES)}")
        enabled = (self.enabled | switch["enable"]) - switch["disable"]
        return replace(self, **stages, enabled=enabled, by_profile={})

    def without(self, *stages: str) -> PreprocessConfig:
        """The same config with ``stages`` disabled, for every profile."""
        by_profile = {
            p: {**o, "enable": [s for s in o.get("enable", ()) if s not in stages]}
            for p, o in self.by_profile.items()
        }
        return replace(self, enabled=self.enabled - set(stages), by_profile=by_profile)

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable form, for build reports."""
        d = {name: asdict(getattr(self, name)) for name in STAGES}
        return {
            **d, "order": list(self.order), "enabled": sorted(self.enabled),
            "by_profile": copy.deepcopy(self.by_profile),
        }  # fmt: skip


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
    """Run the enabled stages of ``cfg.order`` on ``take`` (never modified), with the settings
    of its source profile (:meth:`PreprocessConfig.for_profile`); each stage appends its note to
    ``history``."""
    cfg = cfg.for_profile(take.profile)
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
