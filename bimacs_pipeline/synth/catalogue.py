"""The object catalogue: KIT class names, detector class indices, colours and sizes.

Every object the generator can place is one :class:`ObjectKind`. The ``class_name`` is KIT's
spelling (``cuttingboard``, ``LeftHand``); the canonical toolkit name and the documented object id
come from :mod:`bimacs_pipeline.vocab`, never from this file.

``class_index`` is *detector style*, as in the KIT release and the OptiTrack variant: both hands
share index 0, then bowl 1, ..., whisk 5, bottle 7, cup 9, banana 10, cereals 11 (the values the
format notes confirm); the remaining indices are invented but fixed, and the toolkit's ``box``
extension takes 15. Readers must map objects by ``class_name``; the index is informational.

Sizes are axis-aligned extents in millimetres along the camera axes (x right, y up, z towards the
camera): ``rest`` while the object lies on the table, ``held`` while it is carried (only the whisk
changes orientation: it lies flat and is carried upright).
"""

from __future__ import annotations

from dataclasses import dataclass

from bimacs_pipeline.vocab import OBJECT_ID, canonical_object


@dataclass(frozen=True)
class ObjectKind:
    """One object class as the synthetic detector reports it."""

    class_name: str  # KIT spelling
    class_index: int  # detector-style index
    colour: tuple[int, int, int]  # RGB the detector's visualisation uses
    rest: tuple[float, float, float]  # (x, y, z) extents on the table, mm
    held: tuple[float, float, float]  # extents while carried, mm

    @property
    def name(self) -> str:
        """Canonical toolkit object name (``cuttingboard`` -> ``cutting_board``)."""
        name = canonical_object(self.class_name)
        assert name is not None, self.class_name
        return name

    @property
    def object_id(self) -> int:
        """Documented object id (``vocab.OBJECT_ID``), as in object-labelled ground truth."""
        return OBJECT_ID[self.name]

    @property
    def is_hand(self) -> bool:
        return self.name in ("left_hand", "right_hand")


def _kind(
    name: str,
    index: int,
    colour: tuple[int, int, int],
    rest: tuple[float, float, float],
    held: tuple[float, float, float] | None = None,
) -> ObjectKind:
    return ObjectKind(name, index, colour, rest, held if held is not None else rest)


#: Every class, keyed by KIT class name.
KINDS: dict[str, ObjectKind] = {
    k.class_name: k
    for k in (
        _kind("LeftHand", 0, (199, 7, 247), (90.0, 110.0, 100.0)),
        _kind("RightHand", 0, (199, 7, 247), (90.0, 110.0, 100.0)),
        _kind("bowl", 1, (255, 0, 175), (200.0, 90.0, 200.0)),
        _kind("knife", 2, (0, 133, 255), (200.0, 25.0, 30.0)),
        _kind("screwdriver", 3, (255, 216, 0), (30.0, 30.0, 180.0)),
        _kind("cuttingboard", 4, (153, 102, 51), (350.0, 20.0, 250.0)),
        _kind("whisk", 5, (255, 143, 0), (70.0, 60.0, 260.0), (70.0, 260.0, 70.0)),
        _kind("hammer", 6, (128, 128, 128), (100.0, 35.0, 300.0)),
        _kind("bottle", 7, (207, 255, 0), (75.0, 240.0, 75.0)),
        _kind("harddrive", 8, (0, 255, 255), (100.0, 25.0, 150.0)),
        _kind("cup", 9, (0, 255, 31), (85.0, 100.0, 85.0)),
        _kind("banana", 10, (255, 255, 80), (190.0, 45.0, 70.0)),
        _kind("cereals", 11, (0, 0, 255), (190.0, 280.0, 70.0)),
        _kind("sponge", 12, (255, 60, 60), (100.0, 40.0, 70.0)),
        _kind("woodenwedge", 13, (170, 110, 40), (80.0, 40.0, 120.0)),
        _kind("saw", 14, (90, 0, 160), (120.0, 30.0, 450.0)),
        _kind("box", 15, (140, 90, 20), (300.0, 150.0, 230.0)),
    )
}

#: Every class, keyed by canonical toolkit name (``cutting_board``, ``left_hand``).
KINDS_BY_NAME: dict[str, ObjectKind] = {k.name: k for k in KINDS.values()}

#: Hand kinds in the order of :data:`bimacs_pipeline.vocab.HANDS` (left, right).
HAND_KINDS: tuple[ObjectKind, ObjectKind] = (KINDS["LeftHand"], KINDS["RightHand"])

#: Classes a clear-up take draws its objects from.
CLEAR_UP_CLASSES: tuple[str, ...] = (
    "cup",
    "bowl",
    "sponge",
    "banana",
    "cereals",
    "bottle",
    "knife",
)
