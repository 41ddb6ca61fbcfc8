"""The deployable bundle: what the planner loads (``taskgraph export``).

A bundle is a checkpoint folder without optimizer state, marked ``"kind": "bundle"``, carrying
everything needed to build graphs online exactly as offline: the model config, vocabulary,
window spec, normalisation statistics and the graph config (relation settings, preprocessing).
"""

from __future__ import annotations

from pathlib import Path

from taskgraph_models.training.checkpoint import Checkpoint, load_checkpoint, save_checkpoint


def export_bundle(checkpoint: Path, out: Path) -> Path:
    ck = load_checkpoint(checkpoint)  # validates version and shapes
    meta = {
        k: v
        for k, v in ck.meta.items()
        if k not in ("format_version", "model", "model_config", "code_version")
    }
    meta["kind"] = "bundle"
    meta["exported_from"] = str(checkpoint)
    return save_checkpoint(Path(out), ck.model, ck.meta["model"], meta)


def load_bundle(path: Path, expect_vocabulary: dict | None = None) -> Checkpoint:
    """Load a bundle (or any checkpoint) for inference: the model in eval mode and its meta."""
    ck = load_checkpoint(path, expect_vocabulary=expect_vocabulary)
    ck.model.eval()
    return ck
