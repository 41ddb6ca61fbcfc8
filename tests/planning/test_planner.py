"""The planner's decision logic on a scripted scene: masks, scoring, requery, failure rule."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bimacs_pipeline.graphs import GraphConfig, WindowSpec
from bimacs_pipeline.preprocess.standardise import Standardiser
from bimacs_pipeline.relations import RelationConfig
from bimacs_pipeline.vocab import ACTION_ID, ACTIONS, DEFAULT_VOCABULARY, OBJECT_ID
from taskgraph_models.bundle import Bundle
from taskgraph_models.models import build_model
from taskgraph_models.planning.library import ProMPLibrary
from taskgraph_models.planning.planner import Planner, PlannerConfig

WINDOW = WindowSpec(H=4, S=3, P=3, n_past=4)
NAMES = ["bowl_1", "cup_1", "left_hand_1", "right_hand_1"]
IDS = np.array([OBJECT_ID[n.rsplit("_", 1)[0]] for n in NAMES])


class FakeScene:
    """Four objects on a line; ``reject`` lists (action, target) the feasibility check refuses."""

    def __init__(self, reject=(), allow_all=True):
        self.reject = set(reject)
        self.allow_all = allow_all
        self.centres = np.array(
            [[0.0, 0.0, -1.0], [0.2, 0.0, -1.0], [0.3, 0.1, -0.9], [-0.3, 0.1, -0.9]]
        )
        self.checked = []

    def instances(self):
        return NAMES

    def object_ids(self):
        return IDS

    def boxes(self):
        c = self.centres[:, [0, 0, 1, 1, 2, 2]]  # (N, 6) [x0, x1, y0, y1, z0, z1]
        return c + np.array([-0.03, 0.03] * 3)

    def hand_state(self, hand):
        return np.r_[self.centres[2 + hand], 0, 0, 0, 1.0]

    def target_xyz(self, instance):
        return self.centres[NAMES.index(instance)]

    def goal_xyz(self, hand, action, instance):
        return None if instance is None else self.target_xyz(instance)

    def precondition_mask(self, hand):
        m = np.zeros((len(ACTIONS), len(DEFAULT_VOCABULARY.objects) + 1), bool)
        if self.allow_all:
            m[:, [OBJECT_ID["bowl"], OBJECT_ID["cup"]]] = True
        else:
            m[ACTION_ID["approach"], OBJECT_ID["cup"]] = True
        return m

    def feasible(self, hand, action, target, trajectory):
        self.checked.append((action, target))
        if (action, target) in self.reject or ("*", "*") in self.reject:
            return False, "out of reach"
        assert trajectory.shape[1] == 7
        return True, ""


@pytest.fixture(scope="module")
def library():
    rng = np.random.default_rng(0)
    demos = {}
    for a in ACTIONS:
        demos[a] = []
        for _ in range(4):
            T = np.linspace(0, 1.5, 45)
            start, end = rng.normal(size=3) * 0.05, rng.normal(size=3) * 0.05 + [0, 0, -1]
            xyz = start + (end - start) * (T / T[-1])[:, None]
            demos[a].append((T, np.c_[xyz, np.zeros((45, 3)), np.ones(45)]))
    return ProMPLibrary(n_dims=7, n_weights_per_dim=5).fit(demos)


def _planner(library, cfg=PlannerConfig()):
    torch.manual_seed(0)  # the same untrained model in every test
    model = build_model("mpnn", d_mp=16, window=WINDOW, decoder={"d_ff": 16})
    norm = Standardiser(mean=(0.0, 0.0, -1.0), std=(0.3, 0.3, 0.3))
    bundle = Bundle("mpnn", model, DEFAULT_VOCABULARY, norm, GraphConfig(WINDOW))
    return Planner(bundle, library, IDS, 0, RelationConfig(zeta=0.005, past_offset=3), cfg)


def _run(planner, scene, frames=7):
    for _ in range(frames):
        planner.observe(scene.boxes())


def test_mask_topk_and_decision(library):
    scene = FakeScene(allow_all=False)
    p = _planner(library)
    _run(p, scene)
    res = p.query(scene, hand=1, hand_node=3)
    assert res.decision is not None and not res.failed
    assert (res.decision.action, res.decision.target) == (ACTION_ID["approach"], "cup_1")
    assert len(res.candidates) == 1  # only one pair passes the mask
    assert res.decision.trajectory.shape == (45, 7)
    assert 0.0 < res.decision.score <= res.decision.probability


def test_scores_rank_candidates_and_requery_skips_the_rejected(library):
    scene = FakeScene()
    p = _planner(library)
    _run(p, scene)
    first = p.query(scene, hand=0, hand_node=2)
    assert len(first.candidates) == 4  # k = 4
    scores = sorted((c.score for c in first.candidates), reverse=True)
    assert first.decision.score == scores[0]
    best = (ACTIONS[first.decision.action], first.decision.target)
    scene2 = FakeScene(reject={best})
    again = p.query(scene2, hand=0, hand_node=2)
    assert again.rejected and again.rejected[0][0].target == best[1]
    assert (ACTIONS[again.decision.action], again.decision.target) != best
    assert again.rejected[0][1] == "out of reach"


def test_ten_rejections_in_a_row_fail_the_query(library):
    scene = FakeScene(reject={("*", "*")})
    p = _planner(library)
    _run(p, scene)
    res = p.query(scene, hand=1, hand_node=3)
    assert res.failed and res.decision is None
    assert len(res.rejected) == 10 == len(scene.checked)
    assert len({(c.action, c.object_class) for c, _ in res.rejected}) == 10  # each requery new


def test_ensembled_probabilities_are_normalised(library):
    scene = FakeScene()
    p = _planner(library)
    _run(p, scene, frames=10)
    probs = p.pair_probabilities(0)
    assert probs.shape == (len(ACTIONS), 18)
    assert probs.sum() == pytest.approx(1.0, abs=1e-6)
    assert p.forwards == 4  # frames 0, 3, 6, 9


def test_bootstrapped_rollouts_extend_the_horizon(library):
    scene = FakeScene()
    p = _planner(library, PlannerConfig(rollout_steps=2))
    _run(p, scene)
    res = p.query(scene, hand=0, hand_node=2)
    assert res.decision is not None
    from taskgraph_models.planning.planner import Candidate

    (roll,) = p._rollouts([(0, 2, [Candidate(1, 0, "bowl_1", 1.0)])])
    assert roll.shape == (1, 6, 3)  # 2 windows x P = 3 steps


def test_both_hands_in_one_query_match_separate_queries(library):
    """One batched query of both hands decides as two separate queries would, except that
    where both would take one instance the better-scored keeps it."""
    scene = FakeScene()
    p = _planner(library)
    _run(p, scene)
    left, right = p.query_hands(scene, [(0, 2), (1, 3)])
    a, b = p.query(scene, 0, 2), p.query(scene, 1, 3)
    clash = a.decision.target is not None and a.decision.target == b.decision.target
    keep, give = ((left, a), (right, b)) if a.decision.score >= b.decision.score else (
        (right, b), (left, a))  # fmt: skip
    pairs = ((left, a), (right, b)) if not clash else (keep,)
    for joint, single in pairs:
        assert (joint.decision.action, joint.decision.target) == (
            single.decision.action,
            single.decision.target,
        )
        assert joint.decision.score == pytest.approx(single.decision.score, rel=1e-5)
    if clash:
        joint, single = give
        assert {c.target for c in joint.conflicts} == {single.decision.target}
        assert joint.decision is None or joint.decision.target != single.decision.target


def test_segment_decision_reads_the_next_segment_heads(library):
    """decide_on="segment" ranks pairs by p(a_F) p(o_F) of the current state; "step" by the
    ensembled next step; the two are different heads, so the candidates' probabilities differ."""
    scene = FakeScene()
    seg, step = _planner(library), _planner(library, PlannerConfig(decide_on="step"))
    step.model.load_state_dict(seg.model.state_dict())
    _run(seg, scene)
    _run(step, scene)
    joint = seg.segment_probabilities()  # (2, A, O + 1)
    assert joint.shape == (2, len(ACTIONS), 18)
    np.testing.assert_allclose(joint.sum(axis=(1, 2)), 1.0, rtol=1e-6)
    res = seg.query(scene, hand=0, hand_node=2)
    masked = seg.masked(joint[0], scene.precondition_mask(0))
    assert res.candidates[0].probability == pytest.approx(masked.max(), rel=1e-6)
    other = step.query(scene, hand=0, hand_node=2)
    assert other.candidates[0].probability != pytest.approx(res.candidates[0].probability)
    with pytest.raises(ValueError, match="decide_on"):
        PlannerConfig(decide_on="future")


