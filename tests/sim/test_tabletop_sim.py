"""The kinematic robot test bench (tabletop_sim): tasks, physics, checks and export."""

from __future__ import annotations

import numpy as np
import pytest

from bimacs_pipeline.ingest.manifest import read_manifest
from bimacs_pipeline.ingest.run import ingest
from bimacs_pipeline.ingest.takearrays import load_take
from bimacs_pipeline.vocab import ACTION_ID, OBJECT_ID, OBJECTS
from tabletop_sim import (
    PRIMITIVE_LIBRARY,
    TabletopState,
    default_trajectory,
    execute,
    feasible,
    get_task,
    new_state,
    precondition_mask,
    record,
    robot_demonstrations,
    standing,
    start,
    to_take_arrays,
    write_release,
)
from tabletop_sim.params import HAND_EXTENTS
from tabletop_sim.preconditions import NO_OBJECT, allowed_targets
from tabletop_sim.recording import promp_demos

A = ACTION_ID
LEFT, RIGHT = 0, 1


def _cups(*xz: tuple[float, float]) -> TabletopState:
    return new_state("task_10_s_clear_up", [("cup", standing("cup", x, z)) for x, z in xz])


@pytest.mark.parametrize("task", ["cooking", "clear_up"])
def test_expert_completes_every_subtask(task):
    t = get_task(task)
    sizes = set()
    for seed in range(6):
        state = t.reset(np.random.default_rng(seed))
        sizes.add(len(state.objects))

        def checked(s, h, t=t):  # every expert step passes the mask and the feasibility check
            step = t.expert_step(s, h)
            if step is not None:
                assert step.target in allowed_targets(s, h, step.action), step
                ok, why = feasible(s, h, step.action, step.target)
                assert ok, (step, why)
            return step

        final, rec = record(t, state, checked)
        assert rec.completed == set(rec.subtasks), (seed, set(rec.subtasks) - rec.completed)
        assert rec.success_rate == 1.0 and t.success_rate(final) == 1.0
        assert all(final.at_rest(h) for h in (LEFT, RIGHT))
        assert t.success_rate(state) < 0.5  # the start state has (almost) nothing done
    if task == "clear_up":
        assert len(sizes) > 1  # object sets vary


def test_grasped_object_moves_with_the_hand():
    s0 = _cups((-0.2, -1.2))
    s1, _, _ = execute(s0, "right_hand", "approach", "cup_1")
    assert s1.arms[RIGHT].contact == "cup_1" and s1.arms[RIGHT].held is None
    s2, frames, info = execute(s1, RIGHT, A["lift"], "cup_1")
    assert s2.arms[RIGHT].held == "cup_1" and [g[:2] for g in info.grasped] == [(RIGHT, "cup_1")]
    names = s2.instances
    cup, hand = names.index("cup_1"), names.index("right_hand_1")
    c = 0.5 * (frames[..., 0::2] + frames[..., 1::2])
    k = info.grasped[0][2] - s1.frame  # the grasp frame within this primitive
    rel = c[k:, cup] - c[k:, hand]
    assert np.allclose(rel, rel[0], atol=1e-9)  # rigid: the box follows the hand
    assert np.allclose(c[:k, cup], c[0, cup])  # still before the grasp
    assert c[-1, cup, 1] - c[0, cup, 1] == pytest.approx(s0.motion.lift_height, abs=1e-6)
    assert np.allclose(frames[-1], s2.boxes())
    # the other hand stood still and both hands are labelled per frame
    assert np.allclose(c[:, names.index("left_hand_1")], s0.arms[LEFT].position)
    assert (info.action[:, RIGHT] == A["lift"]).all() and (info.action[:, LEFT] == A["idle"]).all()
    assert (info.object_[:, RIGHT] == OBJECT_ID["cup"]).all() and (info.target[:, LEFT] == -1).all()
    # a supplied trajectory that never closes the gripper grasps nothing
    traj = default_trajectory(s1, RIGHT, "lift", "cup_1")
    traj[:, 6] = 1.0
    s3, _, info3 = execute(s1, RIGHT, "lift", "cup_1", traj)
    assert s3.arms[RIGHT].held is None and not info3.grasped
    assert np.allclose(s3.objects["cup_1"].centre, s1.objects["cup_1"].centre)
    # placing releases it onto the table at its destination (default: where it stood)
    s4, _, info4 = execute(s2, RIGHT, "place", "cup_1")
    assert s4.arms[RIGHT].held is None and s4.on_table("cup_1") and info4.released
    assert np.allclose(s4.objects["cup_1"].centre, s0.objects["cup_1"].centre, atol=1e-6)


