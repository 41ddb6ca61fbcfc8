"""Vectorised spatial and dynamic relations between axis-aligned 3D boxes.

The engine evaluates the heuristic that wrote the Bimacs ``spatial_relations`` files
(``../shared/docs/bimacs-formats.md`` section 3) for all frames x ordered pairs at once, as numpy
arrays of shape (T, N, N) (frame, subject i, object j). The result is a bit mask per pair: bit r
is set when relation id r of :data:`bimacs_pipeline.vocab.RELATIONS` holds for (i, j).

Rules (s = subject box i, o = object box j; bounds as in :data:`BOX_AXES`):

- contact: the boxes overlap on all three axes, bounds inclusive (``s.x0 <= o.x1`` and
  ``o.x0 <= s.x1``, same for y and z). Symmetric.
- left of: ``s.x1 < o.x0``; right of: ``s.x0 > o.x1``; below/above use y
  (``s.y1 < o.y0``: s below o), behind/in front use z (``s.z1 < o.z0``: s behind o). Strict.
- inside: ``o.x0 < s.x0``, ``s.x1 < o.x1``, ``o.z0 < s.z0``, ``s.z1 < o.z1``,
  ``o.y0 < s.y0 <= o.y1``; then o surrounds s. ``compatible`` mode evaluates only s = the lower
  list index (the published writer's "s surrounds o" branch never fires, so "o inside s" is
  missed when the container comes first); ``corrected`` mode evaluates both orders.
- dynamic relations need finite, valid past boxes of both members (the given past boxes, or
  with ``past_offset`` k the boxes k frames earlier, clamped at frame 0). Contact in the past
  is the contact rule on the past boxes. With centres c, ``still`` means
  ``|c(now) - c(past)| < zeta / 2`` and d is the Euclidean distance between the two centres:

  - in contact now and in the past boxes: ``compatible``: both still -> moving together,
    neither still -> halting together (the files' meaning); ``corrected``: both still ->
    halting together, neither still -> moving together (the manual's meaning); exactly one
    still -> fixed moving together in both modes.
  - in contact in neither: ``d(now) - d(past) < -zeta`` -> getting close, ``> zeta`` -> moving
    apart, otherwise stable.
  - contact changed: no dynamic relation.
- temporal (id 15) is never produced. The diagonal and every pair with an invalid or
  non-finite member are 0. Index i is the i-th box as given (the files' list order).
- ``omit``: relations evaluated (contact still decides the dynamic relations) but not written,
  as the writer of the real recordings' files never writes contact, inside or surround.

All arithmetic is float64. ``zeta`` is in the boxes' own unit (the published files used 0.5
metres for ZED and 0.5 millimetres for OptiTrack).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np

from bimacs_pipeline.vocab import RELATION_ID, RELATIONS

#: Layout of the last axis of a box array.
BOX_AXES: tuple[str, ...] = ("x0", "x1", "y0", "y1", "z0", "z1")

N_RELATIONS = len(RELATIONS)
_R = RELATION_ID
_LEFT, _RIGHT = _R["left of"], _R["right of"]
#: Per axis x, y, z: (relation of s when s.hi < o.lo, relation of s when o.hi < s.lo).
_AXIS_RELATIONS = (("left of", "right of"), ("below", "above"), ("behind of", "in front of"))
#: the relation of (j, i) for each relation of (i, j): each axis pair and inside/surround swap
_CONVERSE = np.arange(N_RELATIONS)
for _a, _b in (*_AXIS_RELATIONS, ("inside", "surround")):
    _CONVERSE[_R[_a]], _CONVERSE[_R[_b]] = _R[_b], _R[_a]


@dataclass(frozen=True)
class RelationConfig:
    """Parameters of the relation heuristic; the defaults reproduce the published files."""

    zeta: float = 0.5  # distance-equality threshold, in the boxes' own unit
    mode: Literal["compatible", "corrected"] = "compatible"
    # None: use the past boxes given; k: the boxes k frames earlier (clamped at frame 0), which
    # then replace any past boxes / past validity passed to compute_relations.
    past_offset: int | None = None
    #: relation names never set in the result (the source's writer does not emit them)
    omit: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "omit", tuple(self.omit))
        if unknown := sorted(set(self.omit) - set(RELATIONS)):
            raise ValueError(f"unknown relations to omit {unknown}; known: {list(RELATIONS)}")

    @property
    def keep_mask(self) -> int:
        """The 16-bit mask of the relations written."""
        return 0xFFFF & ~sum(1 << RELATION_ID[r] for r in set(self.omit))


def _finite_valid(boxes: np.ndarray, valid: np.ndarray | None) -> np.ndarray:
    ok = np.isfinite(boxes).all(axis=-1)  # (T, N)
    return ok if valid is None else ok & np.asarray(valid, dtype=bool)


def _axes_first(boxes: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(np.moveaxis(boxes, -1, 0))  # (6, T, N)


def _separated(a: np.ndarray) -> np.ndarray:
    """``s.hi < o.lo`` per axis: (3, T, N, N), s left of / below / behind o."""
    return a[1::2, :, :, None] < a[0::2, :, None, :]


def _contact(sep: np.ndarray) -> np.ndarray:
    """Inclusive overlap on all three axes = separated on none, in either direction."""
    apart = sep[0] | sep[1] | sep[2]  # (T, N, N)
    return ~(apart | apart.transpose(0, 2, 1))


def _norm3(v: np.ndarray) -> np.ndarray:
    return np.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])


def shift_past(boxes: np.ndarray, valid: np.ndarray, offset: int) -> tuple[np.ndarray, np.ndarray]:
    """Boxes and validity ``offset`` frames earlier, clamped at frame 0: (T, N, 6), (T, N).

    Index i must denote the same object in every frame (track-ordered arrays).
    """
    if offset < 0:
        raise ValueError(f"past_offset must be >= 0, got {offset}")
    idx = np.maximum(np.arange(boxes.shape[0]) - offset, 0)
    return np.asarray(boxes)[idx], np.asarray(valid, dtype=bool)[idx]


Engine = Literal["auto", "numpy", "numba"]


def compute_relations(
    boxes: np.ndarray,
    past_boxes: np.ndarray | None,
    valid: np.ndarray,
    config: RelationConfig = RelationConfig(),
    past_valid: np.ndarray | None = None,
    engine: Engine = "auto",
) -> np.ndarray:
    """Relation bit masks for every frame and ordered pair.

    boxes (T, N, 6) float, past_boxes (T, N, 6) or None (then ``config.past_offset`` must be
    set), valid (T, N) bool, past_valid (T, N) bool or None (all past boxes valid when finite)
    -> masks (T, N, N) uint16, bit r set where relation id r holds with subject i, object j.
    With ``config.past_offset`` set, the past is ``shift_past(boxes, valid, offset)``.
    """
    b, pb, valid, past_valid = _checked(boxes, past_boxes, valid, config, past_valid)
    if engine == "numba" or (engine == "auto" and _numba_kernel() is not None):
        kernel = _numba_kernel()
        if kernel is None:
            raise ValueError("engine='numba' needs numba (pip install 'bimacs-taskgraph[fast]')")
        masks = _relations_kernel(kernel, b, pb, valid, config, past_valid)
    elif engine in ("auto", "numpy"):
        masks = _relations_numpy(b, pb, valid, config, past_valid)
    else:
        raise ValueError(f"unknown relation engine {engine!r}")
    if config.omit:
        masks &= np.uint16(config.keep_mask)
    return masks


def _checked(
    boxes: np.ndarray,
    past_boxes: np.ndarray | None,
    valid: np.ndarray,
    config: RelationConfig,
    past_valid: np.ndarray | None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """The arguments of :func:`compute_relations` checked, and the past chosen."""
    if config.mode not in ("compatible", "corrected"):
        raise ValueError(f"unknown relation mode {config.mode!r}")
    b = np.asarray(boxes, dtype=np.float64)
    if b.ndim != 3 or b.shape[-1] != len(BOX_AXES):
        raise ValueError(f"boxes must have shape (T, N, 6), got {b.shape}")
    valid = np.asarray(valid, dtype=bool)
    if config.past_offset is not None:
        pb, past_valid = shift_past(b, valid, config.past_offset)
    elif past_boxes is None:
        raise ValueError("past_boxes is None and config.past_offset is not set")
    else:
        pb = np.asarray(past_boxes, dtype=np.float64)
        if pb.shape != b.shape:
            raise ValueError(f"past_boxes shape {pb.shape} != boxes shape {b.shape}")
    return b, pb, valid, past_valid


def _relations_numpy(
    b: np.ndarray,
    pb: np.ndarray,
    valid: np.ndarray,
    config: RelationConfig,
    past_valid: np.ndarray | None,
) -> np.ndarray:
    """The numpy engine: every ordered pair at once as (T, N, N) arrays. The reference that
    the compiled kernel is tested against."""
    T, N, _ = b.shape
    ok = _finite_valid(b, valid)  # (T, N)
    past_ok = ok & _finite_valid(pb, past_valid)
    off_diag = ~np.eye(N, dtype=bool)
    pair_ok = ok[:, :, None] & ok[:, None, :] & off_diag  # (T, N, N)
    dyn_ok = past_ok[:, :, None] & past_ok[:, None, :] & off_diag
    # NaN-free copies so that comparisons never warn; masked out by pair_ok / dyn_ok anyway.
    b = np.where(ok[..., None], b, 0.0)
    pb = np.where(past_ok[..., None], pb, 0.0)

    a, pa = _axes_first(b), _axes_first(pb)  # (6, T, N)
    masks = np.zeros((T, N, N), dtype=np.uint16)

    def put(name: str, cond: np.ndarray) -> None:  # set bit RELATION_ID[name] where cond
        masks[...] |= cond.view(np.uint8) << np.uint16(_R[name])

    sep = _separated(a)  # (3, T, N, N)
    contact = _contact(sep)
    put("contact", contact)
    for k, (lower, upper) in enumerate(_AXIS_RELATIONS):
        put(lower, sep[k])  # s.hi < o.lo
        put(upper, sep[k].transpose(0, 2, 1))  # o.hi < s.lo

    s, o = a[:, :, :, None], a[:, :, None, :]  # subject i, object j: (6, T, N, 1), (6, T, 1, N)
    inside = (
        (o[0] < s[0]) & (s[1] < o[1])
        & (o[4] < s[4]) & (s[5] < o[5])
        & (o[2] < s[2]) & (s[2] <= o[3])
    )  # fmt: skip
    if config.mode == "compatible":
        inside &= np.triu(np.ones((N, N), dtype=bool), k=1)  # s must be the lower index
    put("inside", inside)
    put("surround", inside.transpose(0, 2, 1))

    # Dynamic relations.
    past_contact = _contact(_separated(pa))
    c, pc = 0.5 * (a[0::2] + a[1::2]), 0.5 * (pa[0::2] + pa[1::2])  # centres (3, T, N)
    still = _norm3(c - pc) < config.zeta / 2  # (T, N)
    n_still = still[:, :, None].astype(np.int8) + still[:, None, :]  # (T, N, N)
    touching = contact & past_contact & dyn_ok
    both, neither = ("moving together", "halting together")
    if config.mode == "corrected":
        both, neither = neither, both
    put(both, touching & (n_still == 2))
    put(neither, touching & (n_still == 0))
    put("fixed moving together", touching & (n_still == 1))
    apart = ~contact & ~past_contact & dyn_ok
    d_now = _norm3(c[:, :, :, None] - c[:, :, None, :])  # (T, N, N)
    delta = d_now - _norm3(pc[:, :, :, None] - pc[:, :, None, :])
    put("getting close", apart & (delta < -config.zeta))
    put("moving apart", apart & (delta > config.zeta))
    put("stable", apart & (np.abs(delta) <= config.zeta))

    masks *= pair_ok  # diagonal and pairs with an invalid member
    return masks


# --- the compiled kernel (numba, optional) --------------------------------------------------


def _bits() -> np.ndarray:
    """Relation ids the kernel sets, in a fixed order (see ``_kernel_source``)."""
    names = ("contact", "left of", "right of", "below", "above", "behind of", "in front of",
             "inside", "surround", "moving together", "halting together",
             "fixed moving together", "getting close", "moving apart", "stable")  # fmt: skip
    return np.array([_R[n] for n in names], dtype=np.int64)


def _kernel_source(b, pb, ok, past_ok, zeta, corrected, ids, converse, masks):
    """The heuristic per frame and pair i < j, as loops (compiled by numba; the same float64
    operations in the same order as the numpy engine, so the same masks). ``ids``: relation
    ids in :func:`_bits` order; ``converse``: _CONVERSE."""
    T, N = ok.shape
    half = zeta / 2
    for t in range(T):
        for i in range(N):
            if not ok[t, i]:
                continue
            for j in range(i + 1, N):
                if not ok[t, j]:
                    continue
                s0, s1, s2, s3, s4, s5 = b[t, i, 0], b[t, i, 1], b[t, i, 2], b[t, i, 3], b[t, i, 4], b[t, i, 5]  # noqa: E501
                o0, o1, o2, o3, o4, o5 = b[t, j, 0], b[t, j, 1], b[t, j, 2], b[t, j, 3], b[t, j, 4], b[t, j, 5]  # noqa: E501
                lx, rx, ly, ry, lz, rz = s1 < o0, o1 < s0, s3 < o2, o3 < s2, s5 < o4, o5 < s4
                contact = not (lx or rx or ly or ry or lz or rz)
                f = 0
                if contact:
                    f |= 1 << ids[0]
                if lx:
                    f |= 1 << ids[1]
                if rx:
                    f |= 1 << ids[2]
                if ly:
                    f |= 1 << ids[3]
                if ry:
                    f |= 1 << ids[4]
                if lz:
                    f |= 1 << ids[5]
                if rz:
                    f |= 1 << ids[6]
                if o0 < s0 and s1 < o1 and o4 < s4 and s5 < o5 and o2 < s2 and s2 <= o3:
                    f |= 1 << ids[7]  # i inside j
                if corrected and s0 < o0 and o1 < s1 and s4 < o4 and o5 < s5 and s2 < o2 and (
                    o2 <= s3
                ):
                    f |= 1 << ids[8]  # j inside i: i surrounds j
                if past_ok[t, i] and past_ok[t, j]:
                    p0, p1, p2, p3, p4, p5 = pb[t, i, 0], pb[t, i, 1], pb[t, i, 2], pb[t, i, 3], pb[t, i, 4], pb[t, i, 5]  # noqa: E501
                    q0, q1, q2, q3, q4, q5 = pb[t, j, 0], pb[t, j, 1], pb[t, j, 2], pb[t, j, 3], pb[t, j, 4], pb[t, j, 5]  # noqa: E501
                    past_contact = not (
                        p1 < q0 or q1 < p0 or p3 < q2 or q3 < p2 or p5 < q4 or q5 < p4
                    )
                    ci = (0.5 * (s0 + s1), 0.5 * (s2 + s3), 0.5 * (s4 + s5))
                    cj = (0.5 * (o0 + o1), 0.5 * (o2 + o3), 0.5 * (o4 + o5))
                    pi = (0.5 * (p0 + p1), 0.5 * (p2 + p3), 0.5 * (p4 + p5))
                    pj = (0.5 * (q0 + q1), 0.5 * (q2 + q3), 0.5 * (q4 + q5))
                    if contact and past_contact:
                        d0, d1, d2 = ci[0] - pi[0], ci[1] - pi[1], ci[2] - pi[2]
                        e0, e1, e2 = cj[0] - pj[0], cj[1] - pj[1], cj[2] - pj[2]
                        n = int(np.sqrt(d0 * d0 + d1 * d1 + d2 * d2) < half) + int(
                            np.sqrt(e0 * e0 + e1 * e1 + e2 * e2) < half
                        )
                        if n == 2:
                            f |= 1 << ids[9 if not corrected else 10]
                        elif n == 0:
                            f |= 1 << ids[10 if not corrected else 9]
                        else:
                            f |= 1 << ids[11]
                    elif not contact and not past_contact:
                        d0, d1, d2 = ci[0] - cj[0], ci[1] - cj[1], ci[2] - cj[2]
                        e0, e1, e2 = pi[0] - pj[0], pi[1] - pj[1], pi[2] - pj[2]
                        delta = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2) - np.sqrt(
                            e0 * e0 + e1 * e1 + e2 * e2
                        )
                        if delta < -zeta:
                            f |= 1 << ids[12]
                        if delta > zeta:
                            f |= 1 << ids[13]
                        if abs(delta) <= zeta:
                            f |= 1 << ids[14]
                g = 0
                for r in range(16):
                    if (f >> r) & 1:
                        g |= 1 << converse[r]
                masks[t, i, j] = f
                masks[t, j, i] = g


_KERNEL: list = []  # [the compiled kernel or None], filled on first use


def _numba_kernel() -> Callable | None:
    """The compiled kernel, or None without numba (imported on first use: it takes a while)."""
    if not _KERNEL:
        try:
            import numba
        except ImportError:
            _KERNEL.append(None)
        else:
            _KERNEL.append(numba.njit(cache=True, nogil=True)(_kernel_source))
    return _KERNEL[0]


def _relations_kernel(
    kernel: Callable,
    b: np.ndarray,
    pb: np.ndarray,
    valid: np.ndarray,
    config: RelationConfig,
    past_valid: np.ndarray | None,
) -> np.ndarray:
    T, N, _ = b.shape
    ok = _finite_valid(b, valid)
    past_ok = ok & _finite_valid(pb, past_valid)
    masks = np.zeros((T, N, N), dtype=np.uint16)
    kernel(
        np.ascontiguousarray(b), np.ascontiguousarray(pb), ok, past_ok, float(config.zeta),
        config.mode == "corrected", _bits(), _CONVERSE, masks,
    )  # fmt: skip
    return masks


def masks_to_triples(
    masks: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(T, N, N) bit masks -> (frame, subject, object, relation) int64 arrays, sorted in that
    lexicographic order."""
    m = np.asarray(masks, dtype=np.uint16)
    bits = (m[..., None] >> np.arange(N_RELATIONS, dtype=np.uint16)) & np.uint16(1)
    f, s, o, r = np.nonzero(bits)  # C order: sorted by (frame, subject, object, relation)
    return f.astype(np.int64), s.astype(np.int64), o.astype(np.int64), r.astype(np.int64)


