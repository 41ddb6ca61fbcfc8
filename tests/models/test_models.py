"""The model zoo: every registered model through the same checks, plus the building blocks."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
import torch
from torch import Tensor
from torch.nn import functional as F

from taskgraph_models.models import (
    MODELS,
    OUTPUT_SHAPES,
    VocabSizes,
    build_model,
    count_parameters,
    make_config,
    parameter_table,
)
from taskgraph_models.models.attention import MultiHeadAttention
from taskgraph_models.models.decoder import copy_mixture
from taskgraph_models.models.mlp import ConcatLinear
from taskgraph_models.models.rope import RotaryEmbedding
from tests._batches import random_batch

NAMES = list(MODELS)
V = VocabSizes()
CLASS_KEYS = ("next_action", "next_object", "future_action", "future_object",
              "horizon_action", "horizon_object")  # fmt: skip
SMALL = {"B": 4, "N": 5, "H": 6, "P": 5, "n_past": 8}  # the overfit batch


@pytest.fixture(autouse=True, scope="module")
def _one_thread() -> Iterator[None]:
    """Small tensors: one intra-op thread is as fast, and pytest-xdist workers sharing two
    cores do not oversubscribe them (2 workers x 2 OpenMP threads ran the file 8x slower)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def small_model(name: str, **decoder: object) -> torch.nn.Module:
    torch.manual_seed(0)
    window = {"H": SMALL["H"], "P": SMALL["P"], "n_past": SMALL["n_past"]}
    return build_model(name, window=window, decoder=decoder)


def loss_fn(out: dict[str, Tensor], b: dict[str, Tensor]) -> Tensor:
    """Sum of the six cross-entropies (-1 ignored) and the masked motion MSE."""
    ce = sum(
        F.cross_entropy(out[k].flatten(0, -2), b[k].flatten(), ignore_index=-1) for k in CLASS_KEYS
    )
    m = b["motion_mask"][..., None].float()  # (B, N, P, 1)
    mse = ((out["motion"] - b["motion"]) ** 2 * m).sum() / (3 * m.sum())
    return ce + mse


def test_registry_names() -> None:
    assert NAMES == ["mpnn", "dreher", "lagamtzis", "transformer", "decoder_only"]
    with pytest.raises(KeyError, match="unknown model"):
        build_model("gcn")
    with pytest.raises(TypeError, match="unknown config fields"):
        build_model("mpnn", n_layers=3)


@pytest.mark.parametrize("name", NAMES)
def test_forward_shapes(name: str) -> None:
    b = random_batch()
    B, N = b["node_mask"].shape
    P = b["horizon_mask"].shape[1]
    out = build_model(name)(b)
    A, O1 = V.n_actions, V.n_object_classes
    expect = {
        "next_action": (B, 2, A), "next_object": (B, 2, O1),
        "future_action": (B, 2, A), "future_object": (B, 2, O1),
        "horizon_action": (B, 2, P, A), "horizon_object": (B, 2, P, O1), "motion": (B, N, P, 3),
    }  # fmt: skip
    assert set(out) == set(OUTPUT_SHAPES) == set(expect)
    for k, shape in expect.items():
        assert out[k].shape == shape, k
        assert out[k].dtype == torch.float32 and torch.isfinite(out[k]).all(), k


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("priors", [False, True])
def test_segment_logits_are_the_forward_stages(name: str, priors: bool) -> None:
    """The planner's shortcut (stages 1 and 2 without the attention decoders) gives the full
    forward's next and future logits exactly, with or without the decoder's priors."""
    b = random_batch()
    over = {"decoder": {"successor_prior": True, "timing_prior": True}} if priors else {}
    model = build_model(name, config=make_config(name, **over)).eval()
    if priors:
        A, O1 = V.n_actions, V.n_object_classes
        g = torch.Generator().manual_seed(0)
        model.decoder.init_successor_prior(torch.randn(A, O1, A, generator=g))
    with torch.no_grad():
        full = model(b)
        seg = model.decoder.segment_logits(model.encode(b), b)
    assert set(seg) == {"next_action", "next_object", "future_action", "future_object"}
    for k, v in seg.items():
        assert torch.equal(v, full[k]), k


@pytest.mark.parametrize("name", NAMES)
def test_backward_gives_finite_gradients_to_every_parameter(name: str) -> None:
    model = build_model(name)
    b = random_batch()
    loss_fn(model(b), b).backward()
    for k, p in model.named_parameters():
        assert p.grad is not None, f"{k} gets no gradient"
        assert torch.isfinite(p.grad).all(), k
        assert p.grad.abs().sum() > 0, f"{k} gets a zero gradient"


