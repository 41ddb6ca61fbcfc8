"""Bad input: clear errors naming the file, other takes unharmed, strict mode, idempotent reruns."""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import zipfile
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from bimacs_pipeline.ingest.manifest import read_manifest
from bimacs_pipeline.ingest.run import ingest
from bimacs_taskgraph_cli.bimacs import app
from tests._mini import obj, scene, write_take

BAD_CASES = {
    "truncated": (
        {"3d_objects/frame_2.json": b'[{"bounding_box": {"x0": 1'},
        "frame_2.json: invalid or truncated JSON",
    ),
    "empty": ({"3d_objects/frame_1.json": b""}, "frame_1.json: empty file"),
    "unknown_class": (
        {"3d_objects/frame_3.json": json.dumps([obj("spoon_1", "spoon", 0.0)]).encode()},
        "unknown class name 'spoon'",
    ),
    "relation_range": (
        {
            "spatial_relations/frame_4.json": json.dumps(
                [{"object_index": 9, "relation_name": "left of", "subject_index": 0}]
            ).encode()
        },
        "frame_4.json: relation index out of range",
    ),
    "relation_name": (
        {
            "spatial_relations/frame_0.json": json.dumps(
                [{"object_index": 1, "relation_name": "levitating", "subject_index": 0}]
            ).encode()
        },
        "unknown relation name 'levitating'",
    ),
    "missing_field": (
        {"3d_objects/frame_0.json": json.dumps([{"class_name": "bowl"}]).encode()},
        "frame_0.json: entry 0: missing field 'instance_name'",
    ),
    "gt_even": (
        {"gt": json.dumps({"right_hand": [0, 1], "left_hand": [0, 1, 5]}).encode()},
        "right_hand: expected an odd-length list",
    ),
    "gt_action": (
        {"gt": json.dumps({"right_hand": [0, 99, 6], "left_hand": [0, 1, 5]}).encode()},
        "action id 99 out of range",
    ),
}


def _dataset_with(tmp_path: Path, case: str) -> Path:
    src = tmp_path / "src"
    write_take(src, take="take_0")
    write_take(src, take="take_1", raw=BAD_CASES[case][0])
    write_take(src, take="take_2")
    return src


@pytest.mark.parametrize("case", sorted(BAD_CASES))
def test_bad_take_named_and_others_finish(tmp_path, case):
    src = _dataset_with(tmp_path, case)
    result = ingest([src], tmp_path / "out", jobs=1)
    status = {r.take_id.rsplit("/", 1)[1]: r for r in result.results}
    assert status["take_0"].status == status["take_2"].status == "ingested"
    assert status["take_1"].status == "failed"
    assert BAD_CASES[case][1] in status["take_1"].error
    assert "take_1" in status["take_1"].error  # names the file (or take)
    m = read_manifest(tmp_path / "out")
    assert [t["take"] for t in m.takes] == ["take_0", "take_2"]
    assert m.data["failed"][0]["take_id"].endswith("take_1")


def test_missing_ground_truth_and_gap(tmp_path):
    src = tmp_path / "src"
    write_take(src, take="take_0")
    write_take(src, take="take_1")
    (src / "bimacs_rgbd_data_ground_truth/subject_1/task_1_k_cooking/take_1.json").unlink()
    write_take(src, take="take_2")
    (src / "bimacs_derived_data/subject_1/task_1_k_cooking/take_2/3d_objects/frame_3.json").unlink()
    res = {r.take_id[-6:]: r for r in ingest([src], tmp_path / "out", jobs=2).results}
    assert "missing ground truth" in res["take_1"].error
    assert "frame_3.json missing" in res["take_2"].error
    assert res["take_0"].status == "ingested"
    res = {
        r.take_id[-6:]: r
        for r in ingest(
            [src], tmp_path / "out2", jobs=1, options=_opts(allow_missing_labels=True)
        ).results
    }
    assert res["take_1"].status == "ingested"


def _opts(**kw):
    from bimacs_pipeline.ingest.take import TakeOptions

    return TakeOptions(**kw)