def test_rollout_error_variance_keeps_moving_primitives_scoreable(library):
    """With the rollout treated as exact (sigma 0) the scores are far smaller than with the
    model's error variance added: the latter never rules out a primitive by a few cm."""
    scene = FakeScene()
    exact = _planner(library, PlannerConfig(rollout_sigma_m=0.0))
    wide = _planner(library)
    wide.model.load_state_dict(exact.model.state_dict())
    _run(exact, scene)
    _run(wide, scene)
    a = {(c.action, c.object_class): c.motion_score
         for c in exact.query(scene, 0, 2).candidates}  # fmt: skip
    b = {(c.action, c.object_class): c.motion_score for c in wide.query(scene, 0, 2).candidates}
    shared = a.keys() & b.keys()
    assert shared and all(b[k] > a[k] for k in shared)


def test_two_hands_queried_together_never_take_the_same_instance(library):
    """Only "approach cup" passes the mask: one hand gets it, the other records a conflict (not
    an infeasibility) and is left without a decision."""
    scene = FakeScene(allow_all=False)
    p = _planner(library)
    _run(p, scene)
    left, right = p.query_hands(scene, [(0, 2), (1, 3)])
    decided = [r for r in (left, right) if r.decision is not None]
    assert len(decided) == 1 and decided[0].decision.target == "cup_1"
    other = right if decided[0] is left else left
    assert other.failed and [c.target for c in other.conflicts] == ["cup_1"]
    assert not other.rejected and not decided[0].rejected


