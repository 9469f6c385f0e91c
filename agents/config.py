"""Typed configs of CoTDiffusion, validated when made, with JSON round-trip and presets.

One dataclass per model part, all on `ConfigBase` (field type checks, `validate()` in
`__post_init__` raising a ValueError that names the field, `to_dict` / `from_dict` refusing
unknown keys by name, nested configs such as `optim` given as full configs or partial dicts):

- the alignment-stage parts (`PART_CONFIGS`): `object_encoder`, `prompt_encoder`, `observation`,
  `alignment` (with the stage's `optim`), `mask_decoder`, `progress_head`;
- `planner` (`PlannerConfig`, with its `optim`), `low_level` (`LowLevelConfig`, with its `optim`);
- `data` (`DataConfig`: views, image size) and `inference` (`InferenceConfig`: sampler, steps,
  stop threshold of the closed loop);
- `CoTDiffusionConfig`: all of them in one object, checked for agreement between the parts
  (embedding widths, image sizes, view counts, end effectors; the error names every field
  that disagrees). It is what `agents.policy.CoTDiffusionPolicy` takes and saves as JSON beside
  its weights.

Presets (`PRESETS[preset][part]` = the fields that differ from the dataclass defaults, which
are the paper's values):

- `cpu-tiny`: tests (dims 32, 1 layer, 16 px crops, 32 px images);
- `cpu-small`: CPU training runs (dims 128, 2 layers, 32 px crops, 64 px images); its step
  counts are the measured recipe (low-level 600, alignment 500, planner 800 steps: about 2 h
  on one CPU thread), so `--preset cpu-small --stage all` is the whole training;
- `paper`: the reference's §E / Table 4 (t5-base dims 768, ViT 4 layers x 24 heads, fusion
  3 self-attention blocks x 8 heads, cross-attention 3 blocks x 8 heads, DDIM 50, CFG 2.0,
  EMA 0.999, 128 px).

The CPU presets depart from the paper where its choices do not learn at CPU scale (`paper`
keeps them all): the planner diffuses the change x_i - x_(i-1) (`planner.target="residual"`)
and predicts x_0 (`planner.prediction_type="sample"`); cpu-small's planner also starts its last
convolution at zero (`zero_init_output`), weighs the changed pixels (`change_weight=100`) and
trains at lr 1e-3, batch 8, its change weight falling from 100 to 2 over the stage
(`change_weight_end`); the low-level heads read dense maps over the top view
(`low_level.encoder="top-view-maps"`), cpu-small's `gcbc` matching rotated crops for the
object's turn (`low_level.turn="rotated-crops"`); a grounding module gives the planner maps of what moves
next and where (`grounding.enabled`, `planner.grounding_maps`) and the closed loop its done
signal (`inference.done_from="grounding"`); cpu-small's object encoder adds Fourier features of
the bounding boxes (`object_encoder.bbox_fourier_bands=6`) and samples with DPM-Solver++ in 5
steps. Measured:
docs/results.md#the-cpu-presets-departures-from-the-paper and
docs/results.md#the-planners-change-weight-and-zero-initialised-output and
docs/results.md#grounding-maps.

    cfg = CoTDiffusionConfig.from_preset("cpu-tiny", **{"planner.guidance_scale": 3.0},
                                         low_level={"head": "dp"})
    cfg = CoTDiffusionConfig.from_preset("cpu-small", **parse_overrides(["planner.optim.lr=3e-4"]))
    cfgs = preset_configs("cpu-tiny")                      # {part: config} of the alignment parts
    enc = preset_config("cpu-small", "prompt_encoder", text_encoder_path="/models/t5-base")

To add a part: subclass `ConfigBase` as a dataclass, add it to `CONFIG_CLASSES` (and to
`PART_CONFIGS` if the alignment model uses it), its fields per preset to `PRESETS` (a part
missing from a preset takes its defaults), the paths of the fields it shares with other parts
(embed_dim, image_size, ...) to `SHARED_FIELDS`, and a field to `CoTDiffusionConfig`.
"""

from __future__ import annotations

import dataclasses
import json
import os
import types
import typing
from dataclasses import MISSING, dataclass, field, fields, replace
from typing import Any, ClassVar, Union

from agents.samplers import SAMPLERS
from cotd_maniskill.asset_styles import LEGACY_PROMPT_ASSETS, PROMPT_ASSET_STYLES


# ------------------------------------------------------------------------------ base class
class ConfigBase:
    """Field type checks, nested configs, JSON round-trip and small validation helpers for
    dataclass configs.

    Supported field types: int, float, bool, str, `X | None`, `tuple[X, ...]` and other
    `ConfigBase` dataclasses (nested; a dict given for one is merged over the field's default,
    so `optim={"lr": 1e-3}` changes only the learning rate)."""

    part: ClassVar[str] = ""

    def __post_init__(self):
        hints = typing.get_type_hints(type(self))
        for f in fields(self):
            value = getattr(self, f.name)
            sub = _config_class(hints[f.name])
            if sub is not None and isinstance(value, dict):
                default = _field_default(f)
                base = default.to_dict() if isinstance(default, ConfigBase) else {}
                try:
                    value = sub.from_dict(merge_dicts(base, value))
                except ValueError as err:
                    raise ValueError(f"{type(self).__name__}.{f.name}: {err}") from None
                object.__setattr__(self, f.name, value)
            if isinstance(value, list):  # JSON gives lists for tuples
                value = tuple(value)
                object.__setattr__(self, f.name, value)
            if not _type_ok(value, hints[f.name]):
                self._fail(f.name, f"must be {_type_name(hints[f.name])}, got {value!r}")
        self.validate()

    def validate(self):
        """Range and consistency checks of the subclass (raise through `_fail`)."""

    # ------------------------------------------------------------------ helpers
    def _fail(self, name: str, why: str):
        raise ValueError(f"{type(self).__name__}.{name} {why}")

    def _positive(self, *names: str):
        for n in names:
            if getattr(self, n) <= 0:
                self._fail(n, f"must be > 0, got {getattr(self, n)!r}")

    def _fraction(self, *names: str):
        for n in names:
            if not 0.0 <= getattr(self, n) < 1.0:
                self._fail(n, f"must be in [0, 1), got {getattr(self, n)!r}")

    def _divides(self, name: str, divisor: str):
        if getattr(self, name) % getattr(self, divisor):
            self._fail(name, f"({getattr(self, name)}) must be divisible by {divisor} ({getattr(self, divisor)})")

    def _one_of(self, name: str, choices):
        if getattr(self, name) not in choices:
            self._fail(name, f"must be one of {tuple(choices)}, got {getattr(self, name)!r}")

    # ------------------------------------------------------------------ round-trip
    def to_dict(self) -> dict[str, Any]:
        out = {}
        for f in fields(self):
            v = getattr(self, f.name)
            out[f.name] = v.to_dict() if isinstance(v, ConfigBase) else list(v) if isinstance(v, tuple) else v
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]):
        if not isinstance(data, dict):
            raise ValueError(f"{cls.__name__}: expected a dict, got {type(data).__name__}")
        names = [f.name for f in fields(cls)]
        unknown = sorted(set(data) - set(names))
        if unknown:
            raise ValueError(f"{cls.__name__}: unknown keys {unknown}; valid keys: {names}")
        return cls(**data)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_json(cls, text: str):
        return cls.from_dict(json.loads(text))

    def save(self, path: str | os.PathLike):
        with open(path, "w") as fh:
            fh.write(self.to_json() + "\n")

    @classmethod
    def load(cls, path: str | os.PathLike):
        with open(path) as fh:
            return cls.from_json(fh.read())

    def replace(self, **changes):
        """A copy with some fields changed (validated again; a dict for a nested config merges
        over its current value)."""
        for key, value in list(changes.items()):
            current = getattr(self, key, None)
            if isinstance(current, ConfigBase) and isinstance(value, dict):
                changes[key] = type(current).from_dict(merge_dicts(current.to_dict(), value))
        return replace(self, **changes)

    @classmethod
    def from_preset(cls, preset: str, **overrides):
        """This part's config in a preset (`PRESETS[preset][cls.part]`) with `overrides`
        (nested dicts merge: optim=dict(lr=...))."""
        return cls.from_dict(merge_dicts(_preset(preset).get(cls.part, {}), overrides))


def _config_class(tp):
    """The ConfigBase subclass a field holds (also inside `X | None`), else None."""
    if isinstance(tp, type) and issubclass(tp, ConfigBase):
        return tp
    if typing.get_origin(tp) in (Union, types.UnionType):
        for t in typing.get_args(tp):
            if isinstance(t, type) and issubclass(t, ConfigBase):
                return t
    return None


