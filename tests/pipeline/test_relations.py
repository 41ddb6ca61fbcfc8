"""Tests of the vectorised relation engine: the real published files, then literal fixtures."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from bimacs_pipeline.relations import (
    BOX_AXES,
    RelationConfig,
    compute_relations,
    masks_to_triples,
    mirror_masks,
    shift_past,
    triples_to_masks,
)
from bimacs_pipeline.vocab import RELATION_ID, RELATIONS
from tests._raw_bimacs import ARCHIVES, REAL_DIR, RawTake, read_archive, reference_frame

NOT_IN_FILES = {RELATION_ID[n] for n in ("contact", "inside", "surround", "temporal")}
DYNAMIC = {RELATION_ID[n] for n in RELATIONS[9:15]}
COMPATIBLE, CORRECTED = RelationConfig(), RelationConfig(mode="corrected")


# --- the real recordings -------------------------------------------------------------------


@pytest.fixture(scope="module")
def real_takes() -> list[RawTake]:
    missing = [a for a in ARCHIVES if not (REAL_DIR / a).exists()]
    if missing:
        pytest.skip(f"real recordings absent: {', '.join(missing)} not under {REAL_DIR}")
    return [take for a in ARCHIVES for take in read_archive(REAL_DIR / a)]


def _triples(*arrays: np.ndarray) -> set[tuple[int, int, int, int]]:
    return set(zip(*(np.asarray(a).tolist() for a in arrays), strict=True))


@pytest.mark.real
def test_real_takes_are_all_there(real_takes: list[RawTake]) -> None:
    assert len(real_takes) == 28
    for archive in ARCHIVES:
        assert sum(t.name.startswith(archive) for t in real_takes) == 14
    assert sum(t.boxes.shape[0] for t in real_takes) > 18_000


@pytest.mark.real
def test_reproduces_published_relation_files(real_takes: list[RawTake]) -> None:
    failures = []
    for take in real_takes:
        want = _triples(take.rel_frame, take.rel_subject, take.rel_object, take.rel_relation)
        assert not {r for *_, r in want} & NOT_IN_FILES, take.name
        masks = compute_relations(take.boxes, take.past_boxes, take.valid, COMPATIBLE)
        got = {t for t in _triples(*masks_to_triples(masks)) if t[3] not in NOT_IN_FILES}
        if got != want:
            miss = Counter(RELATIONS[r] for *_, r in want - got)
            extra = Counter(RELATIONS[r] for *_, r in got - want)
            failures.append(f"{take.name}: missing {dict(miss)}, extra {dict(extra)}")
    assert not failures, "\n".join(failures)


@pytest.mark.real
def test_real_files_contain_every_written_relation(real_takes: list[RawTake]) -> None:
    present = set(np.concatenate([t.rel_relation for t in real_takes]).tolist())
    assert present == set(range(1, 7)) | DYNAMIC


@pytest.mark.real
def test_matches_literal_reference_on_real_frames(real_takes: list[RawTake]) -> None:
    for take in real_takes[::7]:
        masks = compute_relations(take.boxes, take.past_boxes, take.valid)
        f, s, o, r = masks_to_triples(masks)
        for t in range(0, take.boxes.shape[0], 50):
            n = int(take.valid[t].sum())
            ref = reference_frame(take.boxes[t, :n].tolist(), take.past_boxes[t, :n].tolist())
            sel = f == t
            got = {(i, j, RELATIONS[k]) for i, j, k in zip(s[sel], o[sel], r[sel], strict=True)}
            assert got == ref, (take.name, t)


@pytest.mark.real
def test_modes_differ_only_where_documented(real_takes: list[RawTake]) -> None:
    mt, ht = RELATION_ID["moving together"], RELATION_ID["halting together"]
    extra_inside = 0
    for take in real_takes:
        a = compute_relations(take.boxes, take.past_boxes, take.valid, COMPATIBLE)
        b = compute_relations(take.boxes, take.past_boxes, take.valid, CORRECTED)
        keep = np.uint16(0xFFFF & ~((1 << mt) | (1 << ht) | (1 << 7) | (1 << 8)))
        np.testing.assert_array_equal(a & keep, b & keep)
        np.testing.assert_array_equal((a >> mt) & 1, (b >> ht) & 1)
        np.testing.assert_array_equal((a >> ht) & 1, (b >> mt) & 1)
        assert not np.any(a & ~b & np.uint16(3 << 7))  # corrected adds inside/surround only
        extra_inside += int(np.count_nonzero((b & ~a) & np.uint16(1 << 7)))
    assert extra_inside > 0  # ZED whisk-in-bowl frames hit the list-order quirk


# --- literal fixtures ------------------------------------------------------------------------


def box(x0: float, x1: float, y0: float, y1: float, z0: float, z1: float) -> list[float]:
    return [x0, x1, y0, y1, z0, z1]


UNIT = box(0, 1, 0, 1, 0, 1)


def rels(
    boxes: list[list[float]],
    past: list[list[float]] | None = None,
    config: RelationConfig = COMPATIBLE,
    valid: list[bool] | None = None,
) -> dict[tuple[int, int], set[str]]:
    """One frame -> {(subject, object): relation names}; past defaults to the boxes (still)."""
    b = np.array([boxes], dtype=float)
    p = np.array([past if past is not None else boxes], dtype=float)
    v = np.array([valid if valid is not None else [True] * len(boxes)])
    masks = compute_relations(b, p, v, config)
    out: dict[tuple[int, int], set[str]] = {}
    for _, s, o, r in zip(*masks_to_triples(masks), strict=True):
        out.setdefault((int(s), int(o)), set()).add(RELATIONS[r])
    return out


def spatial(d: dict[tuple[int, int], set[str]], i: int, j: int) -> set[str]:
    return {n for n in d.get((i, j), set()) if RELATION_ID[n] not in DYNAMIC}


def dynamic(d: dict[tuple[int, int], set[str]], i: int, j: int) -> set[str]:
    return {n for n in d.get((i, j), set()) if RELATION_ID[n] in DYNAMIC}


def test_box_axes() -> None:
    assert BOX_AXES == ("x0", "x1", "y0", "y1", "z0", "z1")


def test_left_right() -> None:
    d = rels([UNIT, box(2, 3, 0, 1, 0, 1)])
    assert spatial(d, 0, 1) == {"left of"} and spatial(d, 1, 0) == {"right of"}
    d = rels([box(2, 3, 0, 1, 0, 1), UNIT])  # list order does not matter
    assert spatial(d, 0, 1) == {"right of"} and spatial(d, 1, 0) == {"left of"}


def test_below_above_and_behind_in_front() -> None:
    d = rels([UNIT, box(0, 1, 5, 6, 0, 1)])
    assert spatial(d, 0, 1) == {"below"} and spatial(d, 1, 0) == {"above"}
    d = rels([UNIT, box(0, 1, 0, 1, -3, -2)])  # z grows towards the camera: s.z0 > o.z1
    assert spatial(d, 0, 1) == {"in front of"} and spatial(d, 1, 0) == {"behind of"}


def test_contact_bounds_inclusive_and_directions_strict() -> None:
    for cfg in (COMPATIBLE, CORRECTED):
        d = rels([UNIT, box(1, 2, 1, 2, 1, 2)], config=cfg)  # touching at one corner
        assert spatial(d, 0, 1) == {"contact"} == spatial(d, 1, 0)
    d = rels([UNIT, box(1.001, 2, 0, 1, 0, 1)])
    assert spatial(d, 0, 1) == {"left of"}


def test_diagonal_and_temporal_never_set() -> None:
    rng = np.random.default_rng(0)
    lo = rng.uniform(-5, 5, (20, 6, 3))
    b = np.stack([lo, lo + rng.uniform(0.1, 3, lo.shape)], -1).reshape(20, 6, 6)
    past = b + rng.normal(0, 0.5, b.shape)
    m = compute_relations(b, past, np.ones((20, 6), bool))
    assert not m[:, np.arange(6), np.arange(6)].any()
    assert not (m >> RELATION_ID["temporal"]).any()
    for name in ("contact", *RELATIONS[9:15]):  # symmetric relations
        bit = (m >> RELATION_ID[name]) & 1
        np.testing.assert_array_equal(bit, bit.transpose(0, 2, 1))
    for x, y in (("left of", "right of"), ("below", "above"), ("behind of", "in front of")):
        np.testing.assert_array_equal(
            (m >> RELATION_ID[x]) & 1, ((m >> RELATION_ID[y]) & 1).transpose(0, 2, 1)
        )
    for t in range(20):  # and the literal per-pair reading of the formats doc
        triples = zip(*masks_to_triples(m[t : t + 1]), strict=True)
        got = {(int(i), int(j), RELATIONS[r]) for _, i, j, r in triples}
        assert got == reference_frame(b[t].tolist(), past[t].tolist())


CUP = box(0, 10, 0, 10, 0, 10)


@pytest.mark.parametrize(
    ("item", "inside"),
    [
        (box(2, 3, 1, 4, 2, 3), True),
        (box(2, 3, 1, 14, 2, 3), True),  # may stick out of the top
        (box(2, 3, 10, 14, 2, 3), True),  # o.y0 < s.y0 <= o.y1: bottom on the rim still counts
        (box(2, 3, 0, 4, 2, 3), False),  # bottom on the container's bottom: strict
        (box(0, 3, 1, 4, 2, 3), False),  # strict in x
        (box(2, 10, 1, 4, 2, 3), False),
        (box(2, 3, 1, 4, 2, 10), False),  # strict in z
    ],
)
def test_inside_bounds(item: list[float], inside: bool) -> None:
    d = rels([item, CUP])
    assert ("inside" in spatial(d, 0, 1)) is inside
    assert ("surround" in spatial(d, 1, 0)) is inside
    assert "contact" in spatial(d, 0, 1)


def test_inside_list_order_quirk() -> None:
    d = rels([CUP, box(2, 3, 1, 4, 2, 3)])  # container listed first: missed by the files
    assert spatial(d, 1, 0) == {"contact"} and spatial(d, 0, 1) == {"contact"}
    d = rels([CUP, box(2, 3, 1, 4, 2, 3)], config=CORRECTED)
    assert spatial(d, 1, 0) == {"contact", "inside"}
    assert spatial(d, 0, 1) == {"contact", "surround"}


def test_moving_together_meaning() -> None:
    a, b = UNIT, box(1, 2, 0, 1, 0, 1)
    moved = [box(0, 1, 1, 2, 0, 1), box(1, 2, 1, 2, 0, 1)]  # both moved by 1 > zeta / 2
    for cfg, both_still, both_moved in (
        (COMPATIBLE, "moving together", "halting together"),
        (CORRECTED, "halting together", "moving together"),
    ):
        assert dynamic(rels([a, b], config=cfg), 0, 1) == {both_still}
        d = rels([a, b], past=moved, config=cfg)
        assert dynamic(d, 0, 1) == {both_moved} == dynamic(d, 1, 0)
        d = rels([a, b], past=[a, box(1, 2, 0.5, 1.5, 0, 1)], config=cfg)
        assert dynamic(d, 0, 1) == {"fixed moving together"} == dynamic(d, 1, 0)


def test_still_threshold_is_strict_half_zeta() -> None:
    a, b = UNIT, box(1, 2, 0, 1, 0, 1)
    d = rels([a, b], past=[a, box(1, 2, 0.25, 1.25, 0, 1)])  # moved exactly zeta / 2
    assert dynamic(d, 0, 1) == {"fixed moving together"}
    d = rels([a, b], past=[a, box(1, 2, 0.2, 1.2, 0, 1)])
    assert dynamic(d, 0, 1) == {"moving together"}


@pytest.mark.parametrize(
    ("past_x0", "expected"),
    [
        (10.6, "getting close"),  # d 10 now, 10.6 before: delta -0.6 < -zeta
        (10.5, "stable"),  # delta exactly -zeta
        (10.0, "stable"),
        (9.5, "stable"),  # delta exactly +zeta
        (9.4, "moving apart"),
    ],
)
def test_getting_close_moving_apart_stable(past_x0: float, expected: str) -> None:
    now = [UNIT, box(10, 11, 0, 1, 0, 1)]
    d = rels(now, past=[UNIT, box(past_x0, past_x0 + 1, 0, 1, 0, 1)])
    assert dynamic(d, 0, 1) == {expected} == dynamic(d, 1, 0)
    assert spatial(d, 0, 1) == {"left of"}


def test_contact_changed_gives_no_dynamic_relation() -> None:
    touching, apart = [UNIT, box(1, 2, 0, 1, 0, 1)], [UNIT, box(5, 6, 0, 1, 0, 1)]
    for cfg in (COMPATIBLE, CORRECTED):
        assert dynamic(rels(touching, past=apart, config=cfg), 0, 1) == set()
        assert dynamic(rels(apart, past=touching, config=cfg), 0, 1) == set()


def test_invalid_and_non_finite_boxes() -> None:
    third = box(0, 1, 5, 6, 0, 1)
    d = rels([UNIT, box(np.nan, 3, 0, 1, 0, 1), third])
    assert not any(1 in k for k in d) and spatial(d, 0, 2) == {"below"}
    d = rels([UNIT, box(2, np.inf, 0, 1, 0, 1), third])
    assert not any(1 in k for k in d)
    d = rels([UNIT, box(2, 3, 0, 1, 0, 1), third], valid=[True, False, True])
    assert not any(1 in k for k in d)
    nan_past = [UNIT, box(np.nan, 3, 0, 1, 0, 1), third]
    d = rels([UNIT, box(2, 3, 0, 1, 0, 1), third], past=nan_past)
    assert spatial(d, 0, 1) == {"left of"} and dynamic(d, 0, 1) == set()
    assert dynamic(d, 0, 2) == {"stable"}


def _track() -> tuple[np.ndarray, np.ndarray]:
    """Box 1 approaches box 0 by 1 per frame, over four frames."""
    b = np.array([[UNIT, box(10 - t, 11 - t, 0, 1, 0, 1)] for t in range(4)], dtype=float)
    return b, np.ones((4, 2), dtype=bool)


def test_shift_past_clamps_at_frame_zero() -> None:
    b, v = _track()
    v[0, 1] = False
    pb, pv = shift_past(b, v, 2)
    np.testing.assert_array_equal(pb, b[[0, 0, 0, 1]])
    np.testing.assert_array_equal(pv, v[[0, 0, 0, 1]])
    np.testing.assert_array_equal(shift_past(b, v, 0)[0], b)
    with pytest.raises(ValueError):
        shift_past(b, v, -1)


def test_past_offset() -> None:
    b, v = _track()
    gc, st = 1 << RELATION_ID["getting close"], 1 << RELATION_ID["stable"]
    m = compute_relations(b, None, v, RelationConfig(past_offset=1))
    assert (m[:, 0, 1] & (gc | st)).tolist() == [st, gc, gc, gc]
    m = compute_relations(b, None, v, RelationConfig(zeta=1.5, past_offset=2))
    assert (m[:, 0, 1] & (gc | st)).tolist() == [st, st, gc, gc]  # delta 0, -1, -2, -2
    v[0, 1] = False  # an invalid past box: no dynamic relation one frame later
    m = compute_relations(b, None, v, RelationConfig(past_offset=1))
    assert (m[:, 0, 1] & (gc | st)).tolist() == [0, 0, gc, gc]
    pb, pv = shift_past(b, v, 1)
    np.testing.assert_array_equal(m, compute_relations(b, pb, v, past_valid=pv))
    with pytest.raises(ValueError, match="past_offset"):
        compute_relations(b, None, v)
    # a configured offset replaces the past boxes passed in
    np.testing.assert_array_equal(
        compute_relations(b, b[::-1], v, RelationConfig(past_offset=1)), m
    )


def test_bad_inputs() -> None:
    b, v = _track()
    with pytest.raises(ValueError, match="mode"):
        compute_relations(b, b, v, RelationConfig(mode="bogus"))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="shape"):
        compute_relations(b[..., :4], b[..., :4], v)
    with pytest.raises(ValueError, match="shape"):
        compute_relations(b, b[:2], v)


def test_masks_triples_round_trip() -> None:
    rng = np.random.default_rng(1)
    masks = rng.integers(0, 1 << 15, (7, 5, 5)).astype(np.uint16)
    masks[:, np.arange(5), np.arange(5)] = 0
    f, s, o, r = masks_to_triples(masks)
    keys = np.stack([f, s, o, r], 1)
    assert keys.tolist() == sorted(keys.tolist())
    np.testing.assert_array_equal(triples_to_masks(f, s, o, r, (7, 5)), masks)
    empty = triples_to_masks(*(np.zeros(0, int),) * 4, (2, 3))
    assert empty.shape == (2, 3, 3) and empty.dtype == np.uint16 and not empty.any()


def test_mirror_masks() -> None:
    rng = np.random.default_rng(2)
    masks = rng.integers(0, 1 << 16, (4, 3, 3)).astype(np.uint16)
    np.testing.assert_array_equal(mirror_masks(mirror_masks(masks)), masks)
    left, right = RELATION_ID["left of"], RELATION_ID["right of"]
    np.testing.assert_array_equal((mirror_masks(masks) >> left) & 1, (masks >> right) & 1)
    # mirroring the masks equals recomputing on boxes with the lateral axis negated
    lo = rng.uniform(-5, 5, (10, 4, 3))
    b = np.stack([lo, lo + rng.uniform(0.1, 3, lo.shape)], -1).reshape(10, 4, 6)
    flipped = b.copy()
    flipped[..., 0], flipped[..., 1] = -b[..., 1], -b[..., 0]
    v = np.ones((10, 4), bool)
    np.testing.assert_array_equal(
        mirror_masks(compute_relations(b, b[::-1], v)), compute_relations(flipped, flipped[::-1], v)
    )


@pytest.mark.parametrize("engine", ["numpy", "auto"])
def test_omitted_relations_are_evaluated_but_not_written(engine) -> None:
    """``omit`` clears only the named bits: touching boxes still get their dynamic relation
    (contact decides it), and a box inside another loses inside/surround but not its axes."""
    touching = [UNIT, box(1, 2, 0, 1, 0, 1)]  # share the face x = 1
    inner = [box(1, 2, 1, 2, 1, 2), box(0, 4, 0, 4, 0, 4)]  # the contained box listed first
    omit = RelationConfig(zeta=0.5, omit=("contact", "inside", "surround"))
    for boxes in (touching, inner):
        b = np.array([boxes], float)
        v = np.ones((1, 2), bool)
        every = compute_relations(b, b, v, COMPATIBLE, engine=engine)
        kept = compute_relations(b, b, v, omit, engine=engine)
        np.testing.assert_array_equal(kept, every & np.uint16(omit.keep_mask))
    both = rels(touching, config=omit)
    assert "contact" in rels(touching)[(0, 1)] and "contact" not in both[(0, 1)]
    assert "moving together" in both[(0, 1)]  # both still, in contact: the files' meaning
    assert "inside" in rels(inner)[(0, 1)] and "surround" in rels(inner)[(1, 0)]
    assert not {"inside", "surround"} & set().union(*rels(inner, config=omit).values())
    assert "below" not in rels(inner, config=omit)[(0, 1)]  # overlapping: no axis relation
    with pytest.raises(ValueError, match=r"unknown relations to omit \['touching'\]"):
        RelationConfig(omit=("touching",))
