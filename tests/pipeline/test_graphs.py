"""build-graphs: shards on real data, relation reproduction, windows, readers, versions."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace

import duckdb
import numpy as np
import pandas as pd
import polars as pl
import pytest

from bimacs_pipeline.errors import FormatVersionError
from bimacs_pipeline.graphs import GraphConfig, build_graphs, read_store
from bimacs_pipeline.graphs.format import ShardMeta
from bimacs_pipeline.graphs.take_graph import relation_masks
from bimacs_pipeline.ingest.manifest import read_manifest
from bimacs_pipeline.ingest.takearrays import load_take
from bimacs_pipeline.preprocess import PreprocessConfig
from bimacs_pipeline.relations import compute_relations
from taskgraph_models.data import GraphWindows, loso_takes
from tests._doc_reads import CHECKS, run_read
from tests.conftest import REPO

STATIC_AND_DYNAMIC = sum(1 << r for r in (1, 2, 3, 4, 5, 6, 9, 10, 11, 12, 13, 14))


@pytest.fixture(scope="module")
def shards(real_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("shards")
    res = build_graphs(real_dataset, out, GraphConfig())
    assert not res.skipped
    return out


def test_recomputed_relations_reproduce_the_files_on_every_real_take(real_dataset):
    """On the canonical dense grid (metres, instance order), compatible mode with the profile's
    zeta, past offset and omitted relations gives the files' relations exactly, every bit,
    wherever each instance is listed once in the frame and the frame before (the files' past box
    is the previous frame). Without the omission the engine also writes contact, which no real
    file carries."""
    m = read_manifest(real_dataset)
    cfg = GraphConfig(relations="recompute")
    checked = contact = 0
    for rec in m.takes:
        take = load_take(m, rec)
        recomputed, how = relation_masks(take, cfg)
        assert how == "recomputed"
        ent = pd.read_parquet(m.take_path(rec, "objects"), columns=["entries"])["entries"]
        once = (ent.to_numpy().reshape(take.n_frames, -1) == 1).all(axis=1)
        ok = once & np.r_[False, once[:-1]]
        assert np.array_equal(recomputed[ok], take.relations[ok]), rec["take_id"]
        assert np.array_equal(recomputed[ok] & STATIC_AND_DYNAMIC, recomputed[ok])
        checked += int(ok.sum())
        rc = cfg.relation_settings.engine_config(take.profile, take.fps)
        every = compute_relations(take.boxes, None, take.valid, replace(rc, omit=()))
        contact += int((every[ok] & 1).sum())
    assert checked > 15000
    assert contact > 1000  # what the omission removes


def test_build_report_and_both_formats_equal(shards):
    rep = json.loads((shards / "shards.json").read_text())["report"]
    assert rep["take_graphs"] == 56  # 28 recordings + 28 mirrored copies
    assert rep["samples_unaugmented"] == 18852
    dropped = {t["take_id"]: t for t in rep["takes"] if t["nodes_kept"] < t["nodes_in"]}
    assert set(dropped) == {f"zed/subject_3/task_1_k_cooking/take_{i}" for i in range(7)}
    assert all("cup_1" not in t["instances"] for t in dropped.values())
    assert rep["bytes_per_sample"]["graphs.h5"] < 400
    a, b = read_store(shards, "hdf5"), read_store(shards, "parquet")
    for key, val in a.__dict__.items():
        if isinstance(val, np.ndarray):
            assert np.array_equal(val, getattr(b, key)), key


def test_the_build_records_per_source_preprocessing_and_reads_old_records_as_built(shards):
    """The default build runs the outlier stage on the ZED takes only, and shards.json records
    that and the relations omitted; a shards.json written before ``by_profile`` and ``omit``
    existed reads as every source alike and nothing omitted, while a user's partial config
    keeps the defaults."""
    meta = ShardMeta.read(shards)
    ran = {t["take_id"]: any(h.startswith("outliers:") for h in t["history"])
           for t in meta.report["takes"]}  # fmt: skip
    assert ran and all(v == k.startswith("zed/") for k, v in ran.items())
    assert meta.graph_config.preprocess.by_profile == PreprocessConfig().by_profile
    assert meta.graph_config.relation_settings.omit["zed"] == ["contact", "inside", "surround"]
    old = dict(meta.config, preprocess={
        k: v for k, v in meta.config["preprocess"].items() if k != "by_profile"},
        relation_settings={
        k: v for k, v in meta.config["relation_settings"].items() if k != "omit"})  # fmt: skip
    legacy = ShardMeta(**{**meta.__dict__, "config": old})
    assert legacy.graph_config.preprocess.by_profile == {}
    assert legacy.graph_config.relation_settings.omit == {}
    partial = GraphConfig.from_dict({"preprocess": {"enabled": ["background", "gaps"]}})
    assert partial.preprocess.by_profile == PreprocessConfig().by_profile


def test_rerun_is_skipped_and_version_mismatch_refused(real_dataset, shards, tmp_path):
    before = (shards / "graphs.h5").stat().st_mtime_ns
    assert build_graphs(real_dataset, shards, GraphConfig()).skipped
    assert (shards / "graphs.h5").stat().st_mtime_ns == before
    meta = json.loads((shards / "shards.json").read_text())
    meta["format_version"] = 999
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "shards.json").write_text(json.dumps(meta))
    with pytest.raises(FormatVersionError, match="version 999"):
        read_store(bad)
    meta["format_version"] = json.loads((shards / "shards.json").read_text())["format_version"]
    for H in (10**7, 0, 2.5, True):  # a window from a file sizes allocations: bounded ints only
        meta["config"]["window"]["H"] = H
        (bad / "shards.json").write_text(json.dumps(meta))
        with pytest.raises(FormatVersionError, match=r"shards\.json.*window sizes"):
            ShardMeta.read(bad)


def test_readers_pandas_polars_duckdb_h5py(shards):
    base = shards / "parquet"
    n_nodes = duckdb.sql(
        f"SELECT count(*) FROM '{base}/nodes/*.parquet' WHERE take_idx = 0 AND frame = 0"
    ).fetchall()[0][0]
    takes = pl.read_parquet(base / "takes" / "*.parquet")
    assert n_nodes == takes["n_nodes"][0]
    rel = duckdb.sql(f"SELECT count(*) FROM '{base}/edges/*.parquet'").fetchall()[0][0]
    assert rel == len(pd.read_parquet(base / "edges"))
    out = subprocess.run(
        [sys.executable, str(REPO / "docs/examples/read_shards.py"), str(shards)],
        capture_output=True,
        text=True,
        check=True,
    )
    assert "frame 0 node centres" in out.stdout and "h5 pos" in out.stdout


def test_documented_reads_on_the_real_recordings(shards):
    """Every block of docs/reading-shards.md, as written, on the real shards."""
    st = read_store(shards)
    for name, check in CHECKS.items():
        check(run_read(name, shards), st)


def test_mirrored_copies_and_loso_split(shards):
    st = read_store(shards)
    takes = st.meta.takes
    mirrored = [t for t in takes if t["augmentation"] == "mirror"]
    assert len(mirrored) == 28
    train, test = loso_takes(st, "optitrack/subject_1")
    keys = {takes[k]["subject_key"] for k in train}
    assert "optitrack/subject_1" not in keys and len(keys) == 3
    assert all(
        takes[k]["augmentation"] == "" and takes[k]["subject_key"] == "optitrack/subject_1"
        for k in test
    )
    folds = st.meta.normalisation["folds"]
    assert set(folds) == set(st.meta.split["subjects"])
    # statistics of a fold come from its training takes only
    k_train = np.isin(st.take_of_frame, train)
    pos = st.pos[k_train][st.valid[k_train]]
    np.testing.assert_allclose(folds["optitrack/subject_1"]["mean"], pos.mean(0), atol=1e-5)


@pytest.fixture(scope="module")
def raw_shards(real_dataset, tmp_path_factory):
    """No preprocessing, no augmentation: windows can be checked against the ingest tables."""
    out = tmp_path_factory.mktemp("raw_shards")
    cfg = GraphConfig(mirror=False, preprocess=PreprocessConfig(enabled=frozenset(), by_profile={}))
    build_graphs(real_dataset, out, cfg)
    return out


def test_windows_against_hand_computed_frames(real_dataset, raw_shards):
    m = read_manifest(real_dataset)
    st = read_store(raw_shards)
    k = next(i for i, t in enumerate(st.meta.takes) if t["take_id"].startswith("zed/subject_2"))
    rec = next(t for t in m.takes if t["take_id"] == st.meta.takes[k]["take_id"])
    norm = {"mean": [0.0, 0.0, 0.0], "std": [1.0, 1.0, 1.0]}
    ds = GraphWindows(st, np.array([k]), norm)
    H, S, P, n_past = 10, 10, 10, 20
    obj = pd.read_parquet(m.take_path(rec, "objects"))
    lab = pd.read_parquet(m.take_path(rec, "labels"))
    rel = pd.read_parquet(m.take_path(rec, "relations"))
    index = {name: i for i, name in enumerate(rec["instances"])}
    T = rec["n_frames"]
    for t in (0, 35, 250, T - 3):
        b = ds[int(np.flatnonzero(ds.frames - st.take_offset[k] == t)[0])]
        for h in range(H):
            f = t - (H - 1 - h) * S
            assert bool(b["hist_mask"][h]) == (f >= 0)
            rows = obj[obj.frame == max(f, 0)]
            centre = (rows[["x0", "y0", "z0"]].to_numpy() + rows[["x1", "y1", "z1"]].to_numpy()) / 2
            n = len(rows)  # the store pads nodes to the largest take
            np.testing.assert_allclose(b["pos"][:n, h].numpy(), np.nan_to_num(centre), atol=1e-6)
            assert not b["node_mask"][n:].any() and not b["pos_valid"][n:].any()
            want = np.zeros((n, n), np.int64)
            for r in rel[rel.frame == max(f, 0)].itertuples():
                want[index[r.subject], index[r.object]] |= 1 << r.relation
            assert np.array_equal(b["edges"][:n, :n, h].numpy(), want)
        for p in range(P):
            f = t + (p + 1) * S
            assert bool(b["horizon_mask"][p]) == (f < T)
            if f < T:
                want = lab[(lab.frame == f)].set_index("hand")["action"]
                assert b["horizon_action"][:, p].tolist() == [want["left_hand"], want["right_hand"]]
        nxt = lab[lab.frame == min(t + S, T - 1)].set_index("hand")["action"]
        assert b["next_action"].tolist() == [nxt["left_hand"], nxt["right_hand"]]
        # history segments and the future pair, by a plain loop over the frames
        for h, hand in enumerate(("left_hand", "right_hand")):
            seq = lab[lab.hand == hand].sort_values("frame")
            pairs = list(zip(seq["action"], seq["object_id"]))
            starts = [0] + [i for i in range(1, T) if pairs[i] != pairs[i - 1]]
            mine = [s for s in starts if s <= t][-n_past:]
            got = b["past_start"][h][b["past_mask"][h]].tolist()
            assert got == mine
            later = [pairs[s] for s in starts if s > t and pairs[s] != pairs[t]]
            fa = later[0][0] if later else pairs[t][0]
            assert int(b["future_action"][h]) == fa
