"""Scripted default trajectories: one generator per action, so the bench runs standalone.

A trajectory is a (T, 7) array per frame (30 fps): EE position (3), rotation vector (3), gripper
opening (1). The defaults are the *robot's* style, unlike the human recordings: straight
minimum-jerk segments between waypoints (no arcs), a constant mean speed
(:attr:`MotionParams.speed`), a pre-grasp :attr:`MotionParams.approach_height` above the grip
point, vertical descents and lifts (per action: ``docs/simulation.md``). Rows start one frame
after the current pose, so consecutive primitives join without a duplicate frame. Only the loop
over a primitive's few waypoints is Python; every segment is vectorised.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from bimacs_pipeline.synth import min_jerk  # (n,) phases at 1/n .. 1, the start excluded
from bimacs_pipeline.vocab import ACTION_ID, ACTIONS
from tabletop_sim.params import CARRY_ROTATION, POUR_INTO, STIR_IN, MotionParams
from tabletop_sim.world import (
    HandLike,
    InvalidActionError,
    TabletopState,
    action_index,
    hand_index,
    rotation,
)


class PrimitiveError(InvalidActionError):
    """The default generator cannot script this primitive in this state."""


class Path:
    """A trajectory under construction: appends segments to the last row."""

    def __init__(self, start7: np.ndarray, params: MotionParams, fps: float) -> None:
        self.rows: list[np.ndarray] = []
        self.last = np.asarray(start7, dtype=np.float64).copy()
        self.p, self.fps = params, fps

    def to(self, pos: np.ndarray | None = None, rot: np.ndarray | None = None,
           grip: float | None = None, duration: float | None = None) -> Path:  # fmt: skip
        """A minimum-jerk segment to the given position / rotation vector / gripper value."""
        p0, r0, g0 = self.last[:3], self.last[3:6], self.last[6]
        p1 = p0 if pos is None else np.asarray(pos, dtype=np.float64)
        r1 = r0 if rot is None else np.asarray(rot, dtype=np.float64)
        g1 = g0 if grip is None else float(grip)
        ends = Rotation.from_rotvec(np.stack([r0, r1]))
        angle = float((ends[0].inv() * ends[1]).magnitude())
        if duration is None:
            dist = float(np.linalg.norm(p1 - p0))
            duration = max(self.p.min_segment, dist / self.p.speed, angle / self.p.angular_speed)
        n = max(1, round(duration * self.fps))
        s = min_jerk(n)
        seg = np.empty((n, 7))
        seg[:, :3] = p0 + s[:, None] * (p1 - p0)
        seg[:, 3:6] = Slerp([0.0, 1.0], ends)(s).as_rotvec() if angle > 1e-9 else r1
        seg[:, 6] = g0 + s * (g1 - g0)
        return self._push(seg)

    def stay(self, seconds: float, offsets: np.ndarray | None = None) -> Path:
        """Stand still for ``seconds`` (plus per-frame position ``offsets`` (n, 3))."""
        n = max(1, round(seconds * self.fps))
        seg = np.repeat(self.last[None], n, axis=0)
        if offsets is not None:
            seg[:, :3] += offsets[:n]
        return self._push(seg)

    def _push(self, seg: np.ndarray) -> Path:
        self.rows.append(seg)
        self.last = seg[-1].copy()
        return self

    def array(self) -> np.ndarray:
        return np.concatenate(self.rows) if self.rows else np.empty((0, 7))


def _held_geometry(state: TabletopState, hand: int) -> tuple[str, np.ndarray, np.ndarray]:
    """(object, centre minus EE position, extents) of what ``hand`` holds now."""
    arm = state.arms[hand]
    if arm.held is None:
        raise PrimitiveError(f"{arm.instance} holds nothing")
    o = state.objects[arm.held]
    return arm.held, o.centre - arm.position, o.extents()


def _receptacle(state: TabletopState, target: str | None, kinds: frozenset[str]) -> np.ndarray:
    if target is None or target not in state.objects or state.objects[target].cls not in kinds:
        raise PrimitiveError(f"target {target!r} is not one of {sorted(kinds)}")
    return state.objects[target].box()


def _object(state: TabletopState, target: str | None) -> str:
    if target is None or not state.graspable(target):
        raise PrimitiveError(f"target {target!r} is not a graspable object")
    return target


def _approach(state: TabletopState, h: int, target: str | None, path: Path) -> None:
    path.to(state.pregrasp_point(_object(state, target), h), np.zeros(3), 1.0)


def _lift(state: TabletopState, h: int, target: str | None, path: Path) -> None:
    o = state.objects[_object(state, target)]
    grip = state.grip_point(o.name, h)
    path.to(grip, np.zeros(3), 1.0).to(grip=0.0, duration=path.p.grasp_s)
    carry = np.asarray(CARRY_ROTATION.get(o.cls, (0.0, 0.0, 0.0)))
    R = rotation(carry)
    off = o.centre - grip
    ext0, ext1 = o.extents(), np.abs(R @ o.rotation()) @ o.size
    bottom0, bottom1 = off[1] - ext0[1] / 2, (R @ off)[1] - ext1[1] / 2
    up = np.array([0.0, path.p.lift_height, 0.0])
    path.to(grip + up)  # straight up, then turn into the carry orientation (if any)
    if np.any(carry):
        path.to(grip + up + np.array([0.0, bottom0 - bottom1, 0.0]), carry)


def _place(state: TabletopState, h: int, target: str | None, path: Path) -> None:
    held, _, _ = _held_geometry(state, h)
    if target is not None and target != held:
        raise PrimitiveError(f"place targets the held object {held!r}, not {target!r}")
    g, o = state.arms[h].grasp, state.objects[held]
    assert g is not None
    dest = np.array(state.destinations.get(held, o.home), dtype=np.float64)
    support = state.support_y(dest[0], dest[2])
    dest[1] = support + o.size[1] / 2
    R_f = g.obj_rot.T @ g.ee_rot  # the EE rotation that turns the object back to rest
    p_f = dest - g.obj_rot.T @ g.offset
    box = state.container_at(dest[0], dest[2])
    top = support if box is None else float(box.box()[3])  # what the object must clear
    carry_y = max(state.arms[h].position[1], p_f[1] + top - support + path.p.carry_clearance)
    cur = state.arms[h].position
    if carry_y > cur[1] + 1e-3:
        path.to(np.array([cur[0], carry_y, cur[2]]))
    rv = Rotation.from_matrix(R_f).as_rotvec()
    path.to(np.array([p_f[0], carry_y, p_f[2]]), rv).to(p_f)
    path.to(grip=1.0, duration=path.p.grasp_s).to(p_f + np.array([0, path.p.approach_height, 0]))


def _retreat(state: TabletopState, h: int, target: str | None, path: Path) -> None:
    rest = state.arms[h].rest7()
    path.to(rest[:3], rest[3:6], 1.0)


def _hold(state: TabletopState, h: int, target: str | None, path: Path) -> None:
    path.to(state.grip_point(_object(state, target), h), np.zeros(3)).stay(path.p.hold_s)


def _idle(state: TabletopState, h: int, target: str | None, path: Path) -> None:
    path.stay(path.p.idle_s)


def _stir(state: TabletopState, h: int, target: str | None, path: Path) -> None:
    b = _receptacle(state, target, STIR_IN)
    _, rel, ext = _held_geometry(state, h)
    low = rel[1] - ext[1] / 2  # tool bottom relative to the EE
    x, z = 0.5 * (b[0] + b[1]) - rel[0], 0.5 * (b[4] + b[5]) - rel[2]
    above = np.array([x, b[3] + 0.05 - low, z])
    path.to(above).to(np.array([x, b[2] + 0.02 - low, z]))
    p = path.p
    n = max(1, round(p.stir_s * path.fps))
    t = np.arange(1, n + 1) / path.fps
    env = np.clip(np.minimum(t, t[-1] - t + 1 / path.fps) / 0.5, 0.0, 1.0)
    w = 2 * np.pi * p.stir_hz * t
    circle = p.stir_radius * env[:, None] * np.stack([np.cos(w), np.zeros(n), np.sin(w)], 1)
    path.stay(p.stir_s, circle).to(above)


def _pour(state: TabletopState, h: int, target: str | None, path: Path) -> None:
    b = _receptacle(state, target, POUR_INTO)
    _, rel, ext = _held_geometry(state, h)
    side = state.robot.arm(h).side
    w, cx, cz = b[1] - b[0], 0.5 * (b[0] + b[1]), 0.5 * (b[4] + b[5])
    upright = path.last[3:6].copy()
    tilt = Rotation.from_rotvec([0.0, 0.0, side * path.p.pour_angle]) * Rotation.from_rotvec(
        upright
    )
    beside = np.array([cx + side * (w / 2 + 0.06), b[3] + 0.02 - (rel[1] - ext[1] / 2), cz])
    mouth = np.array([cx + side * w / 4, b[3] + path.p.pour_height, cz])
    path.to(beside).to(mouth, tilt.as_rotvec()).stay(path.p.pour_s).to(beside, upright)


_GENERATORS: dict[int, Callable[[TabletopState, int, str | None, Path], None]] = {
    ACTION_ID["idle"]: _idle,
    ACTION_ID["approach"]: _approach,
    ACTION_ID["retreat"]: _retreat,
    ACTION_ID["lift"]: _lift,
    ACTION_ID["place"]: _place,
    ACTION_ID["hold"]: _hold,
    ACTION_ID["pour"]: _pour,
    ACTION_ID["stir"]: _stir,
}
#: Actions the robot has a primitive for (the default primitive library).
PRIMITIVE_LIBRARY: frozenset[int] = frozenset(_GENERATORS)


def default_trajectory(state: TabletopState, hand: HandLike, action: int | str,
                       target: str | None, params: MotionParams | None = None
                       ) -> np.ndarray:  # fmt: skip
    """(T, 7) scripted trajectory of ``action`` on ``target`` from the arm's current pose.

    Raises :class:`PrimitiveError` when the action has no scripted primitive or cannot be
    scripted in this state (placing with an empty hand, stirring in a cup, ...)."""
    h = hand_index(hand)
    a = action_index(action)
    if a not in _GENERATORS:
        raise PrimitiveError(f"no primitive for {ACTIONS[a]!r}")
    path = Path(state.arms[h].state7(), params or state.motion, state.fps)
    _GENERATORS[a](state, h, target, path)
    return path.array()
