"""Scripted robot demonstrations and their export to the offline graph pipeline.

:func:`robot_demonstrations` records the scripted expert with the robot's motion style (the
default primitives of :mod:`motion`: straight, slower, with a pre-grasp above the object; speed,
heights and durations varied per demonstration) after a short random idle per hand.

Export, so robot demonstrations go through the same pipeline as the human ones:

- :func:`to_take_arrays`: a :class:`bimacs_pipeline.takearrays.TakeArrays` in memory, equal to
  what ingesting :func:`write_release`'s files gives (boxes rounded to 1/1000 mm; the relations
  of the release files: the relation engine in ``compatible`` mode on the millimetre values,
  zeta = 5 mm, past boxes 333 ms earlier, only the relations the published writer emits).
- :func:`write_release`: the KIT release format through the synthetic generator's writer
  (:mod:`bimacs_pipeline.synth.writer`): millimetres, KIT camera axes (x right, y up, z towards
  the camera, i.e. the canonical axes: only the unit changes), KIT class names, int/null ground
  truth plus the object-labelled ground truth, ``metadata.csv`` with the frame rate. Read it
  back with ``bimacs_pipeline.ingest.ingest([out_dir], dataset_dir)``.
"""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np

from bimacs_pipeline.relations import RelationConfig, compute_relations
from bimacs_pipeline.synth import writer as w
from bimacs_pipeline.synth.catalogue import KINDS
from bimacs_pipeline.synth.groundtruth import GroundTruthChoice, kit_json, objects_json
from bimacs_pipeline.synth.scene import Scene
from bimacs_pipeline.synth.script import Plan, Segment
from bimacs_pipeline.synth.sensor import Observation, past_offset
from bimacs_pipeline.takearrays import TakeArrays
from bimacs_pipeline.vocab import ACTION_ID, ACTIONS
from tabletop_sim.recording import Recording, record
from tabletop_sim.tasks import Step, TableTask, get_task
from tabletop_sim.world import TabletopState

#: Relation threshold of the exported relations (the synthetic release's 5 mm).
ZETA_M = 0.005
_KIND_BY_NAME = {k.name: k for k in KINDS.values()}


def robot_demonstrations(
    task: TableTask | str,
    n: int,
    rng: np.random.Generator,
    noise_m: float = 0.0,
    idle_s: tuple[float, float] = (0.2, 1.0),
) -> list[Recording]:
    """``n`` scripted robot demonstrations of ``task`` in fresh random scenes.

    Per demonstration: a new scene (``task.reset``), the motion style varied
    (:meth:`MotionParams.jitter`), a random idle of ``idle_s`` seconds per hand at the start,
    then the expert. ``noise_m`` adds Gaussian tracking noise (sd, metres) to the recorded
    boxes (not to the trajectories). Deterministic given ``rng``."""
    task = get_task(task) if isinstance(task, str) else task
    out = []
    for _ in range(n):
        state = task.reset(rng)
        state.motion = state.motion.jitter(rng)
        waits = {h: max(1, round(float(rng.uniform(*idle_s)) * state.fps)) for h in (0, 1)}

        def policy(s: TabletopState, h: int, waits: dict[int, int] = waits) -> Step | tuple | None:
            if h in waits:  # the first command of each hand: stand still a moment
                still = np.repeat(s.arms[h].state7()[None], waits.pop(h), axis=0)
                return (h, ACTION_ID["idle"], None, still)
            return task.expert_step(s, h)

        _, rec = record(task, state, policy)
        if noise_m > 0:
            b = rec.boxes + rng.normal(0.0, noise_m, size=rec.boxes.shape)
            lo, hi = np.minimum(b[..., 0::2], b[..., 1::2]), np.maximum(b[..., 0::2], b[..., 1::2])
            b[..., 0::2], b[..., 1::2] = lo, hi
            rec.boxes = b
        out.append(rec)
    return out


def _observation(boxes: np.ndarray, fps: float) -> Observation:
    """What the release files carry: every node listed, boxes in mm rounded to 1/1000 mm,
    past boxes ``round(fps / 3)`` frames earlier (clamped), certainty 1, list order = nodes."""
    mm = np.round(boxes * 1000.0, 3)
    T, N = mm.shape[:2]
    k = past_offset(round(fps))
    return Observation(
        boxes=mm,
        past=mm[np.maximum(np.arange(T) - k, 0)],
        present=np.ones((T, N), dtype=bool),
        certainty=np.ones((T, N)),
        order=np.tile(np.arange(N), (T, 1)),
        count=np.full(T, N),
        past_offset=k,
    )


def release_relations(obs: Observation) -> np.ndarray:
    """(T, N, N) uint16 relation masks exactly as the release files carry them."""
    cfg = RelationConfig(zeta=ZETA_M * 1000.0, mode="compatible")
    return compute_relations(obs.boxes, obs.past, obs.present, cfg) & w.WRITTEN_MASK


