"""A ``shards.json`` whose take list was cut (or a take listed twice) after the build is
refused in both formats, naming the file and both counts: the store never silently holds fewer
takes than the shard files (training fitted 2 takes of 12 and exited 0)."""

from __future__ import annotations

import json
import shutil

import pytest
from typer.testing import CliRunner

from bimacs_pipeline.errors import BimacsError
from bimacs_pipeline.graphs import read_store
from bimacs_taskgraph_cli.taskgraph import app
from tests._synth import synth_shards


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    return synth_shards(tmp_path_factory.mktemp("tl"), 2, 2, 9)


def _edit(src, dst, edit):
    shutil.copytree(src, dst)
    d = json.loads((dst / "shards.json").read_text())
    edit(d)
    (dst / "shards.json").write_text(json.dumps(d))
    return dst


@pytest.mark.parametrize("how", ["cut", "twice"])
def test_an_edited_take_list_is_refused_in_both_formats(shards, tmp_path, how):
    n = read_store(shards).n_takes
    assert n == 4

    def edit(d: dict) -> None:
        d["takes"] = d["takes"][:2] if how == "cut" else [*d["takes"][:3], d["takes"][0]]

    bad = _edit(shards, tmp_path / "sh", edit)
    listed = 2 if how == "cut" else 4
    for fmt in ("hdf5", "parquet"):
        with pytest.raises(BimacsError, match=rf"shards\.json: lists {listed} take graphs, .* "
                                              rf"holds {n}"):  # fmt: skip
            read_store(bad, fmt)
    r = CliRunner().invoke(app, ["train", "--shards", str(bad), "--out", str(tmp_path / "run"),
                                 "--epochs", "1", "--max-steps", "1"])  # fmt: skip
    assert r.exit_code == 2 and "shards.json" in r.stderr, r.output
    assert not (tmp_path / "run" / "final").exists()
