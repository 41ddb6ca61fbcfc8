"""Configuration dataclasses, one per model (lerobot style).

Every default reproduces the paper (section V-A: H = S = P = 10, d_MP = 64, 2-layer Leaky-ReLU
MLP classifiers, 2-layer transformer decoders with 4 heads, n_past = 20; MPNN: K = 3 with 2
temporal attention heads; Dreher: one shared block for 10 iterations; Lagamtzis: 20 RGCN
blocks; Transformer: 8 layers with 16 heads). Where the paper is silent the default is marked
``# silent:`` and the free widths were tuned so that the parameter counts match the paper's
(docs/models.md lists the counts).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Annotated, Any, Literal, Self

from pydantic import AfterValidator, Field

from bimacs_pipeline.config_io import from_dict, to_dict
from bimacs_pipeline.graphs.config import MAX_WINDOW, WindowSpec
from bimacs_pipeline.vocab import ACTIONS, OBJECTS, RELATIONS, TASKS, Vocabulary

#: Bounds of every size a config carries. They are checked where a config is read from a file
#: (``taskgraph_models.bundle_schema``: a bundle's ``config.json`` is validated against these
#: annotations before anything is allocated) and are far above any trained model: the paper's
#: models have d_MP = 64, at most 20 blocks, 16 heads, H = P = 10 and n_past = 20.
MAX_WIDTH = 4096  # d_mp and every hidden width
MAX_DEPTH = 256  # blocks, layers, iterations (one module each: bounded construction time)
MAX_HEADS = 256
MAX_CLASSES = 10_000  # entries of one vocabulary

Width = Annotated[int, Field(ge=1, le=MAX_WIDTH)]
Depth = Annotated[int, Field(ge=1, le=MAX_DEPTH)]
Heads = Annotated[int, Field(ge=1, le=MAX_HEADS)]
Classes = Annotated[int, Field(ge=1, le=MAX_CLASSES)]
Rate = Annotated[float, Field(ge=0.0, lt=1.0)]  # dropout


def _window_within_bounds(w: WindowSpec) -> WindowSpec:
    """The pipeline's :class:`WindowSpec` checks its own bounds (1..``MAX_WINDOW``) when built;
    this re-checks a window pydantic assembled from a file."""
    if big := {k: v for k, v in to_dict(w).items() if v > MAX_WINDOW}:
        raise ValueError(f"window sizes must be at most {MAX_WINDOW}, got {big}")
    return w


Window = Annotated[WindowSpec, AfterValidator(_window_within_bounds)]


@dataclass(frozen=True)
class VocabSizes:
    """Class counts. Object targets have ``n_objects + 1`` classes (the last is "no object")."""

    n_actions: Classes = len(ACTIONS)  # noqa: RUF009 (an int of a constant tuple)
    n_objects: Classes = len(OBJECTS)  # noqa: RUF009
    n_relations: Classes = len(RELATIONS)  # noqa: RUF009
    n_tasks: Classes = len(TASKS)  # noqa: RUF009

    @property
    def n_object_classes(self) -> int:
        return self.n_objects + 1

    @classmethod
    def from_vocabulary(cls, vocab: Vocabulary) -> VocabSizes:
        return cls(len(vocab.actions), len(vocab.objects), len(vocab.relations), len(vocab.tasks))


@dataclass(frozen=True)
class DecoderConfig:
    """The shared multi-stage decoder (section IV-C), identical for every encoder. Its width
    is the model's ``d_mp``, its RoPE base the model's ``rope_base``, its P horizon slots and
    their RoPE positions (``stride`` apart) the model's ``window``."""

    n_layers: Depth = 2
    n_heads: Heads = 4
    d_ff: Width = 64  # silent: feed-forward width of the decoder layers (tuned for the counts)
    mlp_hidden: Width = 32  # silent: hidden width of the 2-layer classifier MLPs (tuned)
    motion_hidden: Width = 32  # silent: hidden width of the per-object motion head (tuned)
    #: silent: what stage 2 and the queries receive of the stage-1 prediction
    stage2_input: Literal["softmax", "argmax"] = "softmax"
    #: silent: in training, feed the ground-truth a_{t+1}, o_{t+1}, a_F, o_F (where labelled)
    #: to stage 2 and to the queries instead of the predictions
    teacher_forcing: bool = False
    #: silent: stop the gradient of the later stages (a_F, o_F, the horizon and the motion
    #: through the queries) at the stage-1/2 predictions they read, so that each classifier
    #: learns from its own objective only (docs/training.md measures it)
    detach_stages: bool = True
    #: silent: a learned logit gain on the current pair (a_t, o_t) added to the a_{t+1},
    #: o_{t+1} and per-step horizon logits (2 + 2P scalars): repeating the current action is
    #: one parameter away instead of a map the MLP has to learn (docs/training.md)
    copy_skip: bool = True
    #: initial gain: the model starts close to repeating (AdamW moves a scalar by about lr per
    #: step, so a gain learnt from 0 takes thousands of steps to reach a useful size)
    copy_init: Annotated[float, Field(ge=-1e3, le=1e3)] = 4.0
    #: silent: a copy gate on the current object o_t (the pointer-generator mixture of See et
    #: al. 2017): every object prediction (o_{t+1}, o_F, each horizon step) is
    #: g onehot(o_t) + (1 - g) softmax(classifier), with g from a small MLP beside the
    #: classifier, per hand. "The next segment acts on the object this one does" (approach X ->
    #: lift X -> place X) is then one probability for every object class, including those rare
    #: in the training takes, whose classifier logit is learnt down (docs/training.md, "The copy
    #: gate")
    copy_gate: bool = True
    #: silent: predict motion as a displacement from each object's current position (the
    #: models that see geometry; measured in docs/training.md). Dreher's config turns it off:
    #: it would hand geometry to an encoder that must not see it
    motion_residual: bool = True
    dropout: Rate = 0.0  # silent: dropout of the decoder's transformer layers
    #: silent: dropout on the pooled scene summary mean_H g_u where the stage-1/2 classifiers
    #: read it (0: off)
    stage_dropout: Rate = 0.0
    #: silent: per training sample, the probability that the stage-1/2 classifiers see a zero
    #: scene summary instead of mean_H g_u (drop-path / modality dropout): they must also
    #: predict from the current pair alone, as decoder_only does (0: off)
    scene_drop: Rate = 0.0
    #: silent: a learnt table of a_F logits over the current pair (a_t, o_t class), added to
    #: stage 2's a_F logits and started at the log-frequency of each successor in the fold's
    #: fit takes (the successor floor's counts): "the next segment after lift X is place X" is
    #: the starting point, not a lookup the stage-2 MLP learns entry by entry (hundreds of
    #: AdamW steps), and it reads the current pair, which a_F is defined by, where stage 2 reads
    #: the predicted next one (docs/training.md, "The successor prior"). Off: the paper's stage 2
    successor_prior: bool = False
    #: silent: the timing floor's rule as a prior on each horizon step a_{t+1:t+P},
    #: o_{t+1:t+P}: per hand, (1 - p_k) onehot(current pair) + p_k onehot(its successor), p_k the
    #: chance that the current segment has ended by step k given how long it has lasted (the
    #: fit takes' segment durations of its action, ``models.timing``), added to the logits with
    #: a learnt gain per step started at ``copy_init``. "Lift ends about a second in" is then the
    #: starting point, not a reading of rotary offsets the action decoder has to learn. Not on
    #: stage 1, whose a_{t+1} stage 2 reads (docs/training.md, "The timing floor"). Off: the
    #: paper's decoder
    timing_prior: bool = False
    #: the longest segment age the prior's duration table resolves, in frames (60 s at 30 fps):
    #: a segment older than that counts as ended (bounded: the table is A x (timing_frames + 2))
    timing_frames: Annotated[int, Field(ge=1, le=100_000)] = 1800


