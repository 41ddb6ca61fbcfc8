"""Trajectory primitives, each vectorised over the frames of one segment.

All functions return arrays over ``n`` frames; a segment's frame k (0-based) is at phase
``s = (k + 1) / n``, so a segment ends exactly on its target and the next segment starts where
it ended. Point-to-point motions follow the minimum-jerk profile
``s -> 10 s^3 - 15 s^4 + 6 s^5`` (zero velocity and acceleration at both ends).
"""

from __future__ import annotations

import numpy as np


def phase(n: int) -> np.ndarray:
    """(n,) linear phase in (0, 1], ending at 1."""
    return np.arange(1, n + 1, dtype=np.float64) / max(n, 1)


def min_jerk(n: int) -> np.ndarray:
    """(n,) minimum-jerk profile from 0 (before the first frame) to 1 (at the last)."""
    s = phase(n)
    return s**3 * (10.0 - 15.0 * s + 6.0 * s**2)


def transit(p0: np.ndarray, p1: np.ndarray, n: int, arc: float = 0.0) -> np.ndarray:
    """(n, 3) minimum-jerk path from ``p0`` to ``p1``, raised by ``arc`` mm at mid-way (y up)."""
    s = min_jerk(n)[:, None]
    path = p0 + (p1 - p0) * s
    path[:, 1] += arc * np.sin(np.pi * s[:, 0])
    return path


def hold(p: np.ndarray, n: int) -> np.ndarray:
    """(n, 3) the point ``p`` repeated."""
    return np.repeat(np.asarray(p, dtype=np.float64)[None], n, axis=0)


def envelope(n: int, fps: float, ramp_s: float = 0.4) -> np.ndarray:
    """(n,) 0 -> 1 -> 0 smooth envelope with ``ramp_s`` second raised-cosine ramps."""
    k = max(1, min(round(ramp_s * fps), n // 2))
    env = np.ones(n)
    up = 0.5 - 0.5 * np.cos(np.pi * np.arange(1, k + 1) / (k + 1))
    env[:k] = up
    env[n - k :] = up[::-1]
    return env


def circle(n: int, fps: float, radius: float, hz: float, phase0: float) -> np.ndarray:
    """(n, 3) stirring offsets: a circle of ``radius`` mm in the table plane (x, z) at ``hz``,
    faded in and out, with a slight radius wobble."""
    t = np.arange(n) / fps
    ang = phase0 + 2.0 * np.pi * hz * t
    r = radius * envelope(n, fps) * (1.0 + 0.15 * np.sin(0.37 * 2.0 * np.pi * t + phase0))
    out = np.zeros((n, 3))
    out[:, 0] = r * np.cos(ang)
    out[:, 2] = r * np.sin(ang)
    return out


def tilt_profile(n: int, fps: float, peak: float, shake_deg: float, hz: float) -> np.ndarray:
    """(n,) pouring tilt angle in radians: up to ``peak`` (minimum jerk over the first 30%),
    a plateau with a small ``shake_deg`` oscillation, back to 0 over the last 25%."""
    n_up = max(1, int(0.3 * n))
    n_down = max(1, int(0.25 * n))
    n_mid = max(0, n - n_up - n_down)
    up = peak * min_jerk(n_up)
    t = np.arange(n_mid) / fps
    mid = peak + np.deg2rad(shake_deg) * np.sin(2.0 * np.pi * hz * t) * envelope(n_mid, fps, 0.3)
    down = peak * (1.0 - min_jerk(n_down))
    return np.concatenate([up, mid, down])[:n]


def tilted_extents(ext: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """(n, 3) axis-aligned extents of a box with extents ``ext`` rotated by ``theta`` (n,)
    radians about the camera's z axis (a bottle tipped sideways)."""
    c, s = np.abs(np.cos(theta)), np.abs(np.sin(theta))
    out = np.empty((theta.shape[0], 3))
    out[:, 0] = ext[0] * c + ext[1] * s
    out[:, 1] = ext[0] * s + ext[1] * c
    out[:, 2] = ext[2]
    return out


def blend(a: np.ndarray, b: np.ndarray, n: int) -> np.ndarray:
    """(n, len(a)) minimum-jerk interpolation from vector ``a`` to ``b``."""
    s = min_jerk(n)[:, None]
    return np.asarray(a)[None] + (np.asarray(b) - np.asarray(a))[None] * s


def sway(T: int, fps: float, amp: float, rng: np.random.Generator) -> np.ndarray:
    """(T, 3) slow physiological sway: three sinusoids per axis at 0.15-1.5 Hz, random phases,
    RMS about ``amp`` mm."""
    t = np.arange(T)[:, None, None] / fps  # (T, 1, 1)
    hz = rng.uniform(0.15, 1.5, size=(1, 3, 3))  # (1, axis, component)
    ph = rng.uniform(0.0, 2.0 * np.pi, size=(1, 3, 3))
    w = rng.uniform(0.5, 1.0, size=(1, 3, 3))
    w *= amp * np.sqrt(2.0 / (w**2).sum(axis=-1, keepdims=True))
    return (w * np.sin(2.0 * np.pi * hz * t + ph)).sum(axis=-1)
