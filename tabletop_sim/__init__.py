"""A kinematic bimanual tabletop simulation: the toolkit's reproducible robot test bench.

Two arms with 6D end-effector poses and grippers, objects with canonical boxes, the paper's two
robot tasks (cooking, clear up) with sub-task checks and scripted experts, symbolic
preconditions and physical feasibility checks for a planner, and scripted robot
demonstrations exportable to the offline pipeline. It depends on the dataset pipeline's
vocabulary and synthetic generator only (never on ``taskgraph_models``). See
``docs/simulation.md``.

>>> env = TabletopEnv("cooking")
>>> obs, info = env.reset(seed=0)
>>> while True:
...     steps = [env.expert_step(h) for h in (0, 1) if not obs.busy[h]]
...     obs, reward, terminated, truncated, info = env.step([s for s in steps if s])
...     if terminated or truncated:
...         break
>>> info["success_rate"]
1.0
"""

from __future__ import annotations

from tabletop_sim.env import Observation, TabletopEnv, TabletopScene
from tabletop_sim.export import to_take_arrays, write_release
from tabletop_sim.motion import PRIMITIVE_LIBRARY, PrimitiveError, default_trajectory
from tabletop_sim.params import FPS, MOTION, ROBOT, MotionParams, RobotParams
from tabletop_sim.preconditions import (
    allowed_targets,
    check_trajectory,
    feasible,
    precondition_mask,
)
from tabletop_sim.primitives import Rollout, advance, execute, start
from tabletop_sim.recording import (
    PrimitiveRecord,
    Recording,
    promp_demos,
    record,
    robot_demonstrations,
)
from tabletop_sim.tasks import TASKS, ClearUp, Cooking, Step, TableTask, get_task
from tabletop_sim.world import InvalidActionError, TabletopState, new_state, standing

__all__ = [
    "FPS", "MOTION", "PRIMITIVE_LIBRARY", "ROBOT", "TASKS", "ClearUp", "Cooking",
    "InvalidActionError", "MotionParams", "Observation", "PrimitiveError", "PrimitiveRecord",
    "Recording", "RobotParams", "Rollout", "Step", "TableTask", "TabletopEnv", "TabletopScene",
    "TabletopState", "advance", "allowed_targets", "check_trajectory", "default_trajectory",
    "execute", "feasible", "get_task", "new_state", "precondition_mask", "promp_demos", "record",
    "robot_demonstrations", "standing", "start", "to_take_arrays", "write_release",
]  # fmt: skip
