"""Shared fixtures: the real recordings (skipped with a reason when absent), their ingest and
their default graph shards."""

from __future__ import annotations

import json
import os
import re
import tarfile
from collections import defaultdict
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
REAL = REPO.parent / "shared" / "data" / "real"
ZED_TAR = REAL / "ours_zed_cooking.tar.xz"
OPTI_TAR = REAL / "optitrack_cooking.tar.xz"
REAL_TARS = (ZED_TAR, OPTI_TAR)

_FRAME = re.compile(
    r"(subject_?\d+)/([^/]+)/(take_\d+)/(3d_objects|spatial_relations)/frame_(\d+)\.json$"
)
_GT = re.compile(r"(subject_?\d+)/([^/]+)/(take_\d+)\.json$")


# The suite runs on two pytest workers already: the grids its tests train (tiny, seconds each)
# run one after another inside each test's process, as `--jobs 1` would, unless a test asks for
# more (tests/sweep/test_local_workers.py runs them in worker processes). Subprocesses inherit it.
os.environ.setdefault("TASKGRAPH_JOBS", "1")


def require_real() -> None:
    if not all(p.exists() for p in REAL_TARS):
        pytest.skip(f"real recordings not found at {REAL} (CI has them at ../shared/data/real)")


def _subject(s: str) -> str:
    return "subject_" + s.removeprefix("subject").lstrip("_")


@pytest.fixture(scope="session")
def raw_real() -> dict[str, dict]:
    """Independent reading of the archives with tarfile + json: take_id -> raw content."""
    require_real()
    takes: dict[str, dict] = defaultdict(
        lambda: {"3d_objects": {}, "spatial_relations": {}, "gt": None}
    )
    for tar_path, dataset in ((ZED_TAR, "zed"), (OPTI_TAR, "optitrack")):
        with tarfile.open(tar_path, "r:xz") as tar:
            for m in tar:
                if not m.isfile():
                    continue
                if (f := _FRAME.search(m.name)) is not None:
                    key = f"{dataset}/{_subject(f[1])}/{f[2]}/{f[3]}"
                    takes[key][f[4]][int(f[5])] = json.load(tar.extractfile(m))
                elif (g := _GT.search(m.name)) is not None:
                    key = f"{dataset}/{_subject(g[1])}/{g[2]}/{g[3]}"
                    takes[key]["gt"] = json.load(tar.extractfile(m))
    return dict(takes)


@pytest.fixture(scope="session")
def real_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Both real archives ingested, as shipped, with two workers."""
    require_real()
    from bimacs_pipeline.ingest.run import ingest

    out = tmp_path_factory.mktemp("real_ds")
    result = ingest(list(REAL_TARS), out, jobs=2)
    assert not result.failed, [r.error for r in result.failed]
    return out


@pytest.fixture(scope="session")
def real_store(real_dataset: Path, tmp_path_factory: pytest.TempPathFactory):
    """The real recordings' graph shards with the default GraphConfig, read back (a GraphStore)."""
    from bimacs_pipeline.graphs import GraphConfig, build_graphs, read_store

    out = tmp_path_factory.mktemp("real_sh")
    build_graphs(real_dataset, out, GraphConfig())
    return read_store(out)
