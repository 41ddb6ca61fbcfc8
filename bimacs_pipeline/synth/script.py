"""Action scripts: what each hand does when, for the cooking and the clear-up task.

A script is planned in seconds and converted to frames once the take's frame rate and length
are known. Each hand's timeline is a contiguous list of :class:`Segment` from frame 0 to the end
frame; a segment names the ground-truth action and object and the motion primitive that renders
it (see :mod:`bimacs_pipeline.synth.kinematics`).

* cooking (fixed order, as in the recorded takes): right hand approach whisk, lift whisk, stir
  bowl, place whisk, retreat; left hand approach bowl, hold bowl, approach bottle, lift bottle,
  pour into the bowl, place bottle, retreat; idle at both ends. Stirring lasts until a little after
  the pouring ends.
* clear up: each object is assigned to the hand whose rest pose is nearer (minus the subject's
  right-hand bias); each hand works through its objects in a random order (approach, lift, place
  into the box, retreat), both hands concurrently. A hand never enters the box while the other
  one is placing: it keeps lifting (holding the object up) until the box is free, or, for a wait
  over 0.8 s, starts its approach later.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bimacs_pipeline.synth.scene import LEFT, RIGHT, TABLE_Y, Scene
from bimacs_pipeline.synth.style import SubjectStyle
from bimacs_pipeline.vocab import ACTION_ID

#: Take lengths the scripts aim at (seconds): longer takes are time-compressed, shorter ones
#: slowed down (by at most 30%) and then padded with idle time at the end.
MIN_SECONDS, MAX_SECONDS = 10.0, 29.5


@dataclass(frozen=True)
class Segment:
    """One ground-truth segment of one hand: frames [start, end)."""

    start: int
    end: int
    action: str  # a vocab.ACTIONS name
    target: int | None  # ground-truth object (scene index); None for idle
    motion: str  # idle | approach_top | approach_side | hold | lift | stir | pour | place |
    #              withdraw | retreat
    carry: int | None = None  # the object in the hand during the segment
    dest: tuple[float, float, float] | None = None  # place: where the object's centre ends

    @property
    def action_id(self) -> int:
        return ACTION_ID[self.action]


@dataclass
class Plan:
    """A take's script in frames."""

    scene: Scene
    fps: int
    n_frames: int
    hands: tuple[list[Segment], list[Segment]]  # left, right


# A segment in seconds: (t0, t1, action, target, motion, carry, dest).
_Step = tuple[
    float, float, str, "int | None", str, "int | None", "tuple[float, float, float] | None"
]


class _Timeline:
    """Appends contiguous steps in seconds for one hand."""

    def __init__(self, rng: np.random.Generator, style: SubjectStyle) -> None:
        self.rng, self.style = rng, style
        self.t = 0.0
        self.steps: list[_Step] = []

    def dur(self, mean: float, sd: float) -> float:
        return max(0.55 * mean, float(self.rng.normal(mean, sd))) / self.style.speed

    def add(
        self,
        seconds: float,
        action: str,
        target: int | None,
        motion: str,
        carry: int | None = None,
        dest: tuple[float, float, float] | None = None,
    ) -> float:
        t0 = self.t
        self.t += seconds
        self.steps.append((t0, self.t, action, target, motion, carry, dest))
        return t0

    def idle(self, seconds: float) -> None:
        """Idle for ``seconds``, merged into a directly preceding idle step."""
        if seconds <= 0.0:
            return
        if self.steps and self.steps[-1][2] == "idle":
            t0 = self.steps.pop()[0]
            self.t += seconds
            self.steps.append((t0, self.t, "idle", None, "idle", None, None))
        else:
            self.add(seconds, "idle", None, "idle")

    def pick(
        self,
        obj: int,
        durations: tuple[float, float, float, float],
        dest: tuple[float, float, float],
        last: bool,
    ) -> tuple[float, float]:
        """Approach, lift, place at ``dest``, withdraw/retreat; returns the place interval."""
        approach_s, lift_s, place_s, retreat_s = durations
        self.add(approach_s, "approach", obj, "approach_top")
        self.add(lift_s, "lift", obj, "lift", carry=obj)
        t0 = self.add(place_s, "place", obj, "place", carry=obj, dest=dest)
        self.add(retreat_s, "retreat", obj, "retreat" if last else "withdraw")
        return t0, self.t


def _jitter_on_table(rng: np.random.Generator, scene: Scene, obj: int) -> tuple[float, ...]:
    c = scene.rest[obj].copy()
    c[0] += rng.normal(0.0, 25.0)
    c[2] += rng.normal(0.0, 25.0)
    return tuple(float(v) for v in c)


def cooking_script(
    rng: np.random.Generator, style: SubjectStyle, scene: Scene
) -> list[list[_Step]]:
    """Left and right timelines (seconds) of the cooking task."""
    bowl, whisk, bottle = scene.roles["bowl"], scene.roles["whisk"], scene.roles["bottle"]
    left, right = _Timeline(rng, style), _Timeline(rng, style)
    left.idle(rng.uniform(0.3, 2.0))
    left.add(left.dur(1.1, 0.25), "approach", bowl, "approach_side")
    left.add(rng.uniform(3.0, 6.0) / style.speed, "hold", bowl, "hold")
    left.add(left.dur(1.1, 0.25), "approach", bottle, "approach_top")
    left.add(left.dur(1.0, 0.2), "lift", bottle, "lift", carry=bottle)
    left.add(rng.uniform(4.0, 8.0) / style.speed, "pour", bowl, "pour", carry=bottle)
    pour_end = left.t
    left.add(
        left.dur(1.8, 0.35),
        "place",
        bottle,
        "place",
        carry=bottle,
        dest=_jitter_on_table(rng, scene, bottle),
    )
    left.add(left.dur(1.2, 0.3), "retreat", bottle, "retreat")

    right.idle(rng.uniform(0.2, 1.5))
    right.add(right.dur(1.1, 0.25), "approach", whisk, "approach_top")
    right.add(right.dur(1.0, 0.2), "lift", whisk, "lift", carry=whisk)
    stir_end = max(right.t + 5.0 / style.speed, pour_end + rng.uniform(0.3, 3.0))
    right.add(stir_end - right.t, "stir", bowl, "stir", carry=whisk)
    right.add(
        right.dur(1.8, 0.35),
        "place",
        whisk,
        "place",
        carry=whisk,
        dest=_jitter_on_table(rng, scene, whisk),
    )
    right.add(right.dur(1.2, 0.3), "retreat", whisk, "retreat")
    return [left.steps, right.steps]


