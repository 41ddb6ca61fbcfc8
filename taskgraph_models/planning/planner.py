"""The coupled online action planner (paper section IV-D).

After each executed primitive, per hand independently (bimanual boundaries are asynchronous):

1. the action and object probabilities of the segment after the current one (a_F, o_F, from a
   forward on the current state; ``decide_on="step"``: the temporally ensembled next step),
   combined into pair probabilities p(a, o) = p(a) p(o) (the decoder predicts them with
   separate heads);
2. a symbolic precondition mask zeroes infeasible pairs (the scene's ``precondition_mask``: no
   grasping what is held, no placing what is not held, ...); ``pair_rule=
   "object_given_action"`` renormalises the object distribution over the objects feasible
   for each action instead (:meth:`Planner.masked`);
3. the top-k pairs (k = 4, paper) are scored: the model's motion prediction for the hand,
   conditioned on the candidate (the candidate becomes the hand's current pair and the newest
   entry of its action history, as if started now; all k candidates in one batched forward)
   and bootstrapped over ``rollout_steps`` windows (the predicted window becomes the next
   window's history; relations are held at the last observed frame, an approximation), is
   compared with the candidate's ProMP conditioned on the current state and the primitive's
   goal. The motion score is ``exp(-d_M^2 / (2 n))`` for the Mahalanobis distance d_M over n
   rollout points, the rollout's own error variance (:func:`rollout_sigma`) added to the
   ProMP's covariance, times ``exp(-max(0, jump - tol) / scale)`` for a rollout whose first
   point jumps away from the hand;
4. score = probability x motion score; the best candidate's command (the conditioned ProMP
   mean, gripper clipped to [0, 1]) is checked by the scene's ``feasible`` (workspace, reach,
   hand side, missing primitive); a rejected candidate is excluded and the planner re-queried;
   ``max_rejections`` (10) rejections in a row fail the query. Hands queried together never
   take one instance: the better-scored keeps it.
5. never both hands idle at once (``break_idle_deadlock``): a hand may not choose idle while
   the other hand waits, unless idle is all it has; a hand so forced whose every other
   candidate is infeasible waits after all, and the other hand acts instead.

docs/planning.md says why each of these departs from the first implementation.

The scene protocol (:class:`taskgraph_models.planning.scene.Scene`) is what a real robot loop
implements too; the simulated tabletop implements it (``tabletop_sim.TabletopScene``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Annotated, Literal

import numpy as np
import torch
from pydantic import Field

from bimacs_pipeline.relations import RelationConfig
from bimacs_pipeline.vocab import ACTIONS
from taskgraph_models.bundle import Bundle
from taskgraph_models.device import DEVICE_PATTERN, resolve_device, to_device
from taskgraph_models.models.base import Encoded
from taskgraph_models.planning.ensemble import TemporalEnsemble
from taskgraph_models.planning.library import ProMPLibrary
from taskgraph_models.planning.online import ActionHistory, OnlineGraphBuilder
from taskgraph_models.planning.promp import ProMP
from taskgraph_models.planning.scene import Scene


def _has_other_pair(pairs: np.ndarray) -> bool:
    """Whether masked (A, O + 1) pair probabilities leave anything but idle."""
    return bool(np.delete(pairs, ACTIONS.index("idle"), axis=0).sum() > 0)


def conditioned_promp(library: ProMPLibrary, scene: Scene, hand: int, action: str,
                      target: str | None, duration_s: float = 1.5, fps: float = 30.0
                      ) -> tuple[ProMP, int]:  # fmt: skip
    """``action``'s ProMP conditioned on the hand's state (phase 0) and the primitive's goal
    point (phase 1), and its length in frames (the median demonstration duration)."""
    n_frames = max(round(library.duration(action, duration_s) * fps), 2)
    goal = scene.goal_xyz(hand, action, target)
    return library.condition_on_target(action, goal, scene.hand_state(hand)), n_frames


def primitive_trajectory(promp: ProMP, n_frames: int) -> np.ndarray:
    """The (n_frames, 7) command of a conditioned ProMP: its mean over the phase, with the
    gripper opening (last column) clipped to [0, 1]. The gripper's demonstrations are near-steps
    (open, close); their basis-function fit overshoots by a few percent, which no gripper can
    execute and the scene's feasibility check would otherwise reject."""
    traj = promp.mean_trajectory(np.linspace(0.0, 1.0, n_frames))
    traj[:, -1] = np.clip(traj[:, -1], 0.0, 1.0)
    return traj


