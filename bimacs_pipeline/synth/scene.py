"""Scenes: which objects stand where on the table at the start of a take.

Coordinates are KIT camera coordinates in millimetres: x to the right of the image, y up, z
negative going away from the camera. The camera looks across the table at the demonstrator, who
faces it: the table surface is the plane ``y = TABLE_Y``, the objects stand between
``z = -1400`` (near the demonstrator) and ``z = -940`` (near the camera), and the demonstrator's
right hand rests at negative x, the left hand at positive x.

Instance names follow the tracker convention of the release (class + ``_`` + number); numbers
are a random permutation of 1..N per take, so they are unique within a take but carry no meaning.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from bimacs_pipeline.synth.catalogue import CLEAR_UP_CLASSES, HAND_KINDS, KINDS, ObjectKind
from bimacs_pipeline.synth.style import SubjectStyle

#: Height of the table surface (mm).
TABLE_Y = -800.0
#: Where objects may stand (mm): x range and z range of the free table area.
TABLE_X = (-460.0, 460.0)
TABLE_Z = (-1400.0, -930.0)
#: Height of a resting hand's centre above the table surface (mm).
HAND_REST_LIFT = 70.0

LEFT, RIGHT = 0, 1  # hand indices, in the order of vocab.HANDS


@dataclass
class Scene:
    """Objects of one take. Indices 0 and 1 are the left and right hand."""

    kinds: list[ObjectKind]
    instance_names: list[str]
    rest: np.ndarray  # (N, 3) centres at the start of the take (hands: rest poses), mm
    roles: dict[str, int] = field(default_factory=dict)  # "bowl"/"whisk"/"bottle"/"box" -> index
    to_clear: list[int] = field(default_factory=list)  # clear-up: objects that go into the box

    @property
    def n(self) -> int:
        return len(self.kinds)

    def rest_ext(self) -> np.ndarray:
        """(N, 3) extents at rest."""
        return np.array([k.rest for k in self.kinds], dtype=np.float64)


def hand_rest(style: SubjectStyle) -> np.ndarray:
    """(2, 3) rest poses of the left and right hand, near the demonstrator's edge of the table."""
    y = TABLE_Y + HAND_REST_LIFT
    return np.array([[style.rest_x_mm, y, style.rest_z_mm], [-style.rest_x_mm, y, style.rest_z_mm]])


def on_table(kind: ObjectKind, x: float, z: float, floor: float = TABLE_Y) -> np.ndarray:
    """Centre of ``kind`` standing on the plane ``y = floor`` at (x, z)."""
    return np.array([x, floor + kind.rest[1] / 2, z])


def _build(
    rng: np.random.Generator,
    style: SubjectStyle,
    kinds: list[ObjectKind],
    centres: list[np.ndarray],
) -> Scene:
    all_kinds = [*HAND_KINDS, *kinds]
    numbers = rng.permutation(len(all_kinds)) + 1
    names = [f"{k.class_name}_{int(i)}" for k, i in zip(all_kinds, numbers, strict=True)]
    rest = np.concatenate([hand_rest(style), np.array(centres).reshape(-1, 3)])
    return Scene(all_kinds, names, rest)


def cooking_scene(rng: np.random.Generator, style: SubjectStyle) -> Scene:
    """Bowl in the middle, whisk on the right hand's side, bottle on the left hand's side, and
    for cluttered subjects a cup and a cereals box near the camera that the hands never reach."""
    kinds = [KINDS["bowl"], KINDS["whisk"], KINDS["bottle"]]
    z = np.clip(rng.normal([-1190.0, -1190.0, -1170.0], [35.0, 45.0, 45.0]), -1270.0, -1120.0)
    x = np.clip(rng.normal([0.0, -265.0, 270.0], [35.0, 30.0, 30.0]), -330.0, 330.0)
    centres = [on_table(k, float(xi), float(zi)) for k, xi, zi in zip(kinds, x, z, strict=True)]
    if style.clutter:  # in front of the action, at least 50 mm from any hand path
        kinds += [KINDS["cup"], KINDS["cereals"]]
        centres += [
            on_table(kinds[3], rng.normal(-360.0, 20.0), rng.normal(-960.0, 8.0)),
            on_table(kinds[4], rng.normal(375.0, 20.0), rng.normal(-970.0, 8.0)),
        ]
    scene = _build(rng, style, kinds, centres)
    scene.roles = {"bowl": 2, "whisk": 3, "bottle": 4}
    return scene