def _field_default(f: dataclasses.Field):
    if f.default_factory is not MISSING:
        return f.default_factory()
    return None if f.default is MISSING else f.default


def _type_ok(value, tp) -> bool:
    origin = typing.get_origin(tp)
    if origin in (Union, types.UnionType):
        return any(_type_ok(value, t) for t in typing.get_args(tp))
    if tp is type(None):
        return value is None
    if origin is tuple:
        inner = typing.get_args(tp)[0]
        return isinstance(value, tuple) and all(_type_ok(v, inner) for v in value)
    if tp is bool:
        return isinstance(value, bool)
    if tp is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if tp is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    return isinstance(value, tp)


def _type_name(tp) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def merge_dicts(base: dict, overrides: dict) -> dict:
    """`base` updated by `overrides`, nested dicts merged key by key (neither is changed)."""
    merged = dict(base)
    for key, value in overrides.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            value = merge_dicts(merged[key], value)
        merged[key] = value
    return merged


# ------------------------------------------------------------------------------ optimiser
@dataclass
class OptimConfig(ConfigBase):
    """AdamW with a linear warm-up, one per training stage (§E.1: alignment lr 2e-4, batch 128,
    10k steps; planner lr 1e-4, 1k warm-up steps, weight decay 0.01, EMA 0.999, batch 32, 50k
    steps; §E.3: low-level lr 1e-4, 500 warm-up steps, batch 64, 5e5 steps). `lr_schedule` is a
    `diffusers.optimization.get_scheduler` name; `max_grad_norm` clips the gradient norm (None:
    no clipping; the reference does not say, 1.0 is diffusers' training scripts' value);
    `ema_decay` is used by the planner's EMA only."""

    lr: float = 1e-4
    weight_decay: float = 0.01
    betas: tuple[float, ...] = (0.9, 0.999)
    warmup_steps: int = 1000
    lr_schedule: str = "constant_with_warmup"
    total_steps: int = 50_000
    batch_size: int = 32
    ema_decay: float = 0.999
    max_grad_norm: float | None = 1.0

    def validate(self):
        self._positive("lr", "total_steps", "batch_size")
        if self.weight_decay < 0:
            self._fail("weight_decay", f"must be >= 0, got {self.weight_decay!r}")
        if len(self.betas) != 2 or not all(0 <= b < 1 for b in self.betas):
            self._fail("betas", f"must be two floats in [0, 1), got {self.betas!r}")
        if self.warmup_steps < 0:
            self._fail("warmup_steps", f"must be an int >= 0, got {self.warmup_steps!r}")
        self._one_of("lr_schedule", LR_SCHEDULES)
        self._fraction("ema_decay")
        if self.max_grad_norm is not None and self.max_grad_norm <= 0:
            self._fail("max_grad_norm", f"must be > 0 or None, got {self.max_grad_norm!r}")


LR_SCHEDULES = ("constant", "constant_with_warmup", "linear", "cosine")


# ------------------------------------------------------------------------------ the parts
@dataclass
class ObjectEncoderConfig(ConfigBase):
    """Object tokens (reference §C.1, VIMA's object encoder): a crop of each object through a
    ViT, its bounding box through an MLP (one per view), both concatenated and mapped to
    `embed_dim`. Shared by the prompt encoder and the observation tokens."""

    part: ClassVar[str] = "object_encoder"
    embed_dim: int = 768
    num_views: int = 2  # front, top
    crop_size: int = 32  # each object's square crop is resized to crop_size x crop_size
    patch_size: int = 16
    vit_width: int = 768
    vit_layers: int = 4
    vit_heads: int = 24
    bbox_dim: int = 768  # width and output of the 2-layer bounding-box MLP
    # > 0: the box MLP also sees sin / cos of 2^k * pi * each box coordinate, k < bbox_fourier_bands
    # (0: the raw box alone, VIMA's encoder; cpu-small: 6, measured in
    # docs/results.md#the-cpu-presets-departures-from-the-paper)
    bbox_fourier_bands: int = 0

    def validate(self):
        self._positive("embed_dim", "num_views", "crop_size", "patch_size", "vit_width", "vit_layers",
                       "vit_heads", "bbox_dim")
        if self.bbox_fourier_bands < 0:
            self._fail("bbox_fourier_bands", f"must be >= 0, got {self.bbox_fourier_bands}")
        self._divides("crop_size", "patch_size")
        self._divides("vit_width", "vit_heads")


@dataclass
class PromptEncoderConfig(ConfigBase):
    """The multimodal prompt encoder (reference §C.1, §E.2): text tokens and object tokens
    (through the adapter MLP) interleaved in reading order, through a T5 encoder.

    `text_encoder_path`: a local directory with a pretrained T5 (t5-small/base/large; the
    encoder of a T5ForConditionalGeneration is fine) and its tokenizer, loaded without network;
    the `d_model`...`d_kv` fields are then ignored. Without it a T5 encoder of those sizes is
    trained from scratch with a tokenizer loaded from `tokenizer_path` (a directory written by
    `save_pretrained`: `agents.train` builds one from the training data's prompts, plus the lines
    of `vocab_file` if given, into RUN/tokenizer and points here), else built offline from
    `agents.tokenizer.FALLBACK_CORPUS` (plus `vocab_file`)."""

    part: ClassVar[str] = "prompt_encoder"
    embed_dim: int = 768
    text_encoder_path: str | None = None
    tokenizer_path: str | None = None
    vocab_file: str | None = None
    max_vocab_size: int = 2000  # upper bound for the offline BPE tokenizer
    d_model: int = 768  # t5-base sizes
    num_layers: int = 12
    num_heads: int = 12
    d_ff: int = 3072
    d_kv: int = 64
    dropout: float = 0.1
    adapter_hidden: int = 768  # adapter MLP between object tokens and the T5 encoder
    freeze_text_encoder: bool = False  # keep the (pretrained) T5 fixed; adapter and object encoder train

    def validate(self):
        self._positive("embed_dim", "max_vocab_size", "d_model", "num_layers", "num_heads", "d_ff", "d_kv",
                       "adapter_hidden")
        self._fraction("dropout")
        if self.max_vocab_size < 200:
            self._fail("max_vocab_size", f"must be >= 200 (the byte alphabet needs ~100), got {self.max_vocab_size}")
        for name in ("text_encoder_path", "tokenizer_path", "vocab_file"):
            if getattr(self, name) == "":
                self._fail(name, "must be a path or None, got ''")


@dataclass
class ObservationConfig(ConfigBase):
    """Observation tokens (reference §C.3): the object tokens of the observation (front view,
    then top view), each concatenated with the end-effector one-hot and mapped by an MLP."""

    part: ClassVar[str] = "observation"
    embed_dim: int = 768
    num_end_effectors: int = 2  # 0 gripper, 1 spatula
    hidden: int = 768

    def validate(self):
        self._positive("embed_dim", "num_end_effectors", "hidden")


@dataclass
class AlignmentConfig(ConfigBase):
    """The semantic alignment module S(x_0, x_i, P) (reference §C.2, Pseudocode 1).

    Fusion modules (one shared by the initial and the current stream, one for progress) are
    `fusion_layers` causal self-attention blocks; the cross-attention modules (contrast, align)
    are `cross_layers` blocks of causal self-attention over the queries + cross-attention.
    `max_tokens`: the length of the learned position embedding (obs tokens + prompt tokens).
    `optim`: the optimiser of the alignment pre-training stage."""

    part: ClassVar[str] = "alignment"
    embed_dim: int = 768
    fusion_layers: int = 3
    fusion_heads: int = 8
    cross_layers: int = 3
    cross_heads: int = 8
    mlp_ratio: float = 4.0
    dropout: float = 0.0
    max_tokens: int = 256
    # The optimiser of the alignment pre-training stage (encoder + S + mask decoder + progress
    # head; §E.1: AdamW lr 2e-4, batch 128, 10k steps; warm-up and weight decay not given: the
    # planner's values are used).
    optim: OptimConfig = field(default_factory=lambda: OptimConfig(lr=2e-4, total_steps=10_000, batch_size=128))

    def validate(self):
        self._positive("embed_dim", "fusion_layers", "fusion_heads", "cross_layers", "cross_heads", "mlp_ratio",
                       "max_tokens")
        self._fraction("dropout")
        self._divides("embed_dim", "fusion_heads")
        self._divides("embed_dim", "cross_heads")


