"""Ingest of the real recordings, checked against an independent reading of the raw files."""

from __future__ import annotations

import json
import re

import numpy as np
import pandas as pd
import pytest

from bimacs_pipeline.ingest.manifest import read_manifest
from bimacs_pipeline.ingest.profiles import PROFILES
from bimacs_pipeline.vocab import ACTIONS, RELATION_ID, RELATIONS

BOX = ["x0", "x1", "y0", "y1", "z0", "z1"]


def _canon_instance(raw: str) -> str:
    m = re.match(r"^(.*?)[_ ]?(\d+)$", raw)
    cls = m[1].lower().replace(" ", "").replace("_", "")
    cls = {"bottel": "bottle", "lefthand": "left_hand", "righthand": "right_hand"}.get(cls, cls)
    return f"{cls}_{int(m[2])}"


@pytest.fixture(scope="module")
def manifest(real_dataset):
    return read_manifest(real_dataset)


def _table(manifest, take, name):
    return pd.read_parquet(manifest.take_path(take, name))


def test_every_take_ingests_with_frame_counts(manifest, raw_real):
    takes = {t["take_id"]: t for t in manifest.takes}
    assert set(takes) == set(raw_real)
    assert len(takes) == 28
    assert manifest.data["failed"] == []
    for tid, raw in raw_real.items():
        assert takes[tid]["n_frames"] == len(raw["3d_objects"]) == len(raw["spatial_relations"])
    assert manifest.data["n_frames"] == sum(len(r["3d_objects"]) for r in raw_real.values())


def test_instance_sets_and_units(manifest, raw_real):
    for take in manifest.takes:
        raw = raw_real[take["take_id"]]
        names = {_canon_instance(o["instance_name"]) for f in raw["3d_objects"].values() for o in f}
        assert set(take["instances"]) == names
        prof = PROFILES[take["source_profile"]]
        assert take["conversion"]["scale_to_m"] == (1e-3 if take["dataset"] == "optitrack" else 1)
        obj = _table(manifest, take, "objects").set_index(["frame", "instance"])
        # frame 7, every listed instance: canonical box = axis-flipped, scaled raw box
        for o in raw["3d_objects"][7]:
            b = o["bounding_box"]
            raw_box = np.array([[b[k] for k in BOX]])
            want = prof.boxes_to_canonical(raw_box)[0]
            got = obj.loc[(7, _canon_instance(o["instance_name"])), BOX].to_numpy(float)
            if (
                sum(
                    _canon_instance(p["instance_name"]) == _canon_instance(o["instance_name"])
                    for p in raw["3d_objects"][7]
                )
                == 1
            ):
                np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
        # metres: a bowl is between 5 cm and 40 cm wide in every setup
        bowl = obj.xs(take["instances"][0], level="instance")
        width = (bowl["x1"] - bowl["x0"]).median()
        assert 0.05 < width < 0.4, (take["take_id"], width)


def test_canonical_axes_put_the_right_hand_at_smaller_x_and_objects_above_table(manifest):
    for take in manifest.takes:
        obj = _table(manifest, take, "objects")
        cx = (obj["x0"] + obj["x1"]) / 2
        by = obj.groupby("instance")
        right = cx[obj["instance"].str.startswith("right_hand")].median()
        left = cx[obj["instance"].str.startswith("left_hand")].median()
        assert right < left, take["take_id"]
        # y up: the top of the bottle is higher than the bottom of the bowl
        top = by["y1"].median()
        bottom = by["y0"].median()
        bottle = next(i for i in take["instances"] if i.startswith("bottle"))
        bowl = next(i for i in take["instances"] if i.startswith("bowl"))
        assert top[bottle] > bottom[bowl]


def _raw_labels(gt_hand: list, n: int) -> tuple[list, list]:
    """Per-frame action and target, by a plain loop: segment k spans [key_k, key_k+1)."""
    keys = np.maximum.accumulate(np.array(gt_hand[0::2]))
    actions, targets = [-1] * n, [None] * n
    for k, lab in enumerate(gt_hand[1::2]):
        stop = n if k == len(keys) - 2 else keys[k + 1]
        for t in range(keys[k], min(stop, n)):
            actions[t] = lab[0]
            targets[t] = None if lab[2] is None else _canon_instance(lab[2])
    return actions, targets


def test_labels_per_frame_match_ground_truth(manifest, raw_real):
    for take in manifest.takes:
        raw = raw_real[take["take_id"]]
        lab = _table(manifest, take, "labels")
        n = take["n_frames"]
        assert len(lab) == 2 * n
        remap = {
            m[1]: m[2]
            for m in (
                re.search(r"target (\S+) is never detected; mapped to (\S+)", q)
                for q in take["quirks"]
            )
            if m
        }
        for hand in ("left_hand", "right_hand"):
            h = lab[lab["hand"] == hand].sort_values("frame")
            actions, targets = _raw_labels(raw["gt"][hand], n)
            np.testing.assert_array_equal(h["action"].to_numpy(), actions)
            got = [None if pd.isna(t) else t for t in h["target"]]
            assert got == [remap.get(t, t) for t in targets], (take["take_id"], hand)
            assert h["action"].max() < len(ACTIONS)
        # the last key frame is the last index here: every frame is labelled
        assert take["labels"]["end_frames"]["right_hand"] == n - 1
        assert (lab["action"] >= 0).all()


