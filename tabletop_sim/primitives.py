"""Executing primitives: the arms follow trajectories, grasped objects follow the hands.

A primitive ``(hand, action, target)`` runs along a (T, 7) trajectory (the conditioned ProMP
mean the planner supplies, or :func:`motion.default_trajectory`), one row per simulation step
(30 fps), one frame of boxes per step. The physics is purely kinematic (``docs/simulation.md``):
a closing gripper near a free object's grip point grasps it rigidly, an opening one drops it
onto its support; stir / pour / hold events count when their condition held long enough; when
a primitive ends, ``last_action`` / ``last_target`` and the hand's ``contact`` are updated.

Both arms can run primitives at once (asynchronous boundaries): :func:`start` a primitive on a
free arm, :func:`advance` until the first running primitive ends (both change the state in
place: the loops of :class:`tabletop_sim.env.TabletopEnv` and :func:`recording.record`).
:func:`execute` is the one-call form on a copy: start one primitive and run until it ends (a
primitive already running on the other arm continues meanwhile; an arm with nothing to do
stands still, labelled idle).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from bimacs_pipeline.vocab import ACTION_ID, OBJECT_ID
from tabletop_sim.motion import default_trajectory
from tabletop_sim.params import (
    HAND_EXTENTS,
    HOLD_MIN_S,
    POUR_MIN_S,
    POUR_MIN_TILT,
    STIR_MIN_S,
)
from tabletop_sim.world import (
    Arm,
    Grasp,
    HandLike,
    InvalidActionError,
    Motion,
    TabletopState,
    action_index,
    as_trajectory,
    hand_index,
    rotation,
    to_boxes,
)

A = ACTION_ID


@dataclass
class Rollout:
    """What a stretch of simulation produced, frame by frame (T frames, N nodes)."""

    boxes: np.ndarray  # (T, N, 6) canonical boxes in state.instances order
    action: np.ndarray  # (T, 2) int64 action id per hand (idle when no primitive runs)
    object_: np.ndarray  # (T, 2) int64 target object id, -1 = none
    target: np.ndarray  # (T, 2) int64 target node index, -1 = none
    ee: np.ndarray  # (T, 2, 7) EE pose + gripper per hand
    finished: list[tuple[int, Motion]] = field(default_factory=list)  # (hand, primitive)
    grasped: list[tuple[int, str, int]] = field(default_factory=list)  # (hand, object, frame)
    released: list[tuple[int, str, int]] = field(default_factory=list)

    @staticmethod
    def concat(parts: list[Rollout], n_nodes: int) -> Rollout:
        if not parts:
            e = np.empty((0, 2), dtype=np.int64)
            return Rollout(np.empty((0, n_nodes, 6)), e, e.copy(), e.copy(), np.empty((0, 2, 7)))
        return Rollout(
            *(np.concatenate([getattr(p, k) for p in parts]) for k in _ARRAYS),
            finished=[f for p in parts for f in p.finished],
            grasped=[g for p in parts for g in p.grasped],
            released=[r for p in parts for r in p.released],
        )


_ARRAYS = ("boxes", "action", "object_", "target", "ee")


def prepare(state: TabletopState, hand: HandLike, action: int | str,
            target: str | None, trajectory: np.ndarray | None = None
            ) -> tuple[int, Motion]:  # fmt: skip
    """Check a command and build its primitive, ``(hand index, motion)``, leaving ``state``
    alone; :class:`InvalidActionError` for an unknown hand, action or target, a busy arm, a bad
    trajectory or (``trajectory=None``) a default that cannot be scripted."""
    h, a = hand_index(hand), action_index(action)
    arm = state.arms[h]
    if arm.motion is not None:
        raise InvalidActionError(f"{arm.instance} is still executing a primitive")
    if target is not None and target not in state.objects:
        raise InvalidActionError(f"unknown target {target!r}")
    if trajectory is None:
        return h, Motion(a, target, default_trajectory(state, h, a, target), state.frame)
    return h, Motion(a, target, as_trajectory(trajectory), state.frame)


def start(state: TabletopState, hand: HandLike, action: int | str, target: str | None,
          trajectory: np.ndarray | None = None) -> None:  # fmt: skip
    """In place: start the primitive on ``hand`` (which must be free); see :func:`prepare`."""
    h, motion = prepare(state, hand, action, target, trajectory)
    state.arms[h].motion = motion


def _contact(state: TabletopState, arm: Arm) -> str | None:
    if arm.held is not None:
        return arm.held
    best, best_d = None, state.robot.at_tol
    for name in state.objects:
        if not state.graspable(name) or state.held_by(name) is not None:
            continue
        d = _segment_distance(
            arm.position, state.objects[name].centre, state.pregrasp_point(name, arm.hand)
        )
        if d <= best_d:
            best, best_d = name, d
    return best


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """Distance of point p to the segment a-b."""
    ab = b - a
    u = float(np.clip(np.dot(p - a, ab) / max(float(np.dot(ab, ab)), 1e-12), 0.0, 1.0))
    return float(np.linalg.norm(p - (a + u * ab)))


def _gripper(state: TabletopState, arm: Arm, row: np.ndarray, out: Rollout, frame: int) -> None:
    """Grasp on a closing, release on an opening gripper at this row."""
    closing, opening = arm.gripper >= 0.5 > row[6], row[6] >= 0.5 > arm.gripper
    if closing and arm.held is None:
        free = [n for n in state.objects if state.graspable(n) and state.held_by(n) is None]
        dist = {n: np.linalg.norm(state.grip_point(n, arm.hand) - row[:3]) for n in free}
        near = sorted((d, n) for n, d in dist.items() if d <= state.robot.grasp_tol)
        if near:
            tgt = arm.motion.target if arm.motion is not None else None
            name = tgt if tgt in [n for _, n in near] else near[0][1]
            o = state.objects[name]
            arm.grasp = Grasp(name, o.centre - row[:3], rotation(row[3:6]), o.rotation())
            out.grasped.append((arm.hand, name, frame))
    elif opening and arm.held is not None:
        o = state.objects[arm.held]
        o.centre[1] += state.support_y(o.centre[0], o.centre[2]) - o.box()[2]
        out.released.append((arm.hand, arm.held, frame))
        arm.grasp = None


def _move(state: TabletopState, arms: list[Arm], m: int) -> Rollout:
    """Advance every arm by ``m`` rows (a free arm stands still); no gripper event inside."""
    names = state.instances
    index = {n: i for i, n in enumerate(names)}
    boxes = np.repeat(state.boxes()[None], m, axis=0)
    ee = np.empty((m, 2, 7))
    labels = np.full((3, m, 2), -1, dtype=np.int64)
    labels[0] = A["idle"]
    tilt: dict[int, np.ndarray] = {}
    for arm in state.arms:
        mo = arm.motion
        poses = (
            mo.trajectory[mo.cursor : mo.cursor + m]
            if mo is not None
            else np.repeat(arm.state7()[None], m, axis=0)
        )
        ee[:, arm.hand] = poses
        boxes[:, index[arm.instance]] = to_boxes(poses[:, :3], HAND_EXTENTS)
        if arm.grasp is not None:
            g, o = arm.grasp, state.objects[arm.grasp.obj]
            rel = rotation(poses[:, 3:6]) @ g.ee_rot.T  # (m, 3, 3)
            centres = poses[:, :3] + rel @ g.offset
            r_obj = rel @ g.obj_rot
            boxes[:, index[o.name]] = to_boxes(centres, np.abs(r_obj) @ o.size)
            o.centre, o.rotvec = centres[-1].copy(), Rotation.from_matrix(r_obj[-1]).as_rotvec()
            tilt[arm.hand] = np.arccos(np.clip(r_obj[:, 1, 1], -1.0, 1.0))
        if mo is not None:
            labels[0, :, arm.hand] = mo.action
            if mo.target is not None:
                labels[1, :, arm.hand] = OBJECT_ID[state.objects[mo.target].cls]
                labels[2, :, arm.hand] = index[mo.target]
    for arm in arms:  # effect conditions on the frames just computed
        mo = arm.motion
        assert mo is not None
        if mo.target is None:
            continue
        tb, p = boxes[:, index[mo.target]], ee[:, arm.hand, :3]
        if mo.action == A["stir"] and arm.held is not None:
            hb = boxes[:, index[arm.held]]
            c = 0.5 * (hb[:, 0::2] + hb[:, 1::2])
            ok = _over(c, tb, 0.0) & (hb[:, 2] < tb[:, 3])
        elif mo.action == A["pour"] and arm.held is not None:
            ok = (tilt[arm.hand] >= POUR_MIN_TILT) & _over(p, tb, 0.03) & (p[:, 1] > tb[:, 3])
        elif mo.action == A["hold"] and arm.held is None:
            grip = state.grip_point(mo.target, arm.hand)
            ok = np.linalg.norm(p - grip, axis=1) <= state.robot.contact_tol
        else:
            continue
        mo.count += int(ok.sum())
    for arm in state.arms:
        arm.pose, arm.gripper = ee[-1, arm.hand, :6].copy(), float(ee[-1, arm.hand, 6])
        if arm.motion is not None:
            arm.motion.cursor += m
    return Rollout(boxes, labels[0], labels[1], labels[2], ee)


def _over(p: np.ndarray, box: np.ndarray, margin: float) -> np.ndarray:
    """(T,) the points (T, 3) lie over the boxes' (T, 6) x-z footprint (grown by margin)."""
    return (
        (box[:, 0] - margin < p[:, 0])
        & (p[:, 0] < box[:, 1] + margin)
        & (box[:, 4] - margin < p[:, 2])
        & (p[:, 2] < box[:, 5] + margin)
    )