def test_object_given_action_renormalises_over_the_feasible_objects(library):
    """Under the mask, p(a) p(o | o feasible for a): an action keeps its whole probability when
    one of its objects is feasible; "product" keeps the plain masked product."""
    p = _planner(library, PlannerConfig(pair_rule="object_given_action"))
    prod = _planner(library)  # the default: the paper's masked product
    pa, po = np.array([0.6, 0.4]), np.array([0.7, 0.2, 0.1])  # 2 actions, 3 object classes
    joint = pa[:, None] * po[None, :]
    mask = np.array([[False, True, False], [True, True, False]])  # action 0: only object 1
    got = p.masked(joint, mask)
    np.testing.assert_allclose(got[0], [0.0, 0.6, 0.0])  # p(a=0) moves to its one object
    np.testing.assert_allclose(got[1], [0.4 * 0.7 / 0.9, 0.4 * 0.2 / 0.9, 0.0])
    np.testing.assert_allclose(prod.masked(joint, mask), joint * mask)
    assert p.masked(joint, np.zeros_like(mask)).sum() == 0.0  # nothing feasible: nothing
    with pytest.raises(ValueError, match="pair_rule"):
        PlannerConfig(pair_rule="sum")


def test_rollouts_see_the_candidate_as_a_new_segment(library, monkeypatch):
    """The decoder input of a candidate's rollout is the history as if the candidate had
    started now: the newest past pair is the candidate at frame t, the others moved up."""
    scene = FakeScene()
    p = _planner(library)
    _run(p, scene, frames=4)
    p.executed(0, ACTION_ID["approach"], OBJECT_ID["bowl"], 0)  # started at frame 3
    _run(p, scene, frames=3)
    seen = {}
    forward = p.model.decoder.forward

    def spy(enc, batch):
        seen.update({k: v.clone() for k, v in batch.items()})
        return forward(enc, batch)

    monkeypatch.setattr(p.model.decoder, "forward", spy)
    from taskgraph_models.planning.planner import Candidate

    lift = Candidate(ACTION_ID["lift"], OBJECT_ID["bowl"], "bowl_1", 1.0)
    same = Candidate(ACTION_ID["approach"], OBJECT_ID["bowl"], "bowl_1", 1.0)
    p._rollouts([(0, 2, [lift, same])])
    t = int(seen["t"][0])
    assert seen["past_action"][0, 0, -1] == ACTION_ID["lift"] and seen["past_start"][0, 0, -1] == t
    assert seen["past_action"][0, 0, -2] == ACTION_ID["approach"]  # the finished one moved up
    assert seen["action"][0, 0] == ACTION_ID["lift"]
    # repeating the current pair continues its segment: the history is untouched
    assert seen["past_action"][1, 0, -1] == ACTION_ID["approach"]
    assert seen["past_start"][1, 0, -1] == 3 and t == 6
    assert seen["past_mask"][0, 1].sum() == seen["past_mask"][1, 1].sum()  # other hand as is