@dataclass(frozen=True)
class PlannerConfig:
    k: Annotated[int, Field(ge=1, le=1000)] = 4  # top-k candidates (paper)
    ensemble_k: Annotated[float, Field(ge=0.0, le=100.0)] = 0.01  # ACT's exponential decay
    #: bootstrapped model windows per candidate (each P steps)
    rollout_steps: Annotated[int, Field(ge=1, le=100)] = 1
    #: no penalty for a first rollout point this close (m) to the hand
    jump_tol_m: Annotated[float, Field(ge=0.0)] = 0.05
    jump_scale_m: Annotated[float, Field(gt=0.0)] = 0.05  # exp(-(jump - tol) / scale)
    #: paper: a trial fails after 10 rejections of the same query
    max_rejections: Annotated[int, Field(ge=1)] = 10
    #: trajectory length (s) of an action without demonstrations
    duration_s: Annotated[float, Field(gt=0.0, le=600.0)] = 1.5
    #: which prediction the pair probabilities come from when a hand is free:
    #: "segment": a_F, o_F (the segment after the current one) from a forward at query time;
    #: "step": the temporally ensembled a_{t+1}, o_{t+1} (mostly the pair just finished, which
    #: the precondition mask then removes, leaving little mass on the rest)
    decide_on: Literal["segment", "step"] = "segment"
    #: std (m) of the model's rollout error, added as variance to the ProMP's covariance in the
    #: Mahalanobis distance; None: the bundle's motion RMSE on its validation takes at the
    #: selected epoch (DEFAULT_ROLLOUT_SIGMA_M where it recorded none); 0 compares the rollout
    #: as if it were exact (a few cm of error then rule out every moving primitive against idle)
    rollout_sigma_m: Annotated[float, Field(ge=0.0)] | None = None
    #: how the mask combines with p(a) p(o): "product" (the paper's reading) or
    #: "object_given_action" (Planner.masked); measured, the product did better (results.md)
    pair_rule: Literal["product", "object_given_action"] = "product"
    #: silent, off: after a primitive ends, do not pick the same (action, object) again at once
    exclude_repeat: bool = False
    #: never both hands idle at once: a hand may not choose idle while the other hand's
    #: current primitive is idle too (of two hands deciding together, the one with the lower
    #: p(idle)). Both waiting is a fixed point: the scene stands still, the history does not
    #: change, and every later query sees the same input and returns the same idle. False: the
    #: paper's planner, which stalls there (results.md, Table II ablations)
    break_idle_deadlock: bool = True
    #: score = probability x motion score ** motion_weight (1: the paper's product)
    motion_weight: Annotated[float, Field(ge=0.0, le=10.0)] = 1.0
    fps: Annotated[float, Field(gt=0.0, le=10_000.0)] = 30.0  # the frame rate of the scene
    #: where the model runs: auto (cuda where present, else cpu), cpu or cuda[:N]
    device: Annotated[str, Field(pattern=DEVICE_PATTERN)] = "auto"

    def __post_init__(self) -> None:
        if self.decide_on not in ("segment", "step"):
            raise ValueError(f"decide_on must be 'segment' or 'step', not {self.decide_on!r}")
        if not 0.0 <= self.motion_weight <= 10.0:
            raise ValueError(f"motion_weight must lie in [0, 10], not {self.motion_weight}")
        if self.pair_rule not in ("object_given_action", "product"):
            raise ValueError(
                f"pair_rule must be 'object_given_action' or 'product', not {self.pair_rule!r}"
            )


#: rollout error std (m) for a bundle that recorded no validation motion RMSE
DEFAULT_ROLLOUT_SIGMA_M = 0.05


def rollout_sigma(bundle: Bundle, cfg: PlannerConfig) -> float:
    """``cfg.rollout_sigma_m``, else the bundle's validation motion RMSE at its selected epoch
    (training provenance), else :data:`DEFAULT_ROLLOUT_SIGMA_M`."""
    if cfg.rollout_sigma_m is not None:
        return float(cfg.rollout_sigma_m)
    train = bundle.provenance.get("train", {})
    best = next((h for h in train.get("history", []) if h.get("epoch") == train.get("epoch")), {})
    v = best.get("val", {}).get("motion_rmse_m")
    ok = isinstance(v, int | float) and np.isfinite(v) and v > 0
    return float(v) if ok else DEFAULT_ROLLOUT_SIGMA_M


