"""One ingested take as dense numpy arrays: the unit every preprocessing stage works on.

Index conventions (fixed everywhere): T frames, N instances in ``instances`` order (the
take's instance order from ingest: object id, then number), hands in :data:`vocab.HANDS` order
(0 = left_hand, 1 = right_hand). Boxes are canonical metres ``[x0, x1, y0, y1, z0, z1]``.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from bimacs_pipeline.ingest.manifest import Manifest
from bimacs_pipeline.io import reading
from bimacs_pipeline.relations import triples_to_masks
from bimacs_pipeline.vocab import HANDS, OBJECT_ID


@dataclass
class TakeArrays:
    """A take's boxes, relations and per-hand labels as arrays. See the module docstring."""

    take_id: str
    dataset: str
    subject: str
    task: str
    profile: str
    fps: float
    instances: list[str]  # (N,)
    object_ids: np.ndarray  # (N,) int64, the instance's class (vocab.OBJECTS id)
    boxes: np.ndarray  # (T, N, 6) float64, NaN where not valid
    valid: np.ndarray  # (T, N) bool
    certainty: np.ndarray  # (T, N) float32, NaN where not detected
    action: np.ndarray  # (T, 2) int64, -1 = no label
    object_: np.ndarray  # (T, 2) int64 target object id, -1 = none
    target: np.ndarray  # (T, 2) int64 target instance index into ``instances``, -1 = none
    #: (T, N, N) uint16 relation masks read from the files (canonical ids), or None once the
    #: geometry changed (mirroring, resampling, smoothing ...) and relations must be recomputed
    relations: np.ndarray | None = None
    #: per-stage notes (what a stage dropped or changed), for the build report
    history: list[str] = field(default_factory=list)

    @property
    def n_frames(self) -> int:
        return self.boxes.shape[0]

    @property
    def n_nodes(self) -> int:
        return self.boxes.shape[1]

    def centres(self) -> np.ndarray:
        """(T, N, 3) box centres."""
        return 0.5 * (self.boxes[..., 0::2] + self.boxes[..., 1::2])

    def hand_nodes(self) -> np.ndarray:
        """(2,) node index of the left and right hand (-1 when the take has none)."""
        out = np.full(2, -1)
        for h, hand in enumerate(HANDS):
            idx = np.flatnonzero(self.object_ids == OBJECT_ID[hand])
            if len(idx):
                out[h] = idx[0]
        return out

    def copy(self, **changes: object) -> TakeArrays:
        """A shallow copy with fields replaced (arrays are not copied)."""
        return replace(self, history=list(self.history), **changes)  # type: ignore[arg-type]


def _codes(col: pa.ChunkedArray, index: dict[str, int]) -> np.ndarray:
    """Dictionary-encoded strings -> positions in ``index`` (-1 for null or unknown)."""
    arr = col.combine_chunks()
    if not pa.types.is_dictionary(arr.type):
        arr = arr.dictionary_encode()
    lookup = np.array([index.get(v, -1) for v in arr.dictionary.to_pylist()] + [-1])
    codes = arr.indices.fill_null(len(lookup) - 1).to_numpy(zero_copy_only=False)
    return lookup[codes.astype(np.int64)]


#: what a reader of a damaged take table is told
_CHECK = "`bimacs validate` lists the damaged files; re-ingest the dataset"


def load_take(manifest: Manifest, take: dict) -> TakeArrays:
    """Read one take's ingest tables into :class:`TakeArrays`."""
    instances: list[str] = list(take["instances"])
    N, T = len(instances), int(take["n_frames"])
    path = manifest.take_path(take, "objects")
    with reading(path, "Parquet table", _CHECK):
        obj = pd.read_parquet(path)
    box_cols = ["x0", "x1", "y0", "y1", "z0", "z1"]
    boxes = obj[box_cols].to_numpy(np.float64).reshape(T, N, 6)  # rows sorted (frame, instance)
    missing = obj["missing"].to_numpy(bool).reshape(T, N)
    certainty = obj["certainty"].to_numpy(np.float32).reshape(T, N)
    index = {name: i for i, name in enumerate(instances)}

    path = manifest.take_path(take, "relations")
    with reading(path, "Parquet table", _CHECK):
        rel = pq.read_table(path, columns=["frame", "subject", "object", "relation"])
    s = _codes(rel.column("subject"), index)
    o = _codes(rel.column("object"), index)
    keep = s != o  # the OptiTrack duplicates relate an instance to its own second entry
    relations = triples_to_masks(
        rel.column("frame").to_numpy()[keep],
        s[keep],
        o[keep],
        rel.column("relation").to_numpy()[keep],
        (T, N),
    )

    path = manifest.take_path(take, "labels")
    with reading(path, "Parquet table", _CHECK):
        lab = pq.read_table(path)
    action = np.full((T, 2), -1, dtype=np.int64)
    object_ = np.full((T, 2), -1, dtype=np.int64)
    target = np.full((T, 2), -1, dtype=np.int64)
    if lab.num_rows:
        f = lab.column("frame").to_numpy().astype(np.int64)
        h = _codes(lab.column("hand"), {hand: i for i, hand in enumerate(HANDS)})
        action[f, h] = lab.column("action").to_numpy()
        object_[f, h] = lab.column("object_id").to_numpy()
        target[f, h] = _codes(lab.column("target"), index)
    return TakeArrays(
        take_id=take["take_id"],
        dataset=take["dataset"],
        subject=take["subject"],
        task=take["task"],
        profile=take["source_profile"],
        fps=float(take["fps"]),
        instances=instances,
        object_ids=np.asarray(take["instance_object_ids"], dtype=np.int64),
        boxes=np.where(missing[..., None], np.nan, boxes),
        valid=~missing,
        certainty=certainty,
        action=action,
        object_=object_,
        target=target,
        relations=relations,
    )
