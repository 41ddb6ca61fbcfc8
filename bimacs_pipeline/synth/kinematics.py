"""Rendering a plan into noise-free object boxes: the kinematic simulation.

Hands are rendered segment by segment (one vectorised primitive per segment, see
:mod:`bimacs_pipeline.synth.motion`); a carried object follows its hand: from the first frame
of the lift to the last frame of the place its centre is ``hand - grip_offset`` (the hand sits on
top of the object's box, overlapping it by :data:`GRIP_OVERLAP` mm, so hand and object are in
contact), plus a pouring shift; before it rests where the scene put it, after it rests where it
was placed. The slow hand sway is added to the hands only, after the carried objects are fixed
(it models the hand detector's centre wandering on the hand, not a motion of the grip).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bimacs_pipeline.synth import motion as mo
from bimacs_pipeline.synth.scene import LEFT, TABLE_Y, Scene
from bimacs_pipeline.synth.script import Plan, Segment
from bimacs_pipeline.synth.style import SubjectStyle

#: How deep a gripping hand's box overlaps the gripped object's box (mm).
GRIP_OVERLAP = 25.0


@dataclass
class Kinematics:
    """Noise-free scene state per frame."""

    centres: np.ndarray  # (T, N, 3) mm
    extents: np.ndarray  # (T, N, 3) mm

    def boxes(self) -> np.ndarray:
        """(T, N, 6) boxes ``[x0, x1, y0, y1, z0, z1]``."""
        lo, hi = self.centres - self.extents / 2, self.centres + self.extents / 2
        out = np.empty((*self.centres.shape[:2], 6))
        out[..., 0::2], out[..., 1::2] = lo, hi
        return out


class _Renderer:
    def __init__(self, plan: Plan, style: SubjectStyle, rng: np.random.Generator) -> None:
        self.plan, self.style, self.rng = plan, style, rng
        self.scene: Scene = plan.scene
        T, N = plan.n_frames, self.scene.n
        self.ext = np.repeat(self.scene.rest_ext()[None], T, axis=0)  # (T, N, 3)
        self.shift = np.zeros((T, N, 3))  # carried objects' centre shift (pouring)
        self.hands = np.repeat(self.scene.rest[None, :2], T, axis=0)  # (T, 2, 3)
        self.cur = self.scene.rest.copy()  # (N, 3) where each object rests now
        self.hand_h = self.scene.kinds[0].rest[1]
        box = self.scene.roles.get("box")
        self.clear_top = (
            TABLE_Y
            if box is None
            else float(self.scene.rest[box, 1] + self.scene.kinds[box].rest[1] / 2)
        )

    def grip(self, ext: np.ndarray) -> np.ndarray:
        """(..., 3) hand-centre minus object-centre for a top grip on extents ``ext``."""
        off = np.zeros(ext.shape)
        off[..., 1] = self.hand_h / 2 + ext[..., 1] / 2 - GRIP_OVERLAP
        return off

    def fps_n(self, seconds: float, n: int, frac: float) -> int:
        return max(1, min(round(seconds * self.plan.fps / self.style.speed), int(frac * n)))

    # --- one primitive per motion kind ------------------------------------------------------
    def segment(self, h: int, seg: Segment, p: np.ndarray) -> np.ndarray:
        n, amp, kinds = seg.end - seg.start, self.style.amplitude, self.scene.kinds
        sl = slice(seg.start, seg.end)
        if seg.carry is not None:  # carried upright unless a primitive says otherwise
            self.ext[sl, seg.carry] = kinds[seg.carry].held
        if seg.motion in ("idle", "hold"):
            return mo.hold(p, n)
        if seg.motion == "approach_top":
            o = seg.target
            goal = self.cur[o] + self.grip(np.array(kinds[o].rest))
            return mo.transit(p, goal, n, arc=40.0 * amp)
        if seg.motion == "approach_side":
            o = seg.target
            side = 1.0 if h == LEFT else -1.0
            dx = kinds[o].rest[0] / 2 + kinds[h].rest[0] / 2 - GRIP_OVERLAP
            goal = self.cur[o] + np.array([side * dx, 10.0, 0.0])
            return mo.transit(p, goal, n, arc=40.0 * amp)
        if seg.motion == "lift":
            o = seg.carry
            rest, held = np.array(kinds[o].rest), np.array(kinds[o].held)
            self.ext[sl, o] = mo.blend(rest, held, n)
            bottom = TABLE_Y + 110.0 * amp
            goal = p + np.array([self.rng.normal(0, 12.0), 0.0, self.rng.normal(0, 12.0)])
            goal[1] = bottom + held[1] + self.hand_h / 2 - GRIP_OVERLAP
            k = self.fps_n(1.0, n, 1.0)
            return np.concatenate([mo.transit(p, goal, k), mo.hold(goal, n - k)])
        if seg.motion == "stir":
            return self.stir(seg, p, n)
        if seg.motion == "pour":
            return self.pour(h, seg, p, n)
        if seg.motion == "place":
            o = seg.carry
            rest, held = np.array(kinds[o].rest), np.array(kinds[o].held)
            dest = np.array(seg.dest)
            goal = dest + self.grip(rest)
            above = goal.copy()
            above[1] = max(
                goal[1] + 60.0 * amp,
                self.clear_top + 40.0 + held[1] + self.hand_h / 2 - GRIP_OVERLAP,
            )
            na = max(1, int(0.6 * n))
            nb = n - na
            self.ext[sl, o] = np.concatenate([mo.hold(held, na), mo.blend(held, rest, nb)])
            self.cur[o] = dest
            return np.concatenate(
                [mo.transit(p, above, na, arc=30.0 * amp), mo.transit(above, goal, nb)]
            )
        if seg.motion == "withdraw":
            goal = p + 0.5 * (self.scene.rest[h] - p) + np.array([0.0, 60.0, 0.0])
            return mo.transit(p, goal, n)
        if seg.motion == "retreat":
            return mo.transit(p, self.scene.rest[h], n, arc=40.0 * amp)
        raise ValueError(f"unknown motion {seg.motion!r}")

    def stir(self, seg: Segment, p: np.ndarray, n: int) -> np.ndarray:
        """Lower the whisk into the bowl, stir in circles, raise it out of the bowl."""
        bowl, whisk = seg.target, seg.carry
        eb, ew = np.array(self.scene.kinds[bowl].rest), np.array(self.scene.kinds[whisk].held)
        cb = self.cur[bowl]
        inside = np.array([cb[0], cb[1] - eb[1] / 2 + 20.0 + ew[1] / 2, cb[2]])
        hand_in = inside + self.grip(ew)
        hand_out = hand_in + np.array([0.0, eb[1] + 20.0, 0.0])
        na, nc = self.fps_n(1.0, n, 0.25), self.fps_n(0.7, n, 0.2)
        nb = n - na - nc
        radius = min(0.2 * eb[0] * self.style.amplitude, (eb[0] - ew[0]) / 2 / 1.15 - 10.0)
        ring = mo.hold(hand_in, nb) + mo.circle(
            nb, self.plan.fps, radius, self.style.stir_hz, self.rng.uniform(0, 2 * np.pi)
        )
        return np.concatenate(
            [mo.transit(p, hand_in, na, arc=50.0), ring, mo.transit(ring[-1], hand_out, nc)]
        )

    def pour(self, h: int, seg: Segment, p: np.ndarray, n: int) -> np.ndarray:
        """Bring the bottle beside and above the bowl, tip it towards the bowl, shake, tip back.
        The tipped bottle's axis-aligned box widens and flattens; its bottom stays 30 mm above
        the bowl's rim."""
        bowl, bottle = seg.target, seg.carry
        eb, e = np.array(self.scene.kinds[bowl].rest), np.array(self.scene.kinds[bottle].held)
        cb = self.cur[bowl]
        side = 1.0 if h == LEFT else -1.0
        na = self.fps_n(1.2, n, 0.25)
        nt = n - na
        peak = np.deg2rad(self.rng.uniform(95.0, 125.0))
        theta = mo.tilt_profile(nt, self.plan.fps, peak, 4.0, self.rng.uniform(2.0, 3.0))
        ext = mo.tilted_extents(e, theta)  # (nt, 3)
        f = seg.start + na
        self.ext[f : seg.end, bottle] = ext
        self.shift[f : seg.end, bottle, 0] = -side * 0.25 * e[1] * np.sin(theta)
        rim = cb[1] + eb[1] / 2
        hand = np.empty((nt, 3))
        hand[:, 0] = cb[0] + side * (eb[0] / 2 + e[0] / 2 + 30.0)
        hand[:, 1] = rim + 30.0 + ext[:, 1] + self.hand_h / 2 - GRIP_OVERLAP
        hand[:, 2] = cb[2]
        hand += 0.25 * mo.circle(nt, self.plan.fps, 12.0, 2.4, 0.0)  # small shaking
        return np.concatenate([mo.transit(p, hand[0], na, arc=40.0), hand])

    # --- whole take ---------------------------------------------------------------------------
    def run(self) -> Kinematics:
        T = self.plan.n_frames
        carried: list[tuple[int, int, int, int]] = []  # (hand, object, first frame, end frame)
        for h, segs in enumerate(self.plan.hands):
            p = self.scene.rest[h].copy()
            for seg in segs:
                path = self.segment(h, seg, p)
                self.hands[seg.start : seg.end, h] = path
                p = path[-1]
                if seg.carry is not None:
                    last = carried[-1] if carried else None
                    if last is not None and last[:2] == (h, seg.carry) and last[3] == seg.start:
                        carried[-1] = (h, seg.carry, last[2], seg.end)
                    else:
                        carried.append((h, seg.carry, seg.start, seg.end))
        centres = np.repeat(self.scene.rest[None], T, axis=0)  # (T, N, 3)
        for h, o, f0, f1 in carried:
            sl = slice(f0, f1)
            centres[sl, o] = self.hands[sl, h] - self.grip(self.ext[sl, o]) + self.shift[sl, o]
            centres[f1:, o] = centres[f1 - 1, o]
        for h in range(2):
            centres[:, h] = self.hands[:, h] + mo.sway(
                T, self.plan.fps, self.style.tremor_mm, self.rng
            )
        return Kinematics(centres, self.ext)


def render(plan: Plan, style: SubjectStyle, rng: np.random.Generator) -> Kinematics:
    """Noise-free centres and extents of every object in every frame of ``plan``."""
    return _Renderer(plan, style, rng).run()