@dataclass
class MaskDecoderConfig(ConfigBase):
    """The pre-training mask decoder D(z_align) (reference Algorithm 1): z_align -> a
    `start_size`^2 feature map of `channels`, doubled in size (channels halved, never below
    `min_channels`) until `image_size`, then one logit per view and pixel of the residual mask
    between adjacent keyframes. `pos_weight` weighs the (rare) changed pixels in the BCE."""

    part: ClassVar[str] = "mask_decoder"
    embed_dim: int = 768
    num_views: int = 2
    image_size: int = 128
    start_size: int = 4
    channels: int = 256
    min_channels: int = 32
    pos_weight: float = 1.0

    def validate(self):
        self._positive("embed_dim", "num_views", "image_size", "start_size", "channels", "min_channels",
                       "pos_weight")
        ratio = self.image_size // self.start_size
        if self.image_size % self.start_size or ratio & (ratio - 1):
            self._fail("image_size", f"({self.image_size}) must be start_size ({self.start_size}) times a power of 2")


@dataclass
class ProgressHeadConfig(ConfigBase):
    """Done / progress head on z_align: whether the chain is finished (x_i is the last
    keyframe) and the progress i/K, so that a closed loop knows when to stop. `loss_weight`:
    its loss relative to the mask loss in alignment pre-training."""

    part: ClassVar[str] = "progress_head"
    embed_dim: int = 768
    hidden: int = 256
    loss_weight: float = 1.0

    def validate(self):
        self._positive("embed_dim", "hidden")
        if self.loss_weight < 0:
            self._fail("loss_weight", f"must be >= 0, got {self.loss_weight!r}")


#: What the grounding module's context knows of the chain's progress (`GroundingConfig.progress`).
GROUNDING_PROGRESS = ("count", "phase")


@dataclass
class GroundingConfig(ConfigBase):
    """The grounding maps (`agents.grounding`; a departure from the paper, off in the `paper`
    preset): a fully convolutional network over the top views of x_0 and x_{i-1}, the prompt's
    images matched against them (cosine similarity of learnt per-pixel features, as a template)
    and a context of the prompt's words and the number of subgoals drawn so far, that gives
    two maps over the top view: where the object that moves next is (source) and where it
    goes (destination), and whether the chain is done. Trained in the alignment stage from what
    the demonstrations know (the segmentation of the objects that moved); the planner reads
    the two maps as input channels (`planner.grounding_maps`), the closed loop its done logit
    (`inference.done_from="grounding"`). `feature_channels`: the template-matching features'
    U-Net; `channels`: the maps' U-Net; `max_assets`: prompt images read (in reading order);
    `max_steps`: subgoal counts told apart (more are clipped); `text_buckets`: hashed word
    buckets of the prompt's bag of words. `destination_from_source`: the destination map also
    reads where the source object's own features appear in the prompt's scene images and in x_0
    (the source's mean feature under its map, cosine-matched; Transporter's place conditioned on
    the pick), teacher-forced with the demonstrated source in training. `source_any_unplaced`:
    the source map is scored against every object the demonstration moves in the rest of the
    current phase (`grounding.unordered_next_moves`: phases end where an object would move
    again, as "... then restore" does; an object whose landing is occupied is left out), not
    only the one it moved next (the likelihood of the set: in a rearrangement any such object
    is a valid next move, the oracle's order is one of them). Off for tasks whose order is part
    of the goal. With it, `planner_on_one_source` reads the planner's training maps for the
    demonstrated source (the source map restricted to its pixels, the destination conditioned
    on it), so the subgoal it learns to draw agrees with its maps, and the closed loop reads
    them for the object under the source map's peak; without it the planner trains on the
    module's own maps, as at test time. `object_colour_augment`: the share of alignment samples
    whose objects each get a random colour, the same in x_0, the current images and the prompt's
    images (`agents.alignment.recoloured_for_grounding`), so that the template match cannot lean
    on the training objects' colours. `progress` is what the context knows of how far the chain
    is: "count", the number of subgoals drawn (the reference-free default: it tells the first
    step of a "... then restore" chain from its last, but a count never seen in training, a
    longer chain's, reads an untrained embedding), or "phase": whether any subgoal was drawn and
    whether the chain is past its first phase (`grounding.move_phases`; the demonstrations' in
    training, at test time latched from the module's own `phase` output, which predicts the
    phase of the next move), the same at every horizon; `phase_loss_weight` weighs that
    output's loss. `pointer_loss_weight`: the context's pointer (which prior maps feed the maps'
    U-Net for the source and for the destination) is trained by cross-entropy against the
    priors that cover the demonstrated target (`grounding.pointer_coverage`, from the
    segmentation ids the demos store: in pick-in-order, container k at step k, the object's
    own start at the restore); 0 leaves the pointer to the maps' loss alone, and its hit is
    logged at every weight (`grounding_pointer_*_hit`). Measured:
    docs/results.md#grounding-maps, #rearrange-the-destination-conditioned-on-the-source,
    #pick-in-order-on-sizes-1-4-the-pointer-trained-on-the-stored-segmentation,
    #rearrange-any-unplaced-object-as-the-next-source and
    #a-drawn-draft-of-the-subgoal-from-the-grounding-maps."""

    part: ClassVar[str] = "grounding"
    enabled: bool = False
    image_size: int = 128
    top_view_index: int = 1
    feature_channels: tuple[int, ...] = (16, 32)
    channels: tuple[int, ...] = (32, 64, 128)
    context_dim: int = 32
    max_assets: int = 8
    max_steps: int = 16
    text_buckets: int = 256
    map_loss_weight: float = 1.0
    done_loss_weight: float = 1.0
    progress: str = "count"
    phase_loss_weight: float = 1.0
    pointer_loss_weight: float = 0.0
    min_changed_pixels: int = 2
    destination_from_source: bool = False
    source_any_unplaced: bool = False
    planner_on_one_source: bool = True
    object_colour_augment: float = 0.0

    def validate(self):
        self._positive("image_size", "context_dim", "max_assets", "max_steps", "text_buckets", "min_changed_pixels")
        for name in ("feature_channels", "channels"):
            value = getattr(self, name)
            if not value or not all(c > 0 for c in value):
                self._fail(name, f"must be positive ints, got {value!r}")
        if self.image_size % 2 ** (len(self.channels) - 1):
            self._fail("channels", f"{len(self.channels)} levels need image_size divisible by "
                                   f"{2 ** (len(self.channels) - 1)}, got {self.image_size}")
        if self.top_view_index < 0:
            self._fail("top_view_index", f"must be >= 0, got {self.top_view_index}")
        self._one_of("progress", GROUNDING_PROGRESS)
        for name in ("map_loss_weight", "done_loss_weight", "phase_loss_weight", "pointer_loss_weight"):
            if getattr(self, name) < 0:
                self._fail(name, f"must be >= 0, got {getattr(self, name)!r}")
        if not 0.0 <= self.object_colour_augment <= 1.0:
            self._fail("object_colour_augment", f"a share of the samples, in [0, 1]; got {self.object_colour_augment!r}")


PREDICTION_TYPES = ("epsilon", "v_prediction", "sample")
PLANNER_TARGETS = ("image", "residual")
BETA_SCHEDULES = ("linear", "scaled_linear", "squaredcos_cap_v2")


