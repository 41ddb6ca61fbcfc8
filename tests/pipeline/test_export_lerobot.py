"""``bimacs export-lerobot``: the LeRobot v3.0 layout, read back with pyarrow and checked
against the ingest tables."""

from __future__ import annotations

import numpy as np
import orjson
import pandas as pd
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from bimacs_pipeline.errors import BimacsError
from bimacs_pipeline.export.lerobot import export_lerobot
from bimacs_pipeline.ingest.manifest import read_manifest
from bimacs_pipeline.ingest.run import ingest
from bimacs_pipeline.synth import SynthConfig, generate
from bimacs_pipeline.vocab import HANDS
from bimacs_taskgraph_cli.bimacs import app
from tests._synth import synth_dataset

BOX = ["x0", "x1", "y0", "y1", "z0", "z1"]
LAYOUT = (
    "meta/info.json",
    "meta/stats.json",
    "meta/tasks.parquet",
    "meta/episodes/chunk-000/file-000.parquet",
    "data/chunk-000/file-000.parquet",
)


@pytest.fixture(scope="module")
def exported(real_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("lerobot") / "real"
    res = CliRunner().invoke(app, ["export-lerobot", str(real_dataset), "--out", str(out)])
    assert res.exit_code == 0, res.output
    return out


def _vectors(table, name: str) -> np.ndarray:
    """A fixed-size-list column as a (rows, D) array."""
    col = table.column(name).combine_chunks()
    return col.flatten().to_numpy(zero_copy_only=False).reshape(len(col), -1)


def test_layout_info_and_tasks(exported, real_dataset):
    m = read_manifest(real_dataset)
    for rel in LAYOUT:
        assert (exported / rel).is_file(), rel
    info = orjson.loads((exported / "meta/info.json").read_bytes())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 30.0
    assert info["total_episodes"] == len(m.takes) == 28
    assert info["total_frames"] == m.data["n_frames"]
    assert info["data_path"].format(chunk_index=0, file_index=0) == LAYOUT[-1]
    data = pq.read_table(exported / LAYOUT[-1])
    assert set(data.column_names) == set(info["features"])
    N = max(len(t["instances"]) for t in m.takes)  # 7: zed/subject_3 with cup and cereals
    assert N == 7
    for name, feat in info["features"].items():
        width = _vectors(data, name).shape[1] if feat["shape"] != [1] else 1
        assert [width] == feat["shape"], name
        if feat["names"] is not None:
            assert len(feat["names"]) == width
    tasks = pd.read_parquet(exported / "meta/tasks.parquet")
    assert list(tasks.index) == ["task_1_k_cooking"] and list(tasks["task_index"]) == [0]
    assert set(data.column("task_index").to_numpy()) == {0}


def test_episodes_and_frames_match_the_ingest_tables(exported, real_dataset):
    m = read_manifest(real_dataset)
    data = pq.read_table(exported / LAYOUT[-1])
    eps = pq.read_table(exported / LAYOUT[3]).to_pylist()
    np.testing.assert_array_equal(data.column("index").to_numpy(), np.arange(data.num_rows))
    boxes, mask = _vectors(data, "observation.boxes"), _vectors(data, "observation.box_mask")
    ids, action = _vectors(data, "observation.object_ids"), _vectors(data, "label.action")
    obj_label, slot = _vectors(data, "label.object"), _vectors(data, "label.target_slot")
    ts = data.column("timestamp").to_numpy()
    start = 0
    for k, (ep, rec) in enumerate(zip(eps, m.takes)):
        T, inst = rec["n_frames"], rec["instances"]
        n = len(inst)
        assert ep["episode_index"] == k and ep["take_id"] == rec["take_id"]
        assert (ep["dataset_from_index"], ep["dataset_to_index"]) == (start, start + T)
        assert ep["length"] == T and ep["tasks"] == [rec["task"]] and ep["instances"] == inst
        rows = slice(start, start + T)
        np.testing.assert_array_equal(data.column("episode_index").to_numpy()[rows], k)
        np.testing.assert_allclose(ts[rows], np.arange(T) / 30.0, atol=1e-5)
        obj = pd.read_parquet(m.take_path(rec, "objects"))
        valid = ~obj["missing"].to_numpy().reshape(T, n)
        want = obj[BOX].to_numpy(np.float32).reshape(T, n, 6)
        got = boxes[rows].reshape(T, 7, 6)
        np.testing.assert_array_equal(mask[rows, :n], valid)
        assert not mask[rows, n:].any() and (ids[rows, n:] == -1).all()
        np.testing.assert_array_equal(got[:, :n][valid], want[valid])
        assert (got[:, :n][~valid] == 0).all()
        np.testing.assert_array_equal(ids[rows, :n], np.tile(rec["instance_object_ids"], (T, 1)))
        lab = pd.read_parquet(m.take_path(rec, "labels"))
        for h, hand in enumerate(HANDS):
            one = lab[lab["hand"].astype(str) == hand].sort_values("frame")
            np.testing.assert_array_equal(action[rows, h], one["action"])
            np.testing.assert_array_equal(obj_label[rows, h], one["object_id"])
            names = one["target"].astype(object).to_numpy()
            want_slot = [inst.index(x) if isinstance(x, str) else -1 for x in names]
            np.testing.assert_array_equal(slot[rows, h], want_slot)
        start += T


def test_relations_are_the_files_relations_by_slot(exported, real_dataset):
    m = read_manifest(real_dataset)
    rec = m.takes[20]  # a ZED take
    eps = pq.read_table(exported / LAYOUT[3]).to_pylist()
    a, b = eps[20]["dataset_from_index"], eps[20]["dataset_to_index"]
    data = pq.read_table(exported / LAYOUT[-1], columns=["observation.relations"])
    got = _vectors(data, "observation.relations")[a:b].reshape(b - a, 7, 7)
    rel = pd.read_parquet(m.take_path(rec, "relations"))
    slot = {name: i for i, name in enumerate(rec["instances"])}
    want = np.zeros_like(got)
    s = rel["subject"].astype(str).map(slot).to_numpy()
    o = rel["object"].astype(str).map(slot).to_numpy()
    bit = np.left_shift(1, rel["relation"].to_numpy().astype(np.int32))
    np.bitwise_or.at(want, (rel["frame"].to_numpy(), s, o), bit)
    np.testing.assert_array_equal(got, want)


def test_stats_are_over_valid_boxes(exported, real_dataset):
    m = read_manifest(real_dataset)
    stats = orjson.loads((exported / "meta/stats.json").read_bytes())
    st = stats["observation.boxes"]
    x0 = []  # slot 0 (the bowl in every take) x0 over its valid frames, from the tables
    for rec in m.takes:
        obj = pd.read_parquet(m.take_path(rec, "objects"))
        first = obj[obj["instance"].astype(str) == rec["instances"][0]]
        x0.append(first.loc[~first["missing"], "x0"].to_numpy(np.float32))
    x0 = np.concatenate(x0).astype(np.float64)
    assert st["count"][0] == len(x0)
    assert st["mean"][0] == pytest.approx(x0.mean(), rel=1e-6)
    assert st["min"][0] == pytest.approx(x0.min()) and st["max"][0] == pytest.approx(x0.max())
    assert stats["label.action"]["min"] == [0, 0]  # every real frame is labelled
    assert stats["timestamp"]["count"] == [m.data["n_frames"]]


def test_mixed_frame_rates_are_refused_or_resampled(tmp_path):
    generate(tmp_path / "rel", SynthConfig(subjects=1, takes=2, fps_15_fraction=0.5, seed=5))
    ingest([tmp_path / "rel"], tmp_path / "ds", name="synth", jobs=1)
    m = read_manifest(tmp_path / "ds")
    rates = {t["take_id"]: t["fps"] for t in m.takes}
    assert set(rates.values()) == {15.0, 30.0}
    with pytest.raises(BimacsError, match="several frame rates"):
        export_lerobot(tmp_path / "ds", tmp_path / "out")
    res = CliRunner().invoke(
        app, ["export-lerobot", str(tmp_path / "ds"), "-o", str(tmp_path / "o")]
    )
    assert res.exit_code == 2 and "--fps" in res.output and not (tmp_path / "o").exists()
    res = CliRunner().invoke(
        app, ["export-lerobot", str(tmp_path / "ds"), "--out", str(tmp_path / "out"), "--fps", "30"]
    )
    assert res.exit_code == 0, res.output
    slow = sorted(t for t, r in rates.items() if r == 15.0)
    bimacs = orjson.loads((tmp_path / "out/meta/bimacs.json").read_bytes())
    assert sorted(bimacs["resampled"]) == slow
    eps = {e["take_id"]: e for e in pq.read_table(tmp_path / "out" / LAYOUT[3]).to_pylist()}
    for rec in m.takes:
        want = rec["n_frames"] * (2 if rates[rec["take_id"]] == 15.0 else 1)
        assert eps[rec["take_id"]]["length"] == want
    info = orjson.loads((tmp_path / "out/meta/info.json").read_bytes())
    assert info["total_tasks"] == 2  # cooking and clear_up
    tasks = pd.read_parquet(tmp_path / "out/meta/tasks.parquet")
    assert list(tasks.index) == ["task_1_k_cooking", "task_10_s_clear_up"]


def test_a_folder_that_is_not_an_export_is_not_overwritten(real_dataset, tmp_path):
    (tmp_path / "keep.txt").write_text("mine")
    with pytest.raises(BimacsError, match="not a LeRobot export"):
        export_lerobot(real_dataset, tmp_path)
    assert (tmp_path / "keep.txt").read_text() == "mine"


def test_reads_with_hugging_face_datasets(exported):
    import datasets  # a dev dependency: this test never skips
    ds = datasets.load_dataset("parquet", data_files=str(exported / LAYOUT[-1]), split="train")
    assert len(ds) == orjson.loads((exported / "meta/info.json").read_bytes())["total_frames"]
    assert len(ds[0]["observation.boxes"]) == 42


# --- never delete or overwrite what the export did not write -----------------------------------


@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory):
    return synth_dataset(tmp_path_factory.mktemp("lr_small"), 1, 1, 3)