def _free(
    x: float,
    z: float,
    kind: ObjectKind,
    placed: list[tuple[float, float, ObjectKind]],
    margin: float,
) -> bool:
    for px, pz, pk in placed:
        if (
            abs(x - px) < (kind.rest[0] + pk.rest[0]) / 2 + margin
            and abs(z - pz) < (kind.rest[2] + pk.rest[2]) / 2 + margin
        ):
            return False
    return True


def clear_up_scene(rng: np.random.Generator, style: SubjectStyle) -> Scene:
    """A box on the camera's side of the table and 2-5 distinct objects scattered over the
    table, none overlapping another or the box.

    Placement is rejection sampling with a 30 mm margin between footprints, retried as a whole
    until every object fits (after 50 layouts the last one is kept, objects that did not fit
    left out; never seen with at most five objects)."""
    box = KINDS["box"]
    bx, bz = rng.uniform(-160.0, 160.0), rng.uniform(-1060.0, -1035.0)
    n = int(rng.integers(2, 6))
    classes = rng.choice(len(CLEAR_UP_CLASSES), size=n, replace=False)
    placed: list[tuple[float, float, ObjectKind]] = []
    for _ in range(50):  # whole layouts, until one fits every object
        placed = [(bx, bz, box)]
        for c in classes:
            kind = KINDS[CLEAR_UP_CLASSES[int(c)]]
            hx, hz = kind.rest[0] / 2, kind.rest[2] / 2
            for _ in range(100):
                x = rng.uniform(TABLE_X[0] + hx, TABLE_X[1] - hx)
                z = rng.uniform(TABLE_Z[0] + hz, TABLE_Z[1] - hz)
                if _free(x, z, kind, placed, 30.0):
                    placed.append((x, z, kind))
                    break
        if len(placed) == n + 1:
            break
    kinds = [k for _, _, k in placed]  # the box first
    centres = [on_table(k, x, z) for x, z, k in placed]
    scene = _build(rng, style, kinds, centres)
    scene.roles = {"box": 2}
    scene.to_clear = list(range(3, scene.n))
    return scene


#: The style a scene without a demonstrator is drawn with (a robot's table): the scene functions
#: read only ``clutter`` and the hands' rest poses from a style.
_NEUTRAL = SubjectStyle(
    subject=1, speed=1.0, amplitude=1.0, noise_mm=0.0, tremor_mm=0.0, stir_hz=1.0,
    right_bias_mm=0.0, clutter=False, rest_x_mm=260.0, rest_z_mm=-1420.0,
)  # fmt: skip


def draw_scene(task: str, rng: np.random.Generator, clutter: bool = False) -> Scene:
    """A scene of ``task`` (``task_1_k_cooking`` or ``task_10_s_clear_up``) by the placement
    rules of the human takes, for a table without a demonstrator (e.g. the robot's).

    Draws from ``rng`` exactly as :func:`cooking_scene` / :func:`clear_up_scene` do; ``clutter``
    adds the cooking task's untouched cup and cereals. The hands (indices 0 and 1) rest at a
    neutral pose; the objects follow in placement order."""
    style = replace(_NEUTRAL, clutter=clutter)
    if task == "task_1_k_cooking":
        return cooking_scene(rng, style)
    if task == "task_10_s_clear_up":
        return clear_up_scene(rng, style)
    raise ValueError(f"no scene for task {task!r}")
