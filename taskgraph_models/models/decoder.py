"""The shared multi-stage decoder (section IV-C), identical behind every encoder.

1. stage 1: MLP([a_t; o_t; mean_H g_u]) -> a_{t+1}, o_{t+1}
2. stage 2: MLP([predicted a_{t+1}, o_{t+1}; mean_H g_u]) -> a_F, o_F
3. per hand the query ``[n_past history pairs | next | future]`` is embedded linearly and
   rotated (RoPE) at the pairs' start frames; both hands are concatenated feature-wise and
   merged into Q^A (B, n_past + 2, D). P learned horizon slots, rotated at frames t + pS, are
   appended; the decoders' outputs at the slots are the P prediction steps.
4. the action-object decoder attends to g_u (B, H, D) -> a_{t+1:t+P}, o_{t+1:t+P};
   the motion decoder attends to h_v (B, N * H, D); each slot output is combined with every
   object's current embedding h_v[:, :, -1] into its xyz at that step (B, N, P, 3), a
   displacement from the object's current position where ``motion_residual``.

Where the paper is silent (``DecoderConfig``): the later stages read the earlier predictions
with the gradient stopped (``detach_stages``), and a learned gain on the current pair is added
to the a_{t+1}, o_{t+1} and horizon logits (``copy_skip``), so that repeating the current
action, the strongest trivial predictor, is one parameter away; and a copy gate (``copy_gate``)
mixes the current object o_t into every object prediction (o_{t+1}, o_F, each horizon step) with
an input-dependent probability, as a pointer-generator network copies a source token. With
``timing_prior`` the timing floor's rule (the current pair until the fit takes' durations say
it has ended, then its successor) is added to the horizon logits with a learnt gain per step.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from bimacs_pipeline.graphs.config import WindowSpec
from taskgraph_models.models.attention import TransformerDecoder
from taskgraph_models.models.base import Encoded
from taskgraph_models.models.configuration import DecoderConfig, VocabSizes
from taskgraph_models.models.features import one_hot, pool_time
from taskgraph_models.models.mlp import MLP, ConcatLinear, alpha
from taskgraph_models.models.rope import RotaryEmbedding
from taskgraph_models.models.timing import elapsed_frames, ended_probability


def copy_mixture(logits: Tensor, gate: Tensor, current: Tensor) -> Tensor:
    """The pointer-generator mixture: log(g * onehot(o_t) + (1 - g) * softmax(logits)) with
    g = sigmoid(gate), as log-probabilities (what the losses and metrics read as logits: their
    softmax is the mixture itself). ``logits`` (..., O1), ``gate`` (...), ``current`` the one-hot
    current object (..., O1), broadcasting against ``logits``; all zeros where the hand has no
    label, and there g is 0, so the classifier alone predicts."""
    has = current.sum(-1) > 0  # (...)
    gate = torch.where(has, gate, torch.full_like(gate, -torch.inf))
    gen = logits.log_softmax(-1) + nn.functional.logsigmoid(-gate)[..., None]  # (..., O1)
    cp = nn.functional.logsigmoid(gate)[..., None].expand_as(gen)  # (..., O1)
    return torch.where(current > 0, torch.logaddexp(gen, cp), gen)


class MultiStageDecoder(nn.Module):
    def __init__(self, cfg: DecoderConfig, vocab: VocabSizes, window: WindowSpec,
                 d_model: int = 64, rope_base: float = 10000.0) -> None:  # fmt: skip
        super().__init__()
        self.cfg, self.P, self.stride = cfg, window.P, window.stride
        A, O1, D, hid = vocab.n_actions, vocab.n_object_classes, d_model, cfg.mlp_hidden
        self.A, self.O1 = A, O1
        d_pairs = 2 * (A + O1)  # both hands' one-hot (or probability) action and object
        self.next_action = MLP(d_pairs + D, hid, 2 * A)
        self.next_object = MLP(d_pairs + D, hid, 2 * O1)
        self.future_action = MLP(d_pairs + D, hid, 2 * A)
        self.future_object = MLP(d_pairs + D, hid, 2 * O1)
        self.pair_embed = nn.Linear(A + O1, D)  # one hand's pair -> embedding (shared by hands)
        self.hand_merge = ConcatLinear([D, D], D)  # [left; right] -> Q^A
        self.slots = nn.Parameter(torch.randn(self.P, D) * 0.02)  # horizon steps 1..P
        self.rope = RotaryEmbedding(D, rope_base)
        args = (D, cfg.n_layers, cfg.n_heads, cfg.d_ff, cfg.dropout)
        self.action_decoder = TransformerDecoder(*args)
        self.motion_decoder = TransformerDecoder(*args)
        self.horizon_action = MLP(D, hid, 2 * A)
        self.horizon_object = MLP(D, hid, 2 * O1)
        self.motion_mix = ConcatLinear([D, D], cfg.motion_hidden)  # [slot out; h_v] per object
        self.motion_out = nn.Linear(cfg.motion_hidden, 3)
        self.stage_dropout = nn.Dropout(cfg.stage_dropout)  # on g_bar before stages 1 and 2
        if cfg.copy_skip:  # logit gains on the current pair: a_{t+1}, o_{t+1}, then P steps each
            self.copy_gain = nn.Parameter(torch.full((2, 1 + self.P), cfg.copy_init))
        if cfg.copy_gate:  # per hand, the logit of copying o_t: o_{t+1}, o_F, each horizon step
            self.next_gate = MLP(d_pairs + D, hid, 2)
            self.future_gate = MLP(d_pairs + D, hid, 2)
            self.horizon_gate = MLP(D, hid, 2)
        if cfg.successor_prior:  # a_F logits per current (a_t, o_t class); set by the trainer
            self.successor_logits = nn.Parameter(torch.zeros(A, O1, A))
        if cfg.timing_prior:  # the fit takes' durations and successors; set by the trainer
            self.register_buffer("timing_survival", torch.zeros(A, cfg.timing_frames + 2))
            self.register_buffer("timing_successor", torch.full((A, O1, 2), -1))
            self.timing_gain = nn.Parameter(torch.full((2, self.P), cfg.copy_init))

    @torch.no_grad()
    def init_successor_prior(self, log_prior: Tensor) -> None:
        """Start the successor table at ``log_prior`` (A, O1, A): log p(a_F | a_t, o_t) in the
        fit takes (``training.floors.successor_log_prior``)."""
        if not self.cfg.successor_prior:
            raise ValueError("this decoder has no successor prior (DecoderConfig.successor_prior)")
        if log_prior.shape != self.successor_logits.shape:
            raise ValueError(
                f"successor prior of shape {tuple(log_prior.shape)}, the decoder's vocabulary "
                f"needs {tuple(self.successor_logits.shape)}"
            )
        self.successor_logits.copy_(log_prior)

    @torch.no_grad()
    def init_timing_prior(self, survival: Tensor, successors: Tensor) -> None:
        """Set the timing prior's tables from the fit takes: ``survival`` (A, D + 2) segments
        of each action lasting more than d frames (``training.floors.duration_survival``; cut
        or padded to ``timing_frames``), ``successors`` (A, O1, 2) the successor pair of each
        current pair, -1 where none (``training.floors.successor_table``)."""
        if not self.cfg.timing_prior:
            raise ValueError("this decoder has no timing prior (DecoderConfig.timing_prior)")
        A, O1, width = self.A, self.O1, self.timing_survival.shape[1]
        if survival.shape[0] != A or successors.shape != (A, O1, 2):
            raise ValueError(
                f"timing prior tables of shapes {tuple(survival.shape)} and "
                f"{tuple(successors.shape)}; the decoder's vocabulary needs ({A}, D) and "
                f"({A}, {O1}, 2)"
            )
        table = torch.zeros(A, width)
        n = min(width - 1, survival.shape[1])  # the last column stays 0: older has ended
        table[:, :n] = torch.as_tensor(survival[:, :n], dtype=table.dtype)
        self.timing_survival.copy_(table)
        self.timing_successor.copy_(torch.as_tensor(successors))

    def timing(self, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        """The timing prior per hand and step: (B, 2, P, A) and (B, 2, P, O1), (1 - p_k) on the
        current pair and p_k on its successor; zeros for an unlabelled hand."""
        a, o = batch["action"], batch["object"]  # (B, 2)
        ac, oc = a.clamp_min(0), o.clamp_min(0)
        succ = self.timing_successor[ac, oc]  # (B, 2, 2)
        ok = (a >= 0) & (succ[..., 0] >= 0)
        ahead = torch.arange(1, self.P + 1, device=a.device) * self.stride  # (P,) frames
        p = ended_probability(self.timing_survival, ac, elapsed_frames(batch), ahead)
        p = (p * ok[..., None])[..., None]  # (B, 2, P, 1)
        cur_a, cur_o = one_hot(a, self.A)[:, :, None], one_hot(o, self.O1)[:, :, None]
        suc_a, suc_o = one_hot(succ[..., 0], self.A), one_hot(succ[..., 1], self.O1)  # (B, 2, C)
        pa = (1 - p) * cur_a + p * suc_a[:, :, None]  # (B, 2, P, A)
        po = (1 - p) * cur_o + p * suc_o[:, :, None]  # (B, 2, P, O1)
        return pa, po

    def _pair(self, a: Tensor, o: Tensor, gt_a: Tensor | None, gt_o: Tensor | None) -> Tensor:
        """Stage-1/2 logits (B, 2, A), (B, 2, O1) -> what the next stage sees (B, 2, A + O1)."""
        if self.cfg.detach_stages:
            a, o = a.detach(), o.detach()  # each classifier learns from its own objective only
        if self.cfg.stage2_input == "softmax":
            pa, po = a.softmax(-1), o.softmax(-1)
        else:
            pa, po = one_hot(a.argmax(-1), self.A), one_hot(o.argmax(-1), self.O1)
        if self.training and self.cfg.teacher_forcing and gt_a is not None and gt_o is not None:
            pa = torch.where((gt_a >= 0)[..., None], one_hot(gt_a, self.A), pa)
            po = torch.where((gt_o >= 0)[..., None], one_hot(gt_o, self.O1), po)
        return torch.cat([pa, po], dim=-1)

    def forward(self, enc: Encoded, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        if "horizon_mask" in batch and batch["horizon_mask"].shape[1] != self.P:
            raise ValueError(f"batch horizon {batch['horizon_mask'].shape[1]} != P {self.P}")
        out, nxt, fut = self.stages(pool_time(enc.g_u, enc.hist_mask), batch)
        q, q_mask = self.queries(nxt, fut, batch)
        motion = {"motion": self.motion(q, q_mask, enc, batch)}
        return out | self.horizon(q, q_mask, enc, batch) | motion

    def segment_logits(self, enc: Encoded, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        """Stages 1 and 2 alone (``next_*``, ``future_*`` logits, as :meth:`forward` gives
        them): what a caller that needs no horizon and no motion runs (the planner's segment
        decision), without the two attention decoders."""
        return self.stages(pool_time(enc.g_u, enc.hist_mask), batch)[0]

    def stages(
        self, g_bar: Tensor, batch: dict[str, Tensor]
    ) -> tuple[dict[str, Tensor], Tensor, Tensor]:
        """Stages 1 and 2 from ``g_bar`` (B, D): their logits, and the next and future pairs
        as the queries see them (B, 2, A + O1)."""
        A, O1, B = self.A, self.O1, g_bar.shape[0]
        g_bar = self.stage_dropout(g_bar)
        if self.training and self.cfg.scene_drop > 0:
            keep = torch.rand(B, 1, device=g_bar.device) >= self.cfg.scene_drop  # (B, 1)
            g_bar = g_bar * keep.to(g_bar.dtype)
        cur = torch.cat([one_hot(batch["action"], A), one_hot(batch["object"], O1)], -1)
        x1 = torch.cat([cur.flatten(1), g_bar], -1)  # (B, 2 (A + O1) + D)
        next_a = self.next_action(x1).view(B, 2, A)  # (B, 2 A) -> (B, 2, A)
        next_o = self.next_object(x1).view(B, 2, O1)  # (B, 2, O1)
        if self.cfg.copy_skip:
            next_a = next_a + self.copy_gain[0, 0] * cur[..., :A]
            next_o = next_o + self.copy_gain[1, 0] * cur[..., A:]
        if self.cfg.copy_gate:
            next_o = copy_mixture(next_o, self.next_gate(x1), cur[..., A:])  # (B, 2, O1)
        nxt = self._pair(next_a, next_o, batch.get("next_action"), batch.get("next_object"))
        x2 = torch.cat([nxt.flatten(1), g_bar], -1)  # (B, 2 (A + O1) + D)
        fut_a = self.future_action(x2).view(B, 2, A)  # (B, 2, A)
        if self.cfg.successor_prior:
            a, o = batch["action"], batch["object"]  # (B, 2) current pair; -1: unlabelled
            prior = self.successor_logits[a.clamp_min(0), o.clamp_min(0)]  # (B, 2, A)
            fut_a = fut_a + prior * (a >= 0)[..., None].to(prior.dtype)
        fut_o = self.future_object(x2).view(B, 2, O1)  # (B, 2, O1)
        if self.cfg.copy_gate:
            fut_o = copy_mixture(fut_o, self.future_gate(x2), cur[..., A:])  # (B, 2, O1)
        fut = self._pair(fut_a, fut_o, batch.get("future_action"), batch.get("future_object"))
        out = {"next_action": next_a, "next_object": next_o,
               "future_action": fut_a, "future_object": fut_o}  # fmt: skip
        return out, nxt, fut

    def queries(self, nxt: Tensor, fut: Tensor, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        """``[Q^A | slots]`` (B, L0 + P, D) with L0 = n_past + 2, and its key mask (B, L0 + P)."""
        A, O1 = self.A, self.O1
        pm = batch["past_mask"]  # (B, 2, n_past)
        B = pm.shape[0]
        hist = torch.cat([one_hot(batch["past_action"], A), one_hot(batch["past_object"], O1)], -1)
        tokens = torch.cat([hist, nxt[:, :, None], fut[:, :, None]], dim=2)  # (B, 2, L0, A + O1)
        valid = torch.cat([pm, pm.new_ones(B, 2, 2)], dim=2)  # (B, 2, L0)
        t = batch["t"].long()[:, None, None]  # (B, 1, 1)
        start = torch.where(pm, batch["past_start"].long() - t, 0)  # (B, 2, n_past) relative
        ahead = torch.tensor([1, 2], device=t.device).expand(B, 2, 2) * self.stride  # next, fut
        pos = torch.cat([start, ahead], dim=2)  # (B, 2, L0)
        emb = self.rope(self.pair_embed(tokens), pos) * valid[..., None]  # (B, 2, L0, D)
        q_a = self.hand_merge(emb[:, 0], emb[:, 1])  # (B, L0, D) = Q^A
        steps = torch.arange(1, self.P + 1, device=t.device) * self.stride  # (P,)
        slots = self.rope(self.slots, steps).expand(B, -1, -1)  # (B, P, D)
        q = torch.cat([q_a, slots], dim=1)  # (B, L0 + P, D)
        return q, torch.cat([valid.any(1), valid.new_ones(B, self.P)], dim=1)  # (B, L0 + P)

    def horizon(
        self, q: Tensor, q_mask: Tensor, enc: Encoded, batch: dict[str, Tensor]
    ) -> dict[str, Tensor]:
        """The action-object decoder attends to g_u (B, H, D); its slot outputs are the steps."""
        B, P = q.shape[0], self.P
        out = self.action_decoder(q, enc.g_u, q_mask, enc.hist_mask)[:, -P:]  # (B, P, D)
        act = self.horizon_action(out).view(B, P, 2, self.A).transpose(1, 2)  # (B, 2, P, A)
        obj = self.horizon_object(out).view(B, P, 2, self.O1).transpose(1, 2)  # (B, 2, P, O1)
        cur_o = one_hot(batch["object"], self.O1)[:, :, None]  # (B, 2, 1, O1)
        if self.cfg.copy_skip:
            g = self.copy_gain[:, 1:, None]  # (2, P, 1): per step
            act = act + g[0] * one_hot(batch["action"], self.A)[:, :, None]  # (B, 2, 1, A)
            obj = obj + g[1] * cur_o
        if self.cfg.timing_prior:
            pa, po = self.timing(batch)  # (B, 2, P, A), (B, 2, P, O1)
            g = self.timing_gain[:, :, None]  # (2, P, 1): per step
            act = act + g[0] * pa.to(act.dtype)
            obj = obj + g[1] * po.to(obj.dtype)
        if self.cfg.copy_gate:
            gate = self.horizon_gate(out).transpose(1, 2)  # (B, P, 2) -> (B, 2, P)
            obj = copy_mixture(obj, gate, cur_o)
        return {"horizon_action": act, "horizon_object": obj}

    def motion(self, q: Tensor, q_mask: Tensor, enc: Encoded, batch: dict[str, Tensor]) -> Tensor:
        """The motion decoder attends to h_v (B, N * H, D); each slot output is combined with
        every object's current h_v into its xyz (B, N, P, 3), zero for padding nodes."""
        B, N, H, D = enc.h_v.shape
        mem = enc.h_v.reshape(B, N * H, D)  # (B, N * H, D)
        mem_mask = enc.node_mask[:, :, None] & enc.hist_mask[:, None, :]  # (B, N, H)
        mem_mask = mem_mask.reshape(B, N * H)  # (B, N * H)
        out = self.motion_decoder(q, mem, q_mask, mem_mask)[:, -self.P :]  # (B, P, D)
        h_now = enc.h_v[:, :, -1]  # (B, N, D) at the current frame
        mix = alpha(self.motion_mix(out[:, None], h_now[:, :, None]))  # (B, N, P, hidden)
        xyz = self.motion_out(mix)  # (B, N, P, 3)
        if self.cfg.motion_residual:
            xyz = xyz + batch["pos"][:, :, -1, None].to(xyz.dtype)  # (B, N, 1, 3) current xyz
        return xyz * enc.node_mask[:, :, None, None].to(xyz.dtype)
