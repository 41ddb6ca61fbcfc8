"""Crash safety of training: ``taskgraph train`` killed with SIGKILL at seeded random moments
and rerun ends with the same metrics and weights as a run that was never interrupted (a rerun
resumes from ``last/``, written atomically after every epoch; the resume is bit-identical by
construction: per-epoch shuffling seeds, the rate a function of the step)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import orjson
import pytest
import torch

from bimacs_pipeline.graphs import read_store
from taskgraph_models.bundle import Bundle
from tests._synth import synth_shards

N_KILLS = 3
SEED = 20261215


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    return synth_shards(tmp_path_factory.mktemp("kill"), 2, 2, 4)


def _command(shards: Path, out: Path) -> list[str]:
    subject = read_store(shards).meta.split["subjects"][0]
    return [sys.executable, "-m", "bimacs_taskgraph_cli.taskgraph", "train", "--shards",
            str(shards), "--out", str(out), "--model", "decoder_only", "--test-subject",
            subject, "--epochs", "3", "--batch", "16", "--max-steps", "3", "--validation",
            "take", "--patience", "0", "--seed", "1"]  # fmt: skip


ENV = os.environ | {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def _run(cmd: list[str], kill_after: float | None = None) -> int | None:
    """The exit code, or None where the process was killed before it ended."""
    p = subprocess.Popen(cmd, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        p.wait(timeout=kill_after)
    except subprocess.TimeoutExpired:
        p.send_signal(signal.SIGKILL)
        p.wait()
        return None
    assert p.returncode == 0, p.stderr.read().decode() if p.stderr else ""
    return p.returncode


def _result(run: Path) -> tuple[dict, dict[str, torch.Tensor]]:
    m = orjson.loads((run / "metrics.json").read_bytes())
    for h in m["history"]:
        for k in ("seconds", "samples_per_s"):
            h.pop(k)
    return m, Bundle.from_pretrained(run / "final").model.state_dict()


@pytest.mark.slow
def test_killed_and_rerun_equals_uninterrupted(shards, tmp_path):
    t0 = time.perf_counter()
    assert _run([sys.executable, "-m", "bimacs_taskgraph_cli.taskgraph", "version"]) == 0
    t1 = time.perf_counter()
    assert _run(_command(shards, tmp_path / "clean")) == 0
    startup, duration = t1 - t0, time.perf_counter() - t1  # imports; the whole run
    want_metrics, want_weights = _result(tmp_path / "clean")
    rng = np.random.default_rng(SEED)
    cmd, kills = _command(shards, tmp_path / "killed"), 0
    for u in rng.uniform(0.0, 0.9, N_KILLS):  # moments past the imports, within the run
        kills += _run(cmd, kill_after=startup + float(u) * (duration - startup)) is None
    assert _run(cmd) == 0  # the rerun finishes what is left (or nothing)
    assert kills >= 1  # at least one kill landed before the run ended
    got_metrics, got_weights = _result(tmp_path / "killed")
    assert got_metrics == want_metrics
    assert all(torch.equal(got_weights[k], want_weights[k]) for k in want_weights)
    assert _run(cmd) == 0  # and rerunning a finished run is harmless
    assert _result(tmp_path / "killed")[0] == want_metrics
