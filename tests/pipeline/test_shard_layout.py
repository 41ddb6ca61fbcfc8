"""The shard layout of format 3 (graphs/format.py): a dataset folder per table, a
self-describing HDF5 root, and older folders refused with the version and the fix."""

from __future__ import annotations

import json
import shutil

import h5py
import numpy as np
import pyarrow.dataset as pads
import pytest
from typer.testing import CliRunner

from bimacs_pipeline.errors import FormatVersionError
from bimacs_pipeline.graphs import ShardLayout, build_graphs, read_store
from bimacs_pipeline.graphs.format import (
    HDF5_ARRAYS,
    LEGACY_PARQUET_DIR,
    SHARD_FORMAT_VERSION,
    TABLES,
    hdf5_root_attrs,
)
from bimacs_pipeline.inspect.validate import validate
from bimacs_taskgraph_cli.bimacs import app as bimacs_app
from bimacs_taskgraph_cli.taskgraph import app as taskgraph_app
from tests._synth import synth_shards


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    root = tmp_path_factory.mktemp("layout")
    return root / "ds", synth_shards(root, subjects=2, takes=1, seed=4)


def test_every_table_is_its_own_dataset_at_the_templated_path(built):
    _, sh = built
    lay = ShardLayout(sh)
    assert SHARD_FORMAT_VERSION == 3
    assert sorted(p.name for p in sh.iterdir()) == ["graphs.h5", "parquet", "shards.json"]
    assert sorted(p.name for p in lay.parquet.iterdir()) == sorted(TABLES)
    meta = json.loads(lay.meta.read_text())
    for name, schema in TABLES.items():
        assert lay.parts(name) == [lay.part(name, 0)] == [sh / f"parquet/{name}/part-00000.parquet"]
        table = pads.dataset(lay.table_dir(name), format="parquet").to_table()
        assert table.schema.equals(schema), name  # the folder read as one dataset: one schema
    recorded = set(meta["report"]["sha256"])
    assert recorded == {f"parquet/{n}/part-00000.parquet" for n in TABLES} | {"graphs.h5"}


def test_hdf5_root_describes_the_file(built):
    _, sh = built
    st = read_store(sh)
    take_ids = [t["take_id"] for t in st.meta.takes]
    with h5py.File(sh / "graphs.h5", "r") as f:
        want = hdf5_root_attrs(take_ids)
        assert set(f.attrs) == set(want)
        for key, val in want.items():
            got = f.attrs[key]
            assert (list(got) if isinstance(val, list) else got) == val, key
        dims = json.loads(f.attrs["dims"])
        assert set(dims) == {d for a in HDF5_ARRAYS for d in a.shape}
        for k, take_id in enumerate(f.attrs["take_ids"]):
            g = f[f.attrs["take_group"].format(take_id=take_id)]
            assert set(g.attrs) == set(f.attrs["take_attrs"]) and g.attrs["take_idx"] == k
            size = {"T": st.meta.takes[k]["n_frames"], "N": st.meta.takes[k]["n_nodes"],
                    "G": int(np.diff(st.seg_offset)[k]), "2": 2, "3": 3}  # fmt: skip
            for name, dtype, shape in zip(f.attrs["arrays"], f.attrs["dtypes"], f.attrs["shapes"]):
                arr = g[name]
                assert arr.shape == tuple(size[d] for d in shape.split(",")), (take_id, name)
                if dtype == "str":
                    assert h5py.check_string_dtype(arr.dtype) is not None, name
                else:
                    assert arr.dtype == np.dtype(dtype), (take_id, name)


def _as_format_2(sh):
    """What a format-2 build left: ``graphs.parquet/<table>.parquet`` and version 2."""
    meta = json.loads((sh / "shards.json").read_text())
    meta["format_version"] = 2
    (sh / "shards.json").write_text(json.dumps(meta))
    old = sh / LEGACY_PARQUET_DIR
    old.mkdir()
    for name in TABLES:
        shutil.move(sh / "parquet" / name / "part-00000.parquet", old / f"{name}.parquet")
    shutil.rmtree(sh / "parquet")


def test_a_format_2_folder_is_refused_with_the_version_and_the_fix(built, tmp_path):
    ds, good = built
    sh = tmp_path / "sh"
    shutil.copytree(good, sh)
    _as_format_2(sh)
    for fmt in ("hdf5", "parquet"):
        with pytest.raises(FormatVersionError) as e:
            read_store(sh, fmt)
        msg = str(e.value)
        assert "shards.json: graph shard format version 2" in msg and LEGACY_PARQUET_DIR in msg
        assert "reads 3" in msg and f"--out {sh} --force" in msg
    res = CliRunner().invoke(taskgraph_app, ["baselines", "--shards", str(sh)])
    assert res.exit_code == 2 and "format version 2" in res.output and "--force" in res.output
    res = CliRunner().invoke(bimacs_app, ["validate", str(sh)], env={"COLUMNS": "300"})
    assert res.exit_code == 1 and "format version 2" in res.output
    (sh / "shards.json").unlink()  # no metadata at all, but the old tables: still named
    with pytest.raises(FormatVersionError, match=r"version unknown.*graphs\.parquet"):
        read_store(sh)
    res = build_graphs(ds, sh, read_store(good).meta.graph_config, force=True)
    assert not res.skipped and not (sh / LEGACY_PARQUET_DIR).exists()
    assert validate(sh).ok


def test_a_plain_rebuild_replaces_a_format_2_folder(built, tmp_path):
    ds, good = built
    sh = tmp_path / "sh"
    shutil.copytree(good, sh)
    _as_format_2(sh)
    res = build_graphs(ds, sh, read_store(good).meta.graph_config)
    assert not res.skipped  # another version: never up to date
    assert sorted(p.name for p in sh.iterdir()) == ["graphs.h5", "parquet", "shards.json"]


def test_an_hdf5_of_another_version_is_refused_naming_it(built, tmp_path):
    _, good = built
    sh = tmp_path / "sh"
    shutil.copytree(good, sh)
    with h5py.File(sh / "graphs.h5", "r+") as f:
        f.attrs["format_version"] = 2
    with pytest.raises(FormatVersionError, match=r"graphs\.h5: root attribute format_version 2"):
        read_store(sh, "hdf5", verify=False)
    got = {(p.path, p.problem.split(" ")[0]) for p in validate(sh).problems}
    assert got == {("graphs.h5", "sha256"), ("graphs.h5", "root")}


def test_building_one_format_removes_the_other(built, tmp_path):
    ds, good = built
    sh = tmp_path / "sh"
    shutil.copytree(good, sh)
    cfg = read_store(good).meta.graph_config
    build_graphs(ds, sh, cfg, formats=("hdf5",), force=True)
    assert sorted(p.name for p in sh.iterdir()) == ["graphs.h5", "shards.json"]
    assert validate(sh).ok and read_store(sh).n_takes == 2
