"""The trivial floors, balanced accuracy, the validation split and the learning-rate schedule."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch

from bimacs_pipeline.graphs.config import WindowSpec
from taskgraph_models.batch import IGNORE
from taskgraph_models.data import GraphWindows, loso_takes, validation_takes
from taskgraph_models.training.floors import (
    Floor,
    duration_survival,
    floor_metrics,
    successor_table,
)
from taskgraph_models.training.metrics import METRICS, MetricAccumulator, evaluate, skill
from taskgraph_models.training.schedule import lr_factor


def _fold(store, subject="zed/subject_3"):
    tr, te = loso_takes(store, subject)
    norm = store.meta.normalisation["folds"][subject]
    return GraphWindows(store, tr, norm), GraphWindows(store, te, norm)


def test_repeat_and_hold_floor_equal_a_direct_count(real_store):
    train, test = _fold(real_store)
    m = evaluate(Floor.for_fold("repeat_hold", train), test)
    b = test.batch(np.arange(len(test)))
    a, y = b["action"].numpy(), b["next_action"].numpy()
    keep = y != IGNORE
    assert m["a_next"] == pytest.approx(((a == y) & keep).sum() / keep.sum())
    mask = b["motion_mask"].numpy()  # (B, N, P)
    err = (b["motion"].numpy() - b["pos"].numpy()[:, :, -1:]) * test.std  # metres
    direct = math.sqrt(((err**2).sum(-1) * mask).sum() / mask.sum())
    assert m["motion_rmse_m"] == pytest.approx(direct, rel=1e-5)
    # the real recordings' floor is high: zed/subject_3's repeat-current a_{t+1} and hold RMSE
    assert m["a_next"] == pytest.approx(0.903, abs=2e-3)
    assert m["motion_rmse_m"] == pytest.approx(0.107, abs=2e-3)


def test_successor_floor_beats_repeating_on_the_future_segment(real_store):
    train, test = _fold(real_store)
    floors = floor_metrics(train, test)
    rep, suc = floors["repeat_hold"], floors["successor_velocity"]
    assert suc["a_future"] > rep["a_future"] + 0.3  # the next different segment is predictable
    assert suc["a_next"] == rep["a_next"]  # a_{t+1} repeats in both


def _timing_batch(elapsed: int, t: int = 100) -> dict[str, torch.Tensor]:
    """One sample, left hand doing action 0 on object 1 for ``elapsed`` frames, right hand
    unlabelled; no scene (the timing floor reads labels only)."""
    return {
        "action": torch.tensor([[0, -1]]), "object": torch.tensor([[1, IGNORE]]),
        "t": torch.tensor([t]), "past_start": torch.tensor([[[t - elapsed], [0]]]),
        "pos": torch.zeros(1, 1, 2, 3), "pos_valid": torch.ones(1, 1, 2, dtype=torch.bool),
    }  # fmt: skip


def test_timing_floor_switches_when_the_training_durations_say_the_segment_has_ended():
    """Action 0 always lasts 30 frames in training and is followed by (1, 0): a segment 5 frames
    old has ended by step k (5 + 10 k frames) from k = 3 on; with a successor share q the
    switch needs P(ended) * q > 1 - P(ended), the more probable label."""
    window = WindowSpec(H=2, S=10, P=5, n_past=1, stride=10)
    successors = np.full((2, 3, 2), -1)
    successors[0, 1] = (1, 0)
    survival = np.zeros((2, 32), np.int64)
    survival[0, :30] = 4  # four segments of action 0, each 30 frames: 4 last more than d < 30

    def horizon(share: float, elapsed: int, surv: np.ndarray = survival) -> list[int]:
        q = np.zeros((2, 3))
        q[0, 1] = share
        floor = Floor("timing_hold", 2, 2, window, successors, surv, q)
        return floor(_timing_batch(elapsed))["horizon_action"][0, 0].argmax(-1).tolist()

    assert horizon(1.0, 5) == [0, 0, 1, 1, 1]
    assert horizon(1.0, 25) == [1, 1, 1, 1, 1]  # 35 frames: past every training duration
    assert horizon(0.4, 5) == [0, 0, 1, 1, 1]  # ended for certain: any share switches
    half = survival.copy()
    half[0, 20:30] = 2  # two of the four end after 20 frames instead
    # at e = 15 (4 alive), step 1 reaches 25 frames: P(ended) = 1/2
    assert horizon(1.0, 15, half) == [0, 1, 1, 1, 1]  # 0.5 * 1 > 0.5 is false: repeat at k=1
    assert horizon(0.9, 5, half) == [0, 0, 1, 1, 1]  # k = 2: 0.5 * 0.9 < 0.5; k = 3: certain
    out = Floor("timing_hold", 2, 2, window, successors, survival, np.ones((2, 3)))(
        _timing_batch(25)
    )
    assert out["next_action"][0, 0].argmax() == 1  # a_{t+1} is the rule's first step
    assert out["next_object"][0, 0].argmax() == 0
    assert not out["horizon_action"][0, 1].any()  # the unlabelled hand predicts nothing


def test_timing_floor_counts_segment_durations_and_beats_repeating_on_the_horizon(real_store):
    train, test = _fold(real_store)
    surv = duration_survival(train)
    st = real_store
    g = np.unique(st.segment[train.frames].ravel())  # the fold's training segments
    top = np.bincount(st.seg_action[g][st.seg_action[g] >= 0]).argmax()
    # recounted: survival at d is the number of its segments lasting more than d frames
    mine = np.zeros_like(surv[top])
    for i in g[st.seg_action[g] == top]:
        mine[: (st.segment[:, st.seg_hand[i]] == i).sum()] += 1
    assert (surv[top] == mine).all() and surv[:, -1].sum() == 0
    floors = floor_metrics(train, test)
    rep, tim = floors["repeat_hold"], floors["timing_hold"]
    assert tim["a_horizon"] > rep["a_horizon"] + 0.03  # timing carries over to a new person
    assert tim["o_horizon"] > rep["o_horizon"]
    assert tim["a_future"] == floors["successor_velocity"]["a_future"]
    assert tim["motion_rmse_m"] == rep["motion_rmse_m"]


def test_successor_table_counts_each_segment_once(real_store):
    train, _ = _fold(real_store)
    table = successor_table(train)
    st = real_store
    g = np.unique(st.segment[train.frames].ravel())
    take = np.repeat(np.arange(st.n_takes), np.diff(st.seg_offset))[g]
    first = st.take_offset[take] + st.seg_start[g]
    a = st.action[first, st.seg_hand[g]]
    fa = st.future_action[first, st.seg_hand[g]]
    # the most frequent successor action of the most frequent labelled action, recounted
    top = np.bincount(a[a >= 0]).argmax()
    succ = np.bincount(fa[(a == top) & (fa >= 0) & (fa != top)])
    assert succ[table[top][:, 0][table[top][:, 0] >= 0]].max() == succ.max()


def test_balanced_accuracy_is_the_mean_recall():
    acc = MetricAccumulator(torch.ones(3))
    out = {k: torch.zeros(1, 2, 3) for k in ("next_action", "future_action", "next_object",
                                             "future_object")}  # fmt: skip
    out["next_action"] = torch.tensor([[[1.0, 0, 0], [1.0, 0, 0]]])  # predicts class 0 twice
    out |= {k: torch.zeros(1, 2, 1, 3) for k in ("horizon_action", "horizon_object")}
    out["motion"] = torch.zeros(1, 1, 1, 3)
    batch = {k: torch.tensor([[0, 1]]) for k in ("next_action", "future_action", "next_object",
                                                 "future_object")}  # fmt: skip
    batch |= {k: torch.tensor([[[0], [0]]]) for k in ("horizon_action", "horizon_object")}
    batch |= {"motion": torch.ones(1, 1, 1, 3), "motion_mask": torch.ones(1, 1, 1)}
    acc.add(out, batch)
    r = acc.result()
    assert r["a_next"] == 0.5 and r["a_next_bal"] == 0.5  # recall 1 for class 0, 0 for 1
    assert r["motion_rmse_m"] == pytest.approx(math.sqrt(3))


def test_validation_split_holds_out_a_person_never_the_test_one(real_store):
    st = real_store
    tr, _te = loso_takes(st, "zed/subject_3")
    takes = st.meta.takes
    fit, val, how = validation_takes(st, tr, "auto")  # three training subjects: nested LOSO
    assert "subject" in how
    val_subj = {takes[k]["subject_key"] for k in val}
    assert len(val_subj) == 1 and "zed/subject_3" not in val_subj
    assert not val_subj & {takes[k]["subject_key"] for k in fit}  # mirrored copies too
    assert not any(takes[k]["augmentation"] for k in val)
    fit, val, how = validation_takes(st, tr, "take")
    val_src = {takes[k]["source_take"] for k in val}
    assert len(val_src) == 3  # one recording per training subject
    assert not val_src & {takes[k]["source_take"] for k in fit}
    fit, val, _ = validation_takes(st, tr, "none")
    assert len(val) == 0 and np.array_equal(fit, tr)
    with pytest.raises(ValueError, match="validation split"):
        validation_takes(st, tr, "bogus")


def test_rotated_validation_person_follows_the_seed(real_store):
    st = real_store
    tr, _te = loso_takes(st, "zed/subject_3")
    takes = st.meta.takes

    def person(rotate):
        fit, val, how = validation_takes(st, tr, "auto", rotate)
        (who,) = {takes[k]["subject_key"] for k in val}
        assert who in how and who not in {takes[k]["subject_key"] for k in fit}
        return who

    # the largest training dataset is OptiTrack (two people); the default is its last
    assert person(None) == "optitrack/subject_1"
    assert [person(k) for k in range(4)] == ["optitrack/subject_0", "optitrack/subject_1"] * 2


def test_a_checkpoint_without_a_newer_field_resumes_at_its_default():
    from taskgraph_models.training.trainer import TrainConfig, _same_run, to_dict

    old = {k: v for k, v in to_dict(TrainConfig()).items() if k != "validation_rotate"}
    assert _same_run(old, to_dict(TrainConfig()))
    assert not _same_run(old, to_dict(TrainConfig(validation_rotate=True)))


def test_lr_schedule_warms_up_then_decays_to_the_floor():
    total = 100
    f = [lr_factor(s, total, "cosine", 0.1, 0.05) for s in range(total)]
    assert f[0] == pytest.approx(0.1) and f[9] == pytest.approx(1.0)
    assert all(a >= b for a, b in itertools.pairwise(f[9:]))  # non-increasing after warm-up
    assert f[-1] == pytest.approx(0.05, abs=1e-3)
    assert lr_factor(50, total, "constant", 0.0) == 1.0
    with pytest.raises(ValueError, match="unknown schedule"):
        lr_factor(0, 10, "linear")


def test_translation_augmentation_keeps_displacements(real_store):
    from taskgraph_models.training.trainer import translated

    train, _ = _fold(real_store)
    b = train.batch(np.arange(16))
    t = translated(b, np.array([1.0, 2.0, 3.0]), np.random.default_rng(0))
    shift = t["pos"] - b["pos"]  # (B, N, H, 3): one offset per sample
    assert torch.allclose(shift, shift[:, :1, :1].expand_as(shift))
    assert shift.abs().sum() > 0
    disp = t["motion"] - t["pos"][:, :, -1:]
    assert torch.allclose(disp, b["motion"] - b["pos"][:, :, -1:], atol=1e-5)


def test_scale_augmentation_scales_displacements_about_the_current_centroid(real_store):
    from taskgraph_models.training.trainer import scaled

    train, _ = _fold(real_store)
    b = train.batch(np.arange(16))
    t = scaled(b, 0.2, np.random.default_rng(0))
    seen = b["pos_valid"][:, :, -1] & b["node_mask"]  # (B, N)
    assert seen.sum(1).min() >= 2  # a centroid of more than one node in every sample
    disp_b = b["motion"] - b["pos"][:, :, -1:]  # (B, N, P, 3)
    disp_t = t["motion"] - t["pos"][:, :, -1:]
    both = (b["motion_mask"] & seen[..., None])[..., None].expand_as(disp_b)  # (B, N, P, 3)
    assert both.any()
    factors = []
    for i in range(16):  # one factor per sample, the same for every node, step and axis
        m = both[i] & (disp_b[i].abs() > 1e-3)
        f = disp_t[i][m] / disp_b[i][m]
        assert torch.allclose(f, f[0].expand_as(f), rtol=1e-3)
        factors.append(float(f[0]))
    assert len(set(np.round(factors, 4))) == 16 and not np.allclose(factors, 1.0)
    # the centroid of the nodes seen now stays where it was
    w = seen.to(torch.float32)[..., None]  # (B, N, 1)
    c_b = (b["pos"][:, :, -1] * w).sum(1) / w.sum(1)
    c_t = (t["pos"][:, :, -1] * w).sum(1) / w.sum(1)
    assert torch.allclose(c_b, c_t, atol=1e-5)
    # entries that were not detected keep their values
    assert torch.equal(t["pos"][~b["pos_valid"]], b["pos"][~b["pos_valid"]])
    assert torch.equal(t["motion"][~b["motion_mask"]], b["motion"][~b["motion_mask"]])
    # sigma 0 is the identity (to rounding), and the same generator state gives the same batch
    assert torch.allclose(scaled(b, 0.0, np.random.default_rng(1))["pos"], b["pos"], atol=1e-6)
    again = scaled(b, 0.2, np.random.default_rng(0))
    assert torch.equal(again["pos"], t["pos"]) and torch.equal(again["motion"], t["motion"])


def test_device_is_resolved_or_refused_clearly():
    from taskgraph_models.device import resolve_device

    assert resolve_device("cpu").type == "cpu"
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="no CUDA"):
            resolve_device("cuda")
    with pytest.raises(ValueError, match="use auto, cpu or cuda"):
        resolve_device("tpu")


def test_skill_is_zero_at_the_best_floor_one_when_perfect_and_skips_unlabelled_metrics():
    acc = [m for m in METRICS if m != "motion_rmse_m"]
    floors = {"repeat_hold": {m: 0.8 for m in acc} | {"motion_rmse_m": 0.1},
              "successor_velocity": {m: 0.6 for m in acc} | {"motion_rmse_m": 0.3}}  # fmt: skip
    assert skill(floors["repeat_hold"], floors) == pytest.approx(0.0)
    assert skill({m: 1.0 for m in acc} | {"motion_rmse_m": 0.0}, floors) == pytest.approx(1.0)
    half = {m: 0.9 for m in acc} | {"motion_rmse_m": 0.05}
    assert skill(half, floors) == pytest.approx(0.5)
    worse = {m: 0.7 for m in acc} | {"motion_rmse_m": 0.1}  # under the best floor: negative
    assert skill(worse, floors) == pytest.approx(6 * -0.5 / 7)
    # a metric without labels (NaN) is left out of the mean, not counted as 0
    assert skill(half | {"a_future": math.nan}, floors) == pytest.approx(0.5)
    assert skill(worse | {"a_future": math.nan}, floors) == pytest.approx(5 * -0.5 / 6)