def triples_to_masks(
    frame: np.ndarray,
    subject: np.ndarray,
    object_: np.ndarray,
    relation: np.ndarray,
    shape: tuple[int, int],
) -> np.ndarray:
    """Inverse of :func:`masks_to_triples`; ``shape`` = (T, N) -> masks (T, N, N) uint16."""
    T, N = shape
    rel = np.asarray(relation, dtype=np.int64)
    if rel.size and (rel.min() < 0 or rel.max() >= N_RELATIONS):
        raise ValueError(f"relation ids must lie in [0, {N_RELATIONS})")
    masks = np.zeros((T, N, N), dtype=np.uint16)
    bits = (np.uint16(1) << rel.astype(np.uint16)).astype(np.uint16)
    np.bitwise_or.at(masks, (np.asarray(frame), np.asarray(subject), np.asarray(object_)), bits)
    return masks


def mirror_masks(masks: np.ndarray) -> np.ndarray:
    """Swap the 'left of' and 'right of' bits (negating the lateral x axis)."""
    m = np.asarray(masks, dtype=np.uint16)
    left, right = np.uint16(1 << _LEFT), np.uint16(1 << _RIGHT)
    out = m & ~(left | right)
    out |= np.where(m & left, right, 0).astype(np.uint16)
    out |= np.where(m & right, left, 0).astype(np.uint16)
    return out