def _insert_padding_node(b: dict[str, Tensor], at: int) -> dict[str, Tensor]:
    """The same batch with one more padding node at index ``at``, full of junk features."""
    g = torch.Generator().manual_seed(7)
    out = dict(b)
    B, N, H = b["pos_valid"].shape

    def ins(x: Tensor, dim: int, fill: Tensor) -> Tensor:
        return torch.cat([x.narrow(dim, 0, at), fill, x.narrow(dim, at, N - at)], dim)

    out["node_object"] = ins(b["node_object"], 1, torch.full((B, 1), -1))
    out["node_mask"] = ins(b["node_mask"], 1, torch.zeros(B, 1, dtype=torch.bool))
    out["pos"] = ins(b["pos"], 1, torch.randn(B, 1, H, 3, generator=g))
    out["pos_valid"] = ins(b["pos_valid"], 1, torch.ones(B, 1, H, dtype=torch.bool))
    junk = torch.randint(0, 2**16, (B, N + 1, N + 1, H), generator=g, dtype=torch.int32)
    e = ins(b["edges"], 1, junk[:, :1, :N])  # (B, N + 1, N, H)
    out["edges"] = ins(e, 2, junk[:, :, :1])  # (B, N + 1, N + 1, H)
    P = b["motion"].shape[2]
    out["motion"] = ins(b["motion"], 1, torch.randn(B, 1, P, 3, generator=g))
    out["motion_mask"] = ins(b["motion_mask"], 1, torch.zeros(B, 1, P, dtype=torch.bool))
    return out


@pytest.mark.parametrize("name", NAMES)
def test_padding_nodes_and_node_order_do_not_change_outputs(name: str) -> None:
    model = build_model(name).eval()
    b = random_batch()
    with torch.no_grad():
        ref = model(b)
        padded = model(_insert_padding_node(b, at=2))
        perm = torch.tensor([3, 0, 6, 1, 5, 2, 4])  # sample 0 has no padding: all 7 nodes real
        keys = ("node_object", "node_mask", "pos", "pos_valid", "motion", "motion_mask")
        bp = {k: (v[:, perm] if k in keys else v) for k, v in b.items()}
        bp["edges"] = b["edges"][:, perm][:, :, perm]
        permuted = model(bp)
    for k in CLASS_KEYS:
        torch.testing.assert_close(padded[k], ref[k], atol=1e-5, rtol=1e-5, msg=k)
        torch.testing.assert_close(permuted[k], ref[k], atol=1e-5, rtol=1e-5, msg=k)
    keep = torch.tensor([0, 1, 3, 4, 5, 6, 7])  # the original nodes among the padded ones
    real = b["node_mask"][..., None, None]  # (B, N, 1, 1)
    torch.testing.assert_close(padded["motion"][:, keep] * real, ref["motion"] * real, atol=1e-5,
                               rtol=1e-5)  # fmt: skip
    torch.testing.assert_close(permuted["motion"], ref["motion"][:, perm], atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("name", NAMES)
def test_invalid_history_steps_do_not_leak(name: str) -> None:
    model = build_model(name).eval()
    b = random_batch()
    junk = dict(b)
    dead = ~b["hist_mask"]  # (B, H); sample 1 has six invalid steps
    assert dead.any()
    g = torch.Generator().manual_seed(3)
    junk["pos"] = torch.where(dead[:, None, :, None], torch.randn(b["pos"].shape, generator=g),
                              b["pos"])  # fmt: skip
    junk["pos_valid"] = b["pos_valid"] | dead[:, None]
    junk["edges"] = torch.where(dead[:, None, None], 2**15 - 1, b["edges"])
    with torch.no_grad():
        ref, out = model(b), model(junk)
    for k in ref:
        torch.testing.assert_close(out[k], ref[k], atol=1e-5, rtol=1e-5, msg=k)


@pytest.mark.parametrize("name", NAMES)
def test_parameter_count_matches_the_paper(name: str) -> None:
    n = count_parameters(build_model(name))["total"]
    paper = MODELS[name].paper_parameters
    assert abs(n / paper - 1) < 0.10, f"{name}: {n} parameters vs the paper's {paper}"


@pytest.mark.parametrize("name", NAMES)
def test_config_round_trips_through_a_dict(name: str) -> None:
    cfg = make_config(name, decoder={"teacher_forcing": True})
    assert type(cfg).from_dict(cfg.to_dict()) == cfg
    assert build_model(name, config=cfg).config is cfg


def test_parameter_table() -> None:
    rows = parameter_table()
    assert [r["name"] for r in rows] == NAMES
    for r in rows:
        assert r["parameters"] == r["encoder"] + r["decoder"] and r["encodes"]
        assert abs(r["difference"]) < 0.10


@pytest.mark.parametrize("name", NAMES)
def test_overfits_one_small_batch(name: str) -> None:
    b = random_batch(**SMALL, seed=1)
    model = small_model(name)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(120):
        loss = loss_fn(model(b), b)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    best = min(losses[-10:])  # AdamW on 4 samples spikes now and then
    assert best < losses[0] / 10, f"{name}: {losses[0]:.3f} -> {best:.3f}"


@pytest.mark.parametrize("name", NAMES)
def test_frozen_encoder_changes_only_the_decoder(name: str) -> None:
    model = small_model(name)
    model.freeze_encoder()
    assert all(not p.requires_grad for p in model.encoder_parameters())
    assert all(p.requires_grad for p in model.decoder_parameters())
    model.train()
    assert not model.encoder.training and model.decoder.training
    enc0 = [p.detach().clone() for p in model.encoder_parameters()]
    dec0 = [p.detach().clone() for p in model.decoder_parameters()]
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-3)
    b = random_batch(**SMALL)
    loss_fn(model(b), b).backward()
    opt.step()
    assert all(torch.equal(a, p) for a, p in zip(enc0, model.encoder_parameters()))
    assert all(not torch.equal(a, p) for a, p in zip(dec0, model.decoder_parameters()))


