"""Typed configs of CoTDiffusion's model parts, validated when made, with JSON round-trip.

One dataclass per part (`PART_CONFIGS` maps the part's name to it); each checks its fields in
`__post_init__` and raises a ValueError that names the field. `to_dict` / `from_dict` (unknown
keys are refused by name) and `to_json` / `from_json` / `save` / `load` round-trip them.

Presets (`PRESETS[preset][part]` = the fields that differ from the dataclass defaults, which
are the paper's values):

- `cpu-tiny`: tests (dims 32, 1 layer, 16 px crops, 32 px masks);
- `cpu-small`: CPU training runs (dims 128, 2 layers, 32 px crops, 64 px masks);
- `paper`: the reference's §E / Table 4 (t5-base dims 768, ViT 4 layers x 24 heads, fusion
  3 self-attention blocks x 8 heads, cross-attention 3 blocks x 8 heads).

    cfgs = preset_configs("cpu-tiny")                      # {part: config}
    enc = preset_config("cpu-small", "prompt_encoder", text_encoder_path="/models/t5-base")

To add a part: subclass `ConfigBase` as a dataclass, add it to `PART_CONFIGS`, and its fields
per preset to `PRESETS` (a part missing from a preset takes its defaults).
"""

from __future__ import annotations

import json
import os
import types
import typing
from dataclasses import dataclass, fields, replace
from typing import Any, ClassVar, Union


# ------------------------------------------------------------------------------ base class
class ConfigBase:
    """Field type checks, JSON round-trip and small validation helpers for dataclass configs.

    Supported field types: int, float, bool, str, `X | None`, `tuple[X, ...]`."""

    part: ClassVar[str] = ""

    def __post_init__(self):
        hints = typing.get_type_hints(type(self))
        for f in fields(self):
            value = getattr(self, f.name)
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

    # ------------------------------------------------------------------ round-trip
    def to_dict(self) -> dict[str, Any]:
        return {f.name: list(v) if isinstance(v := getattr(self, f.name), tuple) else v for f in fields(self)}

    @classmethod
    def from_dict(cls, data: dict[str, Any]):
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
        """A copy with some fields changed (validated again)."""
        return replace(self, **changes)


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

    def validate(self):
        self._positive("embed_dim", "num_views", "crop_size", "patch_size", "vit_width", "vit_layers",
                       "vit_heads", "bbox_dim")
        self._divides("crop_size", "patch_size")
        self._divides("vit_width", "vit_heads")


@dataclass
class PromptEncoderConfig(ConfigBase):
    """The multimodal prompt encoder (reference §C.1, §E.2): text tokens and object tokens
    (through the adapter MLP) interleaved in reading order, through a T5 encoder.

    `text_encoder_path`: a local directory with a pretrained T5 (t5-small/base/large; the
    encoder of a T5ForConditionalGeneration is fine) and its tokenizer, loaded without network;
    the `d_model`...`d_kv` fields are then ignored. Without it a T5 encoder of those sizes is
    trained from scratch with a tokenizer built offline from the task packs' prompt words (plus
    the lines of `vocab_file`, if given), or loaded from `tokenizer_path` (a directory written by
    `save_pretrained`, e.g. next to a checkpoint)."""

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
    `max_tokens`: the length of the learned position embedding (obs tokens + prompt tokens)."""

    part: ClassVar[str] = "alignment"
    embed_dim: int = 768
    fusion_layers: int = 3
    fusion_heads: int = 8
    cross_layers: int = 3
    cross_heads: int = 8
    mlp_ratio: float = 4.0
    dropout: float = 0.0
    max_tokens: int = 256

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


PART_CONFIGS: dict[str, type[ConfigBase]] = {
    cls.part: cls
    for cls in (ObjectEncoderConfig, PromptEncoderConfig, ObservationConfig, AlignmentConfig, MaskDecoderConfig,
                ProgressHeadConfig)
}


# ------------------------------------------------------------------------------ presets
def _dims(d: int) -> dict[str, dict[str, Any]]:
    """`embed_dim` of every part: it must agree across the parts of one model."""
    return {part: {"embed_dim": d} for part in PART_CONFIGS}


def _merge(*layers: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    out: dict[str, dict[str, Any]] = {}
    for layer in layers:
        for part, values in layer.items():
            out.setdefault(part, {}).update(values)
    return out


PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    "cpu-tiny": _merge(_dims(32), {
        "object_encoder": {"crop_size": 16, "patch_size": 8, "vit_width": 32, "vit_layers": 1, "vit_heads": 2,
                           "bbox_dim": 16},
        "prompt_encoder": {"d_model": 32, "num_layers": 1, "num_heads": 2, "d_ff": 64, "d_kv": 16, "dropout": 0.0,
                           "adapter_hidden": 32, "max_vocab_size": 400},
        "observation": {"hidden": 32},
        "alignment": {"fusion_layers": 1, "fusion_heads": 2, "cross_layers": 1, "cross_heads": 2, "mlp_ratio": 2.0,
                      "max_tokens": 128},
        "mask_decoder": {"image_size": 32, "channels": 32, "min_channels": 8},
        "progress_head": {"hidden": 32},
    }),
    "cpu-small": _merge(_dims(128), {
        "object_encoder": {"crop_size": 32, "patch_size": 8, "vit_width": 128, "vit_layers": 2, "vit_heads": 4,
                           "bbox_dim": 64},
        "prompt_encoder": {"d_model": 128, "num_layers": 2, "num_heads": 4, "d_ff": 256, "d_kv": 32,
                           "adapter_hidden": 128, "max_vocab_size": 1000},
        "observation": {"hidden": 128},
        "alignment": {"fusion_layers": 2, "fusion_heads": 4, "cross_layers": 2, "cross_heads": 4, "mlp_ratio": 2.0},
        "mask_decoder": {"image_size": 64, "channels": 128, "min_channels": 16},
        "progress_head": {"hidden": 128},
    }),
    # The dataclass defaults are the paper's values. Note: §C.2's counts at width 768 (2 fusion
    # modules x 3 blocks, 2 cross-attention modules x 3 blocks) give a ~99M-parameter alignment
    # module, not Table 4's "20M"; the text does not say how to reconcile them, so the counts
    # are kept (AlignmentModel has ~222M parameters, 85M of them the from-scratch t5-base encoder).
    "paper": _dims(768),
}


def preset_config(preset: str, part: str, **overrides) -> ConfigBase:
    """The config of one part in a preset, with some fields overridden."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; valid: {sorted(PRESETS)}")
    if part not in PART_CONFIGS:
        raise ValueError(f"unknown part {part!r}; valid: {sorted(PART_CONFIGS)}")
    return PART_CONFIGS[part].from_dict({**PRESETS[preset].get(part, {}), **overrides})


def preset_configs(preset: str, overrides: dict[str, dict[str, Any]] | None = None) -> dict[str, ConfigBase]:
    """Every part's config in a preset ({part: config}); `overrides` = {part: {field: value}}.
    The parts' `embed_dim` must agree."""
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
