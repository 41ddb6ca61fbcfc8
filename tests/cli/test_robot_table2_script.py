"""``scripts/robot_table2.sh`` passes the budget it is given: ``STEPS=`` (set, empty) trains full
epochs, as ``docs/results.md`` runs it; unset, the 60-step smoke cap. The commands are
recorded by stand-ins for ``bimacs`` and ``taskgraph`` (``BIN``), so nothing is trained."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "robot_table2.sh"


def _commands(tmp_path: Path, **env: str) -> list[str]:
    log = tmp_path / "calls.log"
    bin_ = tmp_path / "bin"
    bin_.mkdir()
    for tool in ("bimacs", "taskgraph"):
        stand_in = bin_ / tool
        stand_in.write_text(f'#!/bin/sh\necho "{tool} $*" >> "{log}"\n')
        stand_in.chmod(0o755)
    run_env = {**os.environ, "BIN": str(bin_), "OUT": str(tmp_path / "t2"), "MODELS": "mpnn"}
    subprocess.run(["bash", str(SCRIPT)], env={**run_env, **env}, check=True, timeout=60)
    return log.read_text().splitlines()


def _trainings(calls: list[str]) -> list[str]:
    return [c for c in calls if c.startswith(("taskgraph train", "taskgraph finetune"))]


@pytest.mark.parametrize(
    ("env", "cap"),
    [({}, "--max-steps 60"), ({"STEPS": "25"}, "--max-steps 25"), ({"STEPS": ""}, None)],
)
def test_the_script_passes_the_steps_cap_it_is_given(
    tmp_path: Path, env: dict[str, str], cap: str | None
) -> None:
    trainings = _trainings(_commands(tmp_path, EPOCHS="8", **env))
    assert len(trainings) == 2  # pretraining and finetuning of the one model
    for call in trainings:
        assert "--epochs 8" in call
        assert (cap in call) if cap else ("--max-steps" not in call), call


def test_train_args_reach_the_pretraining_only(tmp_path: Path) -> None:
    pre, ft = _trainings(_commands(tmp_path, TRAIN_ARGS="--successor-prior --scene-drop 0.5"))
    assert pre.startswith("taskgraph train") and pre.endswith("--successor-prior --scene-drop 0.5")
    assert ft.startswith("taskgraph finetune") and "--successor-prior" not in ft
