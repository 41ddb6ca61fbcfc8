"""Source profiles: what a recording setup's files mean.

A profile declares everything that differs between the KIT release and the recorded variants:
the length unit, the axis convention, extra class-name spellings, how ground truth is written,
how subject folders are spelled and which root folders identify it. Readers never branch on a
source name; they ask the profile.

The canonical frame every table is written in (``docs/data-model.md``):

* metres;
* the KIT camera convention: x to the right of the camera image, y up (against gravity), z towards
  the camera, right-handed; the demonstrator faces the camera (+z), so their right hand lies at
  smaller x than their left.

A file's coordinates ``p`` map to canonical ``scale_to_m * axes @ p`` where ``axes`` is a signed
permutation (a proper rotation). Relation names depend on the frame they were computed in: a
negated axis swaps its pair (``below``/``above`` for y, ...), which
:meth:`SourceProfile.relation_map` returns so that the relations read from a file mean the same
as those computed on canonical boxes.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Literal

import numpy as np

from bimacs_pipeline.vocab import AXIS_RELATION_PAIRS, RELATION_ID, RELATIONS

GtFormat = Literal["kit", "objects", "auto"]

#: ``subject0`` -> ``subject_0`` (the OptiTrack variant writes both spellings of one subject,
#: formats doc section 2); digits with a leading zero are no alias (``subject_01`` stays itself)
SUBJECT_UNDERSCORE: tuple[tuple[str, str], ...] = ((r"^subject(0|[1-9][0-9]*)$", r"subject_\1"),)


@dataclass(frozen=True)
class SourceProfile:
    """How to read one recording setup. See the module docstring for the canonical frame."""

    name: str
    description: str
    unit: Literal["mm", "m"]
    #: canonical axis i = axis_sign[i] * file axis axis_perm[i]
    axis_perm: tuple[int, int, int] = (0, 1, 2)
    axis_sign: tuple[int, int, int] = (1, 1, 1)
    #: extra spellings -> canonical object name, on top of :func:`vocab.canonical_object`
    class_aliases: dict[str, str] = field(default_factory=dict)
    #: what ``class_index`` means in the files (informational: objects are mapped by name)
    class_index: Literal["detector", "documented"] = "detector"
    gt_format: GtFormat = "auto"
    #: what ``past_bounding_box`` holds
    past_box: str = "the box about 333 ms earlier"
    #: fps when a take carries no ``metadata.csv``
    default_fps: float = 30.0
    #: regular expressions matched against a source's folder names to auto-detect the profile
    root_patterns: tuple[str, ...] = ()
    #: the only folder-name aliases: (pattern, replacement) applied to subject and take folder
    #: names; any other spelling is its own name (takes are keyed by their exact folders)
    folder_aliases: tuple[tuple[str, str], ...] = SUBJECT_UNDERSCORE

    def folder_name(self, name: str) -> str:
        """A subject or take folder's name under this profile's declared aliases."""
        for pattern, repl in self.folder_aliases:
            name = re.sub(pattern, repl, name)
        return name

    @property
    def scale_to_m(self) -> float:
        return 1e-3 if self.unit == "mm" else 1.0

    def axes_matrix(self) -> np.ndarray:
        """(3, 3) signed permutation R with canonical = scale_to_m * R @ file."""
        r = np.zeros((3, 3))
        for i, (j, s) in enumerate(zip(self.axis_perm, self.axis_sign)):
            r[i, j] = s
        return r

    def boxes_to_canonical(self, boxes: np.ndarray) -> np.ndarray:
        """File boxes (..., 6) ``[x0, x1, y0, y1, z0, z1]`` -> canonical metres, min <= max kept."""
        out = np.empty_like(boxes, dtype=np.float64)
        k = self.scale_to_m
        for i, (j, s) in enumerate(zip(self.axis_perm, self.axis_sign)):
            lo, hi = boxes[..., 2 * j], boxes[..., 2 * j + 1]
            if s > 0:
                out[..., 2 * i], out[..., 2 * i + 1] = k * lo, k * hi
            else:  # a negated axis swaps the extents
                out[..., 2 * i], out[..., 2 * i + 1] = -k * hi, -k * lo
        return out

    def boxes_from_canonical(self, boxes: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`boxes_to_canonical` (back to the file's unit and axes)."""
        out = np.empty_like(boxes, dtype=np.float64)
        k = 1.0 / self.scale_to_m
        for i, (j, s) in enumerate(zip(self.axis_perm, self.axis_sign)):
            lo, hi = boxes[..., 2 * i], boxes[..., 2 * i + 1]
            if s > 0:
                out[..., 2 * j], out[..., 2 * j + 1] = k * lo, k * hi
            else:
                out[..., 2 * j], out[..., 2 * j + 1] = -k * hi, -k * lo
        return out

    def relation_map(self) -> np.ndarray:
        """(16,) int: relation id in the file's frame -> id of the same fact, canonical frame."""
        table = np.arange(len(RELATIONS))
        names = "xyz"
        for i, (j, s) in enumerate(zip(self.axis_perm, self.axis_sign)):
            lo_f, hi_f = AXIS_RELATION_PAIRS[names[j]]
            lo_c, hi_c = AXIS_RELATION_PAIRS[names[i]]
            if s < 0:
                lo_c, hi_c = hi_c, lo_c
            table[RELATION_ID[lo_f]] = RELATION_ID[lo_c]
            table[RELATION_ID[hi_f]] = RELATION_ID[hi_c]
        return table

    def conversion(self) -> dict[str, object]:
        """The unit and axis conversion as recorded in the manifest."""
        return {
            "unit": self.unit,
            "scale_to_m": self.scale_to_m,
            "axes": self.axes_matrix().astype(int).tolist(),
            "relation_map": {
                RELATIONS[a]: RELATIONS[b] for a, b in enumerate(self.relation_map()) if a != b
            },
        }


