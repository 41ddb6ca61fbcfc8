"""Ingest writes what it wrote before its fast paths, byte for byte.

The goldens in ``golden/`` were computed by the ingest of commit e7e3cb9 (before the zip
reader, the folder-at-a-time layout, the one-parse NaN decoding, the streamed parsing and the
Arrow tables built from buffers): every take's ``take.json`` without its input paths and
fingerprint, which holds each table's row count, size and sha256. Equal records therefore mean
byte-identical Parquet tables and identical reports.

The Parquet bytes depend on the writer's version too (pyarrow 27 writes other bytes for the same
tables than 26 did), so each golden has a companion ``<name>.content.json``: the pyarrow version
the goldens were written with and, per table, a digest of its decoded content
(:func:`content_digest`). The content is compared always; the sizes and sha256 of the bytes
where the installed pyarrow is the goldens' own.

The content digests were computed under pyarrow 26.0.1 from an ingest whose bytes equalled the
e7e3cb9 goldens. When the tables' default codec became lz4 (it was zstd), the sizes and sha256
were rewritten from an lz4 ingest under pyarrow 27.0.0, after checking that every
table's content digest was unchanged, so the bytes are pinned for that writer and codec and the
content still for the e7e3cb9 ingest.
"""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import orjson
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from bimacs_pipeline.ingest.run import ingest
from bimacs_pipeline.synth import SynthConfig, generate
from tests.conftest import ZED_TAR

GOLDEN = Path(__file__).parent / "golden"
REAL = ZED_TAR.parent


#: what of a table record depends on the Parquet writer's version, not on the content
_BYTES = ("bytes", "sha256")


def content_digest(path: Path) -> str:
    """sha256 of a Parquet table's decoded content: its schema, every column's values as
    JSON (dictionary columns decoded) and where each column is null (JSON writes a null and a
    NaN alike), whatever bytes the writer chose for them."""
    t = pq.read_table(path)
    doc = {"schema": [f"{f.name}:{f.type}" for f in t.schema], "columns": t.to_pydict(),
           "null": {n: t[n].is_null().to_pylist() for n in t.column_names}}  # fmt: skip
    return hashlib.sha256(orjson.dumps(doc, option=orjson.OPT_SERIALIZE_NUMPY)).hexdigest()


def records(out: Path) -> dict[str, dict]:
    """Every take record under ``out``, without what depends on where the inputs lie, each
    table's record with its ``content`` digest."""
    got = {}
    for p in sorted((out / "takes").glob("*/*/*/*/take.json")):
        rec = json.loads(p.read_text())
        for k in ("inputs", "input_fingerprint"):
            rec.pop(k)
        lab = rec["labels"]
        lab["files"] = [f.rsplit(":", 1)[-1] for f in lab["files"]]
        if "used" in lab:
            lab["used"] = lab["used"].rsplit(":", 1)[-1]
        for f in rec["files"].values():
            f["content"] = content_digest(p.parent / f["path"])
        got[rec["take_id"]] = rec
    return got


def _compare(got: dict, name: str) -> None:
    """``got`` against the golden ``name`` and its content companion."""
    want = json.loads((GOLDEN / f"{name}.json").read_text())
    content = json.loads((GOLDEN / f"{name}.content.json").read_text())
    same_writer = pa.__version__ == content["pyarrow"]
    assert sorted(got) == sorted(want)
    for take_id, rec in want.items():
        for key in rec:
            if key != "files":
                assert got[take_id][key] == rec[key], (take_id, key)
                continue
            assert sorted(got[take_id]["files"]) == sorted(rec["files"]), take_id
            for table, f in rec["files"].items():
                g = got[take_id]["files"][table]
                assert g["content"] == content["takes"][take_id][table], (take_id, table)
                keys = [k for k in f if same_writer or k not in _BYTES]
                assert {k: g[k] for k in keys} == {k: f[k] for k in keys}, (take_id, table)


@pytest.mark.parametrize("jobs", [1, 2])
def test_synthetic_release_matches_the_golden(tmp_path: Path, jobs: int) -> None:
    """Zips, NaN boxes in every take (nan_rate 0.02), dropouts, 15 and 30 fps."""
    generate(tmp_path / "rel", SynthConfig(subjects=2, takes=2, nan_rate=0.02, seed=3))
    res = ingest([tmp_path / "rel"], tmp_path / "out", jobs=jobs)
    assert not res.failed
    _compare(records(tmp_path / "out"), "ingest_synth")


@pytest.mark.real
@pytest.mark.slow
def test_real_recordings_match_the_golden(tmp_path: Path) -> None:
    tars = [REAL / "ours_zed_cooking.tar.xz", REAL / "optitrack_cooking.tar.xz"]
    if not all(p.exists() for p in tars):
        pytest.skip(f"real recordings absent under {REAL}")
    res = ingest(tars, tmp_path / "out", jobs=2)
    assert not res.failed
    _compare(records(tmp_path / "out"), "ingest_real")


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
