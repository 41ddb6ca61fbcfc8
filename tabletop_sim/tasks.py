"""The two robot tasks of the paper (Section V-C): cooking and clearing a table into a box.

Scenes are drawn with the human-demonstration generator's placement rules
(:mod:`bimacs_pipeline.synth.scene`, converted to metres), so object sets and placements vary
like the human data: cooking puts the bowl in the middle, the whisk on the right arm's side and
the bottle on the left arm's side; clear up draws 2-5 distinct objects from cup, bowl, sponge,
banana, cereals, bottle and knife, scattered around a box.

Each task defines its sub-tasks, :meth:`TableTask.check` (the completed ones; success rate =
fraction completed, as Table II) and a reactive scripted expert (:meth:`TableTask.expert_step`)
that reads the state and returns the next primitive of one hand.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from bimacs_pipeline.synth import draw_scene
from bimacs_pipeline.vocab import ACTION_ID, resolve_task
from tabletop_sim.params import MOTION, ROBOT, MotionParams, RobotParams
from tabletop_sim.preconditions import check_trajectory
from tabletop_sim.world import TabletopState, new_state

A = ACTION_ID
LEFT, RIGHT = 0, 1
RETREATED = "hands retreated"


class Step(NamedTuple):
    """One primitive command: hand index, action id, target instance (None: no object) and the
    (T, 7) trajectory to follow (None: the scripted default of :mod:`motion`)."""

    hand: int
    action: int
    target: str | None
    trajectory: np.ndarray | None = None


class TableTask:
    """A task: scene sampler, sub-tasks, checks and scripted expert."""

    name: str = ""
    clutter: bool = False  # cooking: an untouched cup and cereals box near the camera
    #: the actions the robot executes in this task (its scripted expert's primitives): a ProMP
    #: library for planning the task needs one per name
    primitives: tuple[str, ...] = ()

    @property
    def short(self) -> str:
        return self.name.split("_", 3)[-1]

    def reset(self, rng: np.random.Generator, robot: RobotParams = ROBOT,
              motion: MotionParams = MOTION) -> TabletopState:  # fmt: skip
        """A fresh randomised scene, both arms at rest: the objects where the human generator
        places them (:func:`bimacs_pipeline.synth.draw_scene`, in metres), then the roles."""
        scene = draw_scene(self.name, rng, self.clutter)
        objects = [(k.name, c / 1000.0) for k, c in zip(scene.kinds[2:], scene.rest[2:])]
        state = new_state(self.name, objects, robot, motion)
        self._arrange(state)
        return state

    def _arrange(self, state: TabletopState) -> None:
        """Task roles and place destinations of a fresh scene."""

    def subtasks(self, state: TabletopState) -> list[str]:
        raise NotImplementedError

    def check(self, state: TabletopState) -> set[str]:
        """The sub-tasks completed in ``state``."""
        raise NotImplementedError

    def success_rate(self, state: TabletopState) -> float:
        return len(self.check(state)) / len(self.subtasks(state))

    def expert_step(self, state: TabletopState, hand: int) -> Step | None:
        """The expert's next primitive for ``hand`` (None: nothing left to do)."""
        raise NotImplementedError

    @staticmethod
    def _finish_hand(state: TabletopState, hand: int) -> Step | None:
        """Retreat to rest when the hand is empty and away from rest, else done."""
        arm = state.arms[hand]
        if arm.held is None and not state.at_rest(hand):
            return Step(hand, A["retreat"], arm.last_target)
        return None