@dataclass(frozen=True)
class ModelConfig:
    """What every model shares: the window, vocabulary, width, decoder."""

    d_mp: Width = 64
    #: the shards' window (P sizes the decoder; H, S and n_past are what the model was trained
    #: on: the models accept any)
    window: Window = field(default_factory=WindowSpec)
    vocab: VocabSizes = field(default_factory=VocabSizes)
    rope_base: Annotated[float, Field(gt=1.0, le=1e12)] = 10000.0  # silent: the RoFormer default
    decoder: DecoderConfig = field(default_factory=DecoderConfig)

    def to_dict(self) -> dict[str, Any]:
        """JSON-able (checkpoint metadata); :meth:`from_dict` inverts it."""
        return to_dict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Self:
        return from_dict(cls, d)


@dataclass(frozen=True)
class MPNNConfig(ModelConfig):
    K: Depth = 3  # message-passing iterations, separate weights per iteration
    temporal_heads: Heads = 2
    block_hidden: Width = 48  # silent: width of alpha(W2 .) and alpha(W3 .) in the updates (tuned)
    aggregation: Literal["mean", "sum"] = "mean"  # silent: incoming edges -> node


@dataclass(frozen=True)
class DreherConfig(ModelConfig):
    decoder: DecoderConfig = field(default_factory=lambda: DecoderConfig(motion_residual=False))
    iterations: Depth = 10  # one block, weights shared across the iterations
    block_hidden: Width = 64  # silent: as for the MPNN (tuned)
    aggregation: Literal["mean", "sum"] = "mean"  # silent
    use_task: bool = True  # silent: the task id as the global input, as for the MPNN


@dataclass(frozen=True)
class LagamtzisConfig(ModelConfig):
    n_blocks: Depth = 20  # 36 in the original; 20 in the paper for parameter comparability


@dataclass(frozen=True)
class TransformerConfig(ModelConfig):
    n_layers: Depth = 8
    n_heads: Heads = 16
    d_ff: Width = 64  # silent: feed-forward width (tuned)


@dataclass(frozen=True)
class DecoderOnlyConfig(ModelConfig):
    pass