@dataclass
class Candidate:
    action: int
    object_class: int  # n_objects = no object
    target: str | None
    probability: float
    motion_score: float = 1.0
    score: float = 0.0
    trajectory: np.ndarray | None = None  # (T, 7) conditioned ProMP mean


@dataclass
class QueryResult:
    hand: int
    decision: Candidate | None
    candidates: list[Candidate] = field(default_factory=list)
    rejected: list[tuple[Candidate, str]] = field(default_factory=list)
    #: decisions given up because a hand queried at the same time took the same instance
    conflicts: list[Candidate] = field(default_factory=list)
    #: the idle-deadlock rule forced this hand to act, no other pair was feasible: it waits
    fallback_idle: bool = False
    failed: bool = False


class Planner:
    """Online planning for one scene: feed frames with :meth:`observe`, ask :meth:`query`."""

    def __init__(self, bundle: Bundle, library: ProMPLibrary, object_ids: np.ndarray,
                 task_id: int, relation_config: RelationConfig,
                 cfg: PlannerConfig = PlannerConfig()) -> None:  # fmt: skip
        self.device = resolve_device(cfg.device)
        self.model, self.library, self.cfg = bundle.model.to(self.device).eval(), library, cfg
        self.sigma = rollout_sigma(bundle, cfg)  # m, the rollout's error std
        self.spec = bundle.window
        self.n_objects = len(bundle.vocabulary.objects)
        self.builder = OnlineGraphBuilder(
            object_ids, task_id, self.spec, bundle.standardiser, relation_config, self.n_objects
        )
        self.history = ActionHistory()
        P = self.spec.P
        self.act_ens = [TemporalEnsemble(P, cfg.ensemble_k, probabilities=True) for _ in range(2)]
        self.obj_ens = [TemporalEnsemble(P, cfg.ensemble_k, probabilities=True) for _ in range(2)]
        self.motion_ens = TemporalEnsemble(P, cfg.ensemble_k)
        self.metres = self.builder.standardiser.inverse  # standardised -> metres
        self.frame = -1
        self.forwards = 0

    def _batch(self) -> dict[str, torch.Tensor]:
        """The model input for the newest frame, on the planner's device."""
        return to_device(self.builder.batch(self.history), self.device)

    # ------------------------------------------------------------------ observation
    @torch.no_grad()
    def observe(self, boxes: np.ndarray, valid: np.ndarray | None = None) -> None:
        """One camera frame; every S-th frame the model runs and feeds the ensembles."""
        self.frame += 1
        self.builder.push(boxes, valid)
        if self.frame % self.spec.S:
            return
        out = self.model(self._batch())
        self.forwards += 1
        step = self.frame // self.spec.S
        for h in range(2):
            self.act_ens[h].add(step, out["horizon_action"][0, h].softmax(-1).cpu().numpy())
            self.obj_ens[h].add(step, out["horizon_object"][0, h].softmax(-1).cpu().numpy())
        motion = self.metres(out["motion"][0].permute(1, 0, 2).double().cpu().numpy())  # (P, N, 3)
        self.motion_ens.add(
            step, motion, self.builder.batch_node_valid()[None].repeat(self.spec.P, 0)
        )

    def predicted_motion(self, frame: int) -> tuple[np.ndarray, np.ndarray]:
        """Ensembled predicted centres (N, 3) for ``frame`` (on the S grid) and their validity."""
        value, valid = self.motion_ens.get(frame // self.spec.S)
        return value, np.asarray(valid)

    def executed(self, hand: int, action: int, object_id: int, target: int = -1) -> None:
        """Record that ``hand`` started a primitive now (the decoder's history input)."""
        self.history.start(hand, action, object_id, max(self.frame, 0), target)

    # ------------------------------------------------------------------ decision
    @torch.no_grad()
    def _encoded(self) -> tuple[dict[str, torch.Tensor], Encoded]:
        """The current state's model input and its encoding: a query computes them once for
        its decision and every round of candidate rollouts (the state does not change)."""
        base = self._batch()
        return base, self.model.encode(base)

    @torch.no_grad()
    def segment_probabilities(self, state: tuple[dict[str, torch.Tensor], Encoded] | None = None
                              ) -> np.ndarray:  # fmt: skip
        """(2, A, O + 1) p(a_F) p(o_F) per hand from a forward on the current state
        (``state``: :meth:`_encoded`, computed here when not given)."""
        base, enc = state or self._encoded()
        out = self.model.decoder.segment_logits(enc, base)  # stages 1-2: no horizon, no motion
        self.forwards += 1
        pa = out["future_action"][0].softmax(-1).double().cpu().numpy()  # (2, A)
        po = out["future_object"][0].softmax(-1).double().cpu().numpy()  # (2, O + 1)
        return pa[:, :, None] * po[:, None, :]

    def pair_probabilities(self, hand: int) -> np.ndarray:
        """(A, O + 1) ensembled p(a) p(o) for the next step."""
        step = self.frame // self.spec.S + 1
        pa, ok_a = self.act_ens[hand].get(step)
        po, ok_o = self.obj_ens[hand].get(step)
        if not (ok_a and ok_o):
            A = len(ACTIONS)
            return np.full((A, self.n_objects + 1), 1.0 / (A * (self.n_objects + 1)))
        return pa[:, None] * po[None, :]

    def masked(self, joint: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """(A, O + 1) pair probabilities p(a) p(o) with the precondition mask applied.

        ``pair_rule="product"``: the masked product (the paper's reading). ``"object_given_
        action"``: p(a) p(o | o feasible for a), the object distribution renormalised over the
        objects the mask allows for each action (an action with none gets 0): the action head
        decides the action, the object head which of its feasible objects. The heads are
        independent, so a confident object of another action (place *the cereals* while the
        hand holds the bowl) no longer drags the feasible pair (place the bowl) under idle.
        """
        m = joint * mask
        if self.cfg.pair_rule == "product":
            return m
        pa = joint.sum(axis=1)  # (A,) p(a): each row of the product is p(a) p(o)
        rows = m.sum(axis=1)  # (A,) p(a) P(o feasible for a)
        scale = np.divide(pa, rows, out=np.zeros_like(pa), where=rows > 0)
        return m * scale[:, None]

    def _instance_for(self, scene: Scene, hand: int, object_class: int) -> str | None:
        if object_class >= self.n_objects:
            return None
        names = [n for n, o in zip(scene.instances(), scene.object_ids()) if o == object_class]
        if not names:
            return None
        hand_xyz = scene.hand_state(hand)[:3]
        return min(names, key=lambda n: float(np.linalg.norm(scene.target_xyz(n) - hand_xyz)))

    @torch.no_grad()
    def _rollouts(self, requests: list[tuple[int, int, list[Candidate]]],
                  state: tuple[dict[str, torch.Tensor], Encoded] | None = None
                  ) -> list[np.ndarray]:  # fmt: skip
        """Predicted hand centres (len(cands), L, 3) in metres per (hand, hand node, candidates).

        The candidates change only the decoder's input (the hand's current pair and its action
        history, as if the candidate had started now), so the scene is encoded once and the
        decoder runs on every candidate of every hand in one batch; bootstrapped windows
        re-encode the predicted history. ``state``: :meth:`_encoded`, computed when not given.
        """
        base, enc = state or self._encoded()
        rows = [(h, node, c) for h, node, cands in requests for c in cands]
        B = len(rows)
        batch = {k: v.expand(B, *v.shape[1:]).clone() for k, v in base.items()}
        now = batch["t"][0]
        for i, (h, _, c) in enumerate(rows):  # <= 2k candidate rows, not frames
            if (c.action, c.object_class) == (int(base["action"][0, h]), int(base["object"][0, h])):
                continue  # the current segment goes on
            # as if executed now (:meth:`executed`): a new segment starts at t, the older ones
            # move up in the n_past history the decoder's queries read
            for key in ("past_action", "past_object", "past_start", "past_mask"):
                batch[key][i, h] = torch.roll(batch[key][i, h], -1)
            batch["past_action"][i, h, -1] = c.action
            batch["past_object"][i, h, -1] = c.object_class
            batch["past_start"][i, h, -1], batch["past_mask"][i, h, -1] = now, True
            batch["action"][i, h], batch["object"][i, h] = c.action, c.object_class
        enc = type(enc)(**{k: v.expand(B, *v.shape[1:]) for k, v in enc.__dict__.items()})
        out = self.model.decoder(enc, batch)
        self.forwards += 1
        nodes = torch.tensor([node for _, node, _ in rows], device=self.device)
        ids = torch.arange(B, device=self.device)
        xyz = self.metres(out["motion"][ids, nodes].double().cpu().numpy())  # (B, P, 3)
        H, P, stride = self.spec.H, self.spec.P, self.spec.stride
        for _ in range(self.cfg.rollout_steps - 1):
            # bootstrap: the predicted window becomes the newest history (positions valid,
            # frame ids advanced by P strides); relations are held at the last observed frame
            pred = out["motion"]  # (B, N, P, 3) standardised
            pos = torch.cat([batch["pos"], pred], dim=2)[:, :, -H:]  # (B, N, H, 3)
            seen = torch.cat(
                [batch["pos_valid"], batch["node_mask"][:, :, None].expand(-1, -1, P)], dim=2
            )[:, :, -H:]  # (B, N, H)
            edges = torch.cat(
                [batch["edges"], batch["edges"][..., -1:].expand(-1, -1, -1, P)], dim=3
            )[..., -H:]  # (B, N, N, H)
            shift = P * stride
            batch |= {
                "pos": pos,
                "pos_valid": seen,
                "edges": edges,
                "t": batch["t"] + shift,
                "hist_frames": batch["hist_frames"] + shift,
                "hist_mask": torch.ones_like(batch["hist_mask"]),
            }
            out = self.model(batch)
            self.forwards += 1
            more = self.metres(out["motion"][ids, nodes].double().cpu().numpy())
            xyz = np.concatenate([xyz, more], axis=1)  # (B, L, 3)
        split = np.cumsum([len(c) for _, _, c in requests])[:-1]
        return np.split(xyz, split)

    def _motion_scores(self, scene: Scene, hand: int, cands: list[Candidate],
                       rollouts: np.ndarray) -> None:  # fmt: skip
        cfg = self.cfg
        state = scene.hand_state(hand)
        for c, roll in zip(cands, rollouts):
            name = ACTIONS[c.action]
            if name not in self.library:
                c.motion_score, c.trajectory = 0.0, None  # missing primitive
                continue
            promp, n_frames = conditioned_promp(
                self.library, scene, hand, name, c.target, cfg.duration_s, cfg.fps
            )
            c.trajectory = primitive_trajectory(promp, n_frames)
            # the rollout covers steps 1..L of the model grid: its phase within the primitive
            z = np.arange(1, len(roll) + 1) * self.spec.stride / n_frames
            keep = z <= 1.0
            if keep.sum() >= 1:
                d = promp.mahalanobis(roll[keep], z[keep], dims=[0, 1, 2], normalize=False,
                                      extra_var=self.sigma**2)  # fmt: skip
                c.motion_score = float(np.exp(-d * d / (2 * keep.sum())))
            jump = float(np.linalg.norm(roll[0] - state[:3]))
            c.motion_score *= float(np.exp(-max(0.0, jump - cfg.jump_tol_m) / cfg.jump_scale_m))
            c.score = c.probability * c.motion_score**cfg.motion_weight

    def _candidates(self, scene: Scene, hand: int, joint: np.ndarray) -> list[Candidate]:
        flat = np.argsort(joint, axis=None)[::-1][: self.cfg.k]
        flat = flat[joint.flat[flat] > 0]
        a, o = np.unravel_index(flat, joint.shape)
        return [Candidate(int(ai), int(oi), self._instance_for(scene, hand, int(oi)),
                          float(joint[ai, oi])) for ai, oi in zip(a, o)]  # fmt: skip

    def _break_idle_deadlock(self, joint: dict[int, np.ndarray]) -> dict[int, np.ndarray]:
        """Zero idle in ``joint`` (hand -> masked (A, O + 1) pairs) where both hands would
        otherwise wait at once (``PlannerConfig.break_idle_deadlock``); a hand with no other
        feasible pair keeps idle. Returns the idle rows it zeroed (hand -> the row as it was),
        for :meth:`query_hands` to give back to a forced hand that turns out unable to act."""
        idle = ACTIONS.index("idle")
        can_act = [h for h in joint if _has_other_pair(joint[h])]
        others_idle = [h for h in (0, 1) if h not in joint and self.history.current(h)[0] == idle]
        if others_idle:
            forced = can_act
        elif len(joint) == 2 and all(self.history.current(h)[0] == idle for h in joint):
            # the one with the lower p(idle) of those that have anything else to do (a hand
            # with nothing left but idle must not take the turn of one that has)
            forced = [min(can_act, key=lambda h: joint[h][idle].sum())] if can_act else []
        else:
            return {}
        zeroed = {}
        for h in forced:
            zeroed[h] = joint[h][idle].copy()
            joint[h][idle] = 0.0
        return zeroed

    def query(self, scene: Scene, hand: int, hand_node: int) -> QueryResult:
        """Choose the next primitive of ``hand`` (see the module docstring)."""
        return self.query_hands(scene, [(hand, hand_node)])[0]

    def query_hands(self, scene: Scene, hands: list[tuple[int, int]]) -> list[QueryResult]:
        """Query several free hands at once, each independently; their candidates share one
        encoder and one decoder forward per (re)query round."""
        state = self._encoded()  # one encoding of the scene for the whole query
        if self.cfg.decide_on == "segment":
            seg = self.segment_probabilities(state)
            joint = {h: self.masked(seg[h], scene.precondition_mask(h)) for h, _ in hands}
        else:
            joint = {h: self.masked(self.pair_probabilities(h), scene.precondition_mask(h))
                     for h, _ in hands}  # fmt: skip
        if self.cfg.exclude_repeat:
            for h in joint:
                if self.history.segments[h]:
                    a, o, _ = self.history.segments[h][-1]
                    joint[h][a, o if o >= 0 else self.n_objects] = 0.0
        forced = self._break_idle_deadlock(joint) if self.cfg.break_idle_deadlock else {}
        res = {h: QueryResult(h, None) for h, _ in hands}
        nodes = dict(hands)
        self._decide(scene, state, nodes, joint, res)
        idle = ACTIONS.index("idle")
        for h, row in forced.items():
            if res[h].decision is not None or len(res[h].rejected) >= self.cfg.max_rejections:
                continue
            # forced off idle, and every other pair failed the feasibility check (an object
            # only the other arm reaches, say) before max_rejections: this hand waits after
            # all, and the other hand, if it chose to wait in this query, must act instead; if
            # it is not in this query it is forced at its next one (this hand is now idle)
            joint[h][:] = 0.0
            joint[h][idle] = row
            res[h].fallback_idle = True
            self._decide(scene, state, {h: nodes[h]}, joint, res)
            o = 1 - h
            d = res[o].decision if o in res else None
            if d is not None and d.action == idle and o not in forced and _has_other_pair(joint[o]):
                kept = d, res[o].candidates
                res[o].decision = None
                joint[o][idle] = 0.0
                self._decide(scene, state, {o: nodes[o]}, joint, res)
                if res[o].decision is None:  # it cannot act either: both wait, as it chose
                    res[o].decision, res[o].candidates = kept
        for r in res.values():
            r.failed = r.decision is None
        return [res[h] for h, _ in hands]

    def _decide(self, scene: Scene, state: tuple[dict[str, torch.Tensor], Encoded],
                open_: dict[int, int], joint: dict[int, np.ndarray],
                res: dict[int, QueryResult]) -> None:  # fmt: skip
        """Score and check the candidates of the hands in ``open_`` (hand -> hand node) until
        each has a feasible decision, runs out of candidates, or ``max_rejections`` rounds
        pass; decisions and rejections go into ``res``, rejected pairs are zeroed in ``joint``."""
        open_ = dict(open_)
        for _ in range(self.cfg.max_rejections):
            requests = [(h, node, self._candidates(scene, h, joint[h]))
                        for h, node in open_.items()]  # fmt: skip
            for h, _, cands in requests:
                if not cands:
                    del open_[h]
            requests = [r for r in requests if r[2]]
            if not requests:
                break
            scored = []
            for (h, _, cands), roll in zip(requests, self._rollouts(requests, state)):
                self._motion_scores(scene, h, cands, roll)
                res[h].candidates = cands
                scored.append((h, max(cands, key=lambda c: c.score)))
            for h, best in sorted(scored, key=lambda hb: -hb[1].score):
                taken = {r.decision.target for r in res.values() if r.decision is not None}
                if best.target is not None and best.target in taken:
                    # both hands chose one instance: the better-scored keeps it, the other is
                    # requeried without it (a conflict of this query, not an infeasibility)
                    res[h].conflicts.append(best)
                    joint[h][best.action, best.object_class] = 0.0
                    continue
                if best.trajectory is None:
                    ok, why = False, "missing primitive"
                else:
                    ok, why = scene.feasible(h, ACTIONS[best.action], best.target, best.trajectory)
                if ok:
                    res[h].decision = best
                    del open_[h]
                else:
                    res[h].rejected.append((best, why))
                    joint[h][best.action, best.object_class] = 0.0  # requery without it
            if not open_:
                break