def test_boxes_layout_like_a_camera_frame():
    s = get_task("clear_up").reset(np.random.default_rng(3))
    b, names, ids = s.boxes(), s.instances, s.object_ids()
    assert b.shape == (len(s.objects) + 2, 6) and len(names) == len(ids) == len(b)
    assert list(ids) == sorted(ids)  # ingest order: object id, then number
    assert {"left_hand_1", "right_hand_1", "box_1"} <= set(names)
    assert (b[:, 0::2] <= b[:, 1::2]).all()
    for h, arm in enumerate(s.arms):
        hb = b[names.index(arm.instance)]
        assert np.allclose(0.5 * (hb[0::2] + hb[1::2]), arm.position)
        assert np.allclose(hb[1::2] - hb[0::2], HAND_EXTENTS)
        assert ids[names.index(arm.instance)] == OBJECT_ID[("left_hand", "right_hand")[h]]
    objs = [names.index(n) for n in s.objects]
    assert np.allclose(b[objs, 2], s.table_y)  # everything stands on the table
    assert (b[:, 0] > -0.6).all() and (b[:, 1] < 0.6).all()
    c = s.copy()
    c.objects["box_1"].centre[0] += 1.0
    assert not np.allclose(c.boxes(), b)  # a deep copy
    assert np.allclose(s.boxes(), b)


def test_preconditions():
    s = _cups((-0.05, -1.15))
    m = precondition_mask(s, LEFT)
    assert m.shape == (14, len(OBJECTS) + 1)
    assert m[A["idle"], NO_OBJECT] and m[:, NO_OBJECT].sum() == 1  # idle: always, no object
    assert not m[A["place"]].any() and not m[A["lift"]].any()  # nothing held, nothing approached
    assert not m[A["retreat"]].any()  # at rest
    assert m[A["approach"], OBJECT_ID["cup"]]
    s, _, _ = execute(s, RIGHT, "approach", "cup_1")
    s, _, _ = execute(s, RIGHT, "lift", "cup_1")
    for arm_state in (s, s.copy()):
        arm_state.arms[LEFT].contact = "cup_1"  # even if the left hand were at the cup
        ml = precondition_mask(arm_state, LEFT)
        assert not ml[A["lift"], OBJECT_ID["cup"]] and not ml[A["approach"], OBJECT_ID["cup"]]
        assert not ml[A["place"]].any()  # the left hand holds nothing
    mr = precondition_mask(s, RIGHT)
    assert mr[A["place"]].tolist() == [i == OBJECT_ID["cup"] for i in range(len(OBJECTS) + 1)]
    assert not mr[A["approach"]].any() and not mr[A["lift"]].any()
    assert mr[A["pour"], OBJECT_ID["cup"]] == 0  # a cup pours, but only into another receptacle
    s, _, _ = execute(s, RIGHT, "place", "cup_1")
    mr = precondition_mask(s, RIGHT)
    assert mr[A["retreat"], OBJECT_ID["cup"]] and not mr[A["place"]].any()


