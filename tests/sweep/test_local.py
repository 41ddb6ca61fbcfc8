"""The local executor: the grid of `taskgraph cv`, resumable, failures reported, never dropped."""

from __future__ import annotations

from dataclasses import replace

import pandas as pd
import pytest
from typer.testing import CliRunner

from bimacs_pipeline.errors import BimacsError
from bimacs_pipeline.graphs import read_store
from bimacs_taskgraph_cli.progress import PLAIN_LINE
from bimacs_taskgraph_cli.taskgraph import app
from taskgraph_models.sweep import local
from taskgraph_models.sweep.config import load_config
from taskgraph_models.sweep.jobs import cv_sweep, plan_sweep
from taskgraph_models.sweep.monitor import Monitor
from taskgraph_models.sweep.run import run_sweep
from taskgraph_models.training.cv import cross_validate
from taskgraph_models.training.trainer import TrainConfig
from tests.sweep._sweeps import TINY_MODEL, tiny_sweep_shards, write_config

QUICK = TrainConfig(epochs=2, batch_size=16, max_steps_per_epoch=2, patience=None)


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    return tiny_sweep_shards(tmp_path_factory.mktemp("sweep_local"))


def _quiet(jobs):
    return Monitor([j.id for j in jobs], live=False)


def test_cv_as_a_sweep_equals_cross_validate(shards, tmp_path):
    """Same jobs, same run folders, same tables as `taskgraph cv` (threads 1 on both)."""
    store = read_store(shards)
    cfg = replace(QUICK, threads=1)  # a sweep job's threads are its cpus (1)
    df = cross_validate(store, ["decoder_only"], tmp_path / "cv", seeds=(1,), cfg=cfg,
                        model_overrides=TINY_MODEL)  # fmt: skip
    plan = cv_sweep(shards, tmp_path / "sw", ["decoder_only"], [1], QUICK,
                    model_overrides=TINY_MODEL)  # fmt: skip
    assert [j.id for j in plan.jobs] == [
        f"decoder_only/{s.replace('/', '_')}/seed{k}" for s in store.meta.split["subjects"]
        for k in (1,)]  # fmt: skip
    report = run_sweep(plan, "local", monitor=_quiet(plan.jobs))
    assert not report.failed and set(report.outcomes) == {j.id for j in plan.jobs}
    pd.testing.assert_frame_equal(report.tables[""], df, check_exact=True)
    for j in plan.jobs:  # cv's layout: OUT/<model>/<subject>/seed<k>
        assert (tmp_path / "sw" / j.id / "final" / "config.json").exists()
    assert (tmp_path / "sw" / "results.csv").read_text() == (tmp_path / "cv" / "results.csv"
                                                             ).read_text()  # fmt: skip


def test_failure_is_reported_then_resume_finishes_it_from_its_last_epoch(shards, tmp_path,
                                                                         monkeypatch):  # fmt: skip
    cfg_path = write_config(tmp_path / "s.toml", shards, epochs=3, max_failures=1)
    plan = plan_sweep(load_config(cfg_path), cfg_path)
    assert len(plan.jobs) == 4 and plan.out == (tmp_path / "out").resolve()
    victim = plan.jobs[1]
    real = local.run_job
    calls = []

    def flaky(job, on_epoch=None, on_step=None):
        calls.append(job.id)
        if job.id != victim.id:
            return real(job, on_epoch=on_epoch)

        def die_after_first_epoch(entry):
            on_epoch(entry)
            raise RuntimeError(f"worker lost after epoch {entry['epoch']}")

        return real(job, on_epoch=die_after_first_epoch)

    monkeypatch.setattr(local, "run_job", flaky)
    report = run_sweep(plan, "local", monitor=_quiet(plan.jobs))
    # retried once (max_failures = 1), resuming each time from last/, then failed for good
    assert calls.count(victim.id) == 2
    assert report.failed == [victim.id]
    o = report.outcomes[victim.id]
    assert o.retries == 1 and "RuntimeError: worker lost after epoch 1" in o.error
    assert {report.outcomes[j.id].state for j in plan.jobs if j is not victim} == {"done"}
    summary = (plan.out / "cooking" / "summary.md").read_text()
    assert "Missing (1 runs" in summary and victim.id in summary and "worker lost" in summary
    rows = pd.read_csv(plan.out / "cooking" / "results.csv")
    members = rows[rows.seed >= 0]  # floors and seed ensembles have seed -1
    assert len(members) == 3  # the failed job is not a row
    # the default recipe scores seed ensembles: the fold whose both seeds finished has one
    assert list(rows.model[rows.model.str.endswith(":ensemble")]) == ["decoder_only:ensemble"]
    jobs = pd.read_csv(plan.out / "jobs.csv")
    assert jobs.set_index("job").loc[victim.id, "state"] == "failed"
    assert "worker lost" in (plan.out / "jobs.md").read_text()

    # a rerun without --resume is refused; with it, finished jobs are skipped and the failed
    # one resumes from its last epoch (epoch 2 of 3) and finishes
    monkeypatch.setattr(local, "run_job", real)
    with pytest.raises(BimacsError, match="pass --resume"):
        run_sweep(plan, "local", monitor=_quiet(plan.jobs))
    mon = _quiet(plan.jobs)
    epochs = []
    mon.hook = lambda job, what, info: epochs.append(info["epoch"]) if (
        job == victim.id and what == "epoch") else None  # fmt: skip
    report = run_sweep(plan, "local", resume=True, monitor=mon)
    assert not report.failed
    assert report.outcomes[victim.id].state == "done" and epochs == [2]
    assert sorted(o.state for o in report.outcomes.values()) == ["done"] + ["skipped"] * 3
    rows = pd.read_csv(plan.out / "cooking" / "results.csv")
    assert len(rows[rows.seed >= 0]) == 4 and rows.model.str.endswith(":ensemble").sum() == 2
    assert "Missing" not in (plan.out / "cooking" / "summary.md").read_text()


