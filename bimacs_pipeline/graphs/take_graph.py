"""One take as a sequence of per-frame graphs: nodes, relation masks and per-hand labels.

Per frame t the graph has N nodes (objects including the hands) with their 3D box centre, all
ordered pairs as edges with a 16-bit relation mask, and per-hand labels. Windows over H past
and P future frames are *not* materialised here: the shards store each frame once and the
Dataset slices windows by index (``taskgraph_models.data``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bimacs_pipeline.graphs.config import GraphConfig
from bimacs_pipeline.graphs.labels import future_pairs, segments
from bimacs_pipeline.ingest.takearrays import TakeArrays
from bimacs_pipeline.relations import compute_relations


@dataclass
class TakeGraph:
    """Per-frame graphs of one (possibly augmented) take."""

    take_id: str  # "<source take id>" or "<source take id>#<augmentation>"
    source_take: str
    augmentation: str  # "" for the recording itself, else e.g. "mirror", "speed1.25+mirror"
    dataset: str
    subject: str
    task: str
    fps: float
    instances: list[str]  # (N,)
    object_ids: np.ndarray  # (N,) int16
    pos: np.ndarray  # (T, N, 3) float32 box centres, canonical metres, 0 where invalid
    valid: np.ndarray  # (T, N) bool
    edges: np.ndarray  # (T, N, N) uint16 relation masks (bit r = vocab.RELATIONS[r])
    action: np.ndarray  # (T, 2) int16, hands (left, right), -1 = unlabelled
    object_: np.ndarray  # (T, 2) int16 target object id, -1 = none
    target: np.ndarray  # (T, 2) int16 target node index, -1 = none
    segment: np.ndarray  # (T, 2) int32 index into the take's stacked segment table
    future_action: np.ndarray  # (T, 2) int16 a_F
    future_object: np.ndarray  # (T, 2) int16 o_F
    seg_hand: np.ndarray  # (G,) int8 segment tables of both hands, left first
    seg_start: np.ndarray  # (G,) int32
    seg_end: np.ndarray  # (G,) int32
    seg_action: np.ndarray  # (G,) int16
    seg_object: np.ndarray  # (G,) int16

    @property
    def n_frames(self) -> int:
        return self.pos.shape[0]

    @property
    def n_nodes(self) -> int:
        return self.pos.shape[1]

    @property
    def subject_key(self) -> str:
        return f"{self.dataset}/{self.subject}"


def relation_masks(take: TakeArrays, cfg: GraphConfig) -> tuple[np.ndarray, str]:
    """The take's (T, N, N) relation masks and where they came from ("files" / "recomputed")."""
    if take.relations is not None and cfg.relations == "files":
        return take.relations, "files"
    rc = cfg.relation_settings.engine_config(take.profile, take.fps)
    return compute_relations(take.boxes, None, take.valid, rc), "recomputed"


def take_graph(
    take: TakeArrays, cfg: GraphConfig, augmentation: str = "", source_take: str | None = None
) -> TakeGraph:
    """Build the per-frame graphs of a preprocessed take."""
    edges, _ = relation_masks(take, cfg)
    pos = np.where(take.valid[..., None], take.centres(), 0.0).astype(np.float32)  # (T, N, 3)
    seg = np.zeros((take.n_frames, 2), dtype=np.int32)
    fa = np.zeros((take.n_frames, 2), dtype=np.int16)
    fo = np.zeros((take.n_frames, 2), dtype=np.int16)
    tables = []
    for h in range(2):
        table, seg_of_frame = segments(take.action[:, h], take.object_[:, h], take.target[:, h])
        f_act, f_obj = future_pairs(table)
        seg[:, h] = seg_of_frame
        fa[:, h], fo[:, h] = f_act[seg_of_frame], f_obj[seg_of_frame]
        tables.append(table)
    seg[:, 1] += len(tables[0].start)  # index into the stacked (left, right) segment table
    source = source_take or take.take_id
    return TakeGraph(
        take_id=source + (f"#{augmentation}" if augmentation else ""),
        source_take=source,
        augmentation=augmentation,
        dataset=take.dataset,
        subject=take.subject,
        task=take.task,
        fps=take.fps,
        instances=list(take.instances),
        object_ids=take.object_ids.astype(np.int16),
        pos=pos,
        valid=take.valid.copy(),
        edges=edges.astype(np.uint16),
        action=take.action.astype(np.int16),
        object_=take.object_.astype(np.int16),
        target=take.target.astype(np.int16),
        segment=seg,
        future_action=fa,
        future_object=fo,
        seg_hand=np.concatenate([np.full(len(t.start), h, np.int8) for h, t in enumerate(tables)]),
        seg_start=np.concatenate([t.start for t in tables]).astype(np.int32),
        seg_end=np.concatenate([t.end for t in tables]).astype(np.int32),
        seg_action=np.concatenate([t.action for t in tables]).astype(np.int16),
        seg_object=np.concatenate([t.object_ for t in tables]).astype(np.int16),
    )
