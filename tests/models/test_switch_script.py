"""scripts/next_step_switches.py scores a_{t+1} as the toolkit's metric code does."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

from bimacs_pipeline.graphs import read_store
from tests._tiny_bundle import tiny_run

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "next_step_switches.py"


def test_the_switch_counts_match_the_runs_own_a_next(tmp_path):
    spec = importlib.util.spec_from_file_location("next_step_switches", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    shards, run = tiny_run(tmp_path)
    rows = mod.switch_counts(read_store(shards), run)
    test = json.loads((run / "metrics.json").read_text())["test"]
    assert rows["stage1"]["acc"] == pytest.approx(test["a_next"], abs=1e-9)
    assert rows["repeat"]["switches"] == 0 and rows["repeat"]["right"] == 0
    for r in rows.values():
        assert r["right"] <= min(r["switches"], r["true"]) and r["true"] < r["n"]
        assert r["right"] + r["on_stay"] <= r["switches"]
        # a_{t+1} is repeating's plus the right switches minus those said on a stay
        assert r["acc"] * r["n"] == pytest.approx(
            rows["repeat"]["acc"] * r["n"] + r["right"] - r["on_stay"], abs=1e-6)
