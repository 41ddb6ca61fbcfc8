"""A take whose frame files are all empty lists: ingest fails that take naming its frame file
and ingests the others; a dataset that holds such a take anyway (written before ingest refused
it) makes build-graphs stop with one line naming the take, never an IndexError."""

from __future__ import annotations

import zipfile

import pytest
from typer.testing import CliRunner

import bimacs_pipeline.ingest.canonical as canonical
from bimacs_pipeline.ingest.manifest import read_manifest
from bimacs_pipeline.ingest.run import ingest
from bimacs_taskgraph_cli.bimacs import app
from tests._synth import synth_release


@pytest.fixture(scope="module")
def release(tmp_path_factory):
    """Two people, one cooking take each; subject_1's object and relation frames all ``[]``."""
    rel = synth_release(tmp_path_factory.mktemp("empty") / "rel", 2, 1, 6)
    for kind in ("3d_objects", "spatial_relations"):
        src = rel / f"bimacs_derived_data_{kind}.zip"
        members = {}
        with zipfile.ZipFile(src) as z:
            for n in z.namelist():
                members[n] = b"[]" if "/subject_1/" in n and n.endswith(".json") else z.read(n)
        with zipfile.ZipFile(src, "w") as z:
            for n, data in members.items():
                z.writestr(n, data)
    return rel


def test_ingest_fails_the_empty_take_and_keeps_the_other(release, tmp_path):
    r = CliRunner().invoke(app, ["ingest", str(release), "--out", str(tmp_path / "ds"),
                                 "--name", "synth", "--jobs", "1"])  # fmt: skip
    assert r.exit_code == 1, r.output
    m = read_manifest(tmp_path / "ds")
    assert [t["take_id"] for t in m.takes] == ["synth/subject_2/task_1_k_cooking/take_0"]
    (failed,) = m.data["failed"]
    assert failed["take_id"] == "synth/subject_1/task_1_k_cooking/take_0"
    assert "take_0/3d_objects/frame_0.json: no object in any of the take's" in failed["error"]
    assert failed["error"].endswith("frames (every frame file is an empty list)")


def test_build_graphs_names_an_empty_take_it_finds(release, tmp_path, monkeypatch):
    monkeypatch.setattr(canonical, "refuse_empty", lambda raw, where: None)  # an older ingest
    ingest([release], tmp_path / "ds", name="synth", jobs=1)
    assert len(read_manifest(tmp_path / "ds").takes) == 2
    r = CliRunner().invoke(app, ["build-graphs", str(tmp_path / "ds"), "--out",
                                 str(tmp_path / "sh")])  # fmt: skip
    lines = [x for x in r.stderr.splitlines() if x.strip()]
    assert r.exit_code == 2 and len(lines) == 1, r.output
    assert "subject_1/task_1_k_cooking/take_0: no object instance" in lines[0]
    assert not (tmp_path / "sh" / "shards.json").exists()