def test_rollout_sigma_comes_from_the_bundle_validation(library):
    from taskgraph_models.planning.planner import DEFAULT_ROLLOUT_SIGMA_M, rollout_sigma

    p = _planner(library)
    b = p_bundle = type("B", (), {})()
    p_bundle.provenance = {"train": {"epoch": 1, "history": [
        {"epoch": 0, "val": {"motion_rmse_m": 0.2}}, {"epoch": 1, "val": {"motion_rmse_m": 0.07}}
    ]}}  # fmt: skip
    assert rollout_sigma(b, PlannerConfig()) == 0.07  # the selected epoch's
    assert rollout_sigma(b, PlannerConfig(rollout_sigma_m=0.01)) == 0.01  # explicit wins
    b.provenance = {}
    assert rollout_sigma(b, PlannerConfig()) == DEFAULT_ROLLOUT_SIGMA_M
    assert p.sigma == DEFAULT_ROLLOUT_SIGMA_M  # the test bundle records no training


def test_planner_device(library):
    """cpu is the tested default; auto resolves to what torch sees; cuda without CUDA refused."""
    p = _planner(library, PlannerConfig(device="auto"))
    assert p.device.type == ("cuda" if torch.cuda.is_available() else "cpu")
    assert next(p.model.parameters()).device.type == p.device.type
    _run(p, FakeScene())
    assert p.query(FakeScene(), 0, 2).decision is not None
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="no CUDA"):
            _planner(library, PlannerConfig(device="cuda"))


def test_no_two_hands_idle_at_once(library):
    """While one hand idles, the other may not choose idle (a fixed point: nothing moves, the
    history does not change, every later query returns idle again) unless idle is all it has;
    of two idle hands deciding together, the one with the lower p(idle) must act. Off, the
    pairs are left as the model gave them."""
    idle, approach, none = ACTION_ID["idle"], ACTION_ID["approach"], 17
    joint = np.zeros((len(ACTIONS), 18))
    joint[idle, none], joint[approach, OBJECT_ID["cup"]] = 0.8, 0.1

    def rule(cfg, executed, query):
        p = _planner(library, cfg)
        for hand, action in executed:
            p.executed(hand, action, -1 if action == idle else OBJECT_ID["cup"])
        pairs = {h: joint.copy() for h in query}
        p._break_idle_deadlock(pairs)
        return pairs

    got = rule(PlannerConfig(), [(0, idle)], [1])[1]
    assert got[idle].sum() == 0.0 and got[approach, OBJECT_ID["cup"]] == 0.1
    assert rule(PlannerConfig(), [(0, approach)], [1])[1][idle, none] == 0.8  # other hand busy
    both = rule(PlannerConfig(), [(0, idle), (1, idle)], [0, 1])
    assert sorted(both[h][idle].sum() for h in (0, 1)) == [0.0, 0.8]  # exactly one must act
    only_idle = np.zeros_like(joint)
    only_idle[idle, none] = 0.5
    p = _planner(library)
    p.executed(0, idle, -1)
    pairs = {1: only_idle.copy()}
    p._break_idle_deadlock(pairs)
    assert pairs[1][idle, none] == 0.5  # nothing else feasible: idle stays
    p.executed(1, idle, -1)  # both idle; the lower p(idle) has nothing else: the other acts
    pairs = {0: joint.copy(), 1: only_idle.copy()}
    pairs[0][idle, none] = 0.9
    p._break_idle_deadlock(pairs)
    assert pairs[0][idle].sum() == 0.0 and pairs[1][idle, none] == 0.5

    class IdleScene(FakeScene):  # idle (object: none) is feasible too
        def precondition_mask(self, hand):
            m = super().precondition_mask(hand)
            m[idle, none] = True
            return m

    scene, seg = IdleScene(), np.broadcast_to(joint, (2, *joint.shape))
    off = PlannerConfig(break_idle_deadlock=False)
    for cfg, want in ((PlannerConfig(), approach), (off, idle)):
        q = _planner(library, cfg)
        q.segment_probabilities = lambda state=None: seg.copy()
        _run(q, scene)
        q.executed(0, idle, -1)
        assert q.query(scene, 1, 3).decision.action == want


