"""``bimacs stats``, ``validate`` and ``show`` on the real recordings and on synthetic takes."""

from __future__ import annotations

import shutil

import numpy as np
import orjson
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from bimacs_pipeline.errors import BimacsError
from bimacs_pipeline.graphs import GraphConfig, WindowSpec, build_graphs
from bimacs_pipeline.ingest.manifest import read_manifest
from bimacs_pipeline.ingest.run import ingest
from bimacs_pipeline.inspect.show import (
    HAND_COLOURS,
    instance_colours,
    parse_frames,
    show_take,
    window_frames,
)
from bimacs_pipeline.inspect.source import open_folder
from bimacs_pipeline.inspect.stats import compute_stats
from bimacs_pipeline.inspect.validate import validate
from bimacs_pipeline.io import sha256_file
from bimacs_pipeline.synth import SynthConfig, generate
from bimacs_pipeline.vocab import HANDS, RELATIONS
from bimacs_taskgraph_cli.bimacs import app

PNG = b"\x89PNG\r\n\x1a\n"
DROPOUT_TAKE = "zed/subject_2/task_1_k_cooking/take_3"  # whisk_1 missing in 2 of 511 frames


SMALL = GraphConfig(window=WindowSpec(H=4, S=5, P=3, n_past=4))


@pytest.fixture(scope="module")
def real_shards(real_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("real_shards")
    build_graphs(real_dataset, out, SMALL)
    return out


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    """Two subjects, two tasks, half the takes at 15 fps: (dataset, shards)."""
    root = tmp_path_factory.mktemp("synth_inspect")
    generate(root / "rel", SynthConfig(subjects=2, takes=1, fps_15_fraction=0.5, seed=5))
    res = ingest([root / "rel"], root / "ds", name="synth", jobs=1)
    assert not res.failed
    build_graphs(root / "ds", root / "sh", SMALL)
    return root / "ds", root / "sh"


def _labels(manifest, take):
    return pd.read_parquet(manifest.take_path(take, "labels"))


def _segments(lab: pd.DataFrame, hand: str) -> int:
    """Labelled (action, object) runs of one hand, counted with pandas."""
    h = lab[lab["hand"] == hand].sort_values("frame")
    pair = h["action"].astype(int) * 100 + h["object_id"].astype(int)
    starts = pair != pair.shift()
    return int((starts & (h["action"] >= 0)).sum())


# --- stats -----------------------------------------------------------------------------------


def test_stats_of_the_real_dataset_agree_with_its_tables(real_dataset):
    m = read_manifest(real_dataset)
    st = compute_stats(real_dataset)
    assert st.kind == "dataset" and len(st.takes) == len(m.takes) == 28
    total_labelled_s = 0.0
    for row, rec in zip(st.takes, m.takes):
        assert row.take_id == rec["take_id"] and row.frames == rec["n_frames"]
        assert row.seconds == pytest.approx(rec["n_frames"] / rec["fps"])
        assert row.quirks == rec["quirks"]
        lab = _labels(m, rec)
        assert row.segments == tuple(_segments(lab, h) for h in HANDS)
        assert row.objects == (5 if rec["take_id"].startswith("zed/subject_3") else 3)
        total_labelled_s += (lab["action"] >= 0).sum() / rec["fps"]
        assert row.action_counts.sum() == sum(row.segments)
        assert row.action_seconds.sum() == pytest.approx((lab["action"] >= 0).sum() / rec["fps"])
    # per subject and task, the action counts add up to the dataset's per action
    groups = st.by_subject_task()
    assert len(groups) == 4
    per_action = sum(g["action_counts"] for g in groups)
    assert per_action.tolist() == [sum(st.action_segments[a]) for a in st.action_segments]
    # every labelled frame lies in exactly one segment: the durations add up to the labels
    assert sum(d.sum() for d in st.durations.values()) == pytest.approx(total_labelled_s)
    # relation frequencies: the distinct (frame, subject, object, relation) facts of the files
    want = np.zeros(len(RELATIONS), np.int64)
    for rec in m.takes:
        rel = pd.read_parquet(m.take_path(rec, "relations"))
        rel = rel[rel["subject"].astype(str) != rel["object"].astype(str)]
        rel = rel.drop_duplicates(["frame", "subject", "object", "relation"])
        want += np.bincount(rel["relation"], minlength=len(RELATIONS))
    np.testing.assert_array_equal(st.relation_counts, want)
    assert st.relation_counts[RELATIONS.index("contact")] == 0  # the files never write it
    # presence: the whisk dropouts of one ZED take
    k = [t.take_id for t in st.takes].index(DROPOUT_TAKE)
    rec = m.takes[k]
    obj = pd.read_parquet(m.take_path(rec, "objects"))
    whisk = obj[obj["instance"].astype(str) == "whisk_1"]
    share = st.presence[k, st.presence_objects.index("whisk")]
    assert share == pytest.approx(1 - whisk["missing"].mean()) and share < 1
    # cup and cereals only for zed/subject_3
    cup = st.presence[:, st.presence_objects.index("cup")]
    has_cup = [t.take_id.startswith("zed/subject_3") for t in st.takes]
    np.testing.assert_array_equal(~np.isnan(cup), has_cup)


def test_stats_of_shards_count_the_mirrored_copies_with_their_hands_swapped(real_shards):
    st = compute_stats(real_shards)
    assert st.kind == "shards" and len(st.takes) == 56
    rows = {t.take_id: t for t in st.takes}
    for t in st.takes:
        if t.augmentation == "mirror":
            rec = rows[t.take_id.removesuffix("#mirror")]
            assert t.segments == rec.segments[::-1] and t.frames == rec.frames
    # the background filter drops the untouched cup and cereals of zed/subject_3
    assert "cup" not in st.presence_objects


def test_stats_cli_prints_tables_and_writes_markdown_and_png(synth, tmp_path):
    ds, sh = synth
    for folder in (ds, sh):
        out = tmp_path / folder.name
        res = CliRunner().invoke(app, ["stats", str(folder), "--out", str(out)])
        assert res.exit_code == 0, res.output
        md = (out / "stats.md").read_text()
        for t in open_folder(folder).take_ids:
            assert f"| {t} |" in md
        assert "relations:" in res.output and "stable" in res.output
        assert "## relations" in md and "| stable |" in md
        assert (out / "stats.png").read_bytes()[:8] == PNG
        js = orjson.loads((out / "stats.json").read_bytes())
        fps = {t["fps"] for t in js["takes"]}
        assert fps == ({15.0, 30.0} if folder == ds else {30.0})  # shards are resampled


# --- validate --------------------------------------------------------------------------------


def test_clean_dataset_and_shards_validate(real_dataset, real_shards, synth):
    for folder in (real_dataset, real_shards, *synth):
        v = validate(folder)
        assert v.ok, [str(p) for p in v.problems]
        assert v.checked["checksums"] > 0 and v.checked["tables"] > 0
    res = CliRunner().invoke(app, ["validate", str(real_dataset)])
    assert res.exit_code == 0 and "valid" in res.output and "28 takes" in res.output


def _rewrite(path, column, row, value):
    t = pq.read_table(path)
    arr = t.column(column).to_numpy().copy()
    arr[row] = value
    t = t.set_column(t.schema.get_field_index(column), t.schema.field(column), pa.array(arr))
    pq.write_table(t, path)


def test_a_corrupted_dataset_fails_naming_each_problem(real_dataset, tmp_path):
    ds = tmp_path / "ds"
    shutil.copytree(real_dataset, ds)
    m = read_manifest(ds)
    a, b, c = (m.takes[i]["path"] for i in (0, 5, 20))
    obj = ds / a / "objects.parquet"
    obj.write_bytes(obj.read_bytes()[: obj.stat().st_size // 2])  # truncated
    lab = ds / b / "labels.parquet"
    old = pq.read_table(lab).column("action")[10].as_py()
    _rewrite(lab, "action", 10, 1 if old != 1 else 2)  # a label flipped to another action
    _rewrite(lab, "action", 11, 99)  # and one out of the vocabulary
    (ds / c / "relations.parquet").unlink()
    res = CliRunner().invoke(app, ["validate", str(ds)], env={"COLUMNS": "300"})
    assert res.exit_code == 1
    v = validate(ds)
    found = {(p.path, p.problem.split(" ")[0]) for p in v.problems}
    assert found == {
        (f"{a}/objects.parquet", "sha256"),
        (f"{a}/objects.parquet", "unreadable"),
        (f"{b}/labels.parquet", "sha256"),
        (f"{b}/labels.parquet", "action:"),
        (f"{c}/relations.parquet", "table"),
    }, [str(p) for p in v.problems]
    for path in (a, b, c):
        assert path.rsplit("/", 1)[-1] in res.output
    assert "5 problem(s)" in res.output


def test_consistency_problems_are_found_behind_matching_checksums(synth, tmp_path):
    """A tool that rewrites a table and its checksums consistently still leaves the tables
    disagreeing with each other: objects missing a frame, a label naming an unknown instance."""
    ds = tmp_path / "ds"
    shutil.copytree(synth[0], ds)
    m = read_manifest(ds)
    rec = m.takes[0]
    obj = m.take_path(rec, "objects")
    t = pq.read_table(obj)
    pq.write_table(t.slice(0, t.num_rows - len(rec["instances"])), obj)  # last frame dropped
    lab = m.take_path(rec, "labels")
    t = pq.read_table(lab)
    pq.write_table(t.slice(0, t.num_rows - 2), lab)  # and the labels of the last frame
    for name, p in (("objects", obj), ("labels", lab)):
        for rec_ in (rec, orjson.loads((p.parent / "take.json").read_bytes())):
            rec_["files"][name].update(sha256=sha256_file(p), rows=pq.read_metadata(p).num_rows)
    take_json = orjson.loads((obj.parent / "take.json").read_bytes())
    take_json["files"] = rec["files"]
    (obj.parent / "take.json").write_bytes(orjson.dumps(take_json))
    (ds / "manifest.json").write_bytes(orjson.dumps(m.data))
    v = validate(ds)
    msgs = {p.path.rsplit("/", 1)[-1]: p.problem for p in v.problems}
    assert set(msgs) == {"objects.parquet", "labels.parquet"}, v.problems
    assert "expected n_frames x instances" in msgs["objects.parquet"]
    assert "expected two per frame" in msgs["labels.parquet"]


def test_corrupted_shards_fail_naming_each_problem(synth, tmp_path):
    sh = tmp_path / "sh"
    shutil.copytree(synth[1], sh)
    frames = sh / "parquet" / "frames" / "part-00000.parquet"
    _rewrite(frames, "action_left", 0, 5)  # a flipped label
    (sh / "parquet" / "segments" / "part-00000.parquet").unlink()
    h5 = sh / "graphs.h5"
    h5.write_bytes(h5.read_bytes()[:4096])
    v = validate(sh)
    got = {(p.path, p.problem.split(" ")[0]) for p in v.problems}
    assert got == {
        ("parquet/frames/part-00000.parquet", "sha256"),
        ("parquet/segments/part-00000.parquet", "missing"),  # recorded in shards.json
        ("parquet/segments", "table"),  # no part file left
        ("graphs.h5", "sha256"),
    }, [str(p) for p in v.problems]
    res = CliRunner().invoke(app, ["validate", str(sh)], env={"COLUMNS": "300"})
    assert res.exit_code == 1 and "parquet/segments" in res.output


def test_shards_whose_formats_disagree_are_found(synth, tmp_path):
    """Both formats rewritten consistently with their checksums except the HDF5 copy."""
    sh = tmp_path / "sh"
    shutil.copytree(synth[1], sh)
    meta = orjson.loads((sh / "shards.json").read_bytes())
    meta["report"].pop("sha256")  # as written before checksums were recorded
    (sh / "shards.json").write_bytes(orjson.dumps(meta))
    assert validate(sh).ok
    nodes = sh / "parquet" / "nodes" / "part-00000.parquet"
    _rewrite(nodes, "x", 3, 9.0)
    v = validate(sh)
    assert [p.problem for p in v.problems] == ["pos differ from parquet/"], v.problems
    assert v.problems[0].path.startswith("graphs.h5:/takes/" + meta["takes"][0]["take_id"])


def test_format_versions_and_unlisted_takes_are_reported(synth, tmp_path):
    ds, sh = tmp_path / "ds", tmp_path / "sh"
    shutil.copytree(synth[0], ds)
    shutil.copytree(synth[1], sh)
    m = orjson.loads((ds / "manifest.json").read_bytes())
    dropped = m["takes"].pop()
    m["n_takes"] -= 1
    m["n_frames"] -= dropped["n_frames"]
    (ds / "manifest.json").write_bytes(orjson.dumps(m))
    v = validate(ds)
    assert [str(p) for p in v.problems] == [
        f"{dropped['path']}/take.json: a take the manifest does not list (nor as failed)"
    ]
    m["format_version"] = 99
    (ds / "manifest.json").write_bytes(orjson.dumps(m))
    meta = orjson.loads((sh / "shards.json").read_bytes())
    meta["format_version"] = 99
    (sh / "shards.json").write_bytes(orjson.dumps(meta))
    for folder, name in ((ds, "manifest.json"), (sh, "shards.json")):
        v = validate(folder)
        assert len(v.problems) == 1 and v.problems[0].path == name
        assert "format version 99" in v.problems[0].problem


def test_a_folder_that_is_neither_is_one_problem(tmp_path):
    res = CliRunner().invoke(app, ["validate", str(tmp_path)])
    assert res.exit_code == 1 and "manifest.json" in res.output and "shards.json" in res.output


# --- show ------------------------------------------------------------------------------------


def test_frame_selection():
    assert parse_frames(None, None, 100) == (50, 20, 51)
    assert parse_frames(10, None, 100) == (10, 0, 11)
    assert parse_frames(-1, None, 100) == (99, 69, 100)
    assert parse_frames(None, "20:40", 100) == (39, 20, 40)
    assert parse_frames(None, ":", 100) == (99, 0, 100)
    assert parse_frames(None, "-10:", 100) == (99, 90, 100)
    assert parse_frames(None, ":-10", 100) == (89, 0, 90)
    assert parse_frames(50, None, 100, fps=15.0) == (50, 35, 51)  # the second before
    for bad in ((100, None), (None, "40:20"), (None, "20:200"), (None, "a:b"), (1, "1:2")):
        with pytest.raises(BimacsError):
            parse_frames(*bad, 100)


def test_show_a_real_take_and_its_mirrored_shard(real_dataset, real_shards, tmp_path):
    out, view, f = show_take(real_dataset, DROPOUT_TAKE, tmp_path / "ds.png", frame=200)
    assert out.read_bytes()[:8] == PNG and f == 200 and view.boxes is not None
    colours = instance_colours(view)
    hands = view.hand_nodes()
    assert [colours[h] for h in hands] == list(HAND_COLOURS.values())
    others = [c for n, c in enumerate(colours) if n not in hands]
    assert len(set(others)) == len(others) and not set(others) & set(HAND_COLOURS.values())
    # the shard's mirrored copy: the scene the model trains on, hands swapped, x negated
    take = DROPOUT_TAKE + "#mirror"
    _, mir, _ = show_take(real_shards, take, tmp_path / "mirror.png", frames="100:201")
    _, rec, _ = show_take(real_shards, DROPOUT_TAKE, tmp_path / "rec.png", frames="100:201")
    assert mir.augmentation == "mirror" and mir.boxes is None
    lh_m, rh_r = mir.hand_nodes()[0], rec.hand_nodes()[1]
    np.testing.assert_allclose(mir.centres[200, lh_m, 0], -rec.centres[200, rh_r, 0], atol=1e-6)
    np.testing.assert_array_equal(mir.action[:, 0], rec.action[:, 1])
    # the model's window (H=4, S=5, P=3): clamped at the start, cut at the end
    assert window_frames(view, 100) is None  # an ingested take has no window
    hist, fut = window_frames(rec, 7)
    assert hist.tolist() == [0, 0, 2, 7] and fut.tolist() == [12, 17, 22]
    T = rec.n_frames
    assert window_frames(rec, T - 6)[1].tolist() == [T - 1]


def test_show_cli_names_the_dataset_and_its_takes_for_a_missing_take(synth, tmp_path):
    ds = synth[0]
    res = CliRunner().invoke(app, ["show", str(ds), "take_9", "--out", str(tmp_path / "x.png")])
    assert res.exit_code == 2
    text = " ".join(res.output.split())
    assert str(ds) in text and "is not a take" in text
    assert all(t in text for t in open_folder(ds).take_ids)
    take = open_folder(ds).take_ids[0]
    out = tmp_path / "ok.png"
    res = CliRunner().invoke(app, ["show", str(ds), take, "--out", str(out), "--frame", "-1"])
    assert res.exit_code == 0, res.output
    assert out.read_bytes()[:8] == PNG
