"""The finetuning protocol (Table I) as a sweep experiment: the same table as `table_one`."""

from __future__ import annotations

from dataclasses import replace

import pandas as pd
import pytest

from bimacs_pipeline.errors import BimacsError
from bimacs_pipeline.graphs import read_store
from taskgraph_models.data import loso_takes
from taskgraph_models.recipes import recipe
from taskgraph_models.sweep.config import SweepConfigError, load_config
from taskgraph_models.sweep.jobs import plan_sweep
from taskgraph_models.sweep.monitor import Monitor
from taskgraph_models.sweep.run import run_sweep
from taskgraph_models.training.finetune import table_one
from taskgraph_models.training.trainer import TrainConfig, train_run
from tests.sweep._sweeps import TINY_MODEL, tiny_sweep_shards

CONFIG = """\
out = "out"
seeds = [0, 1]
[train]
epochs = 1
batch_size = 16
max_steps_per_epoch = 2
[[experiment]]
name = "table1"
kind = "finetune"
shards = "{shards}"
checkpoint = "{checkpoint}"
"""


@pytest.fixture(scope="module")
def pretrained(tmp_path_factory):
    root = tmp_path_factory.mktemp("sweep_ft")
    shards = tiny_sweep_shards(root)
    store = read_store(shards)
    tr, _ = loso_takes(store, None)
    cfg = TrainConfig(epochs=1, batch_size=16, max_steps_per_epoch=2, threads=1)
    train_run(store, tr, tr[:0], "decoder_only", root / "pre", cfg, model_overrides=TINY_MODEL)
    return shards, root / "pre" / "final"


def test_finetune_experiment_equals_table_one(pretrained, tmp_path):
    shards, ck = pretrained
    cfg_path = tmp_path / "s.toml"
    cfg_path.write_text(CONFIG.format(shards=shards, checkpoint=ck))
    plan = plan_sweep(load_config(cfg_path), cfg_path)
    assert [j.id for j in plan.jobs] == ["table1/target_only/seed0", "table1/finetuned/seed0",
                                         "table1/target_only/seed1", "table1/finetuned/seed1"]
    report = run_sweep(plan, "local", monitor=Monitor([j.id for j in plan.jobs], live=False))
    assert not report.failed
    # a sweep starts from the default recipe's training settings (its decoder is the
    # checkpoint's): the reference table is that recipe with the config's overrides
    cfg = replace(recipe("default").settings.train, epochs=1, batch_size=16,
                  max_steps_per_epoch=2, threads=1)  # fmt: skip
    ref = table_one(ck, read_store(shards), tmp_path / "ref", cfg, seeds=(0, 1))
    pd.testing.assert_frame_equal(report.tables["table1"], ref, check_exact=True)
    assert list(ref.model[:3]) == ["target only", "pretrained", "finetuned"]
    assert (plan.out / "table1" / "summary.md").read_text() == (tmp_path / "ref" / "summary.md"
                                                                ).read_text()  # fmt: skip


def test_finetune_experiment_errors(pretrained, tmp_path):
    shards, ck = pretrained
    p = tmp_path / "s.toml"
    p.write_text(CONFIG.format(shards=shards, checkpoint=ck) + 'tasks = ["cooking"]\n')
    with pytest.raises(SweepConfigError, match=rf"^{p}:12: experiment\[0\]\.tasks: not a key"):
        load_config(p)
    p.write_text(CONFIG.format(shards=shards, checkpoint=ck).replace(f'checkpoint = "{ck}"\n', ""))
    with pytest.raises(SweepConfigError, match=r"experiment\[0\]\.checkpoint: a finetune"):
        load_config(p)
    p.write_text(CONFIG.format(shards=shards, checkpoint=tmp_path / "nothing"))
    with pytest.raises(BimacsError, match="no pretrained bundle"):
        plan_sweep(load_config(p), p)