def test_corruption_leaves_good_output_intact(tmp_path):
    src = tmp_path / "src"
    for take in ("take_0", "take_1"):
        write_take(src, take=take)
    out = tmp_path / "out"
    ingest([src], out, jobs=1)
    good = out / "takes/kit/subject_1/task_1_k_cooking/take_0/objects.parquet"
    bytes_before = good.read_bytes()
    # corrupt take_1, rerun: take_0 skipped and untouched, take_1 reported
    (
        src / "bimacs_derived_data/subject_1/task_1_k_cooking/take_1/3d_objects/frame_0.json"
    ).write_bytes(b"[{")
    res = {r.take_id[-6:]: r.status for r in ingest([src], out, jobs=1).results}
    assert res == {"take_0": "skipped", "take_1": "failed"}
    assert good.read_bytes() == bytes_before
    assert not list(out.rglob("*.tmp-*"))


def test_strict_stops_at_first_and_cli_exit_codes(tmp_path):
    src = _dataset_with(tmp_path, "truncated")
    res = ingest([src], tmp_path / "strict", jobs=1, strict=True)
    assert [r.status for r in res.results] == ["ingested", "failed"]  # take_2 never started
    runner = CliRunner()
    r = runner.invoke(app, ["ingest", str(src), "--out", str(tmp_path / "cli"), "-j", "1"])
    assert r.exit_code == 1
    assert "1 failed" in r.output and "2 ingested" in r.output
    r = runner.invoke(app, ["ingest", str(tmp_path / "nope"), "--out", str(tmp_path / "cli")])
    assert r.exit_code == 2 and "no such file or folder" in r.output


def test_nan_boxes_dropouts_duplicates_and_order(tmp_path):
    frames = scene(5)
    frames[1][1]["bounding_box"]["x0"] = math.nan  # NaN literal in the file
    frames[2] = frames[2][1:]  # bowl dropout
    frames[3] = frames[3][::-1]  # order change
    dup = obj("cup_2", "cup", 777.0)
    dup["past_bounding_box"] = frames[4][1]["bounding_box"]
    frames[4].append(dup)  # cup listed twice; the later entry is kept
    src = tmp_path / "src"
    write_take(
        src, frames=frames, relations=[[]] * 5, gt={"right_hand": [0, 0, 4], "left_hand": [0, 0, 4]}
    )
    out = tmp_path / "out"
    (res,) = ingest([src], out, jobs=1).results
    assert res.status == "ingested", res.error
    take = read_manifest(out).takes[0]
    obj_t = pd.read_parquet(out / take["path"] / "objects.parquet").set_index(["frame", "instance"])
    assert take["instances"] == ["bowl_1", "cup_2", "left_hand_1", "right_hand_1"]
    assert obj_t.loc[(1, "cup_2"), "missing_reason"] == 2
    assert obj_t.loc[(2, "bowl_1"), "missing_reason"] == 1
    assert obj_t.loc[(4, "cup_2"), "entries"] == 2
    assert obj_t.loc[(4, "cup_2"), "x0"] == pytest.approx(0.777)
    rep = take["report"]
    assert rep["non_finite_boxes"] == 1 and rep["dropouts"] == {"bowl_1": 1}
    assert rep["duplicate_frames"] == 1 and rep["order_changes"] >= 1
    # mm -> m, KIT axes unchanged: bowl x0 = 0 mm, x1 = 50 mm
    assert obj_t.loc[(0, "bowl_1"), ["x0", "x1"]].tolist() == [0.0, 0.05]
    # GT end = 4 = last index of 5 frames: all labelled
    lab = pd.read_parquet(out / take["path"] / "labels.parquet")
    assert (lab["action"] == 0).all()


@pytest.mark.parametrize(
    "end,labelled,note",
    [(6, 6, None), (5, 6, None), (4, 4, "unlabelled"), (9, 6, "past the 6 frames")],
)
def test_ground_truth_end_conventions(tmp_path, end, labelled, note):
    src = tmp_path / "src"
    write_take(src, gt={"right_hand": [0, 3, 2, None, end], "left_hand": [0, 1, end]})
    (res,) = ingest([src], tmp_path / "out", jobs=1).results
    take = read_manifest(tmp_path / "out").takes[0]
    lab = pd.read_parquet(tmp_path / "out" / take["path"] / "labels.parquet")
    left = lab[lab["hand"] == "left_hand"]["action"].to_numpy()
    right = lab[lab["hand"] == "right_hand"]["action"].to_numpy()
    assert np.sum(left >= 0) == labelled
    assert right[:2].tolist() == [3, 3] and (right[2:] == -1).all()  # null segment unlabelled
    if note:
        assert any(note in q for q in res.notes)


