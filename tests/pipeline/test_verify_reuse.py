"""Verify before reuse: ingest re-checks finished takes, build-graphs its input tables and its own
shards, ``read_store`` the files it reads; a changed byte is never skipped or built on."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from bimacs_pipeline.errors import BimacsError
from bimacs_pipeline.graphs import GraphConfig, build_graphs
from bimacs_pipeline.graphs.store import read_store
from bimacs_pipeline.ingest.manifest import read_manifest
from bimacs_pipeline.ingest.run import ingest
from bimacs_taskgraph_cli.bimacs import app
from tests._kill import flip_byte, small_release, table_digests


@pytest.fixture(scope="module")
def release(tmp_path_factory):
    return small_release(tmp_path_factory.mktemp("rel"))


def test_ingest_reingests_a_take_whose_table_changed(release, tmp_path):
    out = tmp_path / "ds"
    ingest([release], out, name="synth", jobs=1)
    before = table_digests(out)
    take = read_manifest(out).takes[0]
    flip_byte(out / take["path"] / "objects.parquet")
    res = {r.take_id: r for r in ingest([release], out, name="synth", jobs=1).results}
    assert res[take["take_id"]].status == "ingested"
    assert "objects.parquet changed since it was written" in res[take["take_id"]].notes[0]
    assert sorted(r.status for r in res.values()) == ["ingested"] + ["skipped"] * 3
    assert table_digests(out) == before  # the same bytes as the first run


def test_build_graphs_refuses_a_changed_input_table(release, tmp_path):
    out = tmp_path / "ds"
    ingest([release], out, name="synth", jobs=1)
    build_graphs(out, tmp_path / "sh", GraphConfig(mirror=False))
    take = read_manifest(out).takes[1]
    table = out / take["path"] / "labels.parquet"
    flip_byte(table)
    with pytest.raises(BimacsError, match=r"labels\.parquet: sha256 differs.*re-ingest"):
        build_graphs(out, tmp_path / "sh", GraphConfig(mirror=False))  # not "up to date"
    r = CliRunner().invoke(app, ["build-graphs", str(out), "--out", str(tmp_path / "sh")])
    assert r.exit_code == 2
    assert "labels.parquet: sha256 differs" in r.output and "Traceback" not in r.output


@pytest.mark.parametrize("fmt,file", [("hdf5", "graphs.h5"), ("parquet", "part-00000.parquet")])
def test_shards_are_verified_on_read_and_rebuilt_when_changed(release, tmp_path, fmt, file):
    ds, sh = tmp_path / "ds", tmp_path / "sh"
    ingest([release], ds, name="synth", jobs=1)
    build_graphs(ds, sh, GraphConfig(mirror=False))
    good = read_store(sh, fmt)
    path = sh / file if file.endswith(".h5") else sh / "parquet" / "nodes" / file
    flip_byte(path, 0.7)
    with pytest.raises(BimacsError, match=f"{file}: sha256 differs.*rebuild"):
        read_store(sh, fmt)
    res = build_graphs(ds, sh, GraphConfig(mirror=False))  # same config: not skipped
    assert not res.skipped and any(file in n for n in res.notes)
    again = read_store(sh, fmt)
    assert (again.pos == good.pos).all() and (again.edges == good.edges).all()
    assert build_graphs(ds, sh, GraphConfig(mirror=False)).skipped