KIT = SourceProfile(
    name="kit",
    description="KIT Bimanual Actions release (and the toolkit's synthetic recordings)",
    unit="mm",
    class_index="detector",
    gt_format="kit",
    past_box="the box about 333 ms earlier (KIT averaged boxes over that window)",
    root_patterns=(r"^bimacs_",),
)

ZED = SourceProfile(
    name="zed",
    description="recorded variant, ZED RGB-D camera (camera frame x right, y down, z forward)",
    unit="m",
    axis_sign=(1, -1, -1),  # y down, z away from the camera -> y up, z towards it
    class_aliases={"bottel": "bottle"},
    class_index="documented",
    gt_format="objects",
    past_box="the previous frame",
    root_patterns=(r"^zed_",),
)

OPTITRACK = SourceProfile(
    name="optitrack",
    description=(
        "recorded variant, OptiTrack motion capture (world frame y up; the demonstrator faces -z, "
        "right hand at larger x, so x and z are negated to match the camera convention)"
    ),
    unit="mm",
    axis_sign=(-1, 1, -1),
    class_index="detector",
    gt_format="objects",
    past_box="the previous frame",
    root_patterns=(r"^optitrack_",),
)

PROFILES: dict[str, SourceProfile] = {p.name: p for p in (KIT, ZED, OPTITRACK)}

_SUBJECT = re.compile(r"^subject_?\d+$")
_TAKE = re.compile(r"^take_?\d+$")


@lru_cache(maxsize=4096)
def canonical_subject(folder: str, profile: str = "kit") -> str | None:
    """``subject0`` and ``subject_0`` -> ``subject_0`` (the declared alias), ``subject_01`` stays
    itself; ``None`` for a non-subject folder."""
    return PROFILES[profile].folder_name(folder) if _SUBJECT.match(folder) else None


@lru_cache(maxsize=4096)
def canonical_take(name: str, profile: str = "kit") -> str | None:
    """The take folder's name (exact: ``take_00`` is not ``take_0``); ``None`` for another."""
    return PROFILES[profile].folder_name(name) if _TAKE.match(name) else None


def detect_profile(folder_names: list[str]) -> SourceProfile | None:
    """The profile whose root pattern matches one of a source's top folder names, if unique."""
    hits = {
        p.name
        for p in PROFILES.values()
        for name in folder_names
        for pat in p.root_patterns
        if re.search(pat, name)
    }
    return PROFILES[hits.pop()] if len(hits) == 1 else None