@dataclass
class PlannerConfig(ConfigBase):
    """The visual planner (`agents.planner`); the defaults are the `paper` preset. `embed_dim` is D
    of the prompt tokens and z_align (from the prompt encoder / semantic alignment module);
    `attention_levels[k]` says whether UNet level k (at image_size / 2**k px) has cross-attention
    blocks; the mid block, at the lowest resolution, always has one. `attention_heads` is the
    number of heads. §E.1 does not give the UNet's widths; the defaults are a common 128 px
    pixel-space choice. `prediction_type` is what the UNet predicts: "epsilon" (the noise, the
    paper), "v_prediction" or "sample" (x_0, the CPU presets).
    `target` is what is diffused: "image", the subgoal x_i itself (the paper), or "residual",
    the change (x_i - x_{i-1}) / 2, which the sampler adds back to x_{i-1}; then the unchanged
    background is the easy zero target and not a copy the UNet must learn pixel for pixel
    (the CPU presets; see `agents.planner`). Measured:
    docs/results.md#the-cpu-presets-departures-from-the-paper.
    `change_weight` w weights the loss at the pixels that change between x_{i-1} and x_i by
    1 + w (0: the paper's plain mean), so that a small moved object is not lost in the
    background. But w biases the x_0 prediction: where a pixel changes with probability p, the
    weighted loss is least at a (1 + w) p / (1 + w p) share of the change, not p (w = 100,
    p = 1 %: half the object's colour), and sampled subgoals come out as smears of the object
    over every place it might go. Hence train with a large w, then lower it on `--resume` (the
    field may differ there, it weighs the loss and is not part of the model). `zero_init_output`
    starts the UNet's last convolution at zero, so that an untrained residual planner is exactly
    "copy x_{i-1}" and training spends itself on the pixels that change. Measured:
    docs/results.md#the-planners-change-weight-and-zero-initialised-output and the sweep run,
    docs/results.md#visual-constraints-sweep-at-l1.
    `change_weight_end` (None: w stays) makes w fall geometrically from `change_weight` at the
    planner's first step to `change_weight_end` at its last (`optim.total_steps`): the "large w
    first, then lower it" recipe in one run.
    `grounding_maps` feeds the grounding module's source and destination maps (`agents.grounding`)
    to the UNet as two more input channels beside the image condition (never dropped for
    classifier-free guidance, like the image); it needs `grounding.enabled`. `grounded_draft`
    adds three more: the change of a draft of the subgoal read off those maps, the top view with
    the object under the source peak pasted where the destination map points (`agents.drafts`);
    it needs `grounding_maps`. `draft_from_demonstration` draws the training drafts from what
    the demonstration moved (the module's maps stay the other two channels; at test time the
    drafts are the module's): the planner learns to draw the draft it is given, right or wrong."""

    part: ClassVar[str] = "planner"
    num_views: int = 2
    image_size: int = 128
    embed_dim: int = 768
    block_out_channels: tuple[int, ...] = (128, 256, 256, 512)
    attention_levels: tuple[bool, ...] = (False, False, True, True)
    layers_per_block: int = 2
    cross_attention_dim: int = 768
    attention_heads: int = 8
    norm_num_groups: int = 32
    num_train_timesteps: int = 1000
    beta_schedule: str = "squaredcos_cap_v2"
    prediction_type: str = "epsilon"
    target: str = "image"
    change_weight: float = 0.0
    change_weight_end: float | None = None
    zero_init_output: bool = False
    grounding_maps: bool = False
    grounded_draft: bool = False
    draft_from_demonstration: bool = False
    p_uncond: float = 0.1
    guidance_scale: float = 2.0
    optim: OptimConfig = field(default_factory=OptimConfig)

    def validate(self):
        self._positive("num_views", "image_size", "embed_dim", "layers_per_block", "cross_attention_dim",
                       "attention_heads", "norm_num_groups", "num_train_timesteps")
        if not self.block_out_channels or not all(c > 0 for c in self.block_out_channels):
            self._fail("block_out_channels", f"must be positive ints, got {self.block_out_channels!r}")
        if len(self.attention_levels) != len(self.block_out_channels):
            self._fail("attention_levels", f"needs one bool per entry of block_out_channels "
                                           f"({len(self.block_out_channels)}), got {self.attention_levels!r}")
        if any(c % self.norm_num_groups for c in self.block_out_channels):
            self._fail("norm_num_groups", f"{self.norm_num_groups} must divide every block_out_channels entry "
                                          f"{self.block_out_channels}")
        attention_channels = [c for c, a in zip(self.block_out_channels, self.attention_levels) if a]
        attention_channels.append(self.block_out_channels[-1])
        if any(c % self.attention_heads for c in attention_channels):
            self._fail("attention_heads", f"{self.attention_heads} must divide the channels of every attention "
                                          f"level {attention_channels}")
        downsamplings = len(self.block_out_channels) - 1
        if self.image_size % 2 ** downsamplings:
            self._fail("image_size", f"{self.image_size} must be divisible by 2**(levels - 1) = {2 ** downsamplings}")
        self._one_of("beta_schedule", BETA_SCHEDULES)
        self._one_of("prediction_type", PREDICTION_TYPES)
        self._one_of("target", PLANNER_TARGETS)
        if not self.change_weight >= 0:
            self._fail("change_weight", f"must be >= 0, got {self.change_weight!r}")
        if self.change_weight_end is not None and not (self.change_weight_end > 0 and self.change_weight > 0):
            self._fail("change_weight_end", f"a schedule needs change_weight and change_weight_end > 0, got "
                                            f"{self.change_weight!r} -> {self.change_weight_end!r}")
        if self.grounded_draft and not self.grounding_maps:
            self._fail("grounded_draft", "reads the grounding maps: it needs grounding_maps=true")
        if self.draft_from_demonstration and not self.grounded_draft:
            self._fail("draft_from_demonstration", "says where the drafts come from: it needs grounded_draft=true")
        self._fraction("p_uncond")
        if self.guidance_scale < 1:
            self._fail("guidance_scale", f"must be >= 1, got {self.guidance_scale!r}")

    @property
    def attention_resolutions(self) -> list[int]:
        """Side lengths (px) of the feature maps that have attention, the mid block's included."""
        levels = [k for k, a in enumerate(self.attention_levels) if a] + [len(self.block_out_channels) - 1]
        return sorted({self.image_size // 2 ** k for k in levels}, reverse=True)


LOW_LEVEL_ENCODERS = ("top-view-maps", "cross-attention", "conv-keypoints")
NORMALIZER_MODES = ("minmax", "meanstd")
DP_PREDICTION_TYPES = ("epsilon", "sample")
#: How the map `gcbc` reads the object's turn (`LowLevelConfig.turn`).
TURN_READERS = ("bins", "rotated-crops")
#: Where the rotated crops are centred (`LowLevelConfig.turn_centre`).
TURN_CENTRES = ("pixel", "changed-centroid")
#: The tabletop workspace (x_min, x_max, y_min, y_max), metres: `cotd_maniskill.workspace.WORKSPACE`
#: (not imported: configs load without the world's code); a test checks the two agree.
DEFAULT_WORKSPACE = (-0.30, 0.10, -0.30, 0.30)


def head_names() -> tuple[str, ...]:
    """The registered low-level heads (`agents.heads.HEADS`)."""
    from agents.heads import HEADS  # the heads import this module

    return HEADS.names()


@dataclass
class LowLevelConfig(ConfigBase):
    """The low-level model (`agents.low_level`); the defaults are the `paper` preset (§E.3:
    width 768 as the ViT, 4 ViT layers, 3 cross-attention blocks x 8 heads, a 5-layer MLP).

    `head`: a registered head (`agents.heads`: `gcbc`, `dp`). `encoder`: how observation and
    subgoal meet:

    - "top-view-maps" (the CPU presets; `agents.top_view_maps`): a U-Net of `map_channels` over
      the top views (`top_view_index` in the data's views) gives pick and place maps over the
      pixels of `workspace` (x_min, x_max, y_min, y_max; pixels map to the table through the top
      camera's geometry), `map_size` px square (None: `image_size`; a smaller size that divides
      it reads the top view averaged down, while the turn's crops keep the rendered pixels);
      `gcbc` reads `yaw_bins` yaw bins at the chosen pixels (loss weight `yaw_loss_weight`): the
      grasp yaw from the features at the pick, the object's turn as `turn` says, "bins"
      (classified from the features at pick and place: only turns the training set showed are
      ever predicted) or "rotated-crops" (`agents.rotated_crops`: the observation's crop at the
      pick, of radius `turn_crop_m` metres, turned by every bin's angle and matched with the
      subgoal's crop at the place; equivariant, so a turn never demonstrated is read as well as
      one that was; in training the subgoal's crop of a `turn_augment` share of the samples is
      turned by a random bin, so that every turn is trained; `turn_centre` "pixel" centres the
      crops at the pick and place pixels, "changed-centroid" at the centroid of the changed
      pixels within the crop around them: the object's own centre at both ends, whatever
      fraction of a pixel the maps' argmax is off); `turn_mask_grow_px` grows the changed mask
      the crops show by that many rendered pixels (an object turned in place keeps part of its
      core unchanged, which the mask would blank); `turn_in_place_m` (0: off): where the pick
      and place are closer than this (metres), both crops show the disc the change spans around
      its centroid instead, pixels and mask channel (an object turned in place: the one changed
      mask is the same region at both ends and matches itself best unturned);
      `turn_read_offset_deg` (when acting; 0: off): the subgoal's crop is read turned by this
      many degrees too, and the turn read less them, so that no candidate is matched against an
      unresampled crop (resampling blurs every turned crop but the unturned one); `dp` samples
      the features at its noisy action and trains the maps beside its diffusion loss with
      weight `map_loss_weight` (with
      `turn` "rotated-crops" its yaw1 is the sampled yaw0 plus the turn matched at the sampled
      pick and place); `flip_augment` trains both on
      samples mirrored at random about the workspace's axes, `reverse_augment` on pick-and-place
      samples played backwards (subgoal and observation, place and pick swapped),
      `colour_augment` on recoloured samples (RGB channels permuted, brightness scaled);
      any encoder: `object_colour_augment` is the share of training samples whose objects each
      get a random colour (`agents.top_view_maps.random_object_colours`; read from the demos'
      segmentation), `stack_augment` the share of pick-and-place samples turned into a placement
      onto a copy of another object (`random_stacks`, the top view only), `turn_in_place_augment`
      the share replaced by a turn of the moved object in place (`random_turns_in_place`);
      `reverse_check` (when acting): pick and place swapped where the pick map read from the
      subgoal back to the observation prefers it (`TopViewMaps.reverse_checked`);
      `failed_pick_radius_m` (when acting): no pick is proposed within this many metres of a pick
      that failed on the scene as it is (a primitive that moved nothing: the agents keep the
      list, `agents.low_level.FailedPicks`), so a retry takes the maps' next-best pick instead of
      repeating the failed one (0: off); `test_flips` (when acting): the pick and place maps are
      averaged over the scene's four mirror images (the mirrors `flip_augment` trains on;
      `agents.mirrors`), four times the maps' cost; `turn_test_flips` the same for the turn's
      matching scores;
    - "cross-attention" (§E.2: a ViT on each image, observation tokens querying subgoal tokens;
      `patch_size`, `dim`, `heads`, `encoder_layers`, `fusion_blocks`);
    - "conv-keypoints" (early fusion through a CNN of `conv_channels`, read out as `keypoints`
      spatial-softmax keypoints).

    `mlp_layers` / `mlp_hidden`: the vector `gcbc` MLP (its Linear layers) and the yaw MLPs of the
    map `gcbc` (hidden width); `dp_*`: the diffusion policy (diffusion_policy's 100 DDPM steps for
    training, 10 DDIM steps for sampling; `dp_prediction_type` what the denoiser predicts;
    `dp_condition_noise_px`: the map `dp` is conditioned in training on the maps' own argmax
    (None) or on the demonstrated pixels moved by Gaussian noise of this many pixels)."""

    part: ClassVar[str] = "low_level"
    head: str = "gcbc"
    encoder: str = "cross-attention"
    conv_channels: tuple[int, ...] = (32, 64, 64)
    keypoints: int = 16
    map_channels: tuple[int, ...] = (32, 64, 128)
    map_size: int | None = None  # None: image_size
    top_view_index: int = 1
    workspace: tuple[float, ...] = DEFAULT_WORKSPACE
    yaw_bins: int = 36
    turn: str = "bins"  # the reader of checkpoints saved before it existed; cpu-small reads rotated crops
    turn_crop_m: float = 0.045
    turn_augment: float = 0.5
    turn_centre: str = "pixel"  # as checkpoints saved before it existed; cpu-small centres on the change
    turn_mask_grow_px: int = 0
    turn_in_place_m: float = 0.0
    turn_read_offset_deg: float = 0.0
    yaw_loss_weight: float = 0.5
    map_loss_weight: float = 1.0
    flip_augment: bool = True
    reverse_augment: bool = True
    colour_augment: bool = True
    object_colour_augment: float = 0.0  # as checkpoints saved before it existed; cpu-small recolours objects
    stack_augment: float = 0.0
    turn_in_place_augment: float = 0.0
    reverse_check: bool = False  # as checkpoints saved before it existed; cpu-small checks
    failed_pick_radius_m: float = 0.0  # as checkpoints saved before it existed; the CPU presets retry elsewhere
    test_flips: bool = False  # as checkpoints saved before it existed; cpu-small reads over mirrors
    turn_test_flips: bool = False
    num_views: int = 2
    image_size: int = 128
    patch_size: int = 16
    dim: int = 768
    heads: int = 8
    encoder_layers: int = 4
    fusion_blocks: int = 3
    mlp_layers: int = 5
    mlp_hidden: int = 1024
    dropout: float = 0.0
    action_dim: int = 6
    angle_dims: tuple[int, ...] = (2, 5)
    normalizer: str = "minmax"
    num_end_effectors: int = 2
    dp_hidden: int = 1024
    dp_layers: int = 5
    dp_train_timesteps: int = 100
    dp_inference_steps: int = 10
    dp_beta_schedule: str = "squaredcos_cap_v2"
    dp_prediction_type: str = "epsilon"
    dp_condition_noise_px: float | None = None  # as checkpoints saved before it existed; cpu-small: 0.5
    optim: OptimConfig = field(default_factory=lambda: OptimConfig(warmup_steps=500, total_steps=500_000,
                                                                     batch_size=64))

    def validate(self):
        self._one_of("head", head_names())
        self._one_of("encoder", LOW_LEVEL_ENCODERS)
        self._positive("keypoints", "yaw_bins", "turn_crop_m")
        self._one_of("turn", TURN_READERS)
        if not 0.0 <= self.turn_augment <= 1.0:
            self._fail("turn_augment", f"must be a share in [0, 1], got {self.turn_augment!r}")
        self._one_of("turn_centre", TURN_CENTRES)
        if self.turn_mask_grow_px < 0:
            self._fail("turn_mask_grow_px", f"must be >= 0 pixels, got {self.turn_mask_grow_px!r}")
        if not self.turn_in_place_m >= 0:
            self._fail("turn_in_place_m", f"must be >= 0 metres (0: off), got {self.turn_in_place_m!r}")
        if not abs(self.turn_read_offset_deg) < 180:
            self._fail("turn_read_offset_deg", f"must be within (-180, 180) degrees, got {self.turn_read_offset_deg!r}")
        for name in ("object_colour_augment", "stack_augment", "turn_in_place_augment"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                self._fail(name, f"must be a share in [0, 1], got {getattr(self, name)!r}")
        if self.failed_pick_radius_m < 0:
            self._fail("failed_pick_radius_m", f"must be >= 0 (0: off), got {self.failed_pick_radius_m!r}")
        if not self.conv_channels or not all(c > 0 for c in self.conv_channels):
            self._fail("conv_channels", f"must be positive ints, got {self.conv_channels!r}")
        if self.encoder == "conv-keypoints" and any(c % 8 for c in self.conv_channels):
            self._fail("conv_channels", f"must be multiples of 8 (group norm of 8 groups), got {self.conv_channels!r}")
        if not self.map_channels or not all(c > 0 for c in self.map_channels):
            self._fail("map_channels", f"must be positive ints, got {self.map_channels!r}")
        if self.encoder == "top-view-maps":
            if not 0 <= self.top_view_index < self.num_views:
                self._fail("top_view_index", f"must index one of the {self.num_views} views (top-view-maps reads the "
                                             f"top view), got {self.top_view_index}")
            if self.map_size is not None and (self.map_size <= 0 or self.image_size % self.map_size):
                self._fail("map_size", f"must divide image_size {self.image_size} (the maps average the top view "
                                       f"down to it), got {self.map_size!r}")
            size = self.map_size or self.image_size
            if size % 2 ** (len(self.map_channels) - 1):
                self._fail("map_channels", f"{len(self.map_channels)} levels halve the map size {size} "
                                           f"{len(self.map_channels) - 1} times: it must divide by "
                                           f"{2 ** (len(self.map_channels) - 1)}")
        if len(self.workspace) != 4 or not (self.workspace[0] < self.workspace[1] and self.workspace[2] < self.workspace[3]):
            self._fail("workspace", f"must be (x_min, x_max, y_min, y_max) with min < max, got {self.workspace!r}")
        for name in ("yaw_loss_weight", "map_loss_weight"):
            if getattr(self, name) < 0:
                self._fail(name, f"must be >= 0, got {getattr(self, name)!r}")
        self._positive("num_views", "image_size", "patch_size", "dim", "heads", "encoder_layers", "fusion_blocks",
                       "mlp_layers", "mlp_hidden", "action_dim", "num_end_effectors", "dp_hidden", "dp_layers",
                       "dp_train_timesteps", "dp_inference_steps")
        if self.image_size % self.patch_size:
            self._fail("patch_size", f"{self.patch_size} must divide image_size {self.image_size}")
        if self.dim % self.heads:
            self._fail("heads", f"{self.heads} must divide dim {self.dim}")
        self._fraction("dropout")
        if not all(0 <= d < self.action_dim for d in self.angle_dims) or len(set(self.angle_dims)) != len(
                self.angle_dims):
            self._fail("angle_dims", f"must be distinct dims of 0..{self.action_dim - 1}, got {self.angle_dims!r}")
        self._one_of("normalizer", NORMALIZER_MODES)
        if self.dp_inference_steps > self.dp_train_timesteps:
            self._fail("dp_inference_steps", f"{self.dp_inference_steps} must be <= dp_train_timesteps "
                                             f"{self.dp_train_timesteps}")
        self._one_of("dp_beta_schedule", BETA_SCHEDULES)
        self._one_of("dp_prediction_type", DP_PREDICTION_TYPES)
        if self.dp_condition_noise_px is not None and self.dp_condition_noise_px < 0:
            self._fail("dp_condition_noise_px", f"must be None or >= 0 pixels, got {self.dp_condition_noise_px!r}")
        if self.encoder == "top-view-maps" and (self.action_dim, self.angle_dims) != (6, (2, 5)):
            self._fail("encoder", "top-view-maps reads primitives (x0, y0, yaw0, x1, y1, yaw1): action_dim 6, "
                                  f"angle_dims (2, 5); got {self.action_dim}, {self.angle_dims}")


TASK_MIXES = ("proportional", "equal")


@dataclass
class DataConfig(ConfigBase):
    """What the model expects of the data (`cotd_maniskill.dataset.KeyframeDataset`): the cameras
    in order (front then top, as the reference's §C.3) and the image side in pixels; every
    part's `num_views` / `image_size` must agree with them. `residual_threshold` is the rgb change
    that counts as a residual in the mask decoder's targets: by default the changed-pixel rule's
    `cotd_maniskill.residual.RESIDUAL_THRESHOLD` (not imported: that module loads torch, and
    configs load without it; a test checks the two agree). `task_mix`: how a demo set of several
    tasks is drawn in training: "proportional" (each sample once per epoch, so a task's share of
    the batches is its share of the samples) or "equal" (each task as often as the largest one,
    the smaller ones' samples repeated)."""

    part: ClassVar[str] = "data"
    views: tuple[str, ...] = ("front", "top")
    image_size: int = 128
    residual_threshold: int = 8
    task_mix: str = "proportional"
    #: How the training data's prompt object assets are framed: the closed loop renders prompts so
    #: (`cotd_maniskill.asset_styles`; a config saved before the field is "scene-scale").
    prompt_assets: str = LEGACY_PROMPT_ASSETS

    def validate(self):
        self._positive("image_size")
        if self.prompt_assets not in PROMPT_ASSET_STYLES:
            self._fail("prompt_assets", f"must be one of {list(PROMPT_ASSET_STYLES)}, got {self.prompt_assets!r}")
        if self.task_mix not in TASK_MIXES:
            self._fail("task_mix", f"must be one of {list(TASK_MIXES)}, got {self.task_mix!r}")
        if not self.views or len(set(self.views)) != len(self.views):
            self._fail("views", f"must be distinct camera names, got {self.views!r}")
        if self.residual_threshold < 0:
            self._fail("residual_threshold", f"must be >= 0, got {self.residual_threshold!r}")


#: Which head ends the closed loop (`InferenceConfig.done_from`); "never": none does.
DONE_SOURCES = ("progress_head", "grounding", "never")
#: What the closed loop gives the low-level head as its goal (`InferenceConfig.subgoal_from`).
SUBGOAL_SOURCES = ("planner", "draft")


@dataclass
class InferenceConfig(ConfigBase):
    """The closed loop of `CoTDiffusionPolicy.act`: the planner's sampler (a name registered in
    `agents.samplers.SAMPLERS`; §E.1: DDIM, 50 steps; DPM-Solver++ as the faster option) run on
    the EMA weights (`use_ema`), the guidance scale being `planner.guidance_scale`; the loop stops
    when the progress head's done probability reaches `done_threshold` (not before `min_subgoals`
    subgoals were drawn: a chain has at least one step, and in the "... then restore" tasks the
    first scene equals the last, x_0 = x_K, so done is ambiguous there), or after `max_subgoals`
    subgoals (None: no limit). `done_from` says which head gives the done probability: the
    progress head on z_align (the paper) or the grounding module, which also knows how many
    subgoals were drawn (`agents.grounding`; needs `grounding.enabled`), or "never": the loop
    does not stop itself, and the episode ends at the task's own success or failure or at its
    primitive budget, as VIMA-Bench ends the episodes of a policy with no done signal (and as
    SuSIE's loop runs here); a done said too early is then not the end. `count_reached_only`: the
    count the grounding module sees leaves out the subgoals after which the top view did not
    change (a primitive that was not executed), so that the step is drawn again rather than
    skipped. `subgoal_from` says what the low-level head is given: the planner's subgoal, or
    "draft", the draft read off the grounding maps with no diffusion at all (`agents.drafts`;
    the ablation that says what the planner adds; needs `grounding.enabled`). `seed` seeds the
    sampling noise at every `reset`."""

    part: ClassVar[str] = "inference"
    sampler: str = "ddim"
    sampling_steps: int = 50
    use_ema: bool = True
    done_threshold: float = 0.5
    min_subgoals: int = 1
    max_subgoals: int | None = None
    done_from: str = "progress_head"
    count_reached_only: bool = False
    subgoal_from: str = "planner"
    seed: int = 0

    def validate(self):
        self._one_of("sampler", SAMPLERS)
        self._one_of("done_from", DONE_SOURCES)
        self._one_of("subgoal_from", SUBGOAL_SOURCES)
        self._positive("sampling_steps")
        if not 0.0 < self.done_threshold <= 1.0:
            self._fail("done_threshold", f"must be in (0, 1], got {self.done_threshold!r}")
        if self.min_subgoals < 0:
            self._fail("min_subgoals", f"must be >= 0, got {self.min_subgoals!r}")
        if self.max_subgoals is not None and self.max_subgoals <= 0:
            self._fail("max_subgoals", f"must be > 0 or None, got {self.max_subgoals!r}")
        if self.max_subgoals is not None and self.min_subgoals > self.max_subgoals:
            self._fail("min_subgoals", f"must be <= max_subgoals ({self.max_subgoals}), got {self.min_subgoals!r}")


#: The parts of the alignment model (`agents.alignment.AlignmentModel`).
PART_CONFIGS: dict[str, type[ConfigBase]] = {
    cls.part: cls
    for cls in (ObjectEncoderConfig, PromptEncoderConfig, ObservationConfig, AlignmentConfig, MaskDecoderConfig,
                ProgressHeadConfig, GroundingConfig)
}
#: Every part of `CoTDiffusionConfig`.
CONFIG_CLASSES: dict[str, type[ConfigBase]] = {
    **PART_CONFIGS, **{cls.part: cls for cls in (PlannerConfig, LowLevelConfig, DataConfig, InferenceConfig)}}


#: The fields that several parts hold and that must agree within one model, by where they live
#: (`CoTDiffusionConfig` checks them, `for_data` sets image_size and num_views from the data, and
#: a preset states each once through `_shared`). `num_views` must also equal `len(data.views)`.
SHARED_FIELDS: dict[str, tuple[str, ...]] = {
    "embed_dim": tuple(f"{p}.embed_dim" for p in (*PART_CONFIGS, "planner")
                       if "embed_dim" in {f.name for f in fields(CONFIG_CLASSES[p])}),
    "image_size": ("data.image_size", "planner.image_size", "low_level.image_size", "mask_decoder.image_size",
                   "grounding.image_size"),
    "num_views": ("object_encoder.num_views", "mask_decoder.num_views", "planner.num_views", "low_level.num_views"),
    "num_end_effectors": ("observation.num_end_effectors", "low_level.num_end_effectors"),
}


# ------------------------------------------------------------------------------ presets
def _shared(**values) -> dict[str, dict[str, Any]]:
    """{part: {field: value}} setting each shared field (a key of `SHARED_FIELDS`) in every part
    that holds it, so that a preset states it once: `_shared(embed_dim=128, image_size=64)`.
    (`num_views` follows the preset's `data.views`.)"""
    out: dict[str, dict[str, Any]] = {}
    for name, value in values.items():
        for path in SHARED_FIELDS[name]:
            part, key = path.split(".")
            out.setdefault(part, {})[key] = value
    return out


def _merge(*layers: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    out: dict[str, dict[str, Any]] = {}
    for layer in layers:
        for part, values in layer.items():
            out[part] = merge_dicts(out.get(part, {}), values)
    return out


# The CPU presets keep the planner's attention at feature maps of at most 16 x 16 (256 tokens per
# view; self-attention's cost grows with the square of the token count), and depart from the
# paper where its choices do not learn at CPU scale (the module docstring; measured:
# docs/results.md#the-cpu-presets-departures-from-the-paper).
PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    "cpu-tiny": _merge(_shared(embed_dim=32, image_size=32), {
        "object_encoder": {"crop_size": 16, "patch_size": 8, "vit_width": 32, "vit_layers": 1, "vit_heads": 2,
                           "bbox_dim": 16},
        "prompt_encoder": {"d_model": 32, "num_layers": 1, "num_heads": 2, "d_ff": 64, "d_kv": 16, "dropout": 0.0,
                           "adapter_hidden": 32, "max_vocab_size": 400},
        "observation": {"hidden": 32},
        "alignment": {"fusion_layers": 1, "fusion_heads": 2, "cross_layers": 1, "cross_heads": 2, "mlp_ratio": 2.0,
                      "max_tokens": 128,
                      "optim": dict(lr=1e-3, warmup_steps=10, total_steps=200, batch_size=8)},
        "mask_decoder": {"channels": 32, "min_channels": 8},
        "progress_head": {"hidden": 32},
        "grounding": {"enabled": True, "feature_channels": (8, 16), "channels": (16, 32), "context_dim": 16},
        "planner": dict(
            block_out_channels=(16, 32), attention_levels=(False, True),
            layers_per_block=1, cross_attention_dim=32, attention_heads=2, norm_num_groups=8,
            prediction_type="sample", target="residual", grounding_maps=True,
            optim=dict(lr=1e-3, warmup_steps=10, total_steps=200, batch_size=8),
        ),
        "low_level": dict(
            encoder="top-view-maps", map_channels=(16, 32), conv_channels=(16, 32), failed_pick_radius_m=0.03,
            patch_size=8, dim=32, encoder_layers=1, heads=2, fusion_blocks=1,
            mlp_layers=3, mlp_hidden=64, dp_hidden=64, dp_layers=3, dp_train_timesteps=50,
            dp_inference_steps=8, dp_prediction_type="sample",
            optim=dict(lr=1e-3, warmup_steps=5, total_steps=200, batch_size=8),
        ),
        "inference": {"sampling_steps": 8, "done_from": "grounding"},
    }),
    "cpu-small": _merge(_shared(embed_dim=128, image_size=64), {
        "object_encoder": {"crop_size": 32, "patch_size": 8, "vit_width": 128, "vit_layers": 2, "vit_heads": 4,
                           "bbox_dim": 64, "bbox_fourier_bands": 6},
        "prompt_encoder": {"d_model": 128, "num_layers": 2, "num_heads": 4, "d_ff": 256, "d_kv": 32,
                           "adapter_hidden": 128, "max_vocab_size": 1000},
        "observation": {"hidden": 128},
        "alignment": {"fusion_layers": 2, "fusion_heads": 4, "cross_layers": 2, "cross_heads": 4, "mlp_ratio": 2.0,
                      "optim": dict(lr=1e-3, warmup_steps=50, total_steps=500, batch_size=16)},
        "mask_decoder": {"channels": 128, "min_channels": 16},
        "progress_head": {"hidden": 128},
        "grounding": {"enabled": True, "channels": (16, 32, 64)},
        "planner": dict(
            block_out_channels=(32, 64, 128), attention_levels=(False, False, True),
            layers_per_block=1, cross_attention_dim=128, attention_heads=4, norm_num_groups=16,
            prediction_type="sample", target="residual", zero_init_output=True, change_weight=100.0,
            change_weight_end=2.0, grounding_maps=True,
            optim=dict(lr=1e-3, warmup_steps=50, total_steps=800, batch_size=8),
        ),
        "low_level": dict(
            encoder="top-view-maps", map_channels=(16, 32, 64), turn="rotated-crops", turn_centre="changed-centroid",
            object_colour_augment=0.5, reverse_check=True, failed_pick_radius_m=0.02, test_flips=True,
            turn_test_flips=True, patch_size=8, dim=128, encoder_layers=2, heads=4, fusion_blocks=2,
            mlp_hidden=256, dp_hidden=256, dp_layers=4, dp_prediction_type="sample", dp_condition_noise_px=0.5,
            optim=dict(lr=1e-3, warmup_steps=50, total_steps=600, batch_size=16),
        ),
        "inference": {"sampler": "dpm++", "sampling_steps": 5, "done_from": "grounding", "count_reached_only": True},
    }),
    # The dataclass defaults are the paper's values. Note: §C.2's counts at width 768 (2 fusion
    # modules x 3 blocks, 2 cross-attention modules x 3 blocks) give a ~99M-parameter alignment
    # module, not Table 4's "20M"; the text does not say how to reconcile them, so the counts
    # are kept (AlignmentModel has ~222M parameters, 85M of them the from-scratch t5-base encoder).
    "paper": _shared(embed_dim=768),
}


def _preset(preset: str) -> dict[str, dict[str, Any]]:
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; valid: {sorted(PRESETS)}")
    return PRESETS[preset]


def preset_config(preset: str, part: str, **overrides) -> ConfigBase:
    """The config of one part in a preset, with some fields overridden."""
    _preset(preset)
    if part not in CONFIG_CLASSES:
        raise ValueError(f"unknown part {part!r}; valid: {sorted(CONFIG_CLASSES)}")
    return CONFIG_CLASSES[part].from_preset(preset, **overrides)


def preset_configs(preset: str, overrides: dict[str, dict[str, Any]] | None = None) -> dict[str, ConfigBase]:
    """The alignment model's part configs in a preset ({part: config}, the parts of
    `PART_CONFIGS`); `overrides` = {part: {field: value}}. The parts' `embed_dim` must agree."""
    overrides = overrides or {}
    unknown = sorted(set(overrides) - set(PART_CONFIGS))
    if unknown:
        raise ValueError(f"unknown parts {unknown}; valid: {sorted(PART_CONFIGS)}")
    cfgs = {part: preset_config(preset, part, **overrides.get(part, {})) for part in PART_CONFIGS}
    check_embed_dims(cfgs)
    return cfgs


def check_embed_dims(cfgs: dict[str, ConfigBase]):
    """Raise a ValueError naming the parts if their `embed_dim` fields disagree."""
    dims = {part: c.embed_dim for part, c in cfgs.items() if hasattr(c, "embed_dim")}
    if len(set(dims.values())) > 1:
        raise ValueError(f"embed_dim differs between parts: {dims}")


# ------------------------------------------------------------------------------ the whole model
@dataclass
class CoTDiffusionConfig(ConfigBase):
    """Every part of CoTDiffusion in one config (see the module docstring), saved as config.json
    beside the weights. `preset` records the preset it was made from (None: made by hand).

    The parts must agree (checked here, every disagreeing field named):

    - `embed_dim` of the alignment parts and the planner (the prompt tokens' and z_align's width);
    - `data.image_size` = `planner.image_size` = `low_level.image_size` = `mask_decoder.image_size`;
    - `len(data.views)` = every part's `num_views`;
    - `observation.num_end_effectors` = `low_level.num_end_effectors`.

    `for_data(image_size, views)` adapts all of those to a data set at once."""

    part: ClassVar[str] = "cotdiffusion"
    preset: str | None = None
    data: DataConfig = field(default_factory=DataConfig)
    object_encoder: ObjectEncoderConfig = field(default_factory=ObjectEncoderConfig)
    prompt_encoder: PromptEncoderConfig = field(default_factory=PromptEncoderConfig)
    observation: ObservationConfig = field(default_factory=ObservationConfig)
    alignment: AlignmentConfig = field(default_factory=AlignmentConfig)
    mask_decoder: MaskDecoderConfig = field(default_factory=MaskDecoderConfig)
    progress_head: ProgressHeadConfig = field(default_factory=ProgressHeadConfig)
    grounding: GroundingConfig = field(default_factory=GroundingConfig)
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    low_level: LowLevelConfig = field(default_factory=LowLevelConfig)
    inference: InferenceConfig = field(default_factory=InferenceConfig)

    #: The fields that must agree, and where they live (`SHARED_FIELDS`).
    AGREEMENT: ClassVar[dict[str, tuple[str, ...]]] = SHARED_FIELDS
    #: A baseline's config subclass fixes some fields ({dotted path: value}): `from_preset` sets
    #: them, `validate` refuses other values, naming `METHOD` and why (`FIXED_WHY`).
    FIXED: ClassVar[dict[str, Any]] = {}
    METHOD: ClassVar[str] = "CoTDiffusion"
    FIXED_WHY: ClassVar[str] = ""

    def validate(self):
        if self.preset is not None:
            self._one_of("preset", sorted(PRESETS))
        problems = []
        for what, paths in self.AGREEMENT.items():
            # a disabled grounding module is not built (and configs saved before it have none)
            values = {p: self.get(p) for p in paths if self.grounding.enabled or not p.startswith("grounding.")}
            if what == "num_views":
                values = {"len(data.views)": len(self.data.views), **values}
            if len(set(values.values())) > 1:
                problems.append(f"{what} differs: " + ", ".join(f"{p}={v!r}" for p, v in values.items()))
        ll = self.low_level
        if ll.encoder == "top-view-maps" and (ll.top_view_index >= len(self.data.views)
                                              or self.data.views[ll.top_view_index] != "top"):
            problems.append(f"low_level.top_view_index={ll.top_view_index} must name the 'top' view of "
                            f"data.views={list(self.data.views)} (low_level.encoder=top-view-maps)")
        g = self.grounding
        if g.enabled and (g.top_view_index >= len(self.data.views) or self.data.views[g.top_view_index] != "top"):
            problems.append(f"grounding.top_view_index={g.top_view_index} must name the 'top' view of "
                            f"data.views={list(self.data.views)}")
        if not g.enabled:
            if self.planner.grounding_maps:
                problems.append("planner.grounding_maps=true needs grounding.enabled=true")
            if self.inference.done_from == "grounding":
                problems.append("inference.done_from='grounding' needs grounding.enabled=true")
            if self.inference.subgoal_from == "draft":
                problems.append("inference.subgoal_from='draft' needs grounding.enabled=true")
        if problems:
            raise ValueError("CoTDiffusionConfig: the parts disagree: " + "; ".join(problems))
        wrong = [f"{path}={self.get(path)!r}" for path, value in self.FIXED.items() if self.get(path) != value]
        if wrong:
            fixed = ", ".join(f"{p}={v!r}" for p, v in self.FIXED.items())
            why = f" {self.FIXED_WHY}; it" if self.FIXED_WHY else ""
            raise ValueError(f"{type(self).__name__}: {self.METHOD}{why} fixes {fixed} (got {', '.join(wrong)})")

    def get(self, path: str):
        """The value at a dotted path ("planner.optim.lr")."""
        value = self
        for key in path.split("."):
            value = getattr(value, key)
        return value

    def parts(self) -> dict[str, ConfigBase]:
        """{part: config} of every part (not `preset`)."""
        return {f.name: getattr(self, f.name) for f in fields(self) if isinstance(getattr(self, f.name), ConfigBase)}

    def alignment_parts(self) -> dict[str, ConfigBase]:
        """{part: config} of the alignment model's parts (`agents.alignment.AlignmentModel`)."""
        return {p: getattr(self, p) for p in PART_CONFIGS}

    @classmethod
    def from_preset(cls, preset: str, **overrides) -> "CoTDiffusionConfig":
        """The preset with overrides: a part name with a dict (`planner={"guidance_scale": 3.0}`)
        and/or dotted keys (`**{"planner.optim.lr": 3e-4}`, values as Python values or, as
        `parse_overrides` gives them, already typed)."""
        data: dict[str, Any] = {"preset": preset, **_preset(preset)}
        return cls.from_dict(merge_dicts(data, nest_overrides({**cls.FIXED, **overrides})))

    def with_overrides(self, **overrides) -> "CoTDiffusionConfig":
        """A copy with overrides as `from_preset` takes them (validated again)."""
        return type(self).from_dict(merge_dicts(self.to_dict(), nest_overrides(overrides)))

    #: The key of the saved config.json that names its class (so that a policy of one method is
    #: never read as another's: `load` refuses it, naming both).
    CLASS_KEY: ClassVar[str] = "config_class"

    def save(self, path: str | os.PathLike):
        with open(path, "w") as fh:
            json.dump({**self.to_dict(), self.CLASS_KEY: type(self).__name__}, fh, indent=2, sort_keys=True)
            fh.write("\n")

    @classmethod
    def load(cls, path: str | os.PathLike) -> "CoTDiffusionConfig":
        """The config saved in `path`; one saved by another method's config class is refused,
        naming both methods (files saved before the class was recorded are read as `cls`)."""
        with open(path) as fh:
            data = json.load(fh)
        saved = data.pop(cls.CLASS_KEY, cls.__name__) if isinstance(data, dict) else cls.__name__
        if saved != cls.__name__:
            known = {c.__name__: c for c in _subclasses(CoTDiffusionConfig)}
            method = known[saved].METHOD if saved in known else "an unknown method"
            raise ValueError(f"{path} is the config of a {method} policy ({saved}), not of {cls.METHOD} "
                             f"({cls.__name__}): load it with its own method")
        return cls.from_dict(data)

    def for_data(self, image_size: int, views, keep: typing.Iterable[str] = (),
                 prompt_assets: str | None = None) -> "CoTDiffusionConfig":
        """A copy whose image sizes and view counts are those of the data (`image_size` px,
        `views` in order), and its prompt asset style when given. Dotted paths in `keep` (e.g.
        overrides the user set) are left as they are, so that a disagreement is reported instead
        of being silently replaced."""
        keep = set(keep)
        views = tuple(views)
        changes = {"data.image_size": image_size, "data.views": list(views)}
        if prompt_assets is not None:
            changes["data.prompt_assets"] = prompt_assets
        changes.update({p: image_size for p in self.AGREEMENT["image_size"]})
        changes.update({p: len(views) for p in self.AGREEMENT["num_views"]})
        if "top" in views:
            changes["low_level.top_view_index"] = views.index("top")
            changes["grounding.top_view_index"] = views.index("top")
        return self.with_overrides(**{p: v for p, v in changes.items() if p not in keep})


def _subclasses(cls: type) -> list[type]:
    return [cls] + [s for sub in cls.__subclasses__() for s in _subclasses(sub)]


def nest_overrides(overrides: dict[str, Any]) -> dict[str, Any]:
    """{"planner.optim.lr": 3e-4, "low_level": {"head": "dp"}} -> nested dicts."""
    out: dict[str, Any] = {}
    for key, value in overrides.items():
        parts = key.split(".")
        node = out
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ValueError(f"override {key!r}: {p!r} is not a config")
        leaf = parts[-1]
        if isinstance(value, dict) and isinstance(node.get(leaf), dict):
            value = merge_dicts(node[leaf], value)
        node[leaf] = value
    return out


def parse_overrides(items: typing.Iterable[str], cls: type[ConfigBase] | None = None) -> dict[str, Any]:
    """CLI overrides `["planner.guidance_scale=3.0", "low_level.head=dp"]` -> {dotted path:
    typed value}, each path checked against the config classes (an unknown key is refused with
    the valid ones) and each value parsed as its field's type: int / float / bool (true/false),
    str as given, None as "none"/"null", tuples as JSON lists or comma-separated items."""
    cls = cls or CoTDiffusionConfig
    out = {}
    for item in items:
        if "=" not in item:
            raise ValueError(f"override {item!r} must be key=value (e.g. planner.guidance_scale=3.0)")
        key, raw = item.split("=", 1)
        key = key.strip()
        out[key] = _parse_value(key, _field_type(cls, key), raw.strip())
    return out


def _field_type(cls: type[ConfigBase], path: str):
    node, hint = cls, None
    parts = path.split(".")
    for i, key in enumerate(parts):
        if node is None:
            raise ValueError(f"override {path!r}: {'.'.join(parts[:i])} is not a config")
        names = {f.name for f in fields(node)}
        if key not in names:
            where = ".".join(parts[:i]) or node.__name__
            raise ValueError(f"override {path!r}: {where} has no field {key!r}; valid: {sorted(names)}")
        hint = typing.get_type_hints(node)[key]
        node = _config_class(hint)
    if node is not None:
        raise ValueError(f"override {path!r} names a whole config; set its fields ({path}.<field>=...)")
    return hint


def _parse_value(path: str, tp, raw: str):
    origin = typing.get_origin(tp)
    if origin in (Union, types.UnionType):
        args = [t for t in typing.get_args(tp) if t is not type(None)]
        if raw.lower() in ("none", "null"):
            return None
        tp = args[0] if len(args) == 1 else tp
        origin = typing.get_origin(tp)
    try:
        if tp is str:
            return raw
        if tp is bool:
            if raw.lower() in ("true", "1", "yes"):
                return True
            if raw.lower() in ("false", "0", "no"):
                return False
            raise ValueError("expected true or false")
        if tp is int:
            return int(raw)
        if tp is float:
            return float(raw)
        if origin is tuple:
            inner = typing.get_args(tp)[0]
            items = json.loads(raw) if raw.startswith("[") else [s for s in raw.split(",") if s.strip()]
            return tuple(item if not isinstance(item, str) else _parse_value(path, inner, item.strip())
                         for item in items)
        return json.loads(raw)
    except ValueError as err:
        raise ValueError(f"override {path}={raw!r}: not a valid {_type_name(tp)} ({err})") from None


def config_diff(a: dict[str, Any], b: dict[str, Any], prefix: str = "") -> list[tuple[str, Any, Any]]:
    """(dotted path, value in a, value in b) of every leaf where two config dicts differ."""
    out = []
    for key in sorted(set(a) | set(b)):
        path = f"{prefix}{key}"
        va, vb = a.get(key, "<absent>"), b.get(key, "<absent>")
        if isinstance(va, dict) and isinstance(vb, dict):
            out += config_diff(va, vb, path + ".")
        elif va != vb:
            out.append((path, va, vb))
    return out
