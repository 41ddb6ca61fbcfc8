"""The synthetic release (KIT zip form) through the same ingest path as the real release."""

from __future__ import annotations

import json
import shutil
import zipfile

import numpy as np
import pandas as pd
import pytest

from bimacs_pipeline.ingest.manifest import read_manifest
from bimacs_pipeline.ingest.run import ingest
from bimacs_pipeline.synth import SynthConfig, generate


@pytest.fixture(scope="module")
def release(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth")
    cfg = SynthConfig(subjects=2, takes=2, seed=3, fps_15_fraction=0.5, nan_rate=0.01)
    generate(out, cfg)
    return out


def _zip_members(path):
    with zipfile.ZipFile(path) as z:
        return {n: z.read(n) for n in z.namelist()}


def test_synthetic_zips_ingest(release, tmp_path):
    res = ingest([release], tmp_path / "ds", name="synth", jobs=2)
    assert [r.status for r in res.results] == ["ingested"] * 8, [r.error for r in res.results]
    m = read_manifest(tmp_path / "ds")
    assert {t["task"] for t in m.takes} == {"task_1_k_cooking", "task_10_s_clear_up"}
    meta = _zip_members(release / "bimacs_rgbd_data_metadata.zip")
    objs = _zip_members(release / "bimacs_derived_data_3d_objects.zip")
    for take in m.takes:
        key = f"{take['subject']}/{take['task']}/{take['take']}"
        csv = next(v for k, v in meta.items() if key in k).decode()
        assert f"fps,int,{int(take['fps'])}" in csv and take["fps_source"] == "metadata.csv"
        frames = [k for k in objs if f"/{key}/3d_objects/" in k]
        assert take["n_frames"] == len(frames)
        assert take["labels"]["format"] == "objects"  # object-labelled GT preferred over int
        # units: millimetres in the file, metres in the table (KIT axes: no flips)
        raw = json.loads(
            next(v for k, v in objs.items() if k.endswith(f"{key}/3d_objects/frame_0.json"))
        )
        o = pd.read_parquet(m.take_path(take, "objects")).set_index(["frame", "instance"])
        for e in raw:
            b = e["bounding_box"]
            if not np.isfinite(list(b.values())).all():
                continue
            inst = (
                e["instance_name"]
                .replace("LeftHand", "left_hand")
                .replace("RightHand", "right_hand")
                .replace("cuttingboard", "cutting_board")
            )
            assert o.loc[(0, inst), "x0"] == pytest.approx(b["x0"] / 1000, abs=1e-12)
            assert o.loc[(0, inst), "y1"] == pytest.approx(b["y1"] / 1000, abs=1e-12)
    assert any(t["fps"] == 15 for t in m.takes)
    assert sum(t["report"]["non_finite_boxes"] for t in m.takes) > 0


def test_labels_agree_between_int_and_object_ground_truth(release, tmp_path):
    """The int/null file and the object-labelled file are two views of one script."""
    only_int = tmp_path / "int"
    only_int.mkdir()
    for f in release.iterdir():
        if "ground_truth_objects" not in f.name:
            shutil.copy(f, only_int / f.name)
    ingest([release], tmp_path / "a", jobs=1)
    ingest([only_int], tmp_path / "b", jobs=1)
    ma, mb = read_manifest(tmp_path / "a"), read_manifest(tmp_path / "b")
    for ta, tb in zip(ma.takes, mb.takes):
        assert tb["labels"]["format"] == "kit"
        la = pd.read_parquet(ma.take_path(ta, "labels"))
        lb = pd.read_parquet(mb.take_path(tb, "labels"))
        null = lb["action"].to_numpy() == -1  # KIT null segments are idle in the other file
        np.testing.assert_array_equal(la["action"][~null], lb["action"][~null])
        assert (la["action"][null] == 0).all()
        assert (lb["object_id"] == -1).all() and lb["target"].isna().all()
        assert (la.loc[la["action"] > 0, "object_id"] >= 0).all()


def test_corrupted_copy_reports_errors_and_keeps_good_takes(release, tmp_path):
    bad = tmp_path / "bad"
    shutil.copytree(release, bad)
    # corrupt two takes inside the zips: a truncated frame, an out-of-range relation index
    for zname, pick, payload in (
        (
            "bimacs_derived_data_3d_objects.zip",
            "subject_1/task_1_k_cooking/take_0/3d_objects/frame_5.json",
            b'[{"bounding_box": ',
        ),
        (
            "bimacs_derived_data_spatial_relations.zip",
            "subject_2/task_10_s_clear_up/take_1/spatial_relations/frame_3.json",
            json.dumps(
                [{"object_index": 99, "relation_name": "stable", "subject_index": 0}]
            ).encode(),
        ),
    ):
        members = _zip_members(bad / zname)
        target = next(k for k in members if k.endswith(pick))
        members[target] = payload
        with zipfile.ZipFile(bad / zname, "w") as z:
            for k, v in members.items():
                z.writestr(k, v)
    good_out = tmp_path / "out"
    ingest([release], good_out, jobs=1)
    before = {p: p.read_bytes() for p in good_out.rglob("*.parquet")}
    res = ingest([bad], good_out, jobs=2)
    status = {r.take_id: r for r in res.results}
    failed = {k: r.error for k, r in status.items() if r.status == "failed"}
    assert set(failed) == {
        "kit/subject_1/task_1_k_cooking/take_0",
        "kit/subject_2/task_10_s_clear_up/take_1",
    }
    assert (
        "frame_5.json: invalid or truncated JSON" in failed["kit/subject_1/task_1_k_cooking/take_0"]
    )
    assert "relation index out of range" in failed["kit/subject_2/task_10_s_clear_up/take_1"]
    assert (
        "bimacs_derived_data_spatial_relations.zip:"
        in failed["kit/subject_2/task_10_s_clear_up/take_1"]
    )
    # the six unchanged takes are skipped and the earlier good output of all eight is intact
    assert sum(r.status == "skipped" for r in res.results) == 6
    assert before == {p: p.read_bytes() for p in good_out.rglob("*.parquet")}
    m = read_manifest(good_out)
    assert len(m.takes) == 6 and len(m.data["failed"]) == 2
