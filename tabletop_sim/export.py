"""Robot demonstrations into the offline graph pipeline, through the same files as human ones.

- :func:`to_take_arrays`: a :class:`bimacs_pipeline.ingest.takearrays.TakeArrays` in memory,
  equal to what ingesting :func:`write_release`'s files gives (boxes rounded to 1/1000 mm; the
  relations of the release files: the relation engine in ``compatible`` mode on the millimetre
  values, zeta = 5 mm, past boxes 333 ms earlier, only the relations the published writer
  emits).
- :func:`write_release`: the KIT release format through the synthetic generator's writer
  (:func:`bimacs_pipeline.synth.write_release`): millimetres, KIT camera axes (x right, y up,
  z towards the camera, i.e. the canonical axes: only the unit changes), KIT class names,
  int/null ground truth plus the object-labelled ground truth, ``metadata.csv`` with the frame
  rate. Read it back with ``bimacs_pipeline.ingest.ingest([out_dir], dataset_dir)``.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bimacs_pipeline import synth
from bimacs_pipeline.ingest.takearrays import TakeArrays
from bimacs_pipeline.relations import RelationConfig, compute_relations
from bimacs_pipeline.synth import GroundTruthChoice, Observation, Plan, Scene, Segment
from bimacs_pipeline.vocab import ACTIONS
from tabletop_sim.recording import Recording

#: Relation threshold of the exported relations (the synthetic release's 5 mm).
ZETA_M = 0.005
#: Ground truth of a robot take: the frame count as end frame, every segment labelled.
ROBOT_GROUND_TRUTH = GroundTruthChoice(end="count", null_segment=None)


def _observation(boxes: np.ndarray, fps: float) -> Observation:
    """What the release files carry: every node listed, boxes in mm rounded to 1/1000 mm,
    past boxes ``round(fps / 3)`` frames earlier (clamped), certainty 1, list order = nodes."""
    mm = np.round(boxes * 1000.0, 3)
    T, N = mm.shape[:2]
    k = synth.past_offset(round(fps))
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
    return compute_relations(obs.boxes, obs.past, obs.present, cfg) & synth.WRITTEN_MASK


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


@dataclass(frozen=True)
class ReleaseTake:
    """One recording as the release writer sees it (:class:`bimacs_pipeline.synth.ReleaseTake`):
    ground truth with the frame count as end frame and no unlabelled segment."""

    key: str
    plan: Plan
    observation: Observation
    masks: np.ndarray
    ground_truth: GroundTruthChoice = ROBOT_GROUND_TRUTH

    @staticmethod
    def of(rec: Recording, key: str) -> ReleaseTake:
        kinds = [synth.KINDS_BY_NAME[n.rsplit("_", 1)[0]] for n in rec.instances]
        names = [f"{k.class_name}_{n.rsplit('_', 1)[1]}" for k, n in zip(kinds, rec.instances)]
        obs = _observation(rec.boxes, rec.fps)
        mm, T = obs.boxes, obs.boxes.shape[0]
        scene = Scene(kinds, names, 0.5 * (mm[0, :, 0::2] + mm[0, :, 1::2]))
        hands = tuple(_segments(rec.action[:, h], rec.target[:, h]) for h in (0, 1))
        plan = Plan(scene, round(rec.fps), T, hands)  # type: ignore[arg-type]
        return ReleaseTake(key, plan, obs, release_relations(obs))


def write_release(recordings: list[Recording], out_dir: str | Path,
                  subject: str = "subject_1", fmt: str = "zip", seed: int = 0
                  ) -> list[Path]:  # fmt: skip
    """Write ``recordings`` as one subject's takes in the KIT release format below
    ``out_dir`` (``take_0``, ``take_1``, ... per task, in the given order); returns the
    top-level files / folders written."""

    def takes() -> Iterator[ReleaseTake]:
        counts: dict[str, int] = {}
        for rec in recordings:
            k = counts[rec.task] = counts.get(rec.task, -1) + 1
            yield ReleaseTake.of(rec, f"{subject}/{rec.task}/take_{k}")

    number = int(subject.rsplit("_", 1)[-1]) if subject.rsplit("_", 1)[-1].isdigit() else 1
    cam = synth.cam_norm_json(seed, [number], len(recordings))
    return synth.write_release(Path(out_dir), takes(), cam, fmt)