def to_take_arrays(recording: Recording, take_id: str, subject: str) -> TakeArrays:
    """The recording as a :class:`TakeArrays` (profile ``sim``). ``take_id`` is
    ``<dataset>/<subject>/<task>/<take>`` by convention; its first part names the dataset
    (``robot`` when it has fewer than four parts)."""
    parts = take_id.split("/")
    T, N = recording.boxes.shape[:2]
    obs = _observation(recording.boxes, recording.fps)
    return TakeArrays(
        take_id=take_id,
        dataset=parts[0] if len(parts) == 4 else "robot",
        subject=subject,
        task=recording.task,
        profile="sim",
        fps=float(recording.fps),
        instances=list(recording.instances),
        object_ids=recording.object_ids.astype(np.int64),
        boxes=obs.boxes * 1e-3,  # as ingest scales millimetres
        valid=np.ones((T, N), dtype=bool),
        certainty=np.ones((T, N), dtype=np.float32),
        action=recording.action.astype(np.int64),
        object_=recording.object_.astype(np.int64),
        target=recording.target.astype(np.int64),
        relations=release_relations(obs),
        history=["robot demonstration: kinematic simulation (tabletop_sim)"],
    )


def _segments(action: np.ndarray, target: np.ndarray) -> list[Segment]:
    """Run-length segments of one hand's (T,) labels."""
    T = len(action)
    cut = np.flatnonzero((np.diff(action) != 0) | (np.diff(target) != 0)) + 1
    bounds = [0, *cut.tolist(), T]
    segs = []
    for a, b in itertools.pairwise(bounds):
        tgt = int(target[a])
        segs.append(Segment(a, b, ACTIONS[int(action[a])], None if tgt < 0 else tgt, "robot"))
    return segs


def _take_files(rec: Recording) -> tuple[Scene, Observation, np.ndarray, Plan]:
    kinds = [_KIND_BY_NAME[n.rsplit("_", 1)[0]] for n in rec.instances]
    names = [f"{k.class_name}_{n.rsplit('_', 1)[1]}" for k, n in zip(kinds, rec.instances)]
    obs = _observation(rec.boxes, rec.fps)
    mm, T = obs.boxes, obs.boxes.shape[0]
    masks = release_relations(obs)
    scene = Scene(kinds, names, 0.5 * (mm[0, :, 0::2] + mm[0, :, 1::2]))
    hands = tuple(_segments(rec.action[:, h], rec.target[:, h]) for h in (0, 1))
    return scene, obs, masks, Plan(scene, round(rec.fps), T, hands)  # type: ignore[arg-type]


def write_release(
    recordings: list[Recording],
    out_dir: str | Path,
    subject: str = "subject_1",
    fmt: str = "zip",
    seed: int = 0,
) -> list[Path]:
    """Write ``recordings`` as one subject's takes in the KIT release format below
    ``out_dir`` (``take_0``, ``take_1``, ... per task, in the given order); returns the
    top-level files / folders written."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    archives = [w.OBJECTS_ZIP, w.RELATIONS_ZIP, w.GT_ZIP, w.GT_OBJECTS_ZIP, w.METADATA_ZIP]
    sinks = {name: w.open_sink(out, name, fmt) for name in archives}
    counts: dict[str, int] = {}
    choice = GroundTruthChoice(end="count", null_segment=None)
    try:
        for rec in recordings:
            k = counts[rec.task] = counts.get(rec.task, -1) + 1
            key = f"{subject}/{rec.task}/take_{k}"
            scene, obs, masks, plan = _take_files(rec)
            derived = f"bimacs_derived_data/{key}"
            for i, body in enumerate(w.objects_frames(scene, obs)):
                sinks[w.OBJECTS_ZIP].write(f"{derived}/3d_objects/frame_{i}.json", body)
            for i, body in enumerate(w.relation_frames(masks, obs)):
                sinks[w.RELATIONS_ZIP].write(f"{derived}/spatial_relations/frame_{i}.json", body)
            sinks[w.GT_ZIP].write(
                f"bimacs_rgbd_data_ground_truth/{key}.json", kit_json(plan, choice)
            )
            sinks[w.GT_OBJECTS_ZIP].write(
                f"bimacs_rgbd_data_ground_truth_objects/{key}.json", objects_json(plan, choice)
            )
            sinks[w.METADATA_ZIP].write(
                f"bimacs_rgbd_data/{key}/rgb/metadata.csv", w.metadata_csv(plan.fps, plan.n_frames)
            )
    finally:
        paths = [sink.close() for sink in sinks.values()]
    number = int(subject.rsplit("_", 1)[-1]) if subject.rsplit("_", 1)[-1].isdigit() else 1
    cam = out / w.CAM_NORM
    cam.write_bytes(w.cam_norm_json(seed, [number], len(recordings)))
    return [*paths, cam]
