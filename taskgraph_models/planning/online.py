"""Graph features computed online from streaming boxes, with the offline pipeline's code.

:class:`OnlineGraphBuilder` keeps the last ``(H-1)S + 1`` frames of boxes and relation masks
in ring buffers. Each :meth:`push` computes only the new frame's relations, with the same
vectorised engine and settings as ``bimacs build-graphs`` (the past box is the box
``past_offset`` frames earlier, clamped at the first frame). :meth:`batch` assembles the model
input for the current frame exactly like :meth:`taskgraph_models.data.GraphWindows.batch`
(same window indexing, clamping, standardisation and label encoding), for a batch of one; a
test feeds a recorded take frame by frame and compares the two.

The per-hand action history (the decoder's query input) comes from what the robot executed:
:class:`ActionHistory`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

from bimacs_pipeline.graphs.config import WindowSpec
from bimacs_pipeline.preprocess.standardise import Standardiser
from bimacs_pipeline.relations import RelationConfig, compute_relations
from taskgraph_models.batch import IGNORE, history_steps, object_class


@dataclass
class ActionHistory:
    """Per hand, the executed action segments: (action, object id or -1, start frame). A new
    segment starts when the (action, object id, target instance) changes, as offline."""

    segments: list[list[tuple[int, int, int]]] = field(default_factory=lambda: [[], []])
    _keys: list[tuple[int, int, int] | None] = field(default_factory=lambda: [None, None])

    def start(self, hand: int, action: int, object_id: int, frame: int,
              target: int = -1) -> None:  # fmt: skip
        key = (action, object_id, target)
        if self._keys[hand] == key:
            return  # the same segment continues
        self._keys[hand] = key
        self.segments[hand].append((action, object_id, frame))

    def current(self, hand: int) -> tuple[int, int]:
        seg = self.segments[hand]
        return (seg[-1][0], seg[-1][1]) if seg else (0, -1)  # idle, no object


class OnlineGraphBuilder:
    """Streaming graph windows for one scene with a fixed node set (N nodes, their object ids).

    ``relation_config`` is the engine's config in canonical metres (``past_offset`` frames);
    ``standardiser`` the training statistics (the bundle's).
    """

    def __init__(self, object_ids: np.ndarray, task_id: int, spec: WindowSpec,
                 standardiser: Standardiser, relation_config: RelationConfig, n_objects: int,
                 n_nodes: int | None = None) -> None:  # fmt: skip
        self.object_ids = np.asarray(object_ids, np.int64)
        self.N = len(self.object_ids)
        self.n_pad = max(n_nodes or self.N, self.N)
        self.task_id, self.spec, self.n_objects = task_id, spec, n_objects
        if relation_config.past_offset is None:
            raise ValueError("relation_config.past_offset must be set for streaming")
        self.rc = relation_config
        self.standardiser = standardiser
        self.cap = max((spec.H - 1) * spec.S, relation_config.past_offset) + 1
        self.boxes = np.zeros((self.cap, self.N, 6))
        self.valid = np.zeros((self.cap, self.N), bool)
        self.edges = np.zeros((self.cap, self.N, self.N), np.uint16)
        self.t = -1  # frame index of the newest pushed frame

    def _slot(self, frame: np.ndarray | int) -> np.ndarray | int:
        return np.asarray(frame) % self.cap

    def push(self, boxes: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
        """Add frame t+1: boxes (N, 6) canonical metres; returns its (N, N) relation masks."""
        valid = np.isfinite(boxes).all(-1) if valid is None else np.asarray(valid, bool)
        self.t += 1
        past = max(self.t - self.rc.past_offset, 0)
        s, p = self._slot(self.t), self._slot(past)
        self.boxes[s], self.valid[s] = boxes, valid
        cfg = RelationConfig(zeta=self.rc.zeta, mode=self.rc.mode, past_offset=None)
        masks = compute_relations(
            boxes[None], self.boxes[p][None], valid[None], cfg, past_valid=self.valid[p][None]
        )[0]  # (N, N)
        self.edges[s] = masks
        return masks

    def batch_node_valid(self) -> np.ndarray:
        """(N,) validity of the newest frame's nodes."""
        return self.valid[self._slot(self.t)].copy()

    def batch(self, history: ActionHistory) -> dict[str, Tensor]:
        """The model input for the newest frame (B = 1), see the module docstring."""
        if self.t < 0:
            raise RuntimeError("push at least one frame first")
        sp, N, Np = self.spec, self.N, self.n_pad
        th, hist_mask = history_steps(np.array(self.t), sp.H, sp.S)  # (H,) as offline
        slots = self._slot(th)
        centres = 0.5 * (self.boxes[slots][..., 0::2] + self.boxes[slots][..., 1::2])  # (H, N, 3)
        seen = self.valid[slots]  # (H, N); steps before the start repeat the first frame
        pos = np.zeros((sp.H, Np, 3), np.float32)
        pos[:, :N] = np.where(
            seen[..., None], self.standardiser.transform(centres.astype(np.float32)), 0.0
        )  # as offline: float32 centres
        pv = np.zeros((sp.H, Np), bool)
        pv[:, :N] = seen & hist_mask[:, None]
        edges = np.zeros((sp.H, Np, Np), np.int32)
        edges[:, :N, :N] = self.edges[slots]
        node_obj = np.full(Np, -1, np.int64)
        node_obj[:N] = self.object_ids
        cur = np.array([history.current(h) for h in range(2)])  # (2, 2): action, object
        past = np.full((2, sp.n_past, 3), (IGNORE, -1, 0), np.int64)
        mask = np.zeros((2, sp.n_past), bool)
        for h in range(2):  # two hands, each at most n_past entries
            seg = history.segments[h][-sp.n_past :]
            if seg:
                past[h, sp.n_past - len(seg) :] = seg
                mask[h, sp.n_past - len(seg) :] = True
        n = self.n_objects  # object classes: ids, n = "no object"
        out = {
            "node_object": node_obj[None], "node_mask": (node_obj >= 0)[None],
            "task": np.array([self.task_id]),
            "pos": pos.transpose(1, 0, 2)[None],  # (H, N, 3) -> (1, N, H, 3)
            "pos_valid": pv.T[None],  # (1, N, H)
            "edges": edges.transpose(1, 2, 0)[None],  # (H, N, N) -> (1, N, N, H)
            "hist_frames": th[None], "hist_mask": hist_mask[None],
            "t": np.array([self.t]),
            "action": cur[:, 0][None], "object": object_class(cur[:, 1], cur[:, 0], n)[None],
            "horizon_mask": np.ones((1, sp.P), bool),
            "past_action": past[..., 0][None],
            "past_object": object_class(past[..., 1], past[..., 0], n)[None],
            "past_start": past[..., 2][None], "past_mask": mask[None],
        }  # fmt: skip
        return {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in out.items()}
