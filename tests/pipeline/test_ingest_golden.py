"""Ingest writes what it wrote before its fast paths, byte for byte.

The goldens in ``golden/`` were computed by the ingest of commit e7e3cb9 (before the zip
reader, the folder-at-a-time layout, the one-parse NaN decoding, the streamed parsing and the
Arrow tables built from buffers): every take's ``take.json`` without its input paths and
fingerprint, which holds each table's row count, size and sha256. Equal records therefore mean
byte-identical Parquet tables and identical reports.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from bimacs_pipeline.ingest.run import ingest
from bimacs_pipeline.synth import SynthConfig, generate
from tests.conftest import ZED_TAR

GOLDEN = Path(__file__).parent / "golden"
REAL = ZED_TAR.parent


def records(out: Path) -> dict[str, dict]:
    """Every take record under ``out``, without what depends on where the inputs lie."""
    got = {}
    for p in sorted((out / "takes").glob("*/*/*/*/take.json")):
        rec = json.loads(p.read_text())
        for k in ("inputs", "input_fingerprint"):
            rec.pop(k)
        lab = rec["labels"]
        lab["files"] = [f.rsplit(":", 1)[-1] for f in lab["files"]]
        if "used" in lab:
            lab["used"] = lab["used"].rsplit(":", 1)[-1]
        got[rec["take_id"]] = rec
    return got


def _compare(got: dict, want: dict) -> None:
    assert sorted(got) == sorted(want)
    for take_id, rec in want.items():
        for key in rec:
            assert got[take_id][key] == rec[key], (take_id, key)


@pytest.mark.parametrize("jobs", [1, 2])
def test_synthetic_release_matches_the_golden(tmp_path: Path, jobs: int) -> None:
    """Zips, NaN boxes in every take (nan_rate 0.02), dropouts, 15 and 30 fps."""
    generate(tmp_path / "rel", SynthConfig(subjects=2, takes=2, nan_rate=0.02, seed=3))
    res = ingest([tmp_path / "rel"], tmp_path / "out", jobs=jobs)
    assert not res.failed
    _compare(records(tmp_path / "out"), json.loads((GOLDEN / "ingest_synth.json").read_text()))


@pytest.mark.real
@pytest.mark.slow
def test_real_recordings_match_the_golden(tmp_path: Path) -> None:
    tars = [REAL / "ours_zed_cooking.tar.xz", REAL / "optitrack_cooking.tar.xz"]
    if not all(p.exists() for p in tars):
        pytest.skip(f"real recordings absent under {REAL}")
    res = ingest(tars, tmp_path / "out", jobs=2)
    assert not res.failed
    _compare(records(tmp_path / "out"), json.loads((GOLDEN / "ingest_real.json").read_text()))


def test_cli_and_ingest_leave_pandas_unimported(tmp_path: Path) -> None:
    """``bimacs --help`` imports neither pandas nor pyarrow; an ingest imports pyarrow (it
    writes Parquet) but not pandas (about half a second of every run)."""
    generate(tmp_path / "rel", SynthConfig(subjects=1, takes=1, tasks=("task_1_k_cooking",)))
    code = (
        "import sys\n"
        "import bimacs_taskgraph_cli.bimacs\n"
        "assert not {'pandas', 'pyarrow', 'numpy'} & set(sys.modules), sys.modules.keys()\n"
        "from bimacs_pipeline.ingest.run import ingest\n"
        f"res = ingest([{str(tmp_path / 'rel')!r}], {str(tmp_path / 'out')!r}, jobs=1)\n"
        "assert not res.failed and res.results\n"
        "assert 'pandas' not in sys.modules\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