def test_relations_by_instance_pair_and_canonical_id(manifest, raw_real):
    for take in manifest.takes:
        raw = raw_real[take["take_id"]]
        rel = _table(manifest, take, "relations")
        assert len(rel) == sum(len(r) for r in raw["spatial_relations"].values())
        # spot-check frame 3: every file relation is a row with the positions resolved
        f3 = rel[rel["frame"] == 3]
        objs = raw["3d_objects"][3]
        want = sorted(
            (
                _canon_instance(objs[r["subject_index"]]["instance_name"]),
                _canon_instance(objs[r["object_index"]]["instance_name"]),
                RELATION_ID[r["relation_name"]],
            )
            for r in raw["spatial_relations"][3]
        )
        got = sorted(zip(f3["subject"], f3["object"], f3["relation_file"]))
        assert got == want
        assert not set(rel["relation_file"]) & {
            RELATION_ID[r] for r in ("contact", "inside", "surround")
        }


def test_canonical_relation_names_agree_with_canonical_boxes(manifest):
    """After the axis conversion, 'above' means larger canonical y in every setup (ZED's files
    say 'below' for it, since ZED's y points down)."""
    for take in manifest.takes:
        rel = _table(manifest, take, "relations")
        obj = _table(manifest, take, "objects").set_index(["frame", "instance"])
        for name, axis, sign in (("above", "y", 1), ("left of", "x", -1), ("in front of", "z", 1)):
            r = rel[(rel["relation"] == RELATION_ID[name]) & (rel["subject"] != rel["object"])]
            r = r[r["frame"] % 50 == 0]
            assert len(r), (take["take_id"], name)
            s = obj.loc[list(zip(r["frame"], r["subject"]))]
            o = obj.loc[list(zip(r["frame"], r["object"]))]
            sc = (s[f"{axis}0"].to_numpy() + s[f"{axis}1"].to_numpy()) / 2
            oc = (o[f"{axis}0"].to_numpy() + o[f"{axis}1"].to_numpy()) / 2
            dup = (s["entries"].to_numpy() > 1) | (o["entries"].to_numpy() > 1)
            assert np.all(sign * (sc - oc)[~dup] > 0), (take["take_id"], name)
    assert RELATIONS[RELATION_ID["above"]] == "above"


def test_quirks_reported(manifest, raw_real):
    by_id = {t["take_id"]: t for t in manifest.takes}
    # OptiTrack: frames listing every instance twice; the later entry is kept
    t = by_id["optitrack/subject_0/task_1_k_cooking/take_0"]
    raw = raw_real[t["take_id"]]
    dup_frames = [i for i, f in raw["3d_objects"].items() if len(f) == 10]
    assert t["report"]["duplicate_frames"] == len(dup_frames) > 0
    obj = _table(manifest, t, "objects").set_index(["frame", "instance"])
    f = dup_frames[0]
    last = {(_canon_instance(o["instance_name"])): o for o in raw["3d_objects"][f]}
    for inst, o in last.items():
        row = obj.loc[(f, inst)]
        assert row["entries"] == 2
        assert row["x0"] == pytest.approx(-o["bounding_box"]["x1"] / 1000, abs=1e-12)
    det = _table(manifest, t, "detections")
    assert len(det) == sum(len(v) for v in raw["3d_objects"].values())  # lossless
    # ZED subject_3: clutter that is never a target
    z = by_id["zed/subject_3/task_1_k_cooking/take_0"]
    assert set(z["labels"]["unused_instances"]) == {"cup_1", "cereals_1"}
    # ZED: the list order changes between frames
    assert z["report"]["order_changes"] > 0
    # ZED: whisk dropouts are missing rows, not absent rows
    drop = {tid: t["report"]["dropouts"] for tid, t in by_id.items() if t["report"]["dropouts"]}
    raw_drop = {
        tid: sum(
            1
            for fr in r["3d_objects"].values()
            if not any(o["instance_name"].startswith("whisk") for o in fr)
        )
        for tid, r in raw_real.items()
    }
    assert {k: v for k, v in raw_drop.items() if v} == {k: v["whisk_1"] for k, v in drop.items()}
    tid = next(iter(drop))
    obj = _table(manifest, by_id[tid], "objects")
    w = obj[obj["instance"] == "whisk_1"]
    assert w["missing"].sum() == drop[tid]["whisk_1"]
    assert (w.loc[w["missing"], "missing_reason"] == 1).all()
    assert w.loc[w["missing"], "x0"].isna().all()
    # the repaired key frames and the remapped instance numbers are named
    assert any(
        "key frames decrease" in q
        for q in by_id["optitrack/subject_0/task_1_k_cooking/take_5"]["quirks"]
    )
    assert any(
        "whisk_4" in q for q in by_id["optitrack/subject_0/task_1_k_cooking/take_2"]["quirks"]
    )


def test_rerun_skips_everything_and_changes_nothing(real_dataset):
    from bimacs_pipeline.ingest.run import ingest
    from tests.conftest import REAL_TARS

    before = {p: p.stat().st_mtime_ns for p in real_dataset.rglob("*.parquet")}
    result = ingest(list(REAL_TARS), real_dataset, jobs=1)
    assert {r.status for r in result.results} == {"skipped"}
    assert before == {p: p.stat().st_mtime_ns for p in real_dataset.rglob("*.parquet")}
    m = json.loads((real_dataset / "manifest.json").read_text())
    assert m["n_takes"] == 28
