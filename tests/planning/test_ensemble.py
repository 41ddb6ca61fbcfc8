"""Temporal ensembles (section IV-C): hand-computed weights, masks, zeros, wrap-around."""

from __future__ import annotations

import math

import numpy as np
import pytest

from taskgraph_models.planning import ACT_K, TemporalEnsemble


def _chunk(rows: list[list[float]]) -> np.ndarray:
    return np.array(rows, dtype=float)


def test_default_k_is_act() -> None:
    assert TemporalEnsemble(4).k == ACT_K == 0.01


def test_three_overlapping_predictions_by_hand() -> None:
    """P=3, k=0.5; step 3 is covered by the predictions made at 0, 1, 2 (rows 2, 1, 0)."""
    ens = TemporalEnsemble(3, k=0.5, probabilities=True)
    ens.add(0, _chunk([[1.0, 0.0], [0.5, 0.5], [0.2, 0.8]]))
    ens.add(1, _chunk([[0.3, 0.7], [0.9, 0.1], [0.5, 0.5]]), valid=np.array([True, False, True]))
    ens.add(2, _chunk([[0.6, 0.4], [0.4, 0.6], [0.1, 0.9]]))
    # step 3: t=0 row 2 (oldest, i=0), t=1 row 1 INVALID, t=2 row 0 (i=1)
    w0, w1 = 1.0, math.exp(-0.5)
    expect = (w0 * np.array([0.2, 0.8]) + w1 * np.array([0.6, 0.4])) / (w0 + w1)
    p, ok = ens.get(3)
    assert ok is True
    np.testing.assert_allclose(p, expect, atol=1e-12)
    np.testing.assert_allclose(p, [0.351016, 0.648984], atol=1e-6)
    np.testing.assert_allclose(ens.weights(3), [w0 / (w0 + w1), 0.0, w1 / (w0 + w1)])
    # step 2: t=0 row 1 (i=0) and t=1 row 0 (i=1); the slot of t=-1 was never filled
    expect2 = (w0 * np.array([0.5, 0.5]) + w1 * np.array([0.3, 0.7])) / (w0 + w1)
    np.testing.assert_allclose(ens.get(2)[0], expect2, atol=1e-12)
    # step 5: only the newest prediction (t=2, row 2) covers it
    np.testing.assert_allclose(ens.get(5)[0], [0.1, 0.9])
    # step 6 and step 0: nothing covers them
    for s in (0, 6):
        p, ok = ens.get(s)
        assert ok is False and np.isnan(p).all()


def test_older_predictions_weigh_more() -> None:
    ens = TemporalEnsemble(2, k=1.0)
    ens.add(0, _chunk([[0.0], [0.0]]))
    ens.add(1, _chunk([[10.0], [10.0]]))
    value, _ = ens.get(2)  # old says 0, new says 10
    assert value[0] == pytest.approx(10 * math.exp(-1) / (1 + math.exp(-1)))
    assert value[0] < 5.0


def test_probabilities_stay_normalised() -> None:
    rng = np.random.default_rng(0)
    ens = TemporalEnsemble(5, k=0.3, probabilities=True)
    for t in range(12):
        ens.add(t, rng.dirichlet(np.ones(7), size=5), valid=rng.random(5) > 0.3)
        p, ok = ens.get(t + 1)
        if ok:
            assert p.sum() == pytest.approx(1.0) and (p >= 0).all()


def test_unnormalised_probabilities_refused() -> None:
    ens = TemporalEnsemble(2, probabilities=True)
    with pytest.raises(ValueError, match="sum to 1"):
        ens.add(0, _chunk([[0.5, 0.6], [0.5, 0.5]]))
    ens.add(0, _chunk([[0.5, 0.6], [0.5, 0.5]]), valid=np.array([False, True]))  # masked row


def test_zeros_are_valid_values() -> None:
    """A 0 prediction is averaged in, not mistaken for a missing one."""
    ens = TemporalEnsemble(2, k=0.0)
    ens.add(0, np.zeros((2, 1, 3)))
    ens.add(1, np.full((2, 1, 3), 4.0))
    value, ok = ens.get(2)
    np.testing.assert_allclose(value, [[2.0, 2.0, 2.0]])  # plain mean with k = 0
    assert ok is True  # a per-step mask (P,) gives one bool


def test_motion_mask_per_object() -> None:
    """Values (P, N, 3) with a mask (P, N): every object has its own valid predictions."""
    P, N, k = 3, 3, 0.5
    ens = TemporalEnsemble(P, k=k, value_shape=(N, 3))
    xyz = [np.full((P, N, 3), float(t + 1)) for t in range(3)]
    masks = [np.ones((P, N), bool) for _ in range(3)]
    masks[0][2, 1] = False  # t=0 does not predict object 1 for step 3
    masks[0][2, 2] = masks[1][1, 2] = masks[2][0, 2] = False  # nobody predicts object 2
    for t in range(3):
        ens.add(t, xyz[t], valid=masks[t])
    value, ok = ens.get(3)
    w = np.exp(-k * np.arange(3))
    np.testing.assert_allclose(value[0], np.full(3, (w @ [1, 2, 3]) / w.sum()))
    np.testing.assert_allclose(value[1], np.full(3, (w[:2] @ [2, 3]) / w[:2].sum()))
    assert np.isnan(value[2]).all()
    assert ok.tolist() == [True, True, False]


def test_wrap_around_and_skipped_steps_match_a_loop() -> None:
    """Many steps through the ring buffer, some without a prediction, against a plain loop."""
    P, k = 4, 0.2
    rng = np.random.default_rng(1)
    ens = TemporalEnsemble(P, k=k)
    made: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for t in range(40):
        if t % 7 == 3:
            continue  # the planner skipped this step
        vals, valid = rng.normal(size=(P, 2)), rng.random(P) > 0.2
        ens.add(t, vals, valid=valid)
        made[t] = (vals, valid)
        s = t + 1
        olds = [o for o in range(s - P, s) if o in made and made[o][1][s - o - 1]]  # oldest 1st
        covering = [made[o][0][s - o - 1] for o in olds]
        value, ok = ens.get(s)
        assert ok == bool(covering)
        if covering:
            w = np.exp(-k * np.arange(len(covering)))
            np.testing.assert_allclose(value, w @ np.array(covering) / w.sum(), atol=1e-12)


def test_reset_and_errors() -> None:
    ens = TemporalEnsemble(2)
    with pytest.raises(RuntimeError):
        ens.get(0)
    ens.add(5, np.ones((2, 1)))
    with pytest.raises(ValueError, match="increase"):
        ens.add(5, np.ones((2, 1)))
    with pytest.raises(TypeError):
        ens.add(6, np.ones((2, 1)), valid=np.array([1, 0]))
    with pytest.raises(ValueError):
        ens.add(6, np.ones((3, 1)))
    ens.reset()
    assert ens.get(6)[1] is False
    ens.add(0, np.ones((2, 1)))  # steps start over after reset
    assert ens.get(1)[1] is True
