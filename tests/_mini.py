"""Tiny literal recordings in the KIT layout, written to a temporary folder."""

from __future__ import annotations

import json
from pathlib import Path


def obj(
    inst: str,
    cls: str,
    x: float,
    y: float = -800.0,
    z: float = -1000.0,
    size: float = 50.0,
    certainty: float = 0.99,
    class_index: int = 1,
) -> dict:
    box = {"x0": x, "x1": x + size, "y0": y, "y1": y + size, "z0": z, "z1": z + size}
    return {
        "bounding_box": box,
        "certainty": certainty,
        "class_index": class_index,
        "class_name": cls,
        "colour": [1, 2, 3],
        "instance_name": inst,
        "past_bounding_box": dict(box),
    }


def scene(n_frames: int = 6) -> list[list[dict]]:
    """A bowl, a cup and two hands; the right hand moves to the right."""
    return [
        [
            obj("bowl_1", "bowl", 0.0),
            obj("cup_2", "cup", 200.0),
            obj("LeftHand_1", "LeftHand", 400.0, class_index=0),
            obj("RightHand_1", "RightHand", -300.0 + 10 * t, class_index=0),
        ]
        for t in range(n_frames)
    ]


def write_take(
    root: Path,
    subject: str = "subject_1",
    task: str = "task_1_k_cooking",
    take: str = "take_0",
    frames: list[list[dict]] | None = None,
    relations: list[list[dict]] | None = None,
    gt: dict | None = None,
    raw: dict[str, bytes] | None = None,
) -> Path:
    """Write one take under ``root/bimacs_derived_data`` and its ground truth; ``raw`` overrides
    files (relative to the take folder, or 'gt') with literal bytes."""
    frames = scene() if frames is None else frames
    base = root / "bimacs_derived_data" / subject / task / take
    for kind in ("3d_objects", "spatial_relations"):
        (base / kind).mkdir(parents=True, exist_ok=True)
    for i, f in enumerate(frames):
        (base / "3d_objects" / f"frame_{i}.json").write_text(json.dumps(f))
        rel = (
            relations[i]
            if relations
            else [
                {"object_index": 1, "relation_name": "left of", "subject_index": 0},
                {"object_index": 0, "relation_name": "right of", "subject_index": 1},
            ]
        )
        (base / "spatial_relations" / f"frame_{i}.json").write_text(json.dumps(rel))
    n = len(frames)
    gt = gt if gt is not None else {"right_hand": [0, 0, 2, 1, n], "left_hand": [0, None, 3, 5, n]}
    gt_path = root / "bimacs_rgbd_data_ground_truth" / subject / task / f"{take}.json"
    gt_path.parent.mkdir(parents=True, exist_ok=True)
    gt_path.write_text(json.dumps(gt))
    for rel_path, data in (raw or {}).items():
        (gt_path if rel_path == "gt" else base / rel_path).write_bytes(data)
    return base
