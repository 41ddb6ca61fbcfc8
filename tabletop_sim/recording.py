"""Recording episodes: the loop any policy (the expert, a planner) can drive.

:func:`record` runs a policy in the simulation, asynchronously per hand: whenever an arm is
free the policy is asked for that arm's next primitive, then the simulation advances until the
first running primitive ends. The result is a :class:`Recording`: per-frame canonical boxes,
per-hand labels (action, object id, target node) and every executed primitive with its
end-effector trajectory (for fitting one ProMP per action). :func:`robot_demonstrations`
records the scripted expert with the robot's motion style (the default primitives of
:mod:`motion`: straight, slower, with a pre-grasp above the object; speed, heights and
durations varied per demonstration) after a short random idle per hand.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from bimacs_pipeline.vocab import ACTION_ID, ACTIONS
from tabletop_sim.primitives import Rollout, advance, start
from tabletop_sim.tasks import Step, TableTask, get_task
from tabletop_sim.world import TabletopState

#: A policy: (state, hand index) -> Step (or a plain (hand, action, target[, trajectory])
#: tuple), None when the hand has nothing (more) to do.
Policy = Callable[[TabletopState, int], "Step | tuple | None"]


@dataclass
class PrimitiveRecord:
    """One executed primitive."""

    hand: int  # 0 left, 1 right
    action: int
    target: str | None
    start: int  # first frame (inclusive)
    end: int  # last frame (exclusive)
    trajectory: np.ndarray  # (end - start, 7) EE position, rotation vector, gripper
    start_pose: np.ndarray  # (7,) EE pose + gripper just before the first row
    target_centre: np.ndarray  # (3,) target object centre at the start (NaN: none)
    target_end: np.ndarray  # (3,) target object centre at the end (place: where it was put)

    def promp_sample(self, fps: float) -> tuple[np.ndarray, np.ndarray]:
        """``(t, Y)`` for :meth:`ProMPLibrary.fit`: times (s) and the rows with the start pose
        first (so that z = 0 is the state the primitive started from)."""
        Y = np.vstack([self.start_pose, self.trajectory])
        return np.arange(len(Y)) / fps, Y


@dataclass
class Recording:
    """A recorded episode (T frames, N nodes in ingest order)."""

    task: str
    fps: float
    instances: list[str]  # (N,)
    object_ids: np.ndarray  # (N,) int64
    boxes: np.ndarray  # (T, N, 6) canonical metres
    action: np.ndarray  # (T, 2) int64 per hand (left, right)
    object_: np.ndarray  # (T, 2) int64 target object id, -1 none
    target: np.ndarray  # (T, 2) int64 target node index, -1 none
    ee: np.ndarray  # (T, 2, 7) EE pose + gripper per hand
    primitives: list[PrimitiveRecord] = field(default_factory=list)
    subtasks: list[str] = field(default_factory=list)
    completed: set[str] = field(default_factory=set)

    @property
    def success_rate(self) -> float:
        return len(self.completed) / len(self.subtasks) if self.subtasks else 0.0


def promp_demos(recordings: list[Recording]) -> dict[str, list[tuple[np.ndarray, np.ndarray]]]:
    """``{action name: [(t, Y), ...]}`` over all recordings, the input of
    :meth:`taskgraph_models.planning.ProMPLibrary.fit` (Y: (len(t), 7) with the start pose)."""
    out: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
    for rec in recordings:
        for p in rec.primitives:
            out.setdefault(ACTIONS[p.action], []).append(p.promp_sample(rec.fps))
    return out


def record(task: TableTask | str, state: TabletopState, policy: Policy | None = None,
           max_seconds: float = 180.0, tail_s: float = 0.5
           ) -> tuple[TabletopState, Recording]:  # fmt: skip
    """Run ``policy`` (default: the task's expert) from ``state`` until every hand is done
    (or ``max_seconds``), then ``tail_s`` of idle; returns the final state and the recording."""
    task = get_task(task) if isinstance(task, str) else task
    policy = policy or task.expert_step
    s = state.copy()
    parts: list[Rollout] = []
    prims: list[PrimitiveRecord] = []
    starts: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    f0, limit = s.frame, s.frame + round(max_seconds * s.fps)
    tail = False
    while True:
        for h in (0, 1):
            if s.arms[h].motion is not None or tail:
                continue
            cmd = policy(s, h)
            if cmd is None:
                continue
            hand, action, target, traj = Step(*cmd)
            if hand != h:
                raise ValueError(f"the policy was asked for hand {h} but answered for {hand}")
            centre = s.objects[target].centre.copy() if target else np.full(3, np.nan)
            starts[h] = (s.arms[h].state7(), centre)
            start(s, h, action, target, traj)
        if all(a.motion is None for a in s.arms):
            if tail or tail_s <= 0:
                break
            tail = True  # both done: a last idle stretch, like the end of a human take
            n = max(1, round(tail_s * s.fps))
            for a in s.arms:
                start(s, a.hand, ACTION_ID["idle"], None, np.repeat(a.state7()[None], n, 0))
        part = advance(s)
        parts.append(part)
        for h, mo in part.finished:
            pose, centre = starts.pop(h, (mo.trajectory[0], np.full(3, np.nan)))
            begin = mo.start_frame - f0  # frames of this recording
            end = begin + len(mo.trajectory)
            after = s.objects[mo.target].centre.copy() if mo.target else np.full(3, np.nan)
            prims.append(
                PrimitiveRecord(
                    h, mo.action, mo.target, begin, end, mo.trajectory, pose, centre, after
                )
            )
        if s.frame >= limit:
            break
    roll = Rollout.concat(parts, len(s.instances))
    rec = Recording(
        task=task.name,
        fps=s.fps,
        instances=s.instances,
        object_ids=s.object_ids(),
        boxes=roll.boxes,
        action=roll.action,
        object_=roll.object_,
        target=roll.target,
        ee=roll.ee,
        primitives=sorted(prims, key=lambda p: (p.start, p.hand)),
        subtasks=task.subtasks(s),
        completed=task.check(s),
    )
    return s, rec


def robot_demonstrations(task: TableTask | str, n: int, rng: np.random.Generator,
                         noise_m: float = 0.0,
                         idle_s: tuple[float, float] = (0.2, 1.0)) -> list[Recording]:  # fmt: skip
    """``n`` scripted robot demonstrations of ``task`` in fresh random scenes.

    Per demonstration: a new scene (``task.reset``), the motion style varied
    (:meth:`MotionParams.jitter`), a random idle of ``idle_s`` seconds per hand at the start,
    then the expert. ``noise_m`` adds Gaussian tracking noise (sd, metres) to the recorded
    boxes (not to the trajectories). Deterministic given ``rng``."""
    task = get_task(task) if isinstance(task, str) else task
    out = []
    for _ in range(n):
        state = task.reset(rng)
        state.motion = state.motion.jitter(rng)
        waits = {h: max(1, round(float(rng.uniform(*idle_s)) * state.fps)) for h in (0, 1)}

        def policy(s: TabletopState, h: int, waits: dict[int, int] = waits) -> Step | None:
            if h in waits:  # the first command of each hand: stand still a moment
                still = np.repeat(s.arms[h].state7()[None], waits.pop(h), axis=0)
                return Step(h, ACTION_ID["idle"], None, still)
            return task.expert_step(s, h)

        _, rec = record(task, state, policy)
        if noise_m > 0:
            b = rec.boxes + rng.normal(0.0, noise_m, size=rec.boxes.shape)
            lo, hi = np.minimum(b[..., 0::2], b[..., 1::2]), np.maximum(b[..., 0::2], b[..., 1::2])
            b[..., 0::2], b[..., 1::2] = lo, hi
            rec.boxes = b
        out.append(rec)
    return out
