"""One synthetic take, end to end: scene, script, kinematics, detector, relations, labels."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bimacs_pipeline.relations import RelationConfig, compute_relations
from bimacs_pipeline.synth.config import SynthConfig
from bimacs_pipeline.synth.groundtruth import GroundTruthChoice, draw_choice
from bimacs_pipeline.synth.kinematics import Kinematics, render
from bimacs_pipeline.synth.scene import clear_up_scene, cooking_scene
from bimacs_pipeline.synth.script import Plan, clear_up_script, cooking_script, to_frames
from bimacs_pipeline.synth.sensor import Observation, observe
from bimacs_pipeline.synth.style import SubjectStyle
from bimacs_pipeline.vocab import TASK_ID


@dataclass
class SynthTake:
    """Everything known about one generated take (the writer needs all of it, tests some)."""

    subject: str  # "subject_1"
    task: str
    take: str  # "take_0"
    plan: Plan
    kinematics: Kinematics
    observation: Observation
    masks: np.ndarray  # (T, N, N) uint16 relation bit masks, canonical object order
    ground_truth: GroundTruthChoice

    @property
    def key(self) -> str:
        return f"{self.subject}/{self.task}/{self.take}"


def take_rng(seed: int, task: str, subject: int, take: int) -> np.random.Generator:
    """The take's own generator: independent of which other takes are generated."""
    return np.random.default_rng([seed, TASK_ID[task], subject, take])


def simulate(task: str, style: SubjectStyle, take: int, config: SynthConfig) -> SynthTake:
    """Generate take ``take`` (0-based) of ``task`` by the subject with ``style``."""
    rng = take_rng(config.seed, task, style.subject, take)
    fps = 15 if rng.random() < config.fps_15_fraction else 30
    if task == "task_1_k_cooking":
        scene = cooking_scene(rng, style)
        steps = cooking_script(rng, style, scene)
    elif task == "task_10_s_clear_up":
        scene = clear_up_scene(rng, style)
        steps = clear_up_script(rng, style, scene)
    else:
        raise ValueError(f"no script for task {task!r}")
    plan = to_frames(steps, scene, fps, rng)
    kin = render(plan, style, rng)
    obs = observe(kin.boxes(), fps, style.noise_mm, config.dropout_rate, config.nan_rate, rng)
    masks = compute_relations(
        obs.boxes, obs.past, obs.present, RelationConfig(zeta=config.zeta_mm, mode="compatible")
    )
    gt = draw_choice(rng, plan)
    return SynthTake(f"subject_{style.subject}", task, f"take_{take}", plan, kin, obs, masks, gt)
