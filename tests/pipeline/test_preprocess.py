"""The preprocessing stages: literal edge cases, the synthetic release and the real recordings."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest
import torch
from scipy.ndimage import gaussian_filter1d
from scipy.signal import savgol_filter

from bimacs_pipeline.ingest.manifest import read_manifest
from bimacs_pipeline.ingest.run import ingest
from bimacs_pipeline.ingest.takearrays import TakeArrays, load_take
from bimacs_pipeline.preprocess import (
    STAGES,
    BackgroundConfig,
    GapConfig,
    Moments,
    PreprocessConfig,
    ResampleConfig,
    SmoothConfig,
    Standardiser,
    augment,
    background,
    background_report,
    fill_gaps,
    mirror,
    preprocess,
    resample,
    resample_speed,
    smooth,
)
from bimacs_pipeline.preprocess.smooth import run_bounds, savgol_window
from bimacs_pipeline.relations import RelationConfig, compute_relations
from bimacs_pipeline.synth import SynthConfig, generate
from bimacs_pipeline.vocab import OBJECT_ID, RELATION_ID

LR = np.uint16((1 << RELATION_ID["left of"]) | (1 << RELATION_ID["right of"]))
FIELDS = ("boxes", "valid", "certainty", "action", "object_", "target", "object_ids")


def make_take(centres: np.ndarray, names: list[str], fps: float = 30.0, size: float = 0.05,
              relations: bool = True) -> TakeArrays:  # fmt: skip
    """A take from (T, N, 3) centres (NaN: missing) with cubes of side ``size``."""
    c = np.asarray(centres, dtype=np.float64)
    T = c.shape[0]
    boxes = np.repeat(c, 2, axis=-1) + np.tile([-size / 2, size / 2], 3)
    valid = np.isfinite(boxes).all(axis=-1)
    take = TakeArrays(
        take_id="lit/s/t/take_0", dataset="lit", subject="s", task="task_1_k_cooking",
        profile="kit", fps=fps, instances=list(names),
        object_ids=np.array([OBJECT_ID[n.rsplit("_", 1)[0]] for n in names]),
        boxes=boxes, valid=valid, certainty=np.where(valid, 0.99, np.nan).astype(np.float32),
        action=np.full((T, 2), -1), object_=np.full((T, 2), -1), target=np.full((T, 2), -1),
    )  # fmt: skip
    if relations:
        take.relations = compute_relations(boxes, None, valid, RelationConfig(past_offset=1))
    return take


def snapshot(take: TakeArrays) -> TakeArrays:
    return copy.deepcopy(take)


def assert_same(a: TakeArrays, b: TakeArrays) -> None:
    """Bit-for-bit equality of every field (NaN positions included)."""
    for f in FIELDS:
        x, y = getattr(a, f), getattr(b, f)
        assert x.dtype == y.dtype and np.array_equal(x, y, equal_nan=x.dtype.kind == "f"), f
    assert a.instances == b.instances and a.fps == b.fps and a.history == b.history
    assert (a.relations is None) == (b.relations is None)
    if a.relations is not None:
        assert np.array_equal(a.relations, b.relations)


def half_up(x: float) -> int:
    return int(np.floor(x + 0.5))


def rle(labels: np.ndarray) -> list[int]:
    """The sequence of labels with repeats collapsed."""
    keep = np.r_[True, labels[1:] != labels[:-1]]
    return labels[keep].tolist()


# --- fixtures: the real recordings and a small synthetic release ------------------------------


@pytest.fixture(scope="module")
def real(real_dataset) -> list[TakeArrays]:
    m = read_manifest(real_dataset)
    return [load_take(m, t) for t in m.takes]


@pytest.fixture(scope="module")
def synth(tmp_path_factory) -> list[TakeArrays]:
    root = tmp_path_factory.mktemp("pp_synth")
    generate(root / "raw", SynthConfig(subjects=2, takes=1, format="dir", fps_15_fraction=0.5))
    ingest([root / "raw"], root / "ds")
    m = read_manifest(root / "ds")
    return [load_take(m, t) for t in m.takes]


# --- background --------------------------------------------------------------------------------


def literal_scene() -> TakeArrays:
    """Hands, a labelled static bowl, a moving whisk, an untouched cup, a far detection and a
    low-certainty target."""
    T = 30
    t = np.linspace(0.0, 1.0, T)[:, None]
    bowl = np.array([0.0, 0.0, -1.0])
    whisk = np.array([0.2, 0.0, -1.0]) + t * np.array([0.3, 0.0, 0.0])
    c = np.stack([
        np.broadcast_to(bowl, (T, 3)), whisk, np.broadcast_to([0.5, 0.0, -1.5], (T, 3)),
        np.broadcast_to([0.0, 0.0, -9.0], (T, 3)), np.broadcast_to([-0.4, 0.0, -1.0], (T, 3)),
        whisk + np.array([0.0, 0.01, 0.0]), np.broadcast_to([-0.3, 0.3, -1.0], (T, 3)),
    ], axis=1)  # fmt: skip
    names = ["bowl_1", "whisk_1", "cup_1", "cereals_1", "bottle_1", "left_hand_1", "right_hand_1"]
    take = make_take(c, names)
    take.certainty[:, 4] = 0.2  # the bottle: a poor detection
    take.certainty[:, 6] = 0.1  # a hand: never dropped
    take.target[:10, 0] = 0  # the left hand acts on the bowl, the right on the bottle
    take.target[:, 1] = 4
    return take


def test_background_rules_remap_and_report() -> None:
    take = literal_scene()
    before = snapshot(take)
    out = background(take)
    assert_same(take, before)  # input untouched
    assert out.instances == ["bowl_1", "whisk_1", "left_hand_1", "right_hand_1"]
    note = out.history[-1]
    assert "cup_1 (never near a hand, never moved)" in note
    assert "cereals_1 (outside workspace)" in note and "bottle_1 (low certainty)" in note
    assert "30 target labels cleared" in note  # every right-hand label pointed at the bottle
    assert np.array_equal(out.target[:, 0], np.r_[np.zeros(10), -np.ones(20)])
    assert (out.target[:, 1] == -1).all()
    keep = [0, 1, 5, 6]
    assert np.array_equal(out.relations, take.relations[:, keep][:, :, keep])
    assert np.array_equal(out.boxes, take.boxes[:, keep])
    rep = background_report(take, out)
    assert rep["dropped"] == {
        "cup_1": "never near a hand, never moved",
        "cereals_1": "outside workspace",
        "bottle_1": "low certainty",
    }
    assert rep["targets_cleared"] == 30 and json.dumps(rep)
    # without the labels the resting bowl is not involved; a hand reaching into it is enough
    assert "bowl_1" not in background(take, BackgroundConfig(keep_targets=False)).instances
    take.boxes[5:9, 5] = take.boxes[5:9, 0]  # left hand inside the bowl for 4 frames
    assert "bowl_1" in background(take, BackgroundConfig(keep_targets=False)).instances


def test_background_on_real_takes(real) -> None:
    assert len(real) == 28
    for take in real:
        out = background(take)
        dropped = set(take.instances) - set(out.instances)
        kept = {n.rsplit("_", 1)[0] for n in out.instances}
        assert {"bowl", "whisk", "bottle", "left_hand", "right_hand"} <= kept, take.take_id
        if take.take_id.startswith("zed/subject_3/"):
            assert dropped == {"cup_1", "cereals_1"}, take.take_id
        else:
            assert dropped == set(), take.take_id


def test_background_on_synthetic_release_and_workspace_defaults(synth, real) -> None:
    cfg = BackgroundConfig()
    lo, hi = np.array(cfg.workspace_min), np.array(cfg.workspace_max)
    for take in [*synth, *real]:  # every centre, not only the medians, inside with a margin
        c = take.centres()[take.valid]
        assert (c.min(axis=0) > lo + 0.3).all() and (c.max(axis=0) < hi - 0.3).all()
        assert np.nanmedian(take.certainty, axis=0).min() > cfg.min_certainty + 0.3
    for take in synth:
        out = background(take)
        dropped = set(take.instances) - set(out.instances)
        clutter = {n for n in take.instances if n.startswith(("cup_", "cereals_"))}
        if "cooking" in take.task:  # odd subjects: untouched cup and cereals
            assert dropped == clutter and bool(clutter) == (take.subject == "subject_1")
        else:  # clear up: nothing dropped, the box the objects go into included
            assert dropped == set() and any(n.startswith("box_") for n in out.instances)


# --- gaps ---------------------------------------------------------------------------------------


def gap_take(fps: float = 30.0) -> TakeArrays:
    T = 60
    x = np.linspace(0.0, 0.59, T)
    c = np.stack([x, 2 * x, -1.0 - x], axis=-1)[:, None, :].repeat(3, axis=1)
    c[:, 1] += 0.3
    c[:, 2] -= 0.3
    c[0:3, 0] = np.nan  # a gap at the start
    c[10:13, 0] = np.nan  # short: filled
    c[20:40, 0] = np.nan  # longer than 15 frames: kept missing
    c[55:, 0] = np.nan  # at the end
    c[30:45, 1] = np.nan  # exactly 15 frames: filled at 30 fps, not at 15 fps (8 frames)
    return make_take(c, ["bowl_1", "left_hand_1", "right_hand_1"], fps=fps)


def test_gaps_fill_only_short_inner_gaps() -> None:
    take = gap_take()
    before = snapshot(take)
    out = fill_gaps(take)
    assert_same(take, before)
    filled = out.valid & ~take.valid
    assert np.flatnonzero(filled[:, 0]).tolist() == [10, 11, 12]
    assert np.flatnonzero(filled[:, 1]).tolist() == list(range(30, 45))
    assert not out.valid[[0, 1, 2, *range(20, 40), *range(55, 60)], 0].any()
    assert np.isnan(out.boxes[~out.valid]).all() and np.isfinite(out.boxes[out.valid]).all()
    # linear interpolation between the neighbouring valid boxes, per coordinate
    assert np.allclose(out.boxes[10:13, 0], before.boxes[9, 0] + (np.arange(1, 4) / 4)[:, None]
                       * (before.boxes[13, 0] - before.boxes[9, 0]), atol=1e-12)  # fmt: skip
    assert np.isnan(out.certainty[filled]).all()  # nothing was detected there
    assert out.history[-1] == (
        "gaps: filled 2 gaps (18 frames) of <= 15 frames; left 1 longer gaps (20 frames) and "
        "2 leading/trailing gaps (8 frames) missing"
    )
    slow = fill_gaps(gap_take(fps=15.0))  # 0.5 s = 8 frames at 15 fps
    assert slow.valid[10:13, 0].all() and not slow.valid[30:45, 1].any()
    assert fill_gaps(take, GapConfig(keep_file_relations=False)).relations is None


def test_gaps_fill_the_real_zed_whisk_dropouts(real) -> None:
    total = 0
    for take in real:
        out = fill_gaps(take)
        missing = ~take.valid
        assert out.valid.all(), take.take_id  # every real dropout is 1-2 frames
        for t, n in zip(*np.nonzero(missing)):  # independent check with np.interp
            ok = take.valid[:, n]
            ref = [np.interp(t, np.flatnonzero(ok), take.boxes[ok, n, k]) for k in range(6)]
            assert np.allclose(out.boxes[t, n], ref, atol=1e-12)
            assert take.instances[n] == "whisk_1" and take.take_id.startswith("zed/subject_2/")
        total += int(missing.sum())
    assert total == 5


# --- smoothing ----------------------------------------------------------------------------------


def noisy_take() -> TakeArrays:
    rng = np.random.default_rng(0)
    c = np.cumsum(rng.normal(0, 0.01, (80, 3, 3)), axis=0)
    c[20:22, 0] = np.nan  # runs 0-19, 22-79 of node 0
    c[5:10, 1] = np.nan
    c[15:19, 1] = np.nan  # node 1: 5-frame runs 0-4 and 10-14, shorter than the window
    return make_take(c, ["bowl_1", "left_hand_1", "right_hand_1"])


@pytest.mark.parametrize("method", ["savgol", "gaussian"])
def test_smooth_matches_scipy_per_run(method: str) -> None:
    take = noisy_take()
    before = snapshot(take)
    cfg = SmoothConfig(method=method, keep_file_relations=False)
    out = smooth(take, cfg)
    assert_same(take, before)
    assert out.relations is None and np.array_equal(out.valid, take.valid)
    assert np.array_equal(np.isnan(out.boxes), np.isnan(take.boxes))
    w = savgol_window(cfg.window_s, take.fps, cfg.polyorder)
    sigma = cfg.sigma_s * take.fps
    start, end = run_bounds(take.valid)
    n_short = 0
    for n in range(take.n_nodes):
        for s in np.unique(start[take.valid[:, n], n]):
            e = end[s, n]
            run = take.boxes[s:e, n]
            if method == "savgol":
                ref = savgol_filter(run, w, cfg.polyorder, axis=0) if e - s >= w else run
            else:
                ref = gaussian_filter1d(run, sigma, axis=0, truncate=cfg.truncate)
                ref = ref if e - s >= 2 * int(cfg.truncate * sigma + 0.5) + 1 else run
            n_short += ref is run
            assert np.allclose(out.boxes[s:e, n], ref, atol=1e-12, rtol=0), (n, s, e)
    assert n_short == 2 and "2 runs shorter than the window untouched" in out.history[-1]
    assert smooth(take).relations is take.relations  # default: file relations kept
    none = smooth(take, SmoothConfig(method="none"))
    assert none.boxes is take.boxes and none.history[-1] == "smooth: none"


def test_smooth_reduces_real_jitter(real) -> None:
    for take in real[::5]:
        out = smooth(fill_gaps(take))
        acc = lambda b: np.nanmean(np.diff(b, 2, axis=0) ** 2)  # noqa: E731
        assert acc(out.boxes) < 0.5 * acc(take.boxes), take.take_id
        # small: the median coordinate moves by under 5 mm (the ZED depth spikes of ~1 m,
        # e.g. left_hand_1 in zed/subject_2, are spread over the window, not removed)
        assert np.nanmedian(np.abs(out.boxes - take.boxes)) < 0.005


# --- resampling ---------------------------------------------------------------------------------


def test_resample_identity_and_15_to_30() -> None:
    take = gap_take(fps=30.0)
    same = resample(take)
    for f in (*FIELDS, "relations"):
        assert getattr(same, f) is getattr(take, f)
    slow = gap_take(fps=15.0)
    slow.action[:, 0] = np.repeat([1, 3, 4, 5], 15)
    slow.certainty[:, 0] = np.arange(60) / 100
    before = snapshot(slow)
    out = resample(slow)
    assert_same(slow, before)
    assert out.n_frames == 120 and out.fps == 30.0 and out.relations is None
    assert np.array_equal(out.boxes[0::2], slow.boxes, equal_nan=True)
    mid = 0.5 * (slow.boxes[:-1] + slow.boxes[1:])
    assert np.allclose(out.boxes[1:-1:2], mid, equal_nan=True, atol=1e-15)
    assert np.array_equal(out.valid[1:-1:2], slow.valid[:-1] & slow.valid[1:])
    assert np.array_equal(out.boxes[-1], slow.boxes[-1], equal_nan=True)  # held past the end
    assert np.array_equal(out.action[:, 0], np.repeat(slow.action[:, 0], 2))  # floor
    near = np.minimum(np.floor(np.arange(120) / 2 + 0.5).astype(int), 59)
    assert np.array_equal(out.certainty[:, 0], slow.certainty[near, 0], equal_nan=True)
    back = resample(out, ResampleConfig(target_fps=15.0))
    assert back.n_frames == 60 and np.array_equal(back.boxes, slow.boxes, equal_nan=True)


def test_resample_real_takes_keep_label_order(real) -> None:
    for take in real[::3]:
        as15 = take.copy(fps=15.0)  # the same frames, as if recorded at 15 fps
        up = resample(as15)
        assert up.n_frames == 2 * take.n_frames and up.fps == 30.0
        fast = resample_speed(take, 1.25)
        assert fast.n_frames == half_up(take.n_frames / 1.25) and fast.fps == take.fps
        for h in range(2):
            for key in ("action", "object_", "target"):
                assert rle(getattr(up, key)[:, h]) == rle(getattr(take, key)[:, h])
                seq, sub = rle(getattr(take, key)[:, h]), rle(getattr(fast, key)[:, h])
                it = iter(seq)
                assert all(v in it for v in sub)  # a subsequence: order kept
    assert resample_speed(take, 1.0).boxes is take.boxes
    assert resample_speed(take, 0.8).n_frames == half_up(take.n_frames / 0.8)


# --- mirroring ----------------------------------------------------------------------------------


def test_mirror_literal_swaps_and_matches_recomputed_relations() -> None:
    take = literal_scene()
    take.action[:, 0], take.action[:, 1] = 3, 5
    take.object_[:, 0], take.object_[:, 1] = OBJECT_ID["right_hand"], OBJECT_ID["bowl"]
    take.target[:, 0] = 6  # the left hand acts on the right hand
    before = snapshot(take)
    m = mirror(take)
    assert_same(take, before)
    assert m.instances[5:] == ["right_hand_1", "left_hand_1"]
    assert m.object_ids[5:].tolist() == [OBJECT_ID["right_hand"], OBJECT_ID["left_hand"]]
    assert (m.action[:, 1] == 3).all() and (m.action[:, 0] == 5).all()
    assert (m.object_[:, 1] == OBJECT_ID["left_hand"]).all() and (m.target[:, 1] == 6).all()
    assert np.array_equal(m.boxes[..., 0], -take.boxes[..., 1])
    recomputed = compute_relations(m.boxes, None, m.valid, RelationConfig(past_offset=1))
    assert np.array_equal(m.relations & LR, recomputed & LR)
    assert np.array_equal(m.relations, recomputed)  # every other relation is x-invariant
    assert (take.relations & LR).any() and not np.array_equal(m.relations, take.relations)
    twice = mirror(m)
    twice.history = list(take.history)
    assert_same(twice, take)


def test_mirror_real_takes(real) -> None:
    for take in real:
        m = mirror(take)
        twice = mirror(m)
        twice.history = list(take.history)
        assert_same(twice, take)
        left, right = take.hand_nodes()  # node indices of the recorded hands
        x, mx = (np.nanmedian(t.centres()[:, :, 0], axis=0) for t in (take, m))
        assert x[left] > x[right] and mx[right] > mx[left], take.take_id  # opposite after
        assert m.hand_nodes().tolist() == [right, left]  # the hands swapped identity, so the
        ml, mr = m.hand_nodes()  # hand now called right is again at smaller x (canonical frame)
        assert mx[mr] < mx[ml]
        # where the file's left/right bits agree with recomputation, so do the mirrored ones
        cfg = RelationConfig(past_offset=1)
        agree = (take.relations & LR) == (compute_relations(take.boxes, None, take.valid, cfg) & LR)
        rec_m = compute_relations(m.boxes, None, m.valid, cfg) & LR
        assert agree.mean() > 0.99
        assert np.array_equal((m.relations & LR)[agree], rec_m[agree])


# --- standardisation ----------------------------------------------------------------------------


def test_standardiser_literal_torch_and_json() -> None:
    c = np.zeros((4, 2, 3))
    c[:, :, 0] = [[0.0, 2.0], [0.0, 2.0], [0.0, 2.0], [np.nan, np.nan]]  # invalid frame ignored
    c[:, :, 2] = -1.0  # a degenerate axis: floored std
    s = Standardiser.fit([make_take(c, ["bowl_1", "cup_1"], size=0.0, relations=False)])
    assert s.mean == (1.0, 0.0, -1.0) and s.std == (1.0, 1e-3, 1e-3)
    d = json.loads(json.dumps(s.to_dict()))
    assert Standardiser.from_dict(d) == s
    x = np.array([[1.0, 0.5, -1.0], [3.0, 0.0, -0.999]])
    assert np.allclose(s.transform(x), [[0.0, 500.0, 0.0], [2.0, 0.0, 1.0]])
    xt = torch.tensor(x, dtype=torch.float32)
    assert isinstance(s.transform(xt), torch.Tensor) and s.transform(xt).dtype == torch.float32
    assert torch.allclose(s.inverse(s.transform(xt)), xt, atol=1e-6)
    b = np.array([0.0, 2.0, 0.0, 0.001, -1.0, -1.0])
    assert np.allclose(s.transform_boxes(b), [-1.0, 1.0, 0.0, 1.0, 0.0, 0.0])
    assert np.allclose(s.inverse_boxes(s.transform_boxes(b)), b)
    with pytest.raises(ValueError):
        Standardiser.fit([])


def test_standardiser_on_real_takes(real) -> None:
    train, test = real[0::2], real[1::2]
    s = Standardiser.fit(train)
    assert Standardiser.from_dict(json.loads(json.dumps(s.to_dict()))) == s
    z = np.concatenate([s.transform(t.centres()[t.valid]) for t in train])
    assert np.allclose(z.mean(axis=0), 0.0, atol=1e-9) and np.allclose(z.std(axis=0), 1.0)
    for take in test:
        c = take.centres()
        assert np.nanmax(np.abs(s.inverse(s.transform(c)) - c)) < 1e-12
        assert (
            np.nanmax(np.abs(s.inverse_boxes(s.transform_boxes(take.boxes)) - take.boxes)) < 1e-12
        )


# --- pipeline -----------------------------------------------------------------------------------


def test_pipeline_order_enabled_and_augment(synth) -> None:
    cfg = PreprocessConfig()
    assert cfg.order == STAGES == ("background", "outliers", "gaps", "smooth", "resample")
    assert cfg.enabled == set(STAGES) - {"outliers"}  # for every source; ZED adds it
    assert json.dumps(cfg.to_dict())
    slow = next(t for t in synth if t.fps == 15.0)
    before = snapshot(slow)
    out = preprocess(slow, cfg)
    assert_same(slow, before)
    assert [h.split(":")[0] for h in out.history] == [s for s in STAGES if s != "outliers"]
    assert out.fps == 30.0 and out.n_frames == 2 * slow.n_frames and out.relations is None
    partial = preprocess(slow, cfg.without("smooth", "resample"))
    assert [h.split(":")[0] for h in partial.history] == ["background", "gaps"]
    assert partial.relations is not None
    with pytest.raises(ValueError):
        PreprocessConfig(order=("gaps", "blur"))
    aug = augment(out, mirror=True, speed=1.25)
    assert [h.split(":")[0] for h in aug.history[-2:]] == ["mirror", "speed"]
    assert aug.n_frames == half_up(out.n_frames / 1.25)
    plain = augment(out)
    assert plain.boxes is out.boxes and plain.history == out.history


# --- outliers ------------------------------------------------------------------------------------


def test_outliers_catch_the_zed_depth_spikes_and_spare_mocap(real) -> None:
    from bimacs_pipeline.preprocess.outliers import OutlierConfig, reject_outliers

    flagged = {}
    for take in real:
        out = reject_outliers(take, OutlierConfig())
        n = int((take.valid & ~out.valid).sum())
        flagged[take.take_id] = n
        if n:
            assert out.relations is None and np.isnan(out.boxes[take.valid & ~out.valid]).all()
    zed2 = sum(v for k, v in flagged.items() if k.startswith("zed/subject_2"))
    assert zed2 >= 40  # the left-hand spikes of about 1.1 m
    assert sum(v for k, v in flagged.items() if k.startswith("optitrack")) == 0


def test_a_two_second_window_also_catches_the_long_zed_bursts(real) -> None:
    """The left hand's depth bursts of zed/subject_2 last up to about 40 frames: after the gap
    fill the 0.5 s median leaves 39 of the 97 frame-to-frame jumps of more than 10 cm, a 2 s
    one 13 (measured), and flags a handful of OptiTrack frames at most (docs/preprocessing.md)."""
    from bimacs_pipeline.preprocess.outliers import OutlierConfig, reject_outliers

    def jumps(take: TakeArrays, window_s: float) -> int:
        filled = fill_gaps(reject_outliers(take, OutlierConfig(window_s=window_s)))
        j = filled.instances.index("left_hand_1")
        c, v = filled.centres()[:, j], filled.valid[:, j]
        step = np.linalg.norm(np.diff(c, axis=0), axis=-1)
        return int(((step > 0.10) & v[1:] & v[:-1]).sum())

    zed2 = [t for t in real if t.take_id.startswith("zed/subject_2")]
    short, wide_ = sum(jumps(t, 0.5) for t in zed2), sum(jumps(t, 2.0) for t in zed2)
    assert zed2 and 2 * wide_ < short, (short, wide_)
    mocap = [t for t in real if t.take_id.startswith("optitrack")]
    wide = OutlierConfig(window_s=2.0)
    flagged = sum(int((t.valid & ~reject_outliers(t, wide).valid).sum()) for t in mocap)
    assert flagged <= 10, flagged


def test_zed_takes_get_the_two_second_outlier_stage_by_default_and_no_other_source(real) -> None:
    """The per-source default (``PreprocessConfig.by_profile``): a ZED take runs every stage,
    the outliers with the 2 s window, and gives what that config run by hand gives; an
    OptiTrack take skips the outlier stage; ``by_profile={}`` runs every source alike, as every
    build did before the key existed."""
    from bimacs_pipeline.preprocess.outliers import OutlierConfig

    cfg = PreprocessConfig()
    by_hand = PreprocessConfig(enabled=STAGES, outliers=OutlierConfig(window_s=2.0), by_profile={})
    zed2 = next(t for t in real if t.take_id.startswith("zed/subject_2"))
    mocap = next(t for t in real if t.profile == "optitrack")
    assert zed2.profile == "zed"
    out = preprocess(zed2, cfg)
    assert [h.split(":")[0] for h in out.history] == list(STAGES)
    assert "61-frame median" in out.history[1] and out.relations is None
    ref = preprocess(zed2, by_hand)
    np.testing.assert_array_equal(out.boxes, ref.boxes)
    assert out.history == ref.history
    plain = preprocess(zed2, PreprocessConfig(by_profile={}))
    assert "outliers" not in [h.split(":")[0] for h in plain.history]
    assert not np.array_equal(plain.boxes, out.boxes, equal_nan=True)  # the spikes went
    mo = preprocess(mocap, cfg)
    assert [h.split(":")[0] for h in mo.history] == [s for s in STAGES if s != "outliers"]
    alike = preprocess(mocap, PreprocessConfig(by_profile={}))
    np.testing.assert_array_equal(mo.boxes, alike.boxes)
    # a profile's entry also switches stages off, and without() reaches every profile
    no_smooth = PreprocessConfig(by_profile={"zed": {"disable": ["smooth"]}})
    assert "smooth" not in no_smooth.for_profile("zed").enabled
    assert "smooth" in no_smooth.for_profile("optitrack").enabled
    assert "outliers" not in cfg.without("outliers").for_profile("zed").enabled


@pytest.mark.parametrize(
    ("entry", "message"),
    [
        ({"enabel": ["outliers"]}, "unknown keys ['enabel']"),
        ({"enable": ["despike"]}, "unknown stages ['despike']"),
        ({"outliers": {"window": 2.0}}, ".outliers: a mapping of"),
        ("outliers", "a mapping expected"),
    ],
)
def test_a_bad_per_profile_entry_is_refused_when_the_config_is_made(entry, message) -> None:
    with pytest.raises(ValueError, match=r"preprocess\.by_profile\['zed'\]") as e:
        PreprocessConfig(by_profile={"zed": entry})
    assert message in str(e.value)


def test_outlier_literal_spike_is_removed_then_filled() -> None:
    from bimacs_pipeline.preprocess.outliers import reject_outliers

    centres = np.zeros((20, 1, 3)) + np.linspace(0, 0.1, 20)[:, None, None]
    take = make_take(centres, ["cup_1"])
    take.boxes[5, 0, 4:] -= 1.0  # one frame 1 m away in z
    out = reject_outliers(take)
    assert not out.valid[5, 0] and out.valid[4, 0] and out.valid[6, 0]
    filled = fill_gaps(out)
    assert filled.valid[5, 0]
    np.testing.assert_allclose(filled.boxes[5, 0], (take.boxes[4, 0] + take.boxes[6, 0]) / 2)


def test_pooled_moments_equal_one_pass_over_everything():
    rng = np.random.default_rng(0)
    parts = [rng.normal(5.0, 0.1, size=(n, 3)) + 1e4 for n in (1, 7, 300, 0, 50)]
    s = Standardiser.pooled([Moments.of(p) for p in parts])
    allx = np.concatenate(parts)
    assert np.allclose(s.mean, allx.mean(0), rtol=0, atol=1e-9)
    assert np.allclose(s.std, allx.std(0), rtol=1e-9)  # no cancellation at an offset of 1e4
    with pytest.raises(ValueError, match="no valid node"):
        Standardiser.pooled([Moments.of(np.zeros((0, 3)))])