def _tree(folder) -> dict[str, bytes]:
    return {p.relative_to(folder).as_posix(): p.read_bytes()
            for p in sorted(folder.rglob("*")) if p.is_file()}  # fmt: skip


def _export(*args: str):
    return CliRunner().invoke(app, ["export-lerobot", *args])


def test_a_folder_with_an_info_json_and_other_files_is_refused_and_kept(small_dataset, tmp_path):
    """A folder holding ``meta/info.json`` is not therefore an export: with any other file in
    it (or without the bimacs marker) it is refused, with or without --force, and untouched."""
    out = tmp_path / "out"
    (out / "meta").mkdir(parents=True)
    (out / "meta" / "info.json").write_text('{"codebase_version": "v3.0"}')
    (out / "notes.txt").write_text("mine")
    before = _tree(out)
    for force in ([], ["--force"]):
        r = _export(str(small_dataset), "--out", str(out), *force)
        assert r.exit_code == 2, r.output
        assert "not a LeRobot export of bimacs" in r.stderr and str(out) in r.stderr
        assert _tree(out) == before


def test_an_ingested_dataset_is_never_an_export_target(small_dataset, tmp_path):
    """Pointed at an ingested dataset (here one that also holds a meta/info.json), the export
    refuses and the manifest and every take stay."""
    import shutil

    ds = tmp_path / "ds"
    shutil.copytree(small_dataset, ds)
    (ds / "meta").mkdir()
    (ds / "meta" / "info.json").write_text('{"codebase_version": "v3.0"}')
    before = _tree(ds)
    r = _export(str(small_dataset), "--out", str(ds), "--force")
    assert r.exit_code == 2 and "manifest.json" in r.stderr, r.output
    assert _tree(ds) == before


