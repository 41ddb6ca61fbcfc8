"""The Parquet codec of ingest's tables (``TakeOptions.compression``, ``--compression``): every
codec writes the same content, a rerun with another codec keeps the finished takes, an unknown
codec is refused before anything is read."""

from __future__ import annotations

from pathlib import Path

import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from bimacs_pipeline.errors import BimacsError
from bimacs_pipeline.ingest.run import ingest
from bimacs_pipeline.ingest.take import COMPRESSIONS, TABLE_FILES, TakeOptions
from bimacs_taskgraph_cli.bimacs import app
from tests._mini import write_take

#: the codec name a Parquet file's column chunk records for each option
_RECORDED = {"lz4": "LZ4", "zstd": "ZSTD", "snappy": "SNAPPY", "none": "UNCOMPRESSED"}


def _codecs(out: Path) -> set[str]:
    """Every column chunk's codec in every table under ``out``."""
    found = set()
    for p in (out / "takes").glob("*/*/*/*/*.parquet"):
        meta = pq.ParquetFile(p).metadata
        for rg in range(meta.num_row_groups):
            found |= {meta.row_group(rg).column(c).compression for c in range(meta.num_columns)}
    return found


def _tables(out: Path) -> dict[str, object]:
    return {
        str(p.relative_to(out)): pq.read_table(p)
        for p in sorted((out / "takes").glob("*/*/*/*/*.parquet"))
    }


def test_every_codec_writes_the_same_tables(tmp_path: Path) -> None:
    write_take(tmp_path / "src", take="take_0")
    write_take(tmp_path / "src", take="take_1")
    tables = {}
    for codec in COMPRESSIONS:
        out = tmp_path / codec
        res = ingest([tmp_path / "src"], out, options=TakeOptions(compression=codec), jobs=1)
        assert [r.status for r in res.results] == ["ingested", "ingested"]
        assert _codecs(out) == {_RECORDED[codec]}
        tables[codec] = _tables(out)
    first = tables["lz4"]
    assert len(first) == 2 * len(TABLE_FILES)
    for codec, got in tables.items():
        assert sorted(got) == sorted(first), codec
        for name, t in got.items():
            assert t.equals(first[name]), (codec, name)  # type: ignore[attr-defined]


def test_the_default_codec_is_lz4(tmp_path: Path) -> None:
    write_take(tmp_path / "src")
    ingest([tmp_path / "src"], tmp_path / "out", jobs=1)
    assert _codecs(tmp_path / "out") == {"LZ4"}


def test_a_rerun_with_another_codec_keeps_the_finished_takes(tmp_path: Path) -> None:
    """The codec changes bytes, not content: it is not part of the take's options key."""
    write_take(tmp_path / "src")
    out = tmp_path / "out"
    ingest([tmp_path / "src"], out, options=TakeOptions(compression="zstd"), jobs=1)
    before = {p: p.read_bytes() for p in (out / "takes").rglob("*.parquet")}
    res = ingest([tmp_path / "src"], out, options=TakeOptions(compression="lz4"), jobs=1)
    assert [r.status for r in res.results] == ["skipped"]
    assert {p: p.read_bytes() for p in (out / "takes").rglob("*.parquet")} == before


def test_an_unknown_codec_is_refused_naming_the_known_ones() -> None:
    with pytest.raises(BimacsError, match=r"unknown Parquet compression 'brotli'.*'lz4'"):
        TakeOptions(compression="brotli")


def test_the_cli_option_reaches_the_tables(tmp_path: Path) -> None:
    write_take(tmp_path / "src")
    out = tmp_path / "out"
    res = CliRunner().invoke(
        app, ["ingest", str(tmp_path / "src"), "--out", str(out), "--compression", "zstd", "-q"]
    )
    assert res.exit_code == 0, res.output
    assert _codecs(out) == {"ZSTD"}
    res = CliRunner().invoke(
        app, ["ingest", str(tmp_path / "src"), "--out", str(tmp_path / "o2"), "--compression", "gz"]
    )
    assert res.exit_code == 2 and "gz" in res.output