def test_no_approach_to_what_the_other_arm_is_on_its_way_to():
    s = _cups((-0.05, -1.15), (0.1, -1.1))
    assert allowed_targets(s, LEFT, "approach") == ["cup_1", "cup_2"]
    start(s, RIGHT, "approach", "cup_1")  # running, not arrived: no contact yet
    assert s.arms[RIGHT].contact is None
    assert allowed_targets(s, LEFT, "approach") == ["cup_2"]
    assert allowed_targets(s, RIGHT, "approach") == ["cup_1", "cup_2"]  # its own target: free


def test_feasibility():
    s = _cups((-0.45, -0.82), (-0.45, -1.2), (-0.2, -1.1))
    ok, why = feasible(s, RIGHT, "approach", "cup_1")  # in the workspace, beyond the arm's reach
    assert not ok and why.startswith("reach"), why
    ok, why = feasible(s, LEFT, "approach", "cup_2")  # the left arm far into the right side
    assert not ok and why.startswith("side"), why
    assert feasible(s, RIGHT, "approach", "cup_2") == (True, "ok")
    ok, why = feasible(s, RIGHT, "cut", "cup_3")
    assert not ok and why.startswith("missing primitive") and A["cut"] not in PRIMITIVE_LIBRARY
    ok, why = feasible(s, RIGHT, "place", "cup_3")  # no trajectory: nothing is held
    assert not ok and why.startswith("no trajectory"), why
    traj = default_trajectory(s, RIGHT, "approach", "cup_3")
    assert feasible(s, RIGHT, "approach", "cup_3", traj) == (True, "ok")
    traj[5:, 1] = 0.5  # above the workspace
    ok, why = feasible(s, RIGHT, "approach", "cup_3", traj)
    assert not ok and why.startswith("workspace"), why
    assert get_task("clear_up").assign(s, "cup_2") == RIGHT


def test_robot_demonstrations_reproducible_and_ingest(tmp_path):
    a = robot_demonstrations("cooking", 1, np.random.default_rng(7)) + robot_demonstrations(
        "clear_up", 2, np.random.default_rng(8)
    )
    b = robot_demonstrations("cooking", 1, np.random.default_rng(7))
    assert np.array_equal(a[0].boxes, b[0].boxes) and np.array_equal(a[0].action, b[0].action)
    c = robot_demonstrations("cooking", 1, np.random.default_rng(9))
    assert a[0].boxes.shape != c[0].boxes.shape or not np.allclose(a[0].boxes, c[0].boxes)
    for rec in a:
        assert rec.success_rate == 1.0
        for p in rec.primitives:  # the per-primitive trajectories are the executed EE path
            assert p.trajectory.shape == (p.end - p.start, 7)
            assert np.allclose(rec.ee[p.start : p.end, p.hand], p.trajectory)
            assert (rec.action[p.start : p.end, p.hand] == p.action).all()
    demos = promp_demos(a)
    assert {"approach", "lift", "place", "retreat", "hold", "stir", "pour"} <= set(demos)
    t, Y = demos["approach"][0]
    assert Y.shape == (len(t), 7)

    write_release(a, tmp_path / "release")
    res = ingest([tmp_path / "release"], tmp_path / "ds", jobs=1)
    assert [r.status for r in res.results] == ["ingested"] * 3, [r.error for r in res.results]
    m = read_manifest(tmp_path / "ds")
    by_task: dict[str, list] = {}
    for rec in a:
        by_task.setdefault(rec.task, []).append(rec)
    for take in m.takes:
        assert take["labels"]["format"] == "objects" and take["fps"] == 30
        got = load_take(m, take)
        rec = by_task[got.task][int(got.take_id.rsplit("_", 1)[1])]
        ref = to_take_arrays(rec, got.take_id, got.subject)
        assert got.instances == ref.instances == rec.instances
        assert np.array_equal(got.object_ids, ref.object_ids)
        assert np.allclose(got.boxes, rec.boxes, atol=1e-6) and np.array_equal(got.boxes, ref.boxes)
        for k in ("action", "object_", "target"):
            assert np.array_equal(getattr(got, k), getattr(ref, k)), k
        assert np.array_equal(got.relations, ref.relations)