def _box_slot(rng: np.random.Generator, scene: Scene, obj: int) -> tuple[float, float, float]:
    """A centre for ``obj`` standing on the box floor, inside the box walls."""
    box = scene.roles["box"]
    bk, ok = scene.kinds[box], scene.kinds[obj]
    c = scene.rest[box]
    hx = max(0.0, bk.rest[0] / 2 - 15.0 - ok.rest[0] / 2)
    hz = max(0.0, bk.rest[2] / 2 - 15.0 - ok.rest[2] / 2)
    floor = TABLE_Y + 10.0
    return (
        float(c[0] + rng.uniform(-hx, hx)),
        floor + ok.rest[1] / 2,
        float(c[2] + rng.uniform(-hz, hz)),
    )


def clear_up_script(
    rng: np.random.Generator, style: SubjectStyle, scene: Scene
) -> list[list[_Step]]:
    """Left and right timelines (seconds) of the clear-up task."""
    queues: list[list[int]] = [[], []]
    for obj in scene.to_clear:
        x = scene.rest[obj, 0]
        cost_left = abs(x - scene.rest[LEFT, 0])
        cost_right = abs(x - scene.rest[RIGHT, 0]) - style.right_bias_mm
        queues[RIGHT if cost_right <= cost_left else LEFT].append(obj)
    queues = [[q[i] for i in rng.permutation(len(q))] for q in queues]
    lines = [_Timeline(rng, style), _Timeline(rng, style)]
    busy: list[tuple[float, float]] = []  # place intervals of the hand planned first
    first = int(rng.integers(2))
    for h in (first, 1 - first):
        line = lines[h]
        line.idle(rng.uniform(0.3, 2.0))
        for k, obj in enumerate(queues[h]):
            if k:
                gap = rng.uniform(0.0, 0.9)
                line.idle(gap if gap >= 0.3 else 0.0)
            dest = _box_slot(rng, scene, obj)
            start = scene.rest[h] if k == 0 else 0.5 * (scene.rest[h] + np.array(dest))
            reach = float(np.linalg.norm(scene.rest[obj] - start))
            carry = float(np.linalg.norm(np.array(dest) - scene.rest[obj]))
            # durations grow with the distance covered (peak hand speed stays below ~1.3 m/s)
            approach_s = line.dur(0.6, 0.15) + reach / 900.0 / style.speed
            lift_s = line.dur(0.95, 0.2)
            place_s = line.dur(1.1, 0.25) + carry / 900.0 / style.speed
            last = k == len(queues[h]) - 1
            back = float(np.linalg.norm(np.array(dest) - scene.rest[h])) * (1.0 if last else 0.5)
            retreat_s = line.dur(0.6, 0.15) + back / 900.0 / style.speed
            place_t0 = line.t + approach_s + lift_s
            wait = 0.0
            for b0, b1 in busy:  # the other hand is in the box: wait until it is out
                if place_t0 + wait < b1 + 0.15 and b0 - 0.15 < place_t0 + wait + place_s:
                    wait = b1 + 0.15 - place_t0
            if wait > 0.8:  # a long wait: start later (idle) instead of holding the object up
                line.idle(wait)
            else:
                lift_s += wait
            p0, p1 = line.pick(obj, (approach_s, lift_s, place_s, retreat_s), dest, last)
            if h == first:
                busy.append((p0, p1))
    return [lines[LEFT].steps, lines[RIGHT].steps]


def to_frames(steps: list[list[_Step]], scene: Scene, fps: int, rng: np.random.Generator) -> Plan:
    """Fix the take length (idle tail, time scaling to MIN/MAX_SECONDS) and convert to frames."""
    end = max((s[-1][1] for s in steps if s), default=0.0) + rng.uniform(0.5, 1.5)
    scale = 1.0
    if end > MAX_SECONDS:
        scale = MAX_SECONDS / end
    elif end < MIN_SECONDS:
        scale = min(MIN_SECONDS / end, 1.3)
    n_frames = round(max(end * scale, MIN_SECONDS) * fps)
    hands: list[list[Segment]] = []
    for line in steps:
        segs: list[Segment] = []
        prev = 0
        for _t0, t1, action, target, motion, carry, dest in line:
            f1 = max(prev + 1, round(t1 * scale * fps))
            segs.append(Segment(prev, f1, action, target, motion, carry, dest))
            prev = f1
        if prev >= n_frames - 1:  # keep at least two idle frames at the end
            n_frames = prev + 2
        hands.append(segs)
    for segs in hands:  # the final idle runs to the end (merged with a trailing idle)
        start = segs[-1].end if segs else 0
        if segs and segs[-1].action == "idle":
            start = segs.pop().start
        segs.append(Segment(start, n_frames, "idle", None, "idle"))
    return Plan(scene, fps, n_frames, (hands[LEFT], hands[RIGHT]))