def test_a_previous_export_is_replaced_with_force_only(small_dataset, tmp_path):
    out = tmp_path / "out"
    assert _export(str(small_dataset), "--out", str(out)).exit_code == 0
    first = _tree(out)
    assert "meta/bimacs.json" in first and "data/chunk-000/file-000.parquet" in first
    r = _export(str(small_dataset), "--out", str(out))
    assert r.exit_code == 2 and "--force replaces it" in r.stderr and _tree(out) == first
    r = _export(str(small_dataset), "--out", str(out), "--force")
    assert r.exit_code == 0, r.output
    assert set(_tree(out)) == set(first)
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporaries left
    (out / "data" / "extra.csv").write_text("a,b\n")  # a file the export did not write
    r = _export(str(small_dataset), "--out", str(out), "--force")
    assert r.exit_code == 2 and "data/extra.csv" in r.stderr
    assert (out / "data" / "extra.csv").read_text() == "a,b\n"


@pytest.mark.parametrize("fps", ["1e6", "inf", "nan", "0", "-30"])
def test_an_unbounded_or_invalid_fps_is_refused_before_any_read(tmp_path, fps):
    """Checked before the dataset is read: the dataset here does not even exist."""
    r = _export(str(tmp_path / "nowhere"), "--out", str(tmp_path / "o"), "--fps", fps)
    assert r.exit_code == 2 and "--fps" in r.stderr and "at most 1000" in r.stderr, r.output
    assert not (tmp_path / "o").exists()
