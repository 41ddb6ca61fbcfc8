"""What ingest accepts from the files it reads, declared once: types, ranges, sizes, names.

The tables ingest *writes* are declared in :mod:`bimacs_pipeline.schema`; this module declares
what it *reads*: every number's type and range, every count's bound, every name's pattern and the
resource limits of the sources. Readers (``ingest/parse.py``, ``ingest/labels.py``,
``ingest/take.py``, ``ingest/layout.py``, ``ingest/sources.py``) check against these and nothing
else; a value that breaks a rule fails its take with one :class:`IngestError` naming the file,
the field and the rule (``frame_3.json: entry 2: bounding_box.x0 = 1e+308 breaks |v| <= 1e+06``).

Plain declarative checks rather than a validation library: the hot path checks whole columns at
once (numpy, one pass per field over millions of entries), which per-object validators (pydantic,
msgspec) would turn into a Python call per entry; the slow path only runs to name a failure.

Choices (docs/reliability.md):

* **fps in [1, 1000]**: the recordings are 15 and 30 fps; 1000 leaves room for motion capture
  at its native rate while keeping the smoothing window (a fraction of a second in frames)
  small; 0, negative, NaN and infinite rates are meaningless;
* **box coordinates within 1000 m** of the origin (canonical metres, checked in the file's unit):
  the real recordings stay within 3 m; NaN and infinite boxes stay allowed (the KIT release has
  them; ingest marks them missing), finite ones must have ``min <= max`` on every axis;
* **counts**: 200,000 frames per take (almost two hours at 30 fps), 100 entries per frame
  (``objects.entries`` is int8; the OptiTrack files list 10), 100 instances per take (the dense
  grid is frames x instances), 10,000 ground-truth segments per hand;
* **sizes**: a member file of at most 64 MiB (real frame files are a few kB), a zip member may
  expand at most 200 times its compressed size (text JSON compresses 5-20 times; a bomb of
  whitespace a thousand times), and a tar archive may hold at most 4 GiB of wanted members;
* **names**: dataset names and task folders are one safe path component (letters, digits,
  ``_``, ``-``, ``.``; not ``.`` or ``..``; at most 64 characters), task folders also a task of
  the vocabulary; instance and class names at most 64 characters.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from bimacs_pipeline.errors import BimacsError, IngestError


@dataclass(frozen=True)
class NumberRule:
    """A numeric field: ``lo <= v <= hi``; ``integer`` values must be whole numbers (JSON ints),
    ``nan_ok`` admits NaN (and nothing else non-finite unless ``inf_ok``)."""

    name: str
    lo: float
    hi: float
    integer: bool = False
    nan_ok: bool = False
    inf_ok: bool = False

    #: how the rule reads in an error (default: ``name in [lo, hi]``)
    text: str = ""

    def describe(self) -> str:
        return self.text or f"{self.name} in [{self.lo:g}, {self.hi:g}]"

    def bad(self, values: np.ndarray) -> np.ndarray:
        """Boolean mask of the values that break the rule (vectorised)."""
        v = np.asarray(values, dtype=np.float64)
        ok = (v >= self.lo) & (v <= self.hi)
        if self.nan_ok:
            ok |= np.isnan(v)
        if self.inf_ok:
            ok |= np.isinf(v)
        return ~ok

    def check_scalar(self, value: object, where: str, field: str | None = None) -> float:
        """One value from a file: its type, then its range; returns it as a float. ``field``
        names it in the error (default: the rule's name)."""
        what = f"{field or self.name} = {value!r}"
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise IngestError(where, f"{what} is not a number")
        if self.integer and not isinstance(value, int):
            raise IngestError(where, f"{what} is not an integer")
        if (self.integer and abs(value) > 2**53) or self.bad(np.array([float(value)]))[0]:
            raise IngestError(where, f"{what} breaks {self.describe()}")
        return float(value)


#: metadata.csv
FPS = NumberRule("fps", 1.0, 1000.0)
FRAME_COUNT = NumberRule("frameCount", 0, 200_000, integer=True)

#: 3d_objects entries
BOX_MAX_ABS_M = 1000.0
CERTAINTY = NumberRule("certainty", 0.0, 1.0, nan_ok=True)
CLASS_INDEX = NumberRule("class_index", -1, 32767, integer=True)
COLOUR = NumberRule("colour", 0, 255, integer=True)

#: counts
MAX_FRAMES = 200_000
MAX_ENTRIES_PER_FRAME = 100
MAX_INSTANCES = 100
MAX_RELATIONS_PER_FRAME = 20_000
MAX_SEGMENTS = 10_000
MAX_NAME_CHARS = 64

#: ground truth
KEY_FRAME = NumberRule("key frame", 0, MAX_FRAMES, integer=True)

#: sources
MAX_MEMBER_BYTES = 64 << 20
MAX_EXPANSION = 200
EXPANSION_MIN_BYTES = 1 << 20  # ratios of smaller members are not checked (headers dominate)
MAX_HELD_BYTES = 4 << 30

_SAFE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")


def box_rule(scale_to_m: float) -> NumberRule:
    """Box coordinates in the file's unit: finite within :data:`BOX_MAX_ABS_M` metres, or NaN/inf
    (a missing box)."""
    lim = BOX_MAX_ABS_M / scale_to_m
    return NumberRule("coordinate", -lim, lim, nan_ok=True, inf_ok=True, text=f"|v| <= {lim:g}")


def name_problem(name: str, what: str) -> str | None:
    """Why ``name`` is not a safe single path component, or None when it is."""
    if not name:
        return f"{what} is empty"
    if len(name) > MAX_NAME_CHARS:
        return f"{what} has {len(name)} characters, more than {MAX_NAME_CHARS}"
    if name in (".", "..") or ".." in name or not _SAFE_NAME.match(name):
        return (
            f"{what} {name!r} is not a plain name (letters, digits, '_', '-', '.'; "
            "no path separators, no '..')"
        )
    return None


def check_dataset_name(name: str) -> str:
    """``--name``: one safe path component, or a :class:`BimacsError`."""
    problem = name_problem(name, "dataset name")
    if problem is not None:
        raise BimacsError(f"--name: {problem}")
    return name
