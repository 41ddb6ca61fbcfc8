"""The local executor with several jobs at a time: each job in its own worker process, the
same tables as one after another, a failing job retried then reported while the others finish,
and how many run at once."""

from __future__ import annotations

import os
from dataclasses import replace

import pandas as pd
import pytest
from typer.testing import CliRunner

from bimacs_pipeline.errors import BimacsError
from bimacs_taskgraph_cli.taskgraph import app
from taskgraph_models.sweep import local
from taskgraph_models.sweep.jobs import cv_sweep
from taskgraph_models.sweep.monitor import Monitor
from taskgraph_models.sweep.run import run_sweep
from taskgraph_models.training.trainer import TrainConfig
from tests.sweep._sweeps import TINY_MODEL, tiny_sweep_shards

QUICK = TrainConfig(epochs=2, batch_size=16, max_steps_per_epoch=2, patience=None)


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    return tiny_sweep_shards(tmp_path_factory.mktemp("sweep_workers"))


def test_how_many_run_at_once(monkeypatch):
    monkeypatch.delenv(local.WORKERS_ENV, raising=False)
    monkeypatch.setattr(local, "cores", lambda: 8)
    assert local.local_workers(16) == 8  # a core each
    assert local.local_workers(16, cpus_per_job=3) == 2  # whole jobs only
    assert local.local_workers(3) == 3  # never more than the jobs
    assert local.local_workers(0) == 1 and local.local_workers(16, 16) == 1
    assert local.local_workers(16, workers=5) == 5  # an explicit count wins
    monkeypatch.setenv(local.WORKERS_ENV, "2")
    assert local.local_workers(16) == 2 and local.local_workers(16, workers=4) == 4
    for bad in ("two", "0", "1000"):
        monkeypatch.setenv(local.WORKERS_ENV, bad)
        with pytest.raises(BimacsError, match=f"TASKGRAPH_JOBS='{bad}'"):
            local.local_workers(16)


def _pids(jobs):
    """A monitor that records which process reported each job's epochs."""
    seen: dict[str, set[int]] = {}

    def hook(job: str, what: str, info: dict) -> None:
        if what == "epoch":
            seen.setdefault(job, set()).add(info["pid"])

    return Monitor([j.id for j in jobs], live=False, hook=hook), seen


def test_two_workers_give_the_tables_of_one_after_another(shards, tmp_path):
    """Two jobs in two worker processes at once: both ran outside this process, in different
    processes, and every table equals the one-at-a-time run's to the last digit."""
    plans = {n: cv_sweep(shards, tmp_path / f"w{n}", ["decoder_only"], [0], QUICK,
                         model_overrides=TINY_MODEL) for n in (1, 2)}  # fmt: skip
    one = run_sweep(plans[1], "local", monitor=Monitor([], live=False), workers=1)
    mon, pids = _pids(plans[2].jobs)
    two = run_sweep(plans[2], "local", monitor=mon, workers=2)
    assert not one.failed and not two.failed and len(plans[2].jobs) == 2
    assert set(pids) == {j.id for j in plans[2].jobs}
    workers = set().union(*pids.values())
    assert os.getpid() not in workers and len(workers) == 2
    pd.testing.assert_frame_equal(two.tables[""], one.tables[""], check_exact=True)
    for name in ("results.csv", "per_take.csv", "validation.csv"):
        assert (tmp_path / "w2" / name).read_text() == (tmp_path / "w1" / name).read_text()


def test_a_failing_job_in_a_worker_is_retried_then_reported(shards, tmp_path):
    """A job whose shards are gone fails in its worker, is retried max_failures times and
    reported with its error; the other job finishes; the pool goes on."""
    plan = cv_sweep(shards, tmp_path / "out", ["decoder_only"], [0], QUICK,
                    model_overrides=TINY_MODEL, max_failures=1)  # fmt: skip
    exp = plan.experiments[0]
    bad = replace(exp.jobs[0], shards=str(tmp_path / "no_such_shards"))
    exp.jobs[0] = bad
    events: list[tuple[str, str]] = []
    mon = Monitor([j.id for j in plan.jobs], live=False,
                  hook=lambda j, what, info: events.append((j, what)))  # fmt: skip
    report = run_sweep(plan, "local", monitor=mon, workers=2)
    assert report.failed == [bad.id]
    assert report.outcomes[bad.id].retries == 1
    assert "no_such_shards" in report.outcomes[bad.id].error
    assert report.outcomes[exp.jobs[1].id].state == "done"
    assert (bad.id, "retrying") in events and (bad.id, "failed") in events


def test_cv_jobs_option_runs_the_grid_in_workers(shards, tmp_path):
    """`taskgraph cv --jobs 2` gives the tables of `--jobs 1` (one thread a run on both)."""
    tiny = ["--set", "model.d_mp=16", "--set", "decoder.d_ff=16", "--set",
            "decoder.mlp_hidden=16", "--set", "decoder.motion_hidden=8", "--seeds", "1",
            "--epochs", "2", "--batch-size", "16", "--max-steps", "2", "--patience", "none",
            "--threads", "1", "--model", "decoder_only", "--no-ensemble", "--device", "cpu"]
    runner = CliRunner()
    for n in (1, 2):
        res = runner.invoke(app, ["cv", "--shards", str(shards), "--out", str(tmp_path / str(n)),
                                  "--jobs", str(n), "-q", *tiny])  # fmt: skip
        assert res.exit_code == 0, res.output
    assert (tmp_path / "2" / "sweep.json").exists()  # the worker path: a local sweep
    assert not (tmp_path / "1" / "sweep.json").exists()  # one at a time: in this process
    for name in ("results.csv", "per_take.csv"):
        assert (tmp_path / "2" / name).read_text() == (tmp_path / "1" / name).read_text()
