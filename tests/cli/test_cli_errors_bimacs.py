"""``bimacs``: every command maps project errors to one line and a non-zero exit; ``--debug``
shows the traceback instead."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from bimacs_pipeline.errors import BimacsError
from bimacs_taskgraph_cli.bimacs import app
from tests._mini import write_take


@pytest.mark.parametrize(
    "args,message",
    [
        (["ingest", "{src}", "--out", "{out}", "--name", "../../escaped"], "--name: dataset name"),
        (["build-graphs", "{out}", "--out", "{out}/sh"], "no manifest"),
        (["stats", "{out}"], "{out}"),
        (["show", "{out}", "x", "--out", "{out}/x.png"], "{out}"),
        (["export-lerobot", "{out}", "--out", "{out}/lr"], "no manifest"),
    ],
)
def test_errors_are_one_line_and_exit_2(tmp_path, args, message):
    src, out = tmp_path / "src", tmp_path / "empty"
    write_take(src)
    out.mkdir()
    argv = [a.format(src=src, out=out) for a in args]
    r = CliRunner().invoke(app, argv)
    assert r.exit_code == 2, r.output
    assert "Traceback" not in r.output
    lines = [x for x in r.output.splitlines() if x.startswith("error: ")]
    assert len(lines) == 1 and message.format(out=out) in r.output.replace("\n", "")
    assert not (tmp_path.parent / "escaped").exists()


def test_debug_shows_the_traceback(tmp_path):
    r = CliRunner().invoke(app, ["--debug", "build-graphs", str(tmp_path), "--out", str(tmp_path)])
    assert r.exit_code == 1 and isinstance(r.exception, BimacsError)
