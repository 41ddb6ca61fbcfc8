"""Mirroring augmentation: the demonstration seen in a mirror (lateral axis x negated).

- boxes: ``x0' = -x1``, ``x1' = -x0`` (y and z unchanged);
- hands: the left and right hand swap identity. The hand nodes keep their position in the node
  order (so ``relations`` and ``target`` indices stay valid) but swap class
  (``object_ids`` 14 <-> 15) and name (``left_hand_k`` <-> ``right_hand_k``). The instance list
  is then no longer sorted by object id;
- labels: the per-hand columns swap (``action``, ``object_``, ``target`` [:, 0] <-> [:, 1]), and
  ``object_`` labels that name a hand (14/15) swap too;
- relations: ``left of`` <-> ``right of`` (:func:`bimacs_pipeline.relations.mirror_masks`);
  every other relation is invariant under negating x.

Mirroring twice is the identity, bit for bit.
"""

from __future__ import annotations

import numpy as np

from bimacs_pipeline.ingest.takearrays import TakeArrays
from bimacs_pipeline.relations import mirror_masks
from bimacs_pipeline.vocab import OBJECT_ID

LEFT, RIGHT = OBJECT_ID["left_hand"], OBJECT_ID["right_hand"]


def swap_hand_ids(ids: np.ndarray) -> np.ndarray:
    """A copy of an int array with the hand ids 14 and 15 exchanged."""
    ids = np.asarray(ids)
    return np.where(ids == LEFT, RIGHT, np.where(ids == RIGHT, LEFT, ids)).astype(ids.dtype)


def swap_hand_name(name: str) -> str:
    """``left_hand_5`` -> ``right_hand_5`` and back; other names unchanged."""
    for a, b in (("left_hand", "right_hand"), ("right_hand", "left_hand")):
        if name.startswith(a + "_") or name == a:
            return b + name[len(a) :]
    return name


def mirror_boxes(boxes: np.ndarray) -> np.ndarray:
    """(..., 6) boxes with x negated: ``[-x1, -x0, y0, y1, z0, z1]``."""
    out = np.array(boxes, dtype=np.float64, copy=True)
    out[..., 0], out[..., 1] = -boxes[..., 1], -boxes[..., 0]
    return out


def mirror(take: TakeArrays) -> TakeArrays:
    """The mirrored demonstration; see the module doc."""
    hand_nodes = [i for i, c in enumerate(take.object_ids) if c in (LEFT, RIGHT)]
    names = [swap_hand_name(n) if i in hand_nodes else n for i, n in enumerate(take.instances)]
    relations = None if take.relations is None else mirror_masks(take.relations)
    out = take.copy(
        instances=names,
        object_ids=swap_hand_ids(take.object_ids),
        boxes=mirror_boxes(take.boxes),
        valid=take.valid.copy(),
        certainty=take.certainty.copy(),
        action=take.action[:, ::-1].copy(),
        object_=swap_hand_ids(take.object_[:, ::-1]),
        target=take.target[:, ::-1].copy(),
        relations=relations,
    )
    swapped = ", ".join(f"{take.instances[i]} -> {out.instances[i]}" for i in hand_nodes)
    out.history.append(
        f"mirror: x negated, hands swapped ({swapped or 'no hands'}), label columns swapped"
        + (", left of <-> right of" if relations is not None else "")
    )
    return out
