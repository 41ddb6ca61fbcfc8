"""The world state of the kinematic test bench: two arms, the objects and the table.

A :class:`TabletopState` is what a camera-derived frame would show plus what the robot knows
about itself: per arm the end-effector pose (position + rotation vector, 6D), the gripper
opening in [0, 1] (1 = open), the grasped object and the object the hand is at; per object its
class, instance name, size and pose. :meth:`TabletopState.boxes` gives the (N, 6) canonical boxes
of all objects and both hands in the node order of an ingested take (object id, then instance
number), so a simulated frame looks exactly like a camera-derived one.

Objects are oriented boxes: ``size`` are the extents in the object's rest orientation, the box
reported is the axis-aligned box of the rotated object (``|R| @ size``), as a tracker would.
"""

from __future__ import annotations

import copy
import re
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from bimacs_pipeline.synth import KINDS_BY_NAME
from bimacs_pipeline.vocab import ACTION_ID, ACTIONS, HANDS, OBJECT_ID
from tabletop_sim.params import (
    BOX_FLOOR,
    FIXED_CLASSES,
    FPS,
    GRIP_OVERLAP,
    HAND_EXTENTS,
    MOTION,
    RIM_GRASP_CLASSES,
    RIM_INSET,
    ROBOT,
    TABLE_Y,
    ArmParams,
    MotionParams,
    RobotParams,
)

#: Object sizes (m) by canonical class name, from the synthetic generator's catalogue.
OBJECT_SIZES: dict[str, tuple[float, float, float]] = {
    name: tuple(v / 1000.0 for v in k.rest) for name, k in KINDS_BY_NAME.items()
}
HandLike = int | str


class InvalidActionError(ValueError):
    """A command the simulation cannot run: unknown hand, action or target, a busy arm, a
    trajectory that is not a finite (T, 7) array, or a primitive that cannot be scripted."""


def hand_index(hand: HandLike) -> int:
    """0 / ``"left_hand"`` / ``"left"`` -> 0, 1 / ``"right_hand"`` / ``"right"`` -> 1."""
    if isinstance(hand, (int, np.integer)):
        if hand not in (0, 1):
            raise InvalidActionError(f"hand index must be 0 (left) or 1 (right), got {hand}")
        return int(hand)
    name = hand if hand.endswith("_hand") else f"{hand}_hand"
    if name not in HANDS:
        raise InvalidActionError(f"unknown hand {hand!r}; expected one of {HANDS}")
    return HANDS.index(name)


def action_index(action: int | str) -> int:
    """Vocabulary action id of an id or a name (``"approach"``)."""
    if isinstance(action, str):
        if action not in ACTION_ID:
            raise InvalidActionError(f"unknown action {action!r}; expected one of {ACTIONS}")
        return ACTION_ID[action]
    if not 0 <= int(action) < len(ACTIONS):
        raise InvalidActionError(f"action id must lie in [0, {len(ACTIONS)}), got {action}")
    return int(action)


def as_trajectory(trajectory: np.ndarray) -> np.ndarray:
    """A (T, 7) float64 copy of ``trajectory``; :class:`InvalidActionError` unless it is finite with
    T >= 1 rows of EE position, rotation vector and gripper opening."""
    traj = np.array(trajectory, dtype=np.float64)
    if traj.ndim != 2 or traj.shape[1] != 7 or len(traj) == 0 or not np.isfinite(traj).all():
        shape = traj.shape
        raise InvalidActionError(f"trajectory: expected a finite (T >= 1, 7) array, got {shape}")
    return traj


def rotation(rotvec: np.ndarray) -> np.ndarray:
    """(..., 3) rotation vectors -> (..., 3, 3) matrices."""
    rv = np.asarray(rotvec, dtype=np.float64)
    return Rotation.from_rotvec(rv.reshape(-1, 3)).as_matrix().reshape(*rv.shape[:-1], 3, 3)


def to_boxes(centres: np.ndarray, extents: np.ndarray) -> np.ndarray:
    """(..., 3) centres and extents -> (..., 6) boxes ``[x0, x1, y0, y1, z0, z1]``."""
    c, e = np.broadcast_arrays(np.asarray(centres, float), np.asarray(extents, float))
    out = np.empty((*c.shape[:-1], 6))
    out[..., 0::2], out[..., 1::2] = c - e / 2, c + e / 2
    return out


