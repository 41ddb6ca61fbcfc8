"""Small synthetic cooking sets for tests: a release, an ingested dataset or graph shards, each
generated (and ingested, built) in one call."""

from __future__ import annotations

from pathlib import Path

from bimacs_pipeline.graphs import GraphConfig, WindowSpec, build_graphs
from bimacs_pipeline.ingest.run import ingest
from bimacs_pipeline.synth import SynthConfig, generate


def synth_release(out: Path, subjects: int, takes: int, seed: int, fmt: str = "zip") -> Path:
    """Cooking takes of ``subjects`` x ``takes`` at 30 fps as a release in ``out``."""
    generate(out, SynthConfig(subjects=subjects, takes=takes, tasks=("task_1_k_cooking",),
                              fps_15_fraction=0.0, seed=seed, format=fmt))  # fmt: skip
    return out


def synth_dataset(root: Path, subjects: int, takes: int, seed: int) -> Path:
    """:func:`synth_release` in ``root/rel``, ingested into ``root/ds`` (returned)."""
    ingest([synth_release(root / "rel", subjects, takes, seed)], root / "ds", name="synth",
           jobs=1)  # fmt: skip
    return root / "ds"


def synth_shards(root: Path, subjects: int, takes: int, seed: int, mirror: bool = False) -> Path:
    """:func:`synth_dataset`, built at H=4, S=5, P=3, n_past=4 into ``root/sh`` (returned)."""
    window = WindowSpec(H=4, S=5, P=3, n_past=4)
    build_graphs(synth_dataset(root, subjects, takes, seed), root / "sh",
                 GraphConfig(window, mirror=mirror))  # fmt: skip
    return root / "sh"
