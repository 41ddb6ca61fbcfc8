"""Target-object inference: one literal scene per rule, then agreement on the real recordings."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from bimacs_pipeline.ingest.manifest import read_manifest
from bimacs_pipeline.ingest.takearrays import TakeArrays, load_take
from bimacs_pipeline.targets import (
    TargetConfig,
    apply_inferred_targets,
    infer_targets,
    pooled_agreement,
    target_agreement,
)
from bimacs_pipeline.vocab import ACTION_ID, OBJECT_ID

H = 0.05  # half size of every literal cube (metres)
ID, AP, RE, LI, HO, ST = (ACTION_ID[a] for a in ("idle", "approach", "retreat", "lift", "hold",
                                                 "stir"))  # fmt: skip
EDGE2 = TargetConfig(edge_frames=2)


def _take(tracks: dict[str, list[float]], left: list[int], right: list[int]) -> TakeArrays:
    """Instance ``<name>_1`` per track: a cube of half size H centred at (x, 0, 0) per frame."""
    names = list(tracks)
    x = np.array([tracks[n] for n in names], dtype=float).T  # (T, N)
    T, N = x.shape
    boxes = np.empty((T, N, 6))
    boxes[..., 0], boxes[..., 1] = x - H, x + H
    boxes[..., 2::2], boxes[..., 3::2] = -H, H  # y0, z0 and y1, z1
    return TakeArrays(
        take_id="lit/take_0", dataset="lit", subject="subject_1", task="task_1_k_cooking",
        profile="zed", fps=30.0, instances=[f"{n}_1" for n in names],
        object_ids=np.array([OBJECT_ID[n] for n in names]), boxes=boxes,
        valid=np.ones((T, N), bool), certainty=np.ones((T, N), np.float32),
        action=np.array([left, right]).T, object_=np.full((T, 2), -1), target=np.full((T, 2), -1),
    )  # fmt: skip


def _name(take: TakeArrays, target: np.ndarray) -> list[str | None]:
    return [take.instances[t].rsplit("_", 1)[0] if t >= 0 else None for t in target]


def test_approach_takes_the_object_nearest_at_its_end() -> None:
    # The hand rests at the bowl most of the segment and reaches the cup in its last frames.
    take = _take({"bowl": [0.0] * 6, "cup": [1.0] * 6, "left_hand": [0.1] * 4 + [0.9, 0.95],
                  "right_hand": [5.0] * 6}, left=[AP] * 6, right=[ID] * 6)  # fmt: skip
    obj, tgt = infer_targets(take, EDGE2)
    assert _name(take, tgt[:, 0]) == ["cup"] * 6
    assert (obj[:, 0] == OBJECT_ID["cup"]).all() and (tgt[:, 1] == -1).all()


def test_retreat_takes_the_object_nearest_at_its_start() -> None:
    take = _take({"bowl": [0.0] * 6, "cup": [1.0] * 6, "left_hand": [0.95, 0.9] + [0.1] * 4,
                  "right_hand": [5.0] * 6}, left=[RE] * 6, right=[ID] * 6)  # fmt: skip
    assert _name(take, infer_targets(take, EDGE2)[1][:, 0]) == ["cup"] * 6


def _stir_scene() -> TakeArrays:
    """Right hand lifts the whisk far from the bowl, then stirs in the bowl; left hand idle."""
    whisk = [-1.0, -1.0, 0.1, 0.1, 0.1, 0.1]
    return _take({"bowl": [0.0] * 6, "whisk": whisk, "bottle": [2.0] * 6,
                  "left_hand": [5.0] * 6, "right_hand": [w - 0.02 for w in whisk]},
                 left=[ID] * 6, right=[LI, LI, ST, ST, ST, ST])  # fmt: skip


@pytest.mark.parametrize("chain", [True, False])
def test_tool_action_takes_the_object_acted_upon_not_the_tool(chain: bool) -> None:
    take = _stir_scene()
    obj, tgt = infer_targets(take, TargetConfig(chain=chain))
    assert _name(take, tgt[:, 1]) == ["whisk"] * 2 + ["bowl"] * 4
    assert (obj[2:, 1] == OBJECT_ID["bowl"]).all() and (tgt[:, 0] == -1).all()


def test_hold_takes_what_the_other_hand_acts_upon() -> None:
    # The left hand holds the bowl's edge; a bottle stands even closer to it.
    whisk = [-1.0, -1.0, 0.1, 0.1, 0.1, 0.1]
    take = _take({"bowl": [0.0] * 6, "whisk": whisk, "bottle": [-0.3] * 6,
                  "left_hand": [-0.17] * 6, "right_hand": [w + 0.02 for w in whisk]},
                 left=[AP, AP, HO, HO, HO, RE], right=[LI, LI, ST, ST, ST, ST])  # fmt: skip
    assert _name(take, infer_targets(take)[1][:, 0]) == ["bowl"] * 6  # approach, hold, retreat
    no_chain = infer_targets(take, TargetConfig(chain=False))[1][:, 0]
    assert _name(take, no_chain[2:5]) == ["bottle"] * 3  # nearest only: the wrong object


def test_idle_and_unlabelled_frames_get_no_target() -> None:
    take = _take({"bowl": [0.0] * 4, "left_hand": [0.0] * 4, "right_hand": [0.1] * 4},
                 left=[ID, ID, -1, -1], right=[-1, ID, ID, -1])  # fmt: skip
    obj, tgt = infer_targets(take)
    assert (obj == -1).all() and (tgt == -1).all()
    empty = _take({"left_hand": [], "right_hand": []}, left=[], right=[])
    assert infer_targets(empty)[0].shape == (0, 2)


def test_apply_fills_only_frames_without_object_labels() -> None:
    take = _stir_scene()
    take.object_[:2, 1], take.target[:2, 1] = OBJECT_ID["bottle"], 2  # labelled lift: kept
    out = apply_inferred_targets(take)
    assert out.target[:, 1].tolist() == [2, 2, 0, 0, 0, 0]
    assert (out.target[:, 0] == -1).all() and (take.target[2:, 1] == -1).all()  # input unchanged
    assert out.history[-1] == "targets: inferred on 4 hand-frames"


def test_agreement_per_frame_segment_and_action() -> None:
    take = _take({"bowl": [0.0] * 5, "cup": [1.0] * 5, "left_hand": [0.0] * 5,
                  "right_hand": [5.0] * 5}, left=[ID, AP, AP, LI, LI], right=[ID] * 5)  # fmt: skip
    take.object_[1:, 0], take.target[1:, 0] = OBJECT_ID["bowl"], 0
    inferred = np.array([[-1, -1], [0, -1], [0, -1], [0, -1], [1, -1]])  # instance indices
    r = target_agreement(take, take.object_ids[inferred] * (inferred >= 0) - (inferred < 0),
                         inferred)  # fmt: skip
    assert set(r) == {"approach", "lift", "all"}
    assert r["approach"]["segment_object"] == 1.0 and r["lift"]["frame_instance"] == 0.5
    assert r["lift"]["segment_object"] == 0.0  # half the frames is not a majority
    assert (r["all"]["frames"], r["all"]["segments"], r["all"]["frame_object"]) == (4, 2, 0.75)


@pytest.mark.real
def test_agreement_on_every_real_take(real_dataset: Path) -> None:
    m = read_manifest(real_dataset)
    takes = [load_take(m, t) for t in m.takes]
    assert len(takes) == 28
    result = pooled_agreement(takes)
    geometry_only = pooled_agreement(takes, TargetConfig(chain=False))["all"]["all"]
    print(
        f"\n{'action':9s} {'dataset':9s} {'frames':>6s} {'fr obj':>6s} {'segs':>4s} {'seg obj':>7s}"
    )
    for ds, rows in result.items():
        for name, r in rows.items():
            print(f"{name:9s} {ds:9s} {r['frames']:6d} {r['frame_object']:6.3f} "
                  f"{r['segments']:4d} {r['segment_object']:7.3f}")  # fmt: skip
    print(f"without chaining: segment object {geometry_only['segment_object']:.3f}")
    # Measured: 1.000 everywhere with the defaults, 0.941 (all) without the chaining rules.
    for ds in ("zed", "optitrack", "all"):
        assert result[ds]["all"]["segment_object"] >= 0.97, ds
        assert result[ds]["all"]["frame_object"] >= 0.97, ds
    assert result["all"]["all"]["segment_instance"] >= 0.97
    assert geometry_only["segment_object"] >= 0.90
