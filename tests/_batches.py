"""A random but valid model batch with the keys, dtypes and shapes of ``GraphWindows.batch``."""

from __future__ import annotations

import torch
from torch import Tensor

from bimacs_pipeline.vocab import ACTIONS, OBJECTS, RELATIONS, TASKS

N_ACT, N_OBJ, N_REL, N_TASK = len(ACTIONS), len(OBJECTS), len(RELATIONS), len(TASKS)


def random_batch(B: int = 4, N: int = 7, H: int = 10, P: int = 10, n_past: int = 20,
                 seed: int = 0, S: int = 10) -> dict[str, Tensor]:  # fmt: skip
    """Padding nodes at the end of all but the first sample, early history steps masked in
    the second, unlabelled entries, missing detections and a horizon running past the end."""
    g = torch.Generator().manual_seed(seed)

    def ints(lo: int, hi: int, *shape: int) -> Tensor:
        return torch.randint(lo, hi, shape, generator=g)

    def rand(*shape: int) -> Tensor:
        return torch.rand(shape, generator=g)

    n_real = torch.tensor([N] + [max(2, N - 1 - b % 3) for b in range(1, B)])  # (B,)
    node_mask = torch.arange(N)[None] < n_real[:, None]  # (B, N)
    ids = torch.stack([torch.randperm(N_OBJ, generator=g)[:N] for _ in range(B)])  # unique per take
    node_object = torch.where(node_mask, ids, -1)
    t = ints(100, 400, B)
    if B > 1:
        t[1] = 3 * S + 2  # only the last 4 history steps exist
    hist = t[:, None] + (torch.arange(H) - (H - 1)) * S  # (B, H)
    hist_mask = hist >= 0
    pos_valid = node_mask[:, :, None] & hist_mask[:, None, :] & (rand(B, N, H) > 0.1)
    pos = torch.randn(B, N, H, 3, generator=g) * pos_valid[..., None]
    pair = node_mask[:, :, None] & node_mask[:, None, :] & ~torch.eye(N, dtype=torch.bool)
    edges = (ints(0, 2**N_REL, B, N, N, H) * pair[..., None]).to(torch.int32)

    def pairs(*shape: int) -> tuple[Tensor, Tensor]:
        act = torch.where(rand(*shape) < 0.1, -1, ints(0, N_ACT, *shape))
        return act, torch.where(act < 0, -1, ints(0, N_OBJ + 1, *shape))

    action, object_ = pairs(B, 2)
    next_action, next_object = pairs(B, 2)
    future_action, future_object = pairs(B, 2)
    horizon_mask = torch.arange(P)[None] < torch.tensor([P] + [P - 3] * (B - 1))[:, None]
    ha, ho = pairs(B, 2, P)
    hm = horizon_mask[:, None]  # (B, 1, P)
    motion_mask = node_mask[:, :, None] & horizon_mask[:, None] & (rand(B, N, P) > 0.1)
    n_seg = ints(1, n_past + 1, B, 2)  # segments seen per hand
    past_mask = torch.arange(n_past) >= (n_past - n_seg)[..., None]  # (B, 2, n_past), oldest first
    pa, po = pairs(B, 2, n_past)
    pa = torch.where(past_mask, pa.clamp(min=0), -1)
    po = torch.where(past_mask, po.clamp(min=0), -1)
    gaps = ints(1, 30, B, 2, n_past).flip(-1).cumsum(-1).flip(-1)  # (B, 2, n_past) decreasing
    past_start = torch.where(past_mask, (t[:, None, None] - gaps).clamp(min=0), 0)
    return {
        "node_object": node_object, "node_mask": node_mask, "task": ints(0, N_TASK, B),
        "pos": pos.float(), "pos_valid": pos_valid, "edges": edges,
        "hist_frames": hist.clamp(min=0), "hist_mask": hist_mask, "t": t,
        "action": action, "object": object_,
        "next_action": next_action, "next_object": next_object,
        "future_action": future_action, "future_object": future_object,
        "horizon_action": torch.where(hm, ha, -1), "horizon_object": torch.where(hm, ho, -1),
        "horizon_mask": horizon_mask, "motion": torch.randn(B, N, P, 3, generator=g),
        "motion_mask": motion_mask,
        "past_action": pa, "past_object": po, "past_start": past_start, "past_mask": past_mask,
    }  # fmt: skip
