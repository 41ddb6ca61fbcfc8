"""Crash safety: leftovers of dead processes are removed, --strict counts every take it started,
and a SIGKILL of ``bimacs ingest`` or ``bimacs build-graphs`` at any moment leaves a manifest
(shards.json) that agrees with its files; the rerun equals an uninterrupted run."""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import time
from pathlib import Path

import pytest

from bimacs_pipeline.graphs import GraphConfig, build_graphs
from bimacs_pipeline.graphs.build import verify_inputs
from bimacs_pipeline.graphs.format import ShardMeta
from bimacs_pipeline.graphs.store import shard_problems
from bimacs_pipeline.ingest.manifest import read_manifest
from bimacs_pipeline.ingest.run import ingest
from tests._kill import BIMACS, dead_pid, small_release, table_digests
from tests._mini import write_take
from tests.pipeline.test_ingest_errors import BAD_CASES


@pytest.fixture(scope="module")
def release(tmp_path_factory):
    return small_release(tmp_path_factory.mktemp("rel"))


@pytest.fixture(scope="module")
def reference(release, tmp_path_factory):
    """The uninterrupted run: the dataset and the shards."""
    root = tmp_path_factory.mktemp("ref")
    ingest([release], root / "ds", name="synth", jobs=1)
    build_graphs(root / "ds", root / "sh")
    return root


def test_leftovers_of_dead_processes_are_removed(release, reference, tmp_path):
    ds, sh = tmp_path / "ds", tmp_path / "sh"
    ingest([release], ds, name="synth", jobs=1)
    build_graphs(ds, sh)
    dead = dead_pid()
    take = ds / read_manifest(ds).takes[0]["path"]
    stale = [take / f".objects.parquet.tmp-{dead}", ds / f".manifest.json.tmp-{dead}"]
    live = take / f".labels.parquet.tmp-{os.getpid()}"  # a running writer's: kept
    for p in [*stale, live]:
        p.write_bytes(b"partial")
    (sh / f".building-{dead}" / "parquet").mkdir(parents=True)
    (sh / f".old-{dead}-parquet").mkdir()
    res = ingest([release], ds, name="synth", jobs=1)
    assert len(res.warnings) == 2 and not any(p.exists() for p in stale) and live.exists()
    out = build_graphs(ds, sh, force=True)
    assert sorted(out.notes) == [
        f"removed .building-{dead}, left by a killed build",
        f"removed .old-{dead}-parquet, left by a killed build",
    ]
    assert sorted(p.name for p in sh.iterdir()) == ["graphs.h5", "parquet", "shards.json"]


def test_strict_with_workers_reports_every_take_the_manifest_holds(tmp_path):
    src = tmp_path / "src"
    for i in range(6):
        write_take(src, take=f"take_{i}", raw=BAD_CASES["truncated"][0] if i == 1 else None)
    res = ingest([src], tmp_path / "out", jobs=2, strict=True)
    ingested = {r.take_id for r in res.results if r.status == "ingested"}
    assert [r.status for r in res.results].count("failed") == 1
    assert {t["take_id"] for t in read_manifest(tmp_path / "out").takes} == ingested


def _killed(cmd: list[str], after: float) -> None:
    """Run ``cmd`` in its own process group and SIGKILL the whole group after ``after`` s."""
    p = subprocess.Popen(
        cmd,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    try:
        p.wait(timeout=after)
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)
        p.wait()


def _timed(cmd: list[str]) -> float:
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, capture_output=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    return time.perf_counter() - t0


def test_kill_ingest_at_random_moments(release, reference, tmp_path):
    rng = random.Random(7)
    cmd = [*BIMACS, "ingest", str(release), "--name", "synth", "-j", "2", "--out"]
    full = _timed([*cmd, str(tmp_path / "timing")])
    want = table_digests(reference / "ds")
    ds = tmp_path / "ds"
    for round_ in range(3):
        if round_ == 2:  # a re-ingest killed midway: the options change every take's fingerprint
            cmd = [*cmd[:-1], "--duplicates", "first", "--out"]
        _killed([*cmd, str(ds)], rng.uniform(0.2, full))
        if (ds / "manifest.json").exists():
            verify_inputs(read_manifest(ds))  # whatever it lists matches its tables
        subprocess.run([*cmd, str(ds)], check=True, capture_output=True)
        if round_ < 2:
            assert table_digests(ds) == want
    assert sorted(table_digests(ds)) == sorted(want)
    assert not list(ds.rglob("*.tmp-*"))


def test_kill_build_graphs_at_random_moments(reference, tmp_path):
    rng = random.Random(11)
    cmd = [*BIMACS, "build-graphs", str(reference / "ds"), "--out"]
    full = _timed([*cmd, str(tmp_path / "timing")])
    want = json.loads((reference / "sh" / "shards.json").read_bytes())["report"]["sha256"]
    sh = tmp_path / "sh"
    for _ in range(2):
        _killed([*cmd, str(sh), "--force"], rng.uniform(0.3, full))
        if (sh / "shards.json").exists():  # whatever it describes is what lies there
            assert shard_problems(sh, ShardMeta.read(sh)) == []
        subprocess.run([*cmd, str(sh)], check=True, capture_output=True)
        assert json.loads((sh / "shards.json").read_bytes())["report"]["sha256"] == want
    assert sorted(p.name for p in sh.iterdir()) == ["graphs.h5", "parquet", "shards.json"]


def test_graph_config_of_the_reference_is_the_default(reference):
    assert ShardMeta.read(reference / "sh").config == GraphConfig().to_dict()


def test_a_zombie_writer_counts_as_dead():
    """A killed worker that its new parent has not reaped yet writes nothing: its leftovers go."""
    from bimacs_pipeline.io import pid_alive

    live = subprocess.Popen(["sleep", "30"])
    done = subprocess.Popen(["true"])  # exits at once and stays a zombie until waited for
    try:
        deadline = time.monotonic() + 10
        stat = Path(f"/proc/{done.pid}/stat")
        while stat.read_text().rsplit(")", 1)[1].split()[0] != "Z":
            assert time.monotonic() < deadline
            time.sleep(0.01)
        assert not pid_alive(done.pid)
        assert pid_alive(live.pid) and pid_alive(os.getpid())
    finally:
        live.kill()
        live.wait()
        done.wait()
    assert not pid_alive(done.pid)
