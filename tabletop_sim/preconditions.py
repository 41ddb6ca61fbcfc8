"""Symbolic preconditions and physical feasibility of a primitive (used by the planner).

The planner first zeroes the action-object pairs that :func:`precondition_mask` rules out in the
current state, then checks the chosen candidate with :func:`feasible` before executing it; a
candidate that passes the mask but fails the check counts towards the infeasibility rate. The
precondition table (a *free* object is graspable and held by neither hand) is in
``docs/simulation.md``; :func:`allowed_targets` is its code.

The mask has one column per vocabulary object id plus a last "no object" column; a class column
is true when some instance of the class qualifies. Idle is the only action with "no object".
"""

from __future__ import annotations

import numpy as np

from bimacs_pipeline.vocab import ACTION_ID, ACTIONS, OBJECT_ID, OBJECTS
from tabletop_sim.motion import (
    PRIMITIVE_LIBRARY,
    PrimitiveError,
    default_trajectory,
)
from tabletop_sim.params import POUR_FROM, POUR_INTO, STIR_IN, STIR_WITH
from tabletop_sim.world import (
    HandLike,
    InvalidActionError,
    TabletopState,
    action_index,
    as_trajectory,
    hand_index,
)

A = ACTION_ID
N_ACTIONS, N_OBJECTS = len(ACTIONS), len(OBJECTS)
#: Column of the "no object" class in :func:`precondition_mask`.
NO_OBJECT = N_OBJECTS
#: Tool actions: the classes the hand must hold.
TOOLS: dict[int, frozenset[str]] = {
    A["cut"]: frozenset({"knife"}),
    A["hammer"]: frozenset({"hammer"}),
    A["saw"]: frozenset({"saw"}),
    A["screw"]: frozenset({"screwdriver"}),
    A["wipe"]: frozenset({"sponge"}),
}
_RETREAT_AFTER = frozenset({A["approach"], A["place"], A["hold"]})


def allowed_targets(state: TabletopState, hand: HandLike, action: int | str) -> list[str | None]:
    """Target instances (None = no object) that satisfy the preconditions of ``action``."""
    h, a = hand_index(hand), action_index(action)
    arm, other = state.arms[h], state.arms[1 - h]
    held = arm.held
    free = [n for n in state.objects if state.graspable(n) and state.held_by(n) is None]
    held_cls = None if held is None else state.objects[held].cls

    def at_contact() -> list[str | None]:
        c = arm.contact
        ok = held is None and c in free and not state.in_container(c) and other.contact != c
        return [c] if ok else []

    if a == A["idle"]:
        return [None]
    if a == A["approach"]:
        if held is not None:
            return []
        busy = other.motion.target if other.motion is not None else None  # on its way there
        return [
            n
            for n in free
            if n not in (arm.contact, other.contact, busy) and not state.in_container(n)
        ]
    if a == A["retreat"]:
        ok = held is None and arm.last_action in _RETREAT_AFTER and not state.at_rest(h)
        return [arm.last_target] if ok else []
    if a in (A["lift"], A["hold"]):
        return at_contact()
    if a == A["place"]:
        return [held] if held is not None else []
    if a in (A["pour"], A["stir"]):
        tools, into = (POUR_FROM, POUR_INTO) if a == A["pour"] else (STIR_WITH, STIR_IN)
        if held_cls not in tools:
            return []
        return [n for n in free if state.objects[n].cls in into]
    if a in TOOLS:
        return [n for n in free if n != held] if held_cls in TOOLS[a] else []
    if a == A["drink"]:
        return [held] if held_cls in ("cup", "bottle") else []
    raise ValueError(f"unknown action id {a}")


def precondition_mask(state: TabletopState, hand: HandLike) -> np.ndarray:
    """(n_actions, n_objects + 1) bool: feasible action / object-class pairs for ``hand``."""
    mask = np.zeros((N_ACTIONS, N_OBJECTS + 1), dtype=bool)
    for a in range(N_ACTIONS):
        for name in allowed_targets(state, hand, a):
            col = NO_OBJECT if name is None else OBJECT_ID[state.objects[name].cls]
            mask[a, col] = True
    return mask


def check_trajectory(state: TabletopState, hand: HandLike, trajectory: np.ndarray) -> str:
    """Why the EE path violates the workspace, the arm's side or its reach ("" if it doesn't).

    Checked on every row, in this order: workspace box, side half-space (``side * x >=
    -side_limit``: the left arm may not cross far into the right side and vice versa), reach
    sphere around the shoulder; then the gripper range [0, 1]."""
    h = hand_index(hand)
    try:
        traj = as_trajectory(trajectory)
    except InvalidActionError as e:
        return str(e)
    p, arm, ws = traj[:, :3], state.robot.arm(h), np.asarray(state.robot.workspace)
    name = ("left", "right")[h]
    out = np.flatnonzero(((p < ws[0::2]) | (p > ws[1::2])).any(axis=1))
    if len(out):
        t = int(out[0])
        return f"workspace: frame {t} at {np.round(p[t], 3).tolist()} outside {ws.tolist()}"
    side = arm.side * p[:, 0] < -arm.side_limit
    if side.any():
        t = int(np.argmax(side))
        return (
            f"side: {name} arm at x = {p[t, 0]:.3f} crosses {arm.side_limit} m into the other side"
        )
    dist = np.linalg.norm(p - np.asarray(arm.shoulder), axis=1)
    if (dist > arm.reach).any():
        t = int(np.argmax(dist))
        return f"reach: frame {t} is {dist[t]:.3f} m from the {name} shoulder (> {arm.reach})"
    if ((traj[:, 6] < 0.0) | (traj[:, 6] > 1.0)).any():
        return "gripper: opening outside [0, 1]"
    return ""


def feasible(state: TabletopState, hand: HandLike, action: int | str,
             target: str | None, trajectory: np.ndarray | None = None,
             library: frozenset[int] = PRIMITIVE_LIBRARY) -> tuple[bool, str]:  # fmt: skip
    """Physical feasibility: ``(True, "ok")`` or ``(False, reason)``.

    Reasons start with their category: ``missing primitive`` (the action is not in the
    robot's ``library``), ``unknown target``, ``no trajectory`` (the default one cannot be
    scripted here), ``trajectory``, ``workspace``, ``side``, ``reach``, ``gripper``. The
    symbolic preconditions are not re-checked (see :func:`precondition_mask`)."""
    a = action_index(action)
    if a not in library:
        return False, f"missing primitive: no {ACTIONS[a]!r} primitive"
    if target is not None and target not in state.objects:
        return False, f"unknown target: {target!r}"
    if trajectory is None:
        try:
            trajectory = default_trajectory(state, hand, a, target)
        except PrimitiveError as e:
            return False, f"no trajectory: {e}"
    why = check_trajectory(state, hand, trajectory)
    return (False, why) if why else (True, "ok")
