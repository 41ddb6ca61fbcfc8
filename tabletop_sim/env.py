"""The simulator behind one small interface: :class:`TabletopEnv`, gymnasium's ``Env`` shape.

``reset(seed=...) -> (observation, info)`` draws a fresh scene of the task;
``step(action) -> (observation, reward, terminated, truncated, info)`` starts the given
primitives (one :class:`Step` or a sequence, at most one per free arm) and simulates until the
first running primitive ends (the arms' boundaries are asynchronous). Reward: the gain in
success rate, so an episode's rewards add up to it; ``terminated``: every sub-task complete;
``truncated``: ``max_seconds`` passed. gymnasium is not imported: observations are one
:class:`Observation`, not a ``gymnasium.spaces`` value, as the node count varies per scene.

:class:`TabletopScene` is the planner's view of the current state (the protocol
``taskgraph_models.planning.scene.Scene``), ``env.scene``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from bimacs_pipeline.vocab import ACTIONS
from tabletop_sim.motion import PrimitiveError, default_trajectory
from tabletop_sim.params import MOTION, ROBOT, MotionParams, RobotParams
from tabletop_sim.preconditions import feasible, precondition_mask
from tabletop_sim.primitives import advance, prepare
from tabletop_sim.tasks import Step, TableTask, get_task
from tabletop_sim.world import InvalidActionError, TabletopState


@dataclass(frozen=True)
class Observation:
    """What the env shows after ``reset`` and after every ``step`` (N nodes, ingest order)."""

    frame: int  # frames simulated since the reset (30 fps)
    instances: tuple[str, ...]  # (N,) node names, hands included
    object_ids: np.ndarray  # (N,) vocabulary object id per node
    hand_nodes: tuple[int, int]  # node index of the left and the right hand
    boxes: np.ndarray  # (N, 6) canonical boxes [x0, x1, y0, y1, z0, z1] now, metres
    frames: np.ndarray  # (T, N, 6) the boxes of every frame the step simulated; T = 0 at reset
    hands: np.ndarray  # (2, 7) EE position, rotation vector, gripper opening per hand
    busy: tuple[bool, bool]  # the arm is running a primitive


class TabletopScene:
    """The planner's scene protocol over a simulated state (``state`` is read, never changed)."""

    def __init__(self, state: TabletopState) -> None:
        self.state = state

    def instances(self) -> list[str]:
        return self.state.instances

    def object_ids(self) -> np.ndarray:
        return self.state.object_ids()

    def hand_state(self, hand: int) -> np.ndarray:
        return self.state.arms[hand].state7()

    def target_xyz(self, instance: str) -> np.ndarray:
        b = self.state.boxes()[self.state.node_index(instance)]
        return 0.5 * (b[0::2] + b[1::2])

    def goal_xyz(self, hand: int, action: str, instance: str | None) -> np.ndarray | None:
        """Where the robot's own primitive would end (the scripted trajectory's last point)."""
        try:
            return default_trajectory(self.state, hand, ACTIONS.index(action), instance)[-1, :3]
        except PrimitiveError:
            return None if instance is None else self.target_xyz(instance)

    def precondition_mask(self, hand: int) -> np.ndarray:
        return precondition_mask(self.state, hand)

    def feasible(self, hand: int, action: str, target: str | None, trajectory: np.ndarray
                 ) -> tuple[bool, str]:  # fmt: skip
        return feasible(self.state, hand, action, target, trajectory)


class TabletopEnv:
    """One task of the bimanual tabletop as an episodic environment (module docstring)."""

    metadata: ClassVar[dict[str, Any]] = {"render_modes": [], "render_fps": 30}

    def __init__(self, task: TableTask | str, robot: RobotParams = ROBOT,
                 motion: MotionParams = MOTION, max_seconds: float = 60.0) -> None:  # fmt: skip
        self.task = get_task(task) if isinstance(task, str) else task
        self.robot, self.motion, self.max_seconds = robot, motion, max_seconds
        self.np_random: np.random.Generator | None = None
        self._state: TabletopState | None = None

    @property
    def state(self) -> TabletopState:
        """The current state (the env's own object: copy it before changing it)."""
        if self._state is None:
            raise RuntimeError("call reset() before using the env")
        return self._state

    @property
    def scene(self) -> TabletopScene:
        return TabletopScene(self.state)

    @property
    def fps(self) -> float:
        return self.state.fps

    def reset(self, *, seed: int | None = None, options: dict | None = None
              ) -> tuple[Observation, dict[str, Any]]:  # fmt: skip
        """A fresh random scene, both arms at rest. A ``seed`` restarts the env's generator;
        without one the next scene is drawn from it (the first reset seeds from the OS)."""
        if seed is not None or self.np_random is None:
            self.np_random = np.random.default_rng(seed)
        self._state = self.task.reset(self.np_random, self.robot, self.motion)
        self._done = self.task.check(self._state)
        return self._observe(np.empty((0, len(self._state.instances), 6))), self._info()

    def expert_step(self, hand: int) -> Step | None:
        """The task's scripted expert's next primitive for ``hand`` (None: the hand is done)."""
        return self.task.expert_step(self.state, hand)

    def step(self, action: Step | tuple | Sequence[Step | tuple]
             ) -> tuple[Observation, float, bool, bool, dict[str, Any]]:  # fmt: skip
        """Start ``action`` (one or several :class:`Step`; none: only continue what runs) and
        simulate until the first running primitive ends. Raises :class:`InvalidActionError`
        before changing anything when a command is invalid or nothing would run."""
        state = self.state
        steps = [action] if action and not isinstance(action[0], tuple) else list(action)
        motions = [prepare(state, *s) for s in steps]  # validated: nothing started yet
        if len({h for h, _ in motions}) < len(motions):
            raise InvalidActionError("at most one command per hand and step")
        if not motions and all(a.motion is None for a in state.arms):
            raise InvalidActionError("nothing to run: both arms are free and no command was given")
        for h, mo in motions:
            state.arms[h].motion = mo
        before = len(self._done)
        roll = advance(state)
        self._done = self.task.check(state)
        n_sub = len(self.task.subtasks(state))
        reward = (len(self._done) - before) / n_sub
        terminated = len(self._done) == n_sub
        truncated = state.frame >= self.max_seconds * state.fps
        return self._observe(roll.boxes), reward, terminated, truncated, self._info(rollout=roll)

    def _observe(self, frames: np.ndarray) -> Observation:
        s = self.state
        return Observation(
            frame=s.frame,
            instances=tuple(s.instances),
            object_ids=s.object_ids(),
            hand_nodes=(s.node_index(s.arms[0].instance), s.node_index(s.arms[1].instance)),
            boxes=s.boxes(),
            frames=frames,
            hands=np.stack([a.state7() for a in s.arms]),
            busy=(s.arms[0].motion is not None, s.arms[1].motion is not None),
        )

    def _info(self, **extra: Any) -> dict[str, Any]:
        """``success_rate``, ``completed`` sub-tasks (after a step also the ``rollout``)."""
        done = {"success_rate": self.task.success_rate(self.state), "completed": set(self._done)}
        return done | extra
