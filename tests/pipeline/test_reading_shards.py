"""docs/reading-shards.md: every documented read (pandas, polars, duckdb, pyarrow.dataset,
h5py, Hugging Face datasets) runs as written on a small synthetic shard set and reads what
``read_store`` reads. The same blocks run on the real recordings in test_graphs.py."""

from __future__ import annotations

import pytest

from bimacs_pipeline.graphs import read_store
from tests._doc_reads import CHECKS, doc_reads, run_read
from tests._synth import synth_shards


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    sh = synth_shards(tmp_path_factory.mktemp("reads"), subjects=2, takes=1, seed=3)
    return sh, read_store(sh)


def test_every_documented_read_is_checked():
    assert list(doc_reads()) == list(CHECKS)  # a new block needs a check (and the reverse)


@pytest.mark.parametrize("name", list(CHECKS))
def test_documented_read(tiny, name):
    sh, st = tiny
    CHECKS[name](run_read(name, sh), st)


def test_a_check_fails_on_changed_content(tiny):
    """The checks compare content: node centres moved by a millimetre do not pass."""
    sh, st = tiny
    ns = run_read("pandas", sh)
    ns["nodes"] = ns["nodes"].assign(x=ns["nodes"]["x"] + 1e-3)
    with pytest.raises(AssertionError):
        CHECKS["pandas"](ns, st)
