"""Helpers of the sweep tests: tiny shards and a tiny sweep config written beside them."""

from __future__ import annotations

from pathlib import Path

from tests._synth import synth_shards

#: a small model and a short budget: a job takes about a second
TINY_MODEL = {"d_mp": 16, "decoder": {"d_ff": 16, "mlp_hidden": 16, "motion_hidden": 8}}


def tiny_sweep_shards(root: Path) -> Path:
    """Two subjects x two cooking takes (so validation holds out a take per subject)."""
    return synth_shards(root, 2, 2, 5)


def write_config(path: Path, shards: Path, epochs: int = 2, steps: int = 2, extra: str = "",
                 max_failures: int = 1, seeds: str = "[0, 1]") -> Path:  # fmt: skip
    """One experiment, decoder_only, both held-out subjects x ``seeds`` (default 0 and 1: 4
    jobs)."""
    path.write_text(f"""\
out = "out"
models = ["decoder_only"]
seeds = {seeds}
max_failures = {max_failures}

[train]
epochs = {epochs}
batch_size = 16
max_steps_per_epoch = {steps}
patience = 0

[model]
d_mp = 16
decoder = {{ d_ff = 16, mlp_hidden = 16, motion_hidden = 8 }}

[[experiment]]
name = "cooking"
shards = "{shards}"
tasks = ["cooking"]
{extra}""")
    return path