def test_a_forced_hand_that_cannot_act_waits_and_the_other_acts(library):
    """The idle rule forces a hand off idle; when every other pair then fails the feasibility
    check (an object only the other arm reaches), the hand waits instead of failing the trial,
    and the other hand, which chose to wait in the same query, must act instead."""
    idle, approach, none = ACTION_ID["idle"], ACTION_ID["approach"], 17
    joint = np.zeros((len(ACTIONS), 18))
    joint[idle, none], joint[approach, OBJECT_ID["cup"]] = 0.3, 0.1
    seg = np.stack([joint, joint])
    seg[0, idle, none] = 0.9  # hand 0 would rather wait: hand 1 (lower p(idle)) is forced

    class Scene(FakeScene):  # idle is feasible; only hand 1 cannot reach the cup
        def precondition_mask(self, hand):
            m = super().precondition_mask(hand)
            m[idle, none] = True
            return m

        def feasible(self, hand, action, target, trajectory):
            self.checked.append((hand, action, target))
            if hand == 1 and action != "idle":
                return False, "side: crosses into the other arm's side"
            return True, ""

    def planner(cfg=PlannerConfig()):
        q = _planner(library, cfg)
        q.segment_probabilities = lambda state=None: seg.copy()
        _run(q, Scene())
        return q

    scene = Scene()
    q = planner()
    q.executed(0, idle, -1)  # hand 0 is waiting: hand 1, queried alone, is forced
    res = q.query(scene, 1, 3)
    assert not res.failed and res.fallback_idle and res.decision.action == idle
    assert [why for _, why in res.rejected] == ["side: crosses into the other arm's side"]

    q = planner()  # both hands waiting, queried together
    q.executed(0, idle, -1)
    q.executed(1, idle, -1)
    r0, r1 = q.query_hands(scene, [(0, 2), (1, 3)])
    assert r1.fallback_idle and r1.decision.action == idle and not r1.failed
    assert (r0.decision.action, r0.decision.target) == (approach, "cup_1")  # forced instead
    assert not r0.fallback_idle

    q = planner(PlannerConfig(break_idle_deadlock=False))  # the paper's planner: both wait
    q.executed(0, idle, -1)
    q.executed(1, idle, -1)
    assert [r.decision.action for r in q.query_hands(scene, [(0, 2), (1, 3)])] == [idle, idle]

    class NoOneReaches(Scene):
        def feasible(self, hand, action, target, trajectory):
            return (action == "idle", "" if action == "idle" else "out of reach")

    q = planner()
    q.executed(0, idle, -1)
    q.executed(1, idle, -1)
    r0, r1 = q.query_hands(NoOneReaches(), [(0, 2), (1, 3)])
    assert r0.decision.action == r1.decision.action == idle  # neither can act: both wait
    assert not (r0.failed or r1.failed)
    assert r0.decision in r0.candidates  # hand 0's own choice, as it was scored, is kept


def test_motion_weight_is_the_exponent_of_the_motion_score(library):
    """score = p x m^w: w = 1 is the paper's product, w = 0 ranks by probability alone."""
    scene = FakeScene()
    runs = {}
    for w in (1.0, 0.5, 0.0):
        p = _planner(library, PlannerConfig(motion_weight=w))
        _run(p, scene)
        runs[w] = p.query(scene, 0, 2).candidates
    for w, cands in runs.items():
        for c in cands:
            assert c.score == pytest.approx(c.probability * c.motion_score**w)
    assert [c.score for c in runs[0.0]] == [c.probability for c in runs[0.0]]
    with pytest.raises(ValueError, match="motion_weight"):
        PlannerConfig(motion_weight=-1.0)