class Cooking(TableTask):
    """Right arm: approach / lift whisk, stir bowl, place whisk, retreat. Left arm: approach /
    hold bowl, approach / lift bottle, pour into the bowl, place bottle, retreat."""

    name = resolve_task("cooking")
    primitives = ("approach", "hold", "idle", "lift", "place", "pour", "retreat", "stir")
    SUBTASKS = (
        "bowl held",
        "whisk stirred in bowl",
        "bottle poured into bowl",
        "whisk placed back",
        "bottle placed back",
        RETREATED,
    )

    def __init__(self, clutter: bool = False) -> None:
        self.clutter = clutter

    def _arrange(self, state: TabletopState) -> None:
        state.roles = {"bowl": "bowl_1", "whisk": "whisk_1", "bottle": "bottle_1"}

    def subtasks(self, state: TabletopState) -> list[str]:
        return list(self.SUBTASKS)

    def check(self, state: TabletopState) -> set[str]:
        b, w, p = (state.roles[k] for k in ("bowl", "whisk", "bottle"))
        ev = state.events
        done = set()
        for name, fact in (
            ("bowl held", ("held", b)),
            ("whisk stirred in bowl", ("stirred", w, b)),
            ("bottle poured into bowl", ("poured", p, b)),
        ):
            if fact in ev:
                done.add(name)
        for obj, before in ((w, "whisk stirred in bowl"), (p, "bottle poured into bowl")):
            o = state.objects[obj]
            home = np.linalg.norm((o.centre - o.home)[[0, 2]]) < 0.10
            if before in done and state.on_table(obj) and home:
                done.add(f"{o.cls} placed back")
        if len(done) == len(self.SUBTASKS) - 1 and all(state.at_rest(h) for h in (0, 1)):
            done.add(RETREATED)
        return done

    def expert_step(self, state: TabletopState, hand: int) -> Step | None:
        arm, other = state.arms[hand], state.arms[1 - hand]
        b, w, p = (state.roles[k] for k in ("bowl", "whisk", "bottle"))
        ev = state.events
        if hand == RIGHT:
            stirred = ("stirred", w, b) in ev
            if arm.held == w:
                if stirred:
                    return Step(hand, A["place"], w)
                if ("held", b) not in ev and other.contact != b:  # wait for the bowl
                    return Step(hand, A["idle"], None)
                return Step(hand, A["stir"], b)
            if arm.held is not None:
                return Step(hand, A["place"], arm.held)
            if not stirred:
                return Step(hand, A["lift"] if arm.contact == w else A["approach"], w)
            return self._finish_hand(state, hand)
        poured = ("poured", p, b) in ev
        if arm.held == p:
            return Step(hand, A["place"] if poured else A["pour"], p if poured else b)
        if arm.held is not None:
            return Step(hand, A["place"], arm.held)
        if ("held", b) not in ev:
            return Step(hand, A["hold"] if arm.contact == b else A["approach"], b)
        if not poured:
            return Step(hand, A["lift"] if arm.contact == p else A["approach"], p)
        return self._finish_hand(state, hand)


class ClearUp(TableTask):
    """Every object is approached, lifted, placed into the box and the hand retreats; each
    object goes to the arm on its side (x < 0: right) unless only the other arm reaches it."""

    name = resolve_task("clear_up")
    primitives = ("approach", "idle", "lift", "place", "retreat")

    def _arrange(self, state: TabletopState) -> None:
        box = next(o for o in state.objects.values() if o.cls == "box")
        state.roles = {"box": box.name}
        items = sorted((n for n in state.objects if n != box.name),
                       key=lambda n: state.objects[n].home[0])  # fmt: skip
        dx = np.linspace(-0.07, 0.07, len(items)) if len(items) > 1 else np.zeros(1)
        for n, x in zip(items, box.centre[0] + dx, strict=True):  # slots in the objects' x order
            state.destinations[n] = np.array([x, box.centre[1], box.centre[2]])

    def items(self, state: TabletopState) -> list[str]:
        """The objects to clear, in instance order."""
        return [n for n in state.instances if n in state.objects and n != state.roles["box"]]

    def subtasks(self, state: TabletopState) -> list[str]:
        return [f"{n} in box" for n in self.items(state)] + [RETREATED]

    def check(self, state: TabletopState) -> set[str]:
        done = {f"{n} in box" for n in self.items(state) if state.in_container(n)}
        if len(done) == len(self.items(state)) and all(state.at_rest(h) for h in (0, 1)):
            done.add(RETREATED)
        return done

    def assign(self, state: TabletopState, obj: str) -> int:
        """The arm that clears ``obj``: the one on its side, unless only the other reaches it."""
        pref = RIGHT if state.objects[obj].home[0] < 0 else LEFT
        for h in (pref, 1 - pref):
            pts = np.stack([state.pregrasp_point(obj, h), state.grip_point(obj, h)])
            rows = np.hstack([pts, np.zeros((2, 3)), np.ones((2, 1))])
            if not check_trajectory(state, h, rows):
                return h
        return pref

    def expert_step(self, state: TabletopState, hand: int) -> Step | None:
        arm, other = state.arms[hand], state.arms[1 - hand]
        if arm.held is not None:
            if other.motion is not None and other.motion.action == A["place"]:
                return Step(hand, A["idle"], None)  # one hand in the box at a time
            return Step(hand, A["place"], arm.held)
        todo = [
            n
            for n in self.items(state)
            if not state.in_container(n)
            and state.held_by(n) is None
            and self.assign(state, n) == hand
        ]
        if arm.contact in todo and arm.last_action == A["approach"]:
            return Step(hand, A["lift"], arm.contact)
        if arm.last_action == A["place"]:
            return Step(hand, A["retreat"], arm.last_target)
        if todo:
            near = min(
                todo, key=lambda n: float(np.linalg.norm(state.objects[n].centre - arm.position))
            )
            return Step(hand, A["approach"], near)
        return self._finish_hand(state, hand)


TASKS: dict[str, TableTask] = {t.name: t for t in (Cooking(), ClearUp())}


def get_task(name: str) -> TableTask:
    """The task by full (``task_1_k_cooking``) or short (``cooking``, ``clear_up``) name."""
    return TASKS[resolve_task(name)]