@dataclass
class Grasp:
    """A rigid grasp: the object follows the EE with the transform frozen at the grasp."""

    obj: str
    offset: np.ndarray  # (3,) object centre minus EE position at the grasp, world frame
    ee_rot: np.ndarray  # (3, 3) EE rotation at the grasp
    obj_rot: np.ndarray  # (3, 3) object rotation at the grasp


@dataclass
class Motion:
    """A primitive in progress on one arm."""

    action: int
    target: str | None
    trajectory: np.ndarray  # (T, 7): position, rotation vector, gripper
    start_frame: int
    cursor: int = 0  # rows already executed
    count: int = 0  # frames in which the action's effect condition held (stir, pour, hold)

    @property
    def remaining(self) -> int:
        return self.trajectory.shape[0] - self.cursor


@dataclass
class Arm:
    """One arm: EE pose, gripper and what the hand is doing."""

    hand: int  # 0 left, 1 right
    instance: str  # node name of the hand, e.g. ``left_hand_1``
    params: ArmParams
    pose: np.ndarray  # (6,) position + rotation vector
    gripper: float = 1.0  # 0 closed .. 1 open
    grasp: Grasp | None = None
    contact: str | None = None  # the object the hand is at (approached, held or grasped)
    last_action: int = ACTION_ID["idle"]  # last finished non-idle action
    last_target: str | None = None
    motion: Motion | None = None

    @property
    def held(self) -> str | None:
        return None if self.grasp is None else self.grasp.obj

    @property
    def position(self) -> np.ndarray:
        return self.pose[:3]

    def state7(self) -> np.ndarray:
        """(7,) pose + gripper, the row format of a trajectory."""
        return np.append(self.pose, self.gripper)

    def rest7(self) -> np.ndarray:
        """(7,) rest pose: rest position, rotation 0, gripper open."""
        return np.array([*self.params.rest, 0.0, 0.0, 0.0, 1.0])


@dataclass
class SimObject:
    """An object: class, instance name, size in its rest orientation and its pose."""

    name: str
    cls: str
    size: np.ndarray  # (3,)
    centre: np.ndarray  # (3,)
    rotvec: np.ndarray = field(default_factory=lambda: np.zeros(3))
    home: np.ndarray = field(default_factory=lambda: np.zeros(3))  # centre at the start

    def rotation(self) -> np.ndarray:
        return rotation(self.rotvec)

    def extents(self) -> np.ndarray:
        return np.abs(self.rotation()) @ self.size

    def box(self) -> np.ndarray:
        return to_boxes(self.centre, self.extents())


def _number(name: str) -> int:
    m = re.search(r"_(\d+)$", name)
    return int(m.group(1)) if m else 0


