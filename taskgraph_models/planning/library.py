"""A library of ProMPs, one per action type (paper section IV-D).

Each action of the toolkit's vocabulary (:data:`bimacs_pipeline.vocab.ACTIONS`) gets one ProMP
over the task-space state (default 7 = xyz + rotation vector + gripper opening). Before
execution the planner specialises it with :meth:`ProMPLibrary.condition_on_target`, following a
small per-action table (:data:`DEFAULT_CONDITIONING`):

* start (z = 0): every action starts from the current state, all dims observed;
* end (z = 1): every action ends at the goal point its caller passes (xyz dims 0..2). The
  planner passes ``Scene.goal_xyz``: where the scene's own primitive would end for that target
  (the pre-grasp point of an approach, the destination of a place, the lifted, stirring or
  pouring pose, the rest pose of a retreat, the current position of a hold or idle). Where no
  goal is known (None) only the start is conditioned. With only approach and place
  end-conditioned, the others drifted from their object (docs/planning.md, item 4).

A library is saved as ONE JSON file with a format version; loading another version fails with
:class:`~bimacs_pipeline.errors.FormatVersionError` naming both versions.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bimacs_pipeline.errors import BimacsError, FormatVersionError
from bimacs_pipeline.io import atomic_write_bytes
from bimacs_pipeline.vocab import ACTIONS
from taskgraph_models.planning.promp import PROMP_FORMAT_VERSION, ProMP

#: the bounds :func:`library_problems` checks (a ProMP's weight covariance is
#: (n_dims x n_weights_per_dim)^2 floats: 16 x 64 gives 8 MB)
MAX_DIMS, MAX_WEIGHTS, MAX_DURATION_S = 16, 64, 3600.0


def _finite(x: Any) -> bool:
    """Whether ``x`` is a finite number (an integer beyond a float's range is not)."""
    if not isinstance(x, int | float) or isinstance(x, bool):
        return False
    try:
        return math.isfinite(x)
    except OverflowError:
        return False


def library_problems(d: dict[str, Any]) -> list[str]:
    """The fields of a library dict (:meth:`ProMPLibrary.to_dict`) out of their bounds, each
    named: sizes, dimensions, durations, conditioning dimensions and every ProMP's format
    version, parameters and weights (their shapes from the declared sizes, read before any
    array is built; finite values)."""
    out: list[str] = []
    D, K = d.get("n_dims"), d.get("n_weights_per_dim")
    if not isinstance(D, int) or not 1 <= D <= MAX_DIMS:
        return [f"n_dims {D!r}: an integer from 1 to {MAX_DIMS}"]
    if not isinstance(K, int) or not 2 <= K <= MAX_WEIGHTS:
        return [f"n_weights_per_dim {K!r}: an integer from 2 to {MAX_WEIGHTS}"]
    vocab = d.get("vocabulary", list(ACTIONS))
    if not (isinstance(vocab, list) and all(isinstance(a, str) for a in vocab)
            and len(set(vocab)) == len(vocab) and len(vocab) <= len(ACTIONS)):  # fmt: skip
        out.append(f"vocabulary: a list of distinct action names, at most {len(ACTIONS)}")
    for a, v in (d.get("durations") or {}).items():
        if not _finite(v) or not 0 < v <= MAX_DURATION_S:
            out.append(f"durations.{a} {v!r}: seconds > 0 and at most {MAX_DURATION_S:g}")
    for a, c in (d.get("conditioning") or {}).items():
        for key in ("start_dims", "end_dims"):
            dims = c.get(key) if isinstance(c, dict) else None
            ok = isinstance(dims, list) and all(isinstance(i, int) and 0 <= i < D for i in dims)
            if dims is not None and not ok:
                out.append(f"conditioning.{a}.{key} {dims!r}: dimensions from 0 to {D - 1}")
    for a, p in (d.get("promps") or {}).items():
        if not isinstance(p, dict):
            out.append(f"promps.{a}: not an object")
            continue
        if p.get("format_version") != PROMP_FORMAT_VERSION:
            out.append(f"promps.{a}: ProMP format version {p.get('format_version')!r}, this "
                       f"code reads {PROMP_FORMAT_VERSION}")  # fmt: skip
            continue
        if p.get("n_dims") != D or p.get("n_weights_per_dim") != K:
            got = (p.get("n_dims"), p.get("n_weights_per_dim"))
            out.append(f"promps.{a}: n_dims and n_weights_per_dim {got!r}, the library's are "
                       f"{D} and {K}")  # fmt: skip
            continue
        for key in ("basis_width", "ridge", "sigma_w", "jitter"):
            if not _finite(p.get(key)):
                out.append(f"promps.{a}.{key} {p.get(key)!r}: a finite number")
        sigma_y = p.get("sigma_y")
        if not _finite(sigma_y) and not (isinstance(sigma_y, list) and len(sigma_y) == D
                                         and all(map(_finite, sigma_y))):  # fmt: skip
            out.append(f"promps.{a}.sigma_y: a finite number, or {D} of them")
        n_demos = p.get("n_demos")
        if not isinstance(n_demos, int) or isinstance(n_demos, bool) or n_demos < 0:
            out.append(f"promps.{a}.n_demos {n_demos!r}: a count of demonstrations")
        mean, cov = p.get("weight_mean"), p.get("weight_cov")
        n = D * K
        if not isinstance(mean, list) or len(mean) != n or not all(map(_finite, mean)):
            out.append(f"promps.{a}.weight_mean: {n} finite numbers expected")
        if (not isinstance(cov, list) or len(cov) != n
                or not all(isinstance(r, list) and len(r) == n and all(map(_finite, r))
                           for r in cov)):  # fmt: skip
            out.append(f"promps.{a}.weight_cov: {n} x {n} finite numbers expected")
    return out


class LibraryError(BimacsError):
    """A ProMP library file that cannot be read."""


LIBRARY_FORMAT = "promp_library"
LIBRARY_FORMAT_VERSION = 1
XYZ: tuple[int, ...] = (0, 1, 2)
#: The library's default weight-covariance regulariser (variance per weight, m^2).
LIBRARY_SIGMA_W = 1e-3


@dataclass(frozen=True)
class Conditioning:
    """Which phases of an action's ProMP are conditioned, and on which dims.

    Attributes:
        start: condition on the current state at z = 0.
        end: condition on the target object's position at z = 1.
        start_dims: dims of the start state (None: all n_dims).
        end_dims: dims the target position is observed in (xyz by default).
    """

    start: bool = True
    end: bool = False
    start_dims: tuple[int, ...] | None = None
    end_dims: tuple[int, ...] = field(default=XYZ)


#: The default per-action table: every action starts at the current state and ends where the
#: scene says the primitive ends for its target (``Scene.goal_xyz``: the pre-grasp point, the
#: destination, the lifted or pouring pose, the rest pose of a retreat); an action whose goal
#: the scene cannot tell (None) is conditioned on its start only. Conditioned on the start
#: alone, object-directed primitives drift from their object (a hold that ends 7 cm from the
#: bowl's rim never holds it): the expert's choices executed along start-only ProMPs complete
#: 0.73 of cooking, along start-and-goal ProMPs all of it (docs/planning.md).
DEFAULT_CONDITIONING: dict[str, Conditioning] = {
    a: Conditioning(start=True, end=True) for a in ACTIONS
}


class ProMPLibrary:
    """One :class:`ProMP` per action name.

    Args:
        n_dims: dims of every ProMP (7: xyz + rotation vector + gripper).
        n_weights_per_dim: K of every ProMP.
        conditioning: per-action :class:`Conditioning`; missing actions use
            :data:`DEFAULT_CONDITIONING`, then ``Conditioning()`` (start only).
        vocabulary: the admissible action names (the toolkit's ``ACTIONS``).
        **promp_kwargs: forwarded to every :class:`ProMP` (basis_width, ridge, sigma_y, ...);
            ``sigma_w`` defaults to :data:`LIBRARY_SIGMA_W` here, not the ProMP's 1e-6.
    """

    def __init__(
        self,
        n_dims: int = 7,
        n_weights_per_dim: int = 10,
        conditioning: dict[str, Conditioning] | None = None,
        vocabulary: Sequence[str] = ACTIONS,
        **promp_kwargs: Any,
    ) -> None:
        self.n_dims, self.n_weights_per_dim = int(n_dims), int(n_weights_per_dim)
        self.vocabulary = tuple(vocabulary)
        self.conditioning = {**DEFAULT_CONDITIONING, **(conditioning or {})}
        # silent: the paper gives no weight prior. With fewer demonstrations than weights the
        # ML covariance is rank-deficient and conditioning could only move inside the demos'
        # span; sigma_w = 1e-3 (about 3 cm std per weight) lets a target outside it be reached.
        self.promp_kwargs = {"sigma_w": LIBRARY_SIGMA_W, **promp_kwargs}
        self.promps: dict[str, ProMP] = {}
        #: median demonstration duration per action (s): the length of a planned trajectory
        self.durations: dict[str, float] = {}

    def _check_name(self, action: str) -> None:
        if action not in self.vocabulary:
            raise KeyError(f"unknown action {action!r}; the vocabulary is {self.vocabulary}")

    def fit(self, demos: dict[str, list[tuple[np.ndarray, np.ndarray]]]) -> ProMPLibrary:
        """Fit one ProMP per action from ``{action: [(T, Y), ...]}``, Y (len(T), n_dims)."""
        for action, pairs in demos.items():
            self._check_name(action)
            if not pairs:
                raise ValueError(f"action {action!r}: no demonstrations")
            Ts, Ys = zip(*pairs)
            promp = ProMP(self.n_dims, self.n_weights_per_dim, **self.promp_kwargs)
            self.promps[action] = promp.imitate(list(Ts), list(Ys))
            self.durations[action] = float(np.median([t[-1] - t[0] for t in Ts]))
        return self

    def duration(self, action: str, default: float = 1.5) -> float:
        """Median demonstration duration of ``action`` in seconds (``default`` if unknown)."""
        return self.durations.get(action, default)

    def __getitem__(self, action: str) -> ProMP:
        if action not in self.promps:
            raise KeyError(f"no ProMP for action {action!r}; the library has {sorted(self.promps)}")
        return self.promps[action]

    def __contains__(self, action: object) -> bool:
        return action in self.promps

    def __iter__(self) -> Iterator[str]:
        return iter(self.actions())

    def __len__(self) -> int:
        return len(self.promps)

    def actions(self) -> list[str]:
        """The actions with a ProMP, in vocabulary order."""
        return [a for a in self.vocabulary if a in self.promps]

    def condition_on_target(
        self,
        action: str,
        target_xyz: np.ndarray | None = None,
        start_state: np.ndarray | None = None,
        target_cov: float | np.ndarray | None = None,
        start_cov: float | np.ndarray | None = None,
    ) -> ProMP:
        """The action's ProMP conditioned as its :class:`Conditioning` row says.

        ``start_state`` is used at z = 0 if the row's ``start`` is set, ``target_xyz`` at
        z = 1 if its ``end`` is set; a value the row does not use is ignored, so a planner can
        pass both for every candidate. Covariances default to the ProMP's sigma_y.
        Returns a NEW ProMP; the library's stays unchanged.
        """
        promp, rule = self[action], self.conditioning.get(action, Conditioning())
        if rule.start and start_state is not None:
            promp = promp.condition_position(start_state, 0.0, rule.start_dims, start_cov)
        if rule.end and target_xyz is not None:
            promp = promp.condition_position(target_xyz, 1.0, rule.end_dims, target_cov)
        return promp

    # ---------------------------------------------------------------- persistence
    def to_dict(self) -> dict[str, Any]:
        return {
            "format": LIBRARY_FORMAT,
            "format_version": LIBRARY_FORMAT_VERSION,
            "n_dims": self.n_dims,
            "n_weights_per_dim": self.n_weights_per_dim,
            "vocabulary": list(self.vocabulary),
            "promp_kwargs": {
                k: (np.asarray(v).tolist() if isinstance(v, np.ndarray | list | tuple) else v)
                for k, v in self.promp_kwargs.items()
            },
            "conditioning": {a: asdict(c) for a, c in self.conditioning.items()},
            "promps": {a: p.to_dict() for a, p in self.promps.items()},
            "durations": dict(self.durations),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any], where: str = "<dict>") -> ProMPLibrary:
        """Inverse of :meth:`to_dict`; a format mismatch or a field out of bounds
        (:func:`library_problems`, checked before anything is allocated) is refused."""
        if d.get("format") != LIBRARY_FORMAT:
            raise FormatVersionError(f"{where}: not a ProMP library (format {d.get('format')!r})")
        if d.get("format_version") != LIBRARY_FORMAT_VERSION:
            raise FormatVersionError(
                f"{where}: ProMP library format version {d.get('format_version')!r}, this code "
                f"reads {LIBRARY_FORMAT_VERSION}"
            )
        problems = library_problems(d)
        if problems:
            more = f" (and {len(problems) - 3} more)" if len(problems) > 3 else ""
            raise LibraryError(f"{where}: {'; '.join(problems[:3])}{more}")
        rules = {
            a: Conditioning(
                start=c["start"], end=c["end"],
                start_dims=None if c["start_dims"] is None else tuple(c["start_dims"]),
                end_dims=tuple(c["end_dims"]),
            )
            for a, c in d["conditioning"].items()
        }  # fmt: skip
        lib = cls(d["n_dims"], d["n_weights_per_dim"], rules, d["vocabulary"], **d["promp_kwargs"])
        lib.promps = {a: ProMP.from_dict(p) for a, p in d["promps"].items()}
        lib.durations = {a: float(v) for a, v in d.get("durations", {}).items()}
        return lib

    def save(self, path: str | Path) -> Path:
        """Write the library as one JSON file; returns the path."""
        path = Path(path)
        atomic_write_bytes(path, json.dumps(self.to_dict()).encode())
        return path

    @classmethod
    def load(cls, path: str | Path) -> ProMPLibrary:
        """Read a library written by :meth:`save`; a format-version mismatch raises, and so
        does a file that is not one (truncated, edited): a :class:`LibraryError` naming it."""
        try:
            d = json.loads(Path(path).read_bytes())
        except ValueError as e:  # JSON or UTF-8
            raise LibraryError(f"{path}: not valid JSON (truncated or corrupt): {e}") from None
        if not isinstance(d, dict):
            raise LibraryError(f"{path}: not a ProMP library (a JSON object expected)")
        try:
            return cls.from_dict(d, where=str(path))
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            raise LibraryError(f"{path}: not a readable ProMP library "
                               f"({type(e).__name__}: {e})") from None  # fmt: skip
