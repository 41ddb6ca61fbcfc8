"""``bimacs``'s fixed choices equal the pipeline's declarations and are checked by typer."""

from __future__ import annotations

import typing

from typer.testing import CliRunner

from bimacs_pipeline.graphs.config import GraphConfig
from bimacs_pipeline.ingest.canonical import DuplicatePolicy
from bimacs_pipeline.ingest.profiles import PROFILES
from bimacs_pipeline.ingest.take import COMPRESSIONS
from bimacs_pipeline.synth.config import SynthConfig
from bimacs_taskgraph_cli.bimacs import (
    Compression,
    Duplicates,
    Profile,
    Relations,
    ReleaseFormat,
    app,
)


def test_choices_equal_the_pipeline_declarations():
    hints = {c: typing.get_type_hints(c) for c in (GraphConfig, SynthConfig)}
    assert [p.value for p in Profile] == ["auto", *PROFILES]
    assert [d.value for d in Duplicates] == list(typing.get_args(DuplicatePolicy))
    assert [c.value for c in Compression] == list(COMPRESSIONS)
    assert [f.value for f in ReleaseFormat] == list(typing.get_args(hints[SynthConfig]["format"]))
    assert [r.value for r in Relations] == list(typing.get_args(hints[GraphConfig]["relations"]))


def test_an_unknown_choice_is_refused(tmp_path):
    res = CliRunner().invoke(app, ["ingest", str(tmp_path), "--out", str(tmp_path / "o"),
                                   "--duplicates", "median"])  # fmt: skip
    assert res.exit_code == 2 and "median" in res.output
