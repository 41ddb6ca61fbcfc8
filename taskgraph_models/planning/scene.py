"""What planning needs from the world: the seam between the planner and a (simulated) robot.

Declared here, implemented elsewhere: ``tabletop_sim`` implements both protocols
(:class:`tabletop_sim.TabletopScene`, :class:`tabletop_sim.TabletopEnv`), a real robot loop
implements :class:`Scene`. Planning never imports the simulator for these types; only the
evaluation entry point (:mod:`taskgraph_models.planning.evaluate`) builds a simulated bench.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Protocol

import numpy as np

#: A primitive command: (hand index, action id, target instance or None, (T, 7) trajectory or
#: None for the robot's own default).
Command = tuple[int, int, "str | None", "np.ndarray | None"]


class Scene(Protocol):
    """What the planner needs to decide one hand's next primitive."""

    def instances(self) -> list[str]: ...
    def object_ids(self) -> np.ndarray: ...
    def hand_state(self, hand: int) -> np.ndarray: ...  # (7,) pose xyz + rotvec + gripper
    def target_xyz(self, instance: str) -> np.ndarray: ...  # (3,) object centre
    def goal_xyz(self, hand: int, action: str, instance: str | None
                 ) -> np.ndarray | None: ...  # (3,) where the primitive should end  # fmt: skip
    def precondition_mask(self, hand: int) -> np.ndarray: ...  # (A, O + 1) bool
    def feasible(self, hand: int, action: str, target: str | None, trajectory: np.ndarray
                 ) -> tuple[bool, str]: ...  # fmt: skip


class BenchObservation(Protocol):
    """What the evaluator reads after a reset or a step (N nodes)."""

    @property
    def frame(self) -> int: ...  # frames since the reset
    @property
    def instances(self) -> Sequence[str]: ...  # (N,)
    @property
    def object_ids(self) -> np.ndarray: ...  # (N,)
    @property
    def hand_nodes(self) -> tuple[int, int]: ...  # node of the left / right hand
    @property
    def boxes(self) -> np.ndarray: ...  # (N, 6) canonical boxes now
    @property
    def frames(self) -> np.ndarray: ...  # (T, N, 6) every frame the step simulated
    @property
    def busy(self) -> tuple[bool, bool]: ...  # the arm runs a primitive


class Bench(Protocol):
    """An episodic test bench for plan-eval, gymnasium-shaped: ``reset`` / ``step`` (a step
    starts the given commands and runs until the first running primitive ends)."""

    @property
    def fps(self) -> float: ...
    @property
    def scene(self) -> Scene: ...  # the current state, for the planner
    def reset(self, *, seed: int | None = None) -> tuple[BenchObservation, dict[str, Any]]: ...
    def step(self, action: Sequence[Command]
             ) -> tuple[BenchObservation, float, bool, bool, dict[str, Any]]: ...  # fmt: skip
    def expert_step(self, hand: int) -> Command | None: ...  # the scripted expert's choice
