"""The simulator's public episode API (tabletop_sim.env): reset, step, errors, seeds."""

from __future__ import annotations

import numpy as np
import pytest

from bimacs_pipeline.vocab import ACTION_ID, OBJECT_ID
from tabletop_sim import (
    ROBOT,
    InvalidActionError,
    Observation,
    Step,
    TabletopEnv,
    default_trajectory,
    get_task,
)

A = ACTION_ID


def _expert_episode(env: TabletopEnv, seed: int | None) -> tuple[list, float, dict]:
    obs, info = env.reset(seed=seed)
    frames, total = [obs.boxes[None]], 0.0
    while True:
        steps = [env.expert_step(h) for h in (0, 1) if not obs.busy[h]]
        obs, reward, terminated, truncated, info = env.step([s for s in steps if s is not None])
        frames.append(obs.frames)
        total += reward
        if terminated or truncated:
            return frames, total, info


def test_reset_gives_the_documented_observation():
    env = TabletopEnv("clear_up")
    obs, info = env.reset(seed=3)
    assert isinstance(obs, Observation) and obs.frame == 0
    N = len(obs.instances)
    assert obs.boxes.shape == (N, 6) and obs.frames.shape == (0, N, 6)
    assert obs.object_ids.shape == (N,) and list(obs.object_ids) == sorted(obs.object_ids)
    assert obs.busy == (False, False) and obs.hands.shape == (2, 7)
    for h, name in enumerate(("left_hand", "right_hand")):
        node = obs.hand_nodes[h]
        assert obs.instances[node] == f"{name}_1" and obs.object_ids[node] == OBJECT_ID[name]
        centre = 0.5 * (obs.boxes[node, 0::2] + obs.boxes[node, 1::2])
        assert np.allclose(centre, ROBOT.arm(h).rest) and np.allclose(obs.hands[h, :3], centre)
        assert obs.hands[h, 6] == 1.0  # gripper open
    assert np.array_equal(obs.boxes, env.state.boxes())
    assert info["success_rate"] == 0.0 and info["completed"] == set()


@pytest.mark.parametrize("task", ["cooking", "clear_up"])
def test_expert_episode_through_step_completes_the_task(task):
    env = TabletopEnv(task)
    frames, total, info = _expert_episode(env, seed=1)
    assert info["success_rate"] == 1.0 and total == pytest.approx(1.0)
    assert info["completed"] == set(env.task.subtasks(env.state))
    boxes = np.concatenate(frames)
    assert len(boxes) == env.state.frame + 1  # the reset frame, then every simulated frame
    assert isinstance(info["rollout"].action, np.ndarray)


def test_same_seed_same_episode():
    a, _, _ = _expert_episode(TabletopEnv("clear_up"), seed=5)
    b, _, _ = _expert_episode(TabletopEnv("clear_up"), seed=5)
    assert len(a) == len(b) and all(np.array_equal(x, y) for x, y in zip(a, b))
    # without a seed the next scene continues the generator, as one rng drawn in turn
    env, rng, task = TabletopEnv("clear_up"), np.random.default_rng(5), get_task("clear_up")
    for seed in (5, None, None):
        obs, _ = env.reset(seed=seed)
        assert np.array_equal(obs.boxes, task.reset(rng).boxes())


def test_invalid_actions_raise_a_clear_error_and_change_nothing():
    env = TabletopEnv("clear_up")
    with pytest.raises(RuntimeError, match="reset"):
        env.step([])
    obs, _ = env.reset(seed=0)
    cup = next(n for n in obs.instances if not n.endswith("hand_1") and n != "box_1")
    before = env.state.copy()
    bad = [
        (Step(0, A["approach"], "no_such_object"), "unknown target"),
        (Step(2, A["approach"], cup), "hand index"),
        ((0, "fly", cup), "unknown action"),
        (Step(0, A["cut"], cup), "no primitive"),
        (Step(0, A["place"], cup), "holds nothing"),
        (Step(0, A["approach"], cup, np.zeros((5, 6))), "trajectory"),
        (Step(0, A["approach"], cup, np.full((5, 7), np.nan)), "finite"),
        ([Step(0, A["idle"], None), Step(0, A["idle"], None)], "one command per hand"),
        ([], "nothing to run"),
    ]
    for action, message in bad:
        with pytest.raises(InvalidActionError, match=message):
            env.step(action)
        assert env.state.frame == 0 and all(a.motion is None for a in env.state.arms)
    assert np.array_equal(env.state.boxes(), before.boxes())
    # a busy arm takes no second primitive; the free one does
    long = default_trajectory(env.state, 1, "idle", None).repeat(20, axis=0)
    obs, *_ = env.step([Step(1, A["idle"], None, long), Step(0, A["idle"], None)])
    assert obs.busy == (False, True) and obs.frame == len(long) // 20
    with pytest.raises(InvalidActionError, match="still executing"):
        env.step(Step(1, A["idle"], None))
    obs, *_ = env.step([])  # continue what runs
    assert obs.busy == (False, False) and obs.frame == len(long)
