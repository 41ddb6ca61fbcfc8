"""The embedded default dataset: synthetic recordings in the KIT Bimacs release format.

``generate`` writes the release archives (or, with ``format="dir"``, the unpacked folders) so
that the toolkit's ingest reads them through exactly the code path of the real release. What is
simulated and every modelling choice are described in ``docs/synthetic.md``.

>>> from pathlib import Path
>>> paths = generate(Path("/tmp/synth"), SynthConfig(subjects=1, takes=1))  # doctest: +SKIP
"""

from __future__ import annotations

import shutil
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

from bimacs_pipeline.synth import writer as w
from bimacs_pipeline.synth.catalogue import KINDS, KINDS_BY_NAME, ObjectKind
from bimacs_pipeline.synth.config import SUPPORTED_TASKS, SynthConfig
from bimacs_pipeline.synth.groundtruth import GroundTruthChoice
from bimacs_pipeline.synth.motion import min_jerk
from bimacs_pipeline.synth.scene import Scene, draw_scene
from bimacs_pipeline.synth.script import Plan, Segment
from bimacs_pipeline.synth.sensor import Observation, past_offset
from bimacs_pipeline.synth.style import SubjectStyle, draw_style
from bimacs_pipeline.synth.take import SynthTake, simulate
from bimacs_pipeline.synth.writer import WRITTEN_MASK, ReleaseTake, cam_norm_json, write_release

# What the rest of the toolkit may use (the simulator's robot scenes and its release export
# included); every other name is the generator's own.
__all__ = [
    "KINDS", "KINDS_BY_NAME", "SUPPORTED_TASKS", "WRITTEN_MASK", "GroundTruthChoice",
    "ObjectKind", "Observation", "Plan", "ReleaseTake", "Scene", "Segment", "SynthConfig",
    "SynthTake", "cam_norm_json", "draw_scene", "generate", "iter_takes", "min_jerk",
    "past_offset", "simulate", "write_release",
]  # fmt: skip


def _jobs(config: SynthConfig) -> list[tuple[SubjectStyle, str, int]]:
    styles = [draw_style(config.seed, s, config.clutter) for s in range(1, config.subjects + 1)]
    return [(st, task, k) for st in styles for task in config.tasks for k in range(config.takes)]


def iter_takes(config: SynthConfig = SynthConfig()) -> Iterator[SynthTake]:
    """The takes of ``config`` in writing order (subject, task, take), without writing them."""
    config.validate()
    for style, task, k in _jobs(config):
        yield simulate(task, style, k, config)


def _counted(items: list, on_take: Callable[[int, int], None] | None) -> Iterable:
    """``items``, calling ``on_take(done, total)`` before the first and after each one."""
    if on_take is None:
        yield from items
        return
    on_take(0, len(items))
    for i, item in enumerate(items, 1):
        yield item
        on_take(i, len(items))


def generate(
    out: Path,
    config: SynthConfig = SynthConfig(),
    on_take: Callable[[int, int], None] | None = None,
) -> list[Path]:
    """Write the synthetic release below ``out``; returns the top-level files/folders written.

    Output is byte-identical for equal configs. With ``format="dir"`` an existing output folder
    of the same name is replaced (only the generator's own folder names are touched).
    ``on_take(done, total)`` reports progress (takes simulated so far)."""
    config.validate()
    out = Path(out)
    if config.format == "dir":
        for name in w.release_archives(config.object_labels):
            target = out / name.removesuffix(".zip")
            if target.is_dir():
                shutil.rmtree(target)
    jobs = _counted(_jobs(config), on_take)
    takes = (simulate(task, style, k, config) for style, task, k in jobs)
    subjects = list(range(1, config.subjects + 1))
    cam = w.cam_norm_json(config.seed, subjects, len(config.tasks) * config.takes)
    return write_release(out, takes, cam, config.format, config.object_labels)
