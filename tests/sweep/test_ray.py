"""The Ray executor on a local two-CPU cluster: a worker killed mid-run, a job that fails for
good, the aggregate equal to the local executor's, and a stopped sweep restored.

All Ray tests share one xdist group (one pytest worker starts one cluster at a time)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pandas as pd
import pytest
import ray

from taskgraph_models.sweep.config import load_config
from taskgraph_models.sweep.jobs import plan_sweep
from taskgraph_models.sweep.monitor import Monitor
from taskgraph_models.sweep.ray_executor import OBJECT_STORE_BYTES
from taskgraph_models.sweep.run import run_sweep
from tests.sweep._sweeps import tiny_sweep_shards, write_config

pytestmark = pytest.mark.xdist_group("ray")

BROKEN = """
[[experiment]]
name = "broken"
shards = "{shards}"
subjects = ["synth/subject_1"]
seeds = [0]
[experiment.train]
beta_mse = 1e300
"""


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    return tiny_sweep_shards(tmp_path_factory.mktemp("sweep_ray"))


@pytest.fixture(scope="module")
def cluster():
    ray.init(num_cpus=2, object_store_memory=OBJECT_STORE_BYTES, include_dashboard=False,
             log_to_driver=False, logging_level="WARNING")  # fmt: skip
    yield
    ray.shutdown()


def _results(path):
    df = pd.read_csv(path)
    return df.sort_values(["model", "subject", "seed"]).reset_index(drop=True)


def test_killed_worker_is_retried_and_the_aggregate_equals_local(shards, cluster, tmp_path):
    # the broken experiment's motion weight overflows the loss: its job diverges in the
    # worker on every try (a setting out of its range would be refused when the config is read)
    cfg = write_config(tmp_path / "s.toml", shards, epochs=4, steps=3, max_failures=1,
                       extra=BROKEN.format(shards=shards), seeds="[1]")  # fmt: skip
    plan = plan_sweep(load_config(cfg), cfg, tmp_path / "ray")
    killed: dict[str, int] = {}

    def kill_first_worker(job: str, what: str, info: dict) -> None:
        if what == "epoch" and not killed and job.startswith("cooking/") and info["epoch"] == 0:
            os.kill(info["pid"], signal.SIGKILL)  # the worker process running this job
            killed[job] = info["pid"]

    mon = Monitor([j.id for j in plan.jobs], live=False, hook=kill_first_worker)
    t0 = time.monotonic()
    report = run_sweep(plan, "ray", monitor=mon)
    took = time.monotonic() - t0
    assert len(killed) == 1, "no worker was killed"
    (victim,) = killed
    # every cooking job finished, the killed one after one retry on a new worker
    cooking = [j for j in plan.jobs if j.experiment == "cooking"]
    assert all(report.outcomes[j.id].state == "done" for j in cooking), report.outcomes
    assert report.outcomes[victim].retries == 1
    assert mon.jobs[victim].info["pid"] != killed[victim]  # its last epoch ran elsewhere
    # the broken job: retried, then reported with its error, and listed as missing
    (broken,) = [j.id for j in plan.jobs if j.experiment == "broken"]
    assert report.failed == [broken]
    assert "TrainingDivergedError" in report.outcomes[broken].error, report.outcomes[broken].error
    assert report.outcomes[broken].retries == 1
    assert broken in (plan.out / "broken" / "summary.md").read_text()
    assert pd.read_csv(plan.out / "jobs.csv").set_index("job").loc[broken, "state"] == "failed"

    # the same sweep on the local executor (the broken experiment left out): same numbers
    local_cfg = write_config(tmp_path / "l.toml", shards, epochs=4, steps=3, seeds="[1]")
    local_plan = plan_sweep(load_config(local_cfg), local_cfg, tmp_path / "local")
    assert not run_sweep(local_plan, "local", monitor=Monitor([], live=False)).failed
    a = _results(plan.out / "cooking" / "results.csv")
    b = _results(local_plan.out / "cooking" / "results.csv")
    assert len(a) == len(b) == 6 + 2  # floors: 3 kinds x 2 folds; runs: 2 folds x 1 seed
    pd.testing.assert_frame_equal(a, b, check_exact=True)
    print(f"ray sweep with a killed worker: {took:.1f} s")


def test_a_stopped_sweep_is_restored_and_resumes_from_the_last_epoch(shards, cluster, tmp_path):
    """The driver is interrupted (SIGINT, as Ctrl-C) after a job's first epoch; a rerun with
    --resume restores the Tune experiment and the interrupted jobs continue from last/."""
    cfg = write_config(tmp_path / "s.toml", shards, epochs=4, steps=3)
    env = dict(os.environ, OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "bimacs_taskgraph_cli.taskgraph", "sweep", str(cfg),
           "--executor", "ray"]  # fmt: skip
    p = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                         text=True)  # fmt: skip
    plan = plan_sweep(load_config(cfg), cfg)
    lasts = [plan.out / "cooking" / j.id.removeprefix("cooking/") / "last" for j in plan.jobs]
    t0 = time.monotonic()
    while not any((d / "config.json").exists() for d in lasts):
        assert p.poll() is None, p.stdout.read()
        if time.monotonic() - t0 > 600:  # a loaded host: say so rather than test nothing
            p.kill()
            pytest.fail(f"no job finished an epoch within 600 s:\n{p.communicate()[0]}")
        time.sleep(0.2)
    print(f"sweep started, first epoch after {time.monotonic() - t0:.1f} s")
    p.send_signal(signal.SIGINT)
    out, _ = p.communicate(timeout=120)
    unfinished = [d.parent for d in lasts if not (d.parent / "final").exists()]
    assert unfinished, f"the sweep finished before it was stopped:\n{out}"
    assert (plan.out / ".tune" / "sweep-1" / "tuner.pkl").exists()

    first_epoch: dict[str, int] = {}

    def note(job: str, what: str, info: dict) -> None:
        if what == "epoch":
            first_epoch.setdefault(job, info["epoch"])

    mon = Monitor([j.id for j in plan.jobs], live=False, hook=note)
    t0 = time.monotonic()
    report = run_sweep(plan, "ray", resume=True, monitor=mon)
    print(f"restored sweep: {time.monotonic() - t0:.1f} s")
    assert not report.failed, report.outcomes
    # restored, not started anew: no second Tune experiment
    assert not (plan.out / ".tune" / "sweep-2").exists()
    resumed = [j for j in plan.jobs if (plan.out / "cooking" / j.id.removeprefix("cooking/"))
               in unfinished]  # fmt: skip
    # a job that had an epoch in last/ went on after it, not from epoch 0
    assert any(first_epoch.get(j.id, 0) > 0 for j in resumed), first_epoch
    assert len(pd.read_csv(plan.out / "cooking" / "results.csv").query("seed >= 0")) == 4


def test_cv_on_the_ray_executor_equals_the_local_cv(shards, cluster, tmp_path):
    """`taskgraph cv --executor ray` (on the running cluster) writes the table `taskgraph cv`
    writes locally: same jobs, same seeds, the same metrics, with the decoder options passed
    on to the jobs on both executors."""
    from typer.testing import CliRunner

    from bimacs_taskgraph_cli.taskgraph import app

    args = ["cv", "--shards", str(shards), "--model", "decoder_only", "--seeds", "1",
            "--epochs", "1", "--max-steps", "2", "--batch", "16", "-q",
            "--scene-drop", "0.5", "--decoder-dropout", "0.1"]  # fmt: skip
    for where, extra in (("local", []), ("ray", ["--executor", "ray"])):
        r = CliRunner().invoke(app, [*args, "--out", str(tmp_path / where), *extra])
        assert r.exit_code == 0, r.output
    local, on_ray = _results(tmp_path / "local" / "results.csv"), _results(
        tmp_path / "ray" / "results.csv")  # fmt: skip
    assert len(local) == len(on_ray) and (local["model"] == "decoder_only").sum() == 2
    pd.testing.assert_frame_equal(local, on_ray)
    for where in ("local", "ray"):
        files = sorted((tmp_path / where / "decoder_only").glob("*/seed0/final/config.json"))
        assert len(files) == 2, files
        for f in files:
            decoder = json.loads(f.read_text())["model_config"]["decoder"]
            assert (decoder["scene_drop"], decoder["dropout"]) == (0.5, 0.1), (f, decoder)
