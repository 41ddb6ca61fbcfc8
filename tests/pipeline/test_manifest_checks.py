"""The manifest's structure is checked once, where it is read (``read_manifest``), so that
``bimacs validate`` and every command consuming a dataset agree: a take path leaving the
dataset, an fps of 0, a take listed twice, a manifest that is not an object or a take of 10^12
frames is refused by validate and by build-graphs, one line naming the manifest, exit code 2,
before anything is allocated for it."""

from __future__ import annotations

import shutil
from collections.abc import Callable

import orjson
import pytest
from typer.testing import CliRunner

from bimacs_taskgraph_cli.bimacs import app
from tests._synth import synth_dataset


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return synth_dataset(tmp_path_factory.mktemp("mf"), 1, 2, 4)


def _path_out(m: dict) -> None:
    m["takes"][0]["path"] = "../elsewhere"


def _fps_zero(m: dict) -> None:
    m["takes"][0]["fps"] = 0


def _twice(m: dict) -> None:
    m["takes"].append(dict(m["takes"][0]))
    m["n_takes"] += 1


def _huge(m: dict) -> None:
    m["takes"][0]["n_frames"] = 10**12


MUTATIONS: dict[str, tuple[Callable[[dict], object], str]] = {
    "path outside": (_path_out, "lies outside the dataset"),
    "fps 0": (_fps_zero, "fps 0, expected a number > 0"),
    "listed twice": (_twice, "listed twice"),
    "10^12 frames": (_huge, "n_frames 1000000000000"),
}


@pytest.mark.parametrize("case", list(MUTATIONS))
def test_validate_and_build_graphs_refuse_the_same_manifest(dataset, tmp_path, case):
    mutate, words = MUTATIONS[case]
    ds = tmp_path / "ds"
    shutil.copytree(dataset, ds)
    m = orjson.loads((ds / "manifest.json").read_bytes())
    mutate(m)
    (ds / "manifest.json").write_bytes(orjson.dumps(m))
    v = CliRunner().invoke(app, ["validate", str(ds)])
    assert v.exit_code != 0 and words in v.output, v.output
    assert "problem(s)" in v.output.splitlines()[-1]
    b = CliRunner().invoke(app, ["build-graphs", str(ds), "--out", str(tmp_path / "sh")])
    lines = [x for x in b.stderr.splitlines() if x.strip()]
    assert b.exit_code == 2 and len(lines) == 1, b.output
    assert "manifest.json" in lines[0] and words in lines[0]
    assert not (tmp_path / "sh").exists() or not any((tmp_path / "sh").iterdir())


def test_a_manifest_that_is_a_list_is_one_line(dataset, tmp_path):
    ds = tmp_path / "ds"
    shutil.copytree(dataset, ds)
    (ds / "manifest.json").write_bytes(b"[1, 2]")
    for args in (["validate", str(ds)], ["build-graphs", str(ds), "--out", str(tmp_path / "o")]):
        r = CliRunner().invoke(app, args)
        assert r.exit_code != 0 and "a JSON list, expected an object" in r.output, r.output
        assert "internal error" not in r.output
