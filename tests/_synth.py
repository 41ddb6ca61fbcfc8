"""Small synthetic shard sets for training tests: generated, ingested and built in one call."""

from __future__ import annotations

from pathlib import Path

from bimacs_pipeline.graphs import GraphConfig, WindowSpec, build_graphs
from bimacs_pipeline.ingest.run import ingest
from bimacs_pipeline.synth import SynthConfig, generate


def synth_shards(root: Path, subjects: int, takes: int, seed: int, mirror: bool = False) -> Path:
    """Cooking takes of ``subjects`` x ``takes`` at 30 fps, H=4, S=5, P=3, n_past=4 -> shards."""
    generate(
        root / "rel",
        SynthConfig(
            subjects=subjects,
            takes=takes,
            tasks=("task_1_k_cooking",),
            fps_15_fraction=0.0,
            seed=seed,
        ),
    )
    ingest([root / "rel"], root / "ds", name="synth", jobs=1)
    window = WindowSpec(H=4, S=5, P=3, n_past=4)
    build_graphs(root / "ds", root / "sh", GraphConfig(window, mirror=mirror))
    return root / "sh"
