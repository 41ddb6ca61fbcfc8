"""A model config that is inside every field's bound can still describe gigabytes of weights
(``d_mp = 4096``: a billion parameters): training refuses it, naming the overrides, before any
weight is allocated (counted on the meta device), with the limit a bundle loads."""

from __future__ import annotations

import resource

import pytest
from typer.testing import CliRunner

from bimacs_pipeline.errors import InputError
from bimacs_pipeline.graphs import read_store
from bimacs_taskgraph_cli.taskgraph import app
from taskgraph_models.bundle_schema import MAX_PARAMETERS
from taskgraph_models.training.trainer import sized_config
from tests._synth import synth_shards


def test_a_config_beyond_the_bundle_limit_is_refused_without_allocating():
    from bimacs_pipeline.graphs.config import WindowSpec
    from bimacs_pipeline.vocab import DEFAULT_VOCABULARY

    window = WindowSpec(H=4, S=5, P=3, n_past=4)
    assert sized_config("mpnn", DEFAULT_VOCABULARY, window, {"d_mp": 64}).d_mp == 64
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    with pytest.raises(InputError, match=rf"model mpnn with {{'d_mp': 4096}}: [\d,]+ parameters, "
                                         rf"more than the {MAX_PARAMETERS:,}"):  # fmt: skip
        sized_config("mpnn", DEFAULT_VOCABULARY, window, {"d_mp": 4096})
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss < 200_000  # KiB


def test_taskgraph_train_refuses_it_in_one_line(tmp_path):
    shards = synth_shards(tmp_path, 2, 1, 3)
    subject = read_store(shards).meta.split["subjects"][0]
    r = CliRunner().invoke(app, ["train", "--shards", str(shards), "--out", str(tmp_path / "r"),
                                 "--test-subject", subject, "--set", "model.d_mp=4096",
                                 "--epochs", "1", "--max-steps", "1"])  # fmt: skip
    lines = [x for x in r.stderr.splitlines() if x.strip()]
    assert r.exit_code == 2 and len(lines) == 1, r.output
    assert "parameters, more than the 50,000,000 a bundle loads" in lines[0]
    assert not (tmp_path / "r" / "final").exists()
