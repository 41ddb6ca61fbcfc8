"""The vocabularies: actions, objects, relations and tasks.

This module is the single source of truth for every id the toolkit writes or reads. The KIT
Bimanual Actions ids come first and keep their documented values
(``../shared/docs/bimacs-formats.md``); the toolkit's own extensions (the ``box`` object and the
synthetic ``clear_up`` task) are appended after them so that a KIT id never changes meaning.

Class names in the wild are spelled many ways (``bottel``, ``left hand``, ``LeftHand``,
``cuttingboard``, ``woodenwedge``, ``harddrive``); :func:`canonical_object` maps every spelling a
source profile admits onto one canonical snake_case name.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from bimacs_pipeline.errors import UnknownNameError

#: Actions, indexed by the KIT action id.
ACTIONS: tuple[str, ...] = (
    "idle", "approach", "retreat", "lift", "place", "hold", "pour", "cut", "hammer", "saw",
    "stir", "screw", "drink", "wipe",
)  # fmt: skip

#: Objects, indexed by the documented KIT object id; ``box`` (16) is the toolkit's extension.
OBJECTS: tuple[str, ...] = (
    "bowl", "knife", "screwdriver", "cutting_board", "whisk", "hammer", "bottle", "cup",
    "banana", "cereals", "sponge", "wood", "saw", "hard_drive", "left_hand", "right_hand",
    "box",
)  # fmt: skip

#: Number of objects in the KIT release vocabulary (ids 0..15).
N_KIT_OBJECTS = 16

#: Relations, indexed by relation id. ``temporal`` (15) is graph-only and never in the files.
RELATIONS: tuple[str, ...] = (
    "contact", "above", "below", "left of", "right of", "behind of", "in front of", "inside",
    "surround", "moving together", "halting together", "fixed moving together", "getting close",
    "moving apart", "stable", "temporal",
)  # fmt: skip

#: Tasks, indexed by task id: the nine KIT tasks, then the synthetic clearing task.
TASKS: tuple[str, ...] = (
    "task_1_k_cooking", "task_2_k_cooking_with_bowls", "task_3_k_pouring", "task_4_k_wiping",
    "task_5_k_cereals", "task_6_w_hard_drive", "task_7_w_free_hard_drive", "task_8_w_hammering",
    "task_9_w_sawing", "task_10_s_clear_up",
)  # fmt: skip

HANDS: tuple[str, ...] = ("left_hand", "right_hand")
#: Ground-truth keys per hand, in the order of :data:`HANDS`.
GT_HAND_KEYS: tuple[str, ...] = ("left_hand", "right_hand")

ACTION_ID: dict[str, int] = {name: i for i, name in enumerate(ACTIONS)}
OBJECT_ID: dict[str, int] = {name: i for i, name in enumerate(OBJECTS)}
RELATION_ID: dict[str, int] = {name: i for i, name in enumerate(RELATIONS)}
TASK_ID: dict[str, int] = {name: i for i, name in enumerate(TASKS)}

#: Relations whose meaning flips when an axis is negated: (relation, its mirror), per axis.
AXIS_RELATION_PAIRS: dict[str, tuple[str, str]] = {
    "x": ("left of", "right of"),
    "y": ("below", "above"),
    "z": ("behind of", "in front of"),
}

#: Spellings seen in the sources, after :func:`_squash`, mapped to canonical object names.
_OBJECT_ALIASES: dict[str, str] = {
    "bottel": "bottle",
    "cuttingboard": "cutting_board",
    "woodenwedge": "wood",
    "wedge": "wood",
    "harddrive": "hard_drive",
    "lefthand": "left_hand",
    "righthand": "right_hand",
}
_OBJECT_ALIASES.update({name.replace("_", ""): name for name in OBJECTS})


def _squash(name: str) -> str:
    return re.sub(r"[\s_\-]+", "", name.strip().lower())


def canonical_object(class_name: str) -> str | None:
    """Canonical object name for any admitted spelling, or ``None`` if the name is unknown."""
    return _OBJECT_ALIASES.get(_squash(class_name))


def task_short_name(task: str) -> str:
    """``task_1_k_cooking`` -> ``cooking``; names without the KIT prefix are returned as is."""
    m = re.fullmatch(r"task_\d+_[a-z]_(.+)", task)
    return m.group(1) if m else task


def resolve_task(name: str) -> str:
    """Full task name from a full or short name (``cooking`` -> ``task_1_k_cooking``)."""
    if name in TASK_ID:
        return name
    for task in TASKS:
        if task_short_name(task) == name:
            return task
    known = ", ".join(task_short_name(t) for t in TASKS)
    raise UnknownNameError(f"unknown task {name!r}; known: {known}")


@dataclass(frozen=True)
class Vocabulary:
    """The vocabularies as one value, as stored in shard and checkpoint metadata."""

    actions: tuple[str, ...] = ACTIONS
    objects: tuple[str, ...] = OBJECTS
    relations: tuple[str, ...] = RELATIONS
    tasks: tuple[str, ...] = TASKS

    def to_dict(self) -> dict[str, list[str]]:
        return {k: list(v) for k, v in self.__dict__.items()}

    @classmethod
    def from_dict(cls, d: dict[str, list[str]]) -> Vocabulary:
        return cls(**{k: tuple(v) for k, v in d.items()})

    def mismatch(self, other: Vocabulary) -> list[str]:
        """Human-readable differences to ``other`` (empty when identical)."""
        out = []
        for key in ("actions", "objects", "relations", "tasks"):
            a, b = getattr(self, key), getattr(other, key)
            if a != b:
                i = next((i for i, (x, y) in enumerate(zip(a, b)) if x != y), min(len(a), len(b)))
                out.append(f"{key}: {len(a)} entries vs {len(b)}; first difference at index {i}")
        return out


DEFAULT_VOCABULARY = Vocabulary()