def _one_release_three_ways(tmp_path: Path) -> dict[str, list[Path]]:
    """Two takes as a folder, as two KIT-style zips and as one tar.xz."""
    import tarfile

    src = tmp_path / "src"
    write_take(src, subject="subject_3")
    write_take(src, subject="subject3", take="take_1")  # same subject, other spelling
    zips = []
    for top in ("bimacs_derived_data", "bimacs_rgbd_data_ground_truth"):
        z = tmp_path / f"{top}.zip"
        with zipfile.ZipFile(z, "w") as zf:
            for p in sorted((src / top).rglob("*.json")):
                zf.write(p, p.relative_to(src).as_posix())
        zips.append(z)
    tar = tmp_path / "all.tar.xz"
    with tarfile.open(tar, "w:xz") as tf:
        tf.add(src, arcname="bimacs_release")
    return {"dir": [src], "zip": zips, "tar": [tar]}


def _table_digests(root: Path) -> list[dict[str, str]]:
    return [{k: f["sha256"] for k, f in t["files"].items()} for t in read_manifest(root).takes]


def test_zip_tar_and_folder_give_identical_tables(tmp_path):
    sources = _one_release_three_ways(tmp_path)
    outs = {}
    for name, paths in sources.items():
        res = ingest(paths, tmp_path / name, jobs=1)
        assert [r.status for r in res.results] == ["ingested"] * 2, [r.error for r in res.results]
        outs[name] = read_manifest(tmp_path / name)
    ids = {k: [t["take_id"] for t in m.takes] for k, m in outs.items()}
    assert (
        ids["dir"]
        == ids["zip"]
        == ids["tar"]
        == ["kit/subject_3/task_1_k_cooking/take_0", "kit/subject_3/task_1_k_cooking/take_1"]
    )
    for t_dir, t_zip, t_tar in zip(*(m.takes for m in outs.values())):
        for table in ("objects", "relations", "labels"):
            a = pd.read_parquet(outs["dir"].take_path(t_dir, table))
            pd.testing.assert_frame_equal(a, pd.read_parquet(outs["zip"].take_path(t_zip, table)))
            pd.testing.assert_frame_equal(a, pd.read_parquet(outs["tar"].take_path(t_tar, table)))
        for table in ("objects", "relations", "labels"):
            digests = {t["files"][table]["sha256"] for t in (t_dir, t_zip, t_tar)}
            assert len(digests) == 1, table


def test_spawned_workers_write_the_tables_of_the_default(tmp_path):
    """Workers get all they need as arguments: a spawn pool gives the default pool's tables."""
    spawn = mp.get_context("spawn")
    for kind, paths in _one_release_three_ways(tmp_path).items():
        for how, ctx in (("default", None), ("spawn", spawn)):
            res = ingest(paths, tmp_path / kind / how, jobs=2, mp_context=ctx)
            assert [r.status for r in res.results] == ["ingested"] * 2, res.failed
        spawned, default = (_table_digests(tmp_path / kind / how) for how in ("spawn", "default"))
        assert spawned == default, kind


def test_summary_table_lists_failed_takes_first_and_counts_the_rest(tmp_path):
    src = _dataset_with(tmp_path, "truncated")  # take_0 and take_2 good, take_1 bad
    r = CliRunner().invoke(app, ["ingest", str(src), "--out", str(tmp_path / "o"), "-j", "1",
                                 "--rows", "1", "--quiet"])  # fmt: skip
    assert r.exit_code == 1
    rows = [ln for ln in r.output.splitlines() if ln.startswith("│ kit/")]
    assert len(rows) == 1 and "take_1" in rows[0] and "failed" in rows[0]  # the failed one
    assert "... and 2 more takes" in r.output and "manifest.json" in r.output
    r = CliRunner().invoke(app, ["ingest", str(src), "--out", str(tmp_path / "o"), "-j", "1",
                                 "--rows", "2", "--quiet"])  # fmt: skip
    rows = [ln for ln in r.output.splitlines() if ln.startswith("│ kit/")]
    assert [ln.split("take_")[1][0] for ln in rows] == ["0", "1"]  # in order, failed kept
    assert "... and 1 more takes" in r.output
    r = CliRunner().invoke(app, ["ingest", str(src), "--out", str(tmp_path / "o"), "-j", "1",
                                 "--rows", "0", "--quiet"])  # fmt: skip
    assert len([ln for ln in r.output.splitlines() if ln.startswith("│ kit/")]) == 3
    assert "more takes" not in r.output