def test_resume_refuses_a_changed_job(shards, tmp_path):
    cfg_path = write_config(tmp_path / "s.toml", shards, epochs=1, steps=1)
    plan = plan_sweep(load_config(cfg_path), cfg_path)
    run_sweep(plan, "local", monitor=_quiet(plan.jobs))
    write_config(cfg_path, shards, epochs=1, steps=1).write_text(
        cfg_path.read_text().replace("batch_size = 16", "batch_size = 8"))
    plan = plan_sweep(load_config(cfg_path), cfg_path)
    with pytest.raises(BimacsError, match=r"seed0: holds another run \(differs in "
                                          r"train\.batch_size \(16 there, 8 asked\)\)"):
        run_sweep(plan, "local", resume=True, monitor=_quiet(plan.jobs))


def test_cli_sweep_and_its_errors(shards, tmp_path):
    cfg_path = write_config(tmp_path / "s.toml", shards, epochs=1, steps=1)
    r = CliRunner().invoke(app, ["sweep", str(cfg_path)])
    assert r.exit_code == 0, r.output
    assert "4 jobs in 1 experiment(s)" in r.output and "| decoder_only |" in r.output
    # plain lines (the runner's stderr is no terminal), in the form of cli/progress.py's
    done = [m for m in PLAIN_LINE.finditer(r.output) if m["what"].endswith(" done")]
    assert [m["done"] for m in done] == ["1", "2", "3", "4"] and done[-1]["total"] == "4"
    assert all(m["what"].startswith("sweep cooking/decoder_only/") for m in done), r.output
    r = CliRunner().invoke(app, ["sweep", str(cfg_path), "--resume"])
    assert r.exit_code == 0 and r.output.count(" skipped: ") == 4, r.output
    r = CliRunner().invoke(app, ["sweep", str(cfg_path), "--resume", "--quiet"])
    assert r.exit_code == 0 and not PLAIN_LINE.search(r.output) and "| decoder_only |" in r.output
    bad = tmp_path / "bad.toml"
    bad.write_text(cfg_path.read_text().replace("epochs = 1", "epochs = -1x"))
    r = CliRunner().invoke(app, ["sweep", str(bad)])
    assert r.exit_code == 2 and f"error: {bad}: not valid TOML" in r.output
    r = CliRunner().invoke(app, ["sweep", str(cfg_path), "--executor", "slurm"])
    assert r.exit_code == 2 and "slurm" in r.output


def test_monitor_counts_eta_and_table():
    m = Monitor(["a", "b", "c"], live=False)
    m.console.quiet = True
    assert m.eta_s() is None
    m.event("a", "running")
    m.event("a", "epoch", {"epoch": 0, "val_loss": 1.5})
    m.event("a", "done")
    m.event("b", "running")
    m.event("b", "failed", {"error": "boom"})
    assert m.counts() == {"queued": 1, "running": 0, "retrying": 0, "done": 1, "skipped": 0,
                          "failed": 1}  # fmt: skip
    assert m.eta_s() is not None and m.eta_s() >= 0
    assert m.jobs["a"].epoch == 0 and m.jobs["a"].val_loss == 1.5 and m.jobs["b"].error == "boom"
    t = m.table()
    assert t.row_count == 3 and "ETA" in t.caption