@dataclass
class TabletopState:
    """The whole scene. ``arms`` are in :data:`vocab.HANDS` order (left, right)."""

    task: str
    arms: list[Arm]
    objects: dict[str, SimObject]
    robot: RobotParams = ROBOT
    motion: MotionParams = MOTION
    table_y: float = TABLE_Y
    destinations: dict[str, np.ndarray] = field(default_factory=dict)  # place: object centre
    roles: dict[str, str] = field(default_factory=dict)  # task role -> instance
    fps: float = FPS
    frame: int = 0
    events: set[tuple[str, ...]] = field(default_factory=set)  # ("stirred", tool, bowl), ...

    @property
    def instances(self) -> list[str]:
        """Node names in ingest order: object id, then instance number (hands included)."""
        names = [*self.objects, *(a.instance for a in self.arms)]
        return sorted(names, key=lambda n: (OBJECT_ID[self.cls(n)], _number(n), n))

    def cls(self, name: str) -> str:
        """Class of an object or hand instance."""
        for a in self.arms:
            if a.instance == name:
                return HANDS[a.hand]
        return self.objects[name].cls

    def object_ids(self) -> np.ndarray:
        """(N,) vocabulary object id per node."""
        return np.array([OBJECT_ID[self.cls(n)] for n in self.instances], dtype=np.int64)

    def node_index(self, name: str | None) -> int:
        """Index of ``name`` in :attr:`instances` (-1 for None)."""
        return -1 if name is None else self.instances.index(name)

    def boxes(self) -> np.ndarray:
        """(N, 6) canonical boxes of every node, in :attr:`instances` order."""
        hands = {a.instance: to_boxes(a.position, HAND_EXTENTS) for a in self.arms}
        return np.stack([hands[n] if n in hands else self.objects[n].box() for n in self.instances])

    def copy(self) -> TabletopState:
        """A deep copy (parameters are immutable and shared)."""
        robot, motion = self.robot, self.motion
        out = copy.deepcopy(self)
        out.robot, out.motion = robot, motion
        return out

    def held_by(self, obj: str) -> int | None:
        """Hand index grasping ``obj``, or None."""
        return next((a.hand for a in self.arms if a.held == obj), None)

    def graspable(self, obj: str) -> bool:
        return obj in self.objects and self.objects[obj].cls not in FIXED_CLASSES

    def grip_point(self, obj: str, hand: HandLike) -> np.ndarray:
        """(3,) where the EE grasps ``obj``: on top of it, or for a bowl on its rim on the
        arm's side; the hand's box overlaps the object's by :data:`GRIP_OVERLAP`."""
        o = self.objects[obj]
        box, ext = o.box(), o.extents()
        p = np.array([o.centre[0], box[3] + HAND_EXTENTS[1] / 2 - GRIP_OVERLAP, o.centre[2]])
        if o.cls in RIM_GRASP_CLASSES:
            p[0] += self.robot.arm(hand_index(hand)).side * (ext[0] / 2 - RIM_INSET)
        return p

    def pregrasp_point(self, obj: str, hand: HandLike) -> np.ndarray:
        """(3,) the approach goal: :attr:`MotionParams.approach_height` above the grip point."""
        return self.grip_point(obj, hand) + np.array([0.0, self.motion.approach_height, 0.0])

    def container_at(self, x: float, z: float) -> SimObject | None:
        """The container whose footprint contains (x, z), if any."""
        for c in (o for o in self.objects.values() if o.cls == "box"):
            b = c.box()
            if b[0] < x < b[1] and b[4] < z < b[5]:
                return c
        return None

    def support_y(self, x: float, z: float) -> float:
        """Height an object released at (x, z) comes to rest on: a container's floor when
        (x, z) lies over its footprint, else the table."""
        c = self.container_at(x, z)
        return self.table_y if c is None else float(c.box()[2] + BOX_FLOOR)

    def in_container(self, obj: str) -> bool:
        """``obj`` is not held, its centre lies over a container's footprint and its bottom
        below the container's top."""
        o = self.objects[obj]
        c = None if self.held_by(obj) is not None else self.container_at(o.centre[0], o.centre[2])
        return c is not None and bool(o.box()[2] < c.box()[3])

    def on_table(self, obj: str, tol: float = 0.01) -> bool:
        """``obj`` is not held and rests on the table surface."""
        return self.held_by(obj) is None and abs(self.objects[obj].box()[2] - self.table_y) < tol

    def at_rest(self, hand: HandLike) -> bool:
        """The arm is empty and its EE within :attr:`RobotParams.rest_tol` of its rest."""
        a = self.arms[hand_index(hand)]
        near = np.linalg.norm(a.position - np.asarray(a.params.rest)) <= self.robot.rest_tol
        return a.held is None and bool(near)


def new_state(task: str, objects: list[tuple[str, np.ndarray]],
              robot: RobotParams = ROBOT, motion: MotionParams = MOTION
              ) -> TabletopState:  # fmt: skip
    """A state with both arms at rest and ``objects`` (class, centre) standing upright.

    Instances are numbered per class in the given order (``cup_1``, ``cup_2``); the hands are
    ``left_hand_1`` and ``right_hand_1``."""
    counts: dict[str, int] = {}
    objs: dict[str, SimObject] = {}
    for cls, centre in objects:
        if cls not in OBJECT_SIZES or cls in ("left_hand", "right_hand"):
            raise ValueError(f"unknown object class {cls!r}")
        counts[cls] = counts.get(cls, 0) + 1
        name = f"{cls}_{counts[cls]}"
        c = np.asarray(centre, dtype=np.float64).copy()
        objs[name] = SimObject(name, cls, np.array(OBJECT_SIZES[cls]), c, home=c.copy())
    arms = [
        Arm(h, f"{HANDS[h]}_1", robot.arm(h), np.array([*robot.arm(h).rest, 0.0, 0.0, 0.0]))
        for h in (0, 1)
    ]
    return TabletopState(task, arms, objs, robot, motion)


def standing(cls: str, x: float, z: float, floor: float = TABLE_Y) -> np.ndarray:
    """(3,) centre of an upright ``cls`` standing on the plane ``y = floor`` at (x, z)."""
    return np.array([x, floor + OBJECT_SIZES[cls][1] / 2, z])
