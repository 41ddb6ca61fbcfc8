"""Every parameter of the kinematic test bench: robot geometry, tolerances and motion style.

All lengths are canonical metres (``docs/data-model.md``: x to the right of the camera image,
y up, z towards the camera). The robot stands behind the table at ``z ~ -1.6`` facing the camera
(+z), like the human demonstrator of the Bimacs recordings: its LEFT arm is at larger x, its RIGHT
arm at smaller x. Orientations are rotation vectors; the zero rotation is the gripper pointing
down with its fingers closing along x. ``docs/simulation.md`` tabulates every value.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

#: Simulation (and recording) frame rate.
FPS = 30.0
#: Height of the table surface.
TABLE_Y = -0.80
#: Extents of a hand / gripper box around the end effector (the catalogue's hand size).
HAND_EXTENTS = (0.09, 0.11, 0.10)
#: How deep the gripper box overlaps a top-gripped object's box.
GRIP_OVERLAP = 0.025
#: A bowl is gripped at its rim, this far inside its box on the arm's side.
RIM_INSET = 0.03
#: Height of a container's inner floor above its box bottom.
BOX_FLOOR = 0.01
#: Objects that are never grasped, approached or lifted (the hands and the container).
FIXED_CLASSES = frozenset({"left_hand", "right_hand", "box"})
#: Objects gripped at the rim on the arm's side (all others: at the top centre).
RIM_GRASP_CLASSES = frozenset({"bowl"})
#: Receptacles one can pour into / stir in, and the tools for it.
POUR_INTO = frozenset({"bowl", "cup"})
POUR_FROM = frozenset({"bottle", "cup"})
STIR_IN = frozenset({"bowl"})
STIR_WITH = frozenset({"whisk", "knife"})
#: Carry orientation per class (rotation vector of the EE relative to the grasp): the whisk is
#: turned upright while it is lifted (it lies flat on the table).
CARRY_ROTATION: dict[str, tuple[float, float, float]] = {"whisk": (np.pi / 2, 0.0, 0.0)}


@dataclass(frozen=True)
class ArmParams:
    """One arm: shoulder, reach sphere, side half-space and rest pose."""

    shoulder: tuple[float, float, float]
    reach: float  # the end effector must stay within this distance of the shoulder
    side: int  # +1 left arm (larger x), -1 right arm
    side_limit: float  # the EE may cross x = 0 by at most this much (side * x >= -limit)
    rest: tuple[float, float, float]  # rest position of the EE (rotation 0, gripper open)


@dataclass(frozen=True)
class RobotParams:
    """Geometry of the bimanual robot and its workspace."""

    #: EE workspace box [x0, x1, y0, y1, z0, z1]
    workspace: tuple[float, ...] = (-0.60, 0.60, -0.78, -0.20, -1.60, -0.80)
    left: ArmParams = ArmParams((0.22, -0.45, -1.60), 0.80, +1, 0.25, (0.26, -0.62, -1.42))
    right: ArmParams = ArmParams((-0.22, -0.45, -1.60), 0.80, -1, 0.25, (-0.26, -0.62, -1.42))
    grasp_tol: float = 0.04  # a closing gripper grasps an object whose grip point is this near
    at_tol: float = 0.05  # the EE is "at" an object within this of its centre-to-pre-grasp segment
    contact_tol: float = 0.03  # hold: the EE within this of the grip point counts as holding
    rest_tol: float = 0.03  # the EE is "at rest" within this of its rest position

    def arm(self, hand: int) -> ArmParams:
        """Arm of hand index ``hand`` (0 = left, 1 = right, as :data:`vocab.HANDS`)."""
        return self.left if hand == 0 else self.right


@dataclass(frozen=True)
class MotionParams:
    """How the scripted (default) primitives move: slower and straighter than the humans."""

    speed: float = 0.25  # mean Cartesian speed of a point-to-point segment (m/s)
    angular_speed: float = 1.2  # mean rotation speed (rad/s)
    min_segment: float = 0.4  # shortest segment (s)
    approach_height: float = 0.08  # pre-grasp: this far above the grip point
    lift_height: float = 0.15  # lift: raise the object's bottom this far (plus a turn margin)
    carry_clearance: float = 0.10  # place: carry the object this far above the destination top
    grasp_s: float = 0.5  # closing / opening the gripper
    hold_s: float = 4.0  # hold: time in contact
    idle_s: float = 0.5  # idle: time standing still
    stir_s: float = 6.0  # stir: time circling inside the bowl
    stir_radius: float = 0.03
    stir_hz: float = 0.8
    pour_s: float = 3.0  # pour: time tilted over the bowl
    pour_angle: float = np.deg2rad(110.0)
    pour_height: float = 0.12  # pour: the EE (bottle mouth) this far above the rim

    def jitter(self, rng: np.random.Generator) -> MotionParams:
        """A varied copy for one robot demonstration (speed, heights and durations)."""
        u = rng.uniform
        return replace(
            self,
            speed=self.speed * u(0.85, 1.15),
            approach_height=u(0.06, 0.10),
            lift_height=u(0.12, 0.18),
            hold_s=self.hold_s * u(0.8, 1.2),
            stir_s=self.stir_s * u(0.85, 1.15),
            stir_hz=self.stir_hz * u(0.85, 1.15),
            pour_s=self.pour_s * u(0.8, 1.2),
            pour_angle=self.pour_angle + np.deg2rad(u(-10.0, 10.0)),
        )


#: Event thresholds: a stir / pour / hold counts when its condition held this long (s).
STIR_MIN_S, POUR_MIN_S, HOLD_MIN_S = 1.5, 0.5, 1.0
#: A pour counts while the poured object's up axis is tilted at least this far.
POUR_MIN_TILT = np.deg2rad(75.0)

ROBOT = RobotParams()
MOTION = MotionParams()