def test_teacher_forcing_feeds_the_ground_truth_in_training_only() -> None:
    b = random_batch(**SMALL)
    other = dict(b, next_action=(b["next_action"] + 1) % V.n_actions)
    model = small_model("decoder_only", teacher_forcing=True)
    with torch.no_grad():
        train_diff = model.train()(b)["future_action"] - model(other)["future_action"]
        eval_diff = model.eval()(b)["future_action"] - model(other)["future_action"]
    assert train_diff.abs().max() > 1e-4 and eval_diff.abs().max() == 0


def test_argmax_stage_input() -> None:
    b = random_batch(**SMALL)
    out = small_model("decoder_only", stage2_input="argmax")(b)
    assert torch.isfinite(out["future_action"]).all()


def test_attention_with_fully_masked_rows_is_finite_and_zero() -> None:
    attn = MultiHeadAttention(16, 4)
    x = torch.randn(2, 5, 16, requires_grad=True)
    mask = torch.ones(2, 5, dtype=torch.bool)
    mask[1] = False  # sample 1 sees no key at all
    y = attn(x, x, mask)
    assert torch.isfinite(y).all()
    torch.testing.assert_close(y[1], attn.out.bias.expand(5, 16))
    y.sum().backward()
    assert x.grad is not None and torch.isfinite(x.grad).all()


def test_rope_is_a_rotation_with_relative_dot_products() -> None:
    rope = RotaryEmbedding(8)
    x, y = torch.randn(8), torch.randn(8)
    torch.testing.assert_close(rope(x, torch.tensor(0)), x)
    torch.testing.assert_close(rope(x, torch.tensor(-37)).norm(), x.norm())
    d1 = rope(x, torch.tensor(5)) @ rope(y, torch.tensor(2))
    d2 = rope(x, torch.tensor(-90)) @ rope(y, torch.tensor(-93))
    torch.testing.assert_close(d1, d2, atol=1e-4, rtol=1e-4)


def test_concat_linear_equals_linear_on_the_concatenation() -> None:
    lin = ConcatLinear([3, 5], 4)
    a, c = torch.randn(2, 1, 3), torch.randn(1, 6, 5)
    ref = torch.cat([a.expand(2, 6, 3), c.expand(2, 6, 5)], -1) @ lin.weight.T + lin.bias
    torch.testing.assert_close(lin(a, c), ref)



def test_copy_mixture_is_the_pointer_generator_distribution() -> None:
    g = torch.Generator().manual_seed(0)
    logits, gate = torch.randn(5, 2, 7, generator=g), torch.randn(5, 2, generator=g)
    current = F.one_hot(torch.randint(0, 7, (5, 2), generator=g), 7).float()
    current[4, 1] = 0  # an unlabelled hand: the classifier alone
    p = copy_mixture(logits, gate, current).exp()
    has = current.sum(-1, keepdim=True)  # (5, 2, 1)
    g_ = torch.sigmoid(gate)[..., None] * has
    torch.testing.assert_close(p, g_ * current + (1 - g_) * logits.softmax(-1))
    torch.testing.assert_close(p.sum(-1), torch.ones(5, 2))
    torch.testing.assert_close(p[4, 1], logits[4, 1].softmax(-1))


def test_copy_gate_predicts_a_current_object_its_classifier_learnt_down() -> None:
    """An object class absent from the training takes gets its classifier logits learnt down;
    with the gate open the model still predicts it as the current object, without the gate
    (or with the gate shut) it never does."""
    b = random_batch(**SMALL, seed=2)
    c = 5  # the class the classifiers have learnt never to predict
    b["object"] = torch.where(b["action"] >= 0, c, b["object"])
    keys = ("next_object", "future_object", "horizon_object")

    def predictions(gate: bool, bias: float) -> dict[str, Tensor]:
        model = small_model("decoder_only", copy_gate=gate, copy_skip=False).eval()
        dec = model.decoder
        with torch.no_grad():
            for head in (dec.next_object, dec.future_object, dec.horizon_object):
                head[-1].bias.view(2, V.n_object_classes)[:, c] = -30.0  # (2 O1,) per hand
            if gate:
                for head in (dec.next_gate, dec.future_gate, dec.horizon_gate):
                    head[-1].bias.fill_(bias)
            out = model(b)
        return {k: out[k].argmax(-1) for k in keys}

    labelled = b["action"] >= 0  # (B, 2)
    for k, pred in predictions(True, 10.0).items():
        mask = labelled if pred.dim() == 2 else labelled[:, :, None].expand_as(pred)
        assert (pred[mask] == c).all(), k
    for preds in (predictions(False, 0.0), predictions(True, -30.0)):
        assert all((p != c).all() for p in preds.values())