def _finish(state: TabletopState, arm: Arm) -> None:
    mo = arm.motion
    assert mo is not None
    enough = {A["stir"]: STIR_MIN_S, A["pour"]: POUR_MIN_S, A["hold"]: HOLD_MIN_S}
    if mo.action in enough and mo.count >= enough[mo.action] * state.fps:
        if mo.action == A["hold"]:
            state.events.add(("held", str(mo.target)))
        elif arm.held is not None:
            verb = "stirred" if mo.action == A["stir"] else "poured"
            state.events.add((verb, arm.held, str(mo.target)))
    if mo.action != A["idle"]:
        arm.last_action, arm.last_target = mo.action, mo.target
    arm.contact = _contact(state, arm)


def advance(state: TabletopState) -> Rollout:
    """In place: run until the first running primitive ends; what happened meanwhile."""
    arms = [a for a in state.arms if a.motion is not None]
    parts: list[Rollout] = []
    if not arms:
        return Rollout.concat(parts, len(state.instances))
    L = min(a.motion.remaining for a in arms)  # type: ignore[union-attr]
    t = 0
    while t < L:
        out = Rollout.concat([], 0)
        n = L
        for a in arms:  # gripper events at this row; the next crossing splits the stretch
            mo = a.motion
            assert mo is not None
            _gripper(state, a, mo.trajectory[mo.cursor], out, state.frame + t)
            g = mo.trajectory[mo.cursor : mo.cursor + L - t, 6] >= 0.5
            hits = np.flatnonzero(g[1:] != g[:-1])
            if len(hits):
                n = min(n, t + int(hits[0]) + 1)
        part = _move(state, arms, n - t)
        part.grasped, part.released = out.grasped, out.released
        parts.append(part)
        t = n
    done = []
    for a in arms:
        if a.motion is not None and a.motion.remaining == 0:
            _finish(state, a)
            done.append((a.hand, a.motion))
            a.motion = None
    state.frame += L
    result = Rollout.concat(parts, len(state.instances))
    result.finished = done
    return result


def execute(state: TabletopState, hand: HandLike, action: int | str,
            target: str | None, trajectory: np.ndarray | None = None
            ) -> tuple[TabletopState, np.ndarray, Rollout]:  # fmt: skip
    """Run one primitive to its end: ``(new_state, frames (T, N, 6), info)``.

    ``trajectory`` (T, 7) is the EE path to follow (position, rotation vector, gripper); None
    scripts the default one. ``info`` holds per-frame labels and EE poses, grasps, releases."""
    new = state.copy()
    h = hand_index(hand)
    start(new, h, action, target, trajectory)
    parts = []
    while new.arms[h].motion is not None:
        parts.append(advance(new))
    info = Rollout.concat(parts, len(new.instances))
    return new, info.boxes, info
