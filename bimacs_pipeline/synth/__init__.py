"""The embedded default dataset: synthetic recordings in the KIT Bimacs release format.

``generate`` writes the release archives (or, with ``format="dir"``, the unpacked folders) so
that the toolkit's ingest reads them through exactly the code path of the real release. What is
simulated and every modelling choice are described in ``docs/synthetic.md``.

>>> from pathlib import Path
>>> paths = generate(Path("/tmp/synth"), SynthConfig(subjects=1, takes=1))  # doctest: +SKIP
"""

from __future__ import annotations

import shutil
from collections.abc import Iterable, Iterator
from pathlib import Path

from bimacs_pipeline.synth import writer as w
from bimacs_pipeline.synth.config import SUPPORTED_TASKS, SynthConfig
from bimacs_pipeline.synth.groundtruth import kit_json, objects_json
from bimacs_pipeline.synth.style import SubjectStyle, draw_style
from bimacs_pipeline.synth.take import SynthTake, simulate

__all__ = ["SUPPORTED_TASKS", "SynthConfig", "SynthTake", "generate", "iter_takes", "simulate"]


def _jobs(config: SynthConfig) -> list[tuple[SubjectStyle, str, int]]:
    styles = [draw_style(config.seed, s, config.clutter) for s in range(1, config.subjects + 1)]
    return [(st, task, k) for st in styles for task in config.tasks for k in range(config.takes)]


def iter_takes(config: SynthConfig = SynthConfig()) -> Iterator[SynthTake]:
    """The takes of ``config`` in writing order (subject, task, take), without writing them."""
    config.validate()
    for style, task, k in _jobs(config):
        yield simulate(task, style, k, config)


def _track(items: list, progress: bool) -> Iterable:
    if not progress:
        return items
    from rich.progress import track

    return track(items, description="synthesising takes")


def _write_take(sinks: dict[str, w.Sink], t: SynthTake) -> None:
    derived = f"bimacs_derived_data/{t.key}"
    for i, body in enumerate(w.objects_frames(t.plan.scene, t.observation)):
        sinks[w.OBJECTS_ZIP].write(f"{derived}/3d_objects/frame_{i}.json", body)
    for i, body in enumerate(w.relation_frames(t.masks, t.observation)):
        sinks[w.RELATIONS_ZIP].write(f"{derived}/spatial_relations/frame_{i}.json", body)
    sinks[w.GT_ZIP].write(
        f"bimacs_rgbd_data_ground_truth/{t.key}.json", kit_json(t.plan, t.ground_truth)
    )
    if w.GT_OBJECTS_ZIP in sinks:
        sinks[w.GT_OBJECTS_ZIP].write(
            f"bimacs_rgbd_data_ground_truth_objects/{t.key}.json",
            objects_json(t.plan, t.ground_truth),
        )
    sinks[w.METADATA_ZIP].write(
        f"bimacs_rgbd_data/{t.key}/rgb/metadata.csv", w.metadata_csv(t.plan.fps, t.plan.n_frames)
    )


def generate(out: Path, config: SynthConfig = SynthConfig(), progress: bool = False) -> list[Path]:
    """Write the synthetic release below ``out``; returns the top-level files/folders written.

    Output is byte-identical for equal configs. With ``format="dir"`` an existing output folder
    of the same name is replaced (only the generator's own folder names are touched)."""
    config.validate()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    archives = [w.OBJECTS_ZIP, w.RELATIONS_ZIP, w.GT_ZIP, w.METADATA_ZIP]
    if config.object_labels:
        archives.insert(3, w.GT_OBJECTS_ZIP)
    if config.format == "dir":
        for name in archives:
            target = out / name.removesuffix(".zip")
            if target.is_dir():
                shutil.rmtree(target)
    sinks = {name: w.open_sink(out, name, config.format) for name in archives}
    try:
        for style, task, k in _track(_jobs(config), progress):
            _write_take(sinks, simulate(task, style, k, config))
    finally:
        paths = [sink.close() for sink in sinks.values()]
    cam = out / w.CAM_NORM
    cam.write_bytes(
        w.cam_norm_json(
            config.seed, list(range(1, config.subjects + 1)), len(config.tasks) * config.takes
        )
    )
    return [*paths, cam]
