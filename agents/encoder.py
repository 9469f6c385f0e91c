"""The multimodal prompt encoder and the observation tokens (reference §C.1, §C.3, §E.2).

- `ObjectEncoder`: object token = Linear(concat(ViT(crop), bbox MLP of its view(box))) ->
  embed_dim, VIMA's object encoder; objects come from the segmentation (`agents.objects`).
- `PromptEncoder`: text pieces -> T5 token embeddings; each image placeholder -> the object
  tokens of its image (front view objects, then top view) through the adapter MLP; the
  interleaved sequence [text..., objects of image 1..., text..., </s>] through the T5 encoder,
  then (if T5's d_model differs) a linear map to embed_dim.
- `ObservationTokenizer`: the object tokens of an observation (front view, then top view),
  each concatenated with the end-effector one-hot and mapped by an MLP to embed_dim.
- `MultimodalEncoder`: the three with one shared `ObjectEncoder`.

A prompt is a mapping with `segments` ([("text", str) | ("image", name)] in reading order)
and `assets` ({name: {"rgb": (V, 3, H, W) uint8, "segmentation": (V, H, W) int, optional
"kind": "object" | "scene", optional "segmentation_ids": {id: object name}}}), as the
dataset's `sample["prompt"]`; or a (segments, assets) pair. An `object` asset gets the dummy
bounding box; `segmentation_ids`, when given, say which ids are objects (others are ignored).
"""

from __future__ import annotations

import math
import os
from typing import Any, Mapping, Sequence

import torch
from torch import nn
from transformers import T5Config, T5EncoderModel

from agents.config import ObjectEncoderConfig, ObservationConfig, PromptEncoderConfig
from agents.layers import SelfAttentionBlock, mlp
from agents.objects import Objects, find_objects
from agents.tokenizer import build_prompt_tokenizer, corpus_lines, load_tokenizer

Prompt = Any  # Mapping with "segments" and "assets", or a (segments, assets) pair (see the module docstring)


def pad_sequences(seqs: Sequence[torch.Tensor], dim: int, device=None) -> tuple[torch.Tensor, torch.Tensor]:
    """Right-pad a list of (n_i, dim) tensors: (B, N, dim) and the (B, N) mask, N = max n_i
    but at least 1 (a batch without any token still has one padding column)."""
    n = max([s.shape[0] for s in seqs] + [1])
    dtype = seqs[0].dtype if seqs else torch.float32
    out = torch.zeros(len(seqs), n, dim, device=device, dtype=dtype)
    mask = torch.zeros(len(seqs), n, dtype=torch.bool, device=device)
    for i, s in enumerate(seqs):
        out[i, : s.shape[0]] = s
        mask[i, : s.shape[0]] = True
    return out, mask


# ------------------------------------------------------------------------------ objects
class CropViT(nn.Module):
    """The ViT over object crops: patch embedding, [CLS] and learned positions, `layers`
    self-attention blocks, final LayerNorm; returns the [CLS] output (N, width)."""

    def __init__(self, crop_size: int, patch_size: int, width: int, layers: int, heads: int):
        super().__init__()
        self.patch = nn.Conv2d(3, width, kernel_size=patch_size, stride=patch_size)
        self.cls = nn.Parameter(torch.zeros(1, 1, width))
        self.pos = nn.Parameter(torch.randn(1, (crop_size // patch_size) ** 2 + 1, width) * 0.02)
        self.blocks = nn.ModuleList(SelfAttentionBlock(width, heads) for _ in range(layers))
        self.norm = nn.LayerNorm(width)

    def forward(self, crops: torch.Tensor) -> torch.Tensor:
        x = self.patch(crops * 2 - 1).flatten(2).transpose(1, 2)  # (N, P, width), pixels to [-1, 1]
        x = torch.cat([self.cls.expand(x.shape[0], -1, -1), x], dim=1) + self.pos
        for block in self.blocks:
            x = block(x)
        return self.norm(x[:, 0])


class ObjectEncoder(nn.Module):
    """Object tokens (N, embed_dim) from `Objects`: ViT(crop) and the box MLP of the object's
    view, concatenated and mapped to embed_dim."""

    def __init__(self, cfg: ObjectEncoderConfig):
        super().__init__()
        self.cfg = cfg
        self.vit = CropViT(cfg.crop_size, cfg.patch_size, cfg.vit_width, cfg.vit_layers, cfg.vit_heads)
        box_inputs = 4 * (1 + 2 * cfg.bbox_fourier_bands)
        self.bbox_mlp = nn.ModuleList(mlp([box_inputs, cfg.bbox_dim, cfg.bbox_dim]) for _ in range(cfg.num_views))
        self.proj = nn.Linear(cfg.vit_width + cfg.bbox_dim, cfg.embed_dim)

    @property
    def device(self) -> torch.device:
        return self.proj.weight.device

    def find(self, rgb, seg, object_ids=None, dummy_box: bool = False) -> Objects:
        """`agents.objects.find_objects` at this encoder's crop size, on its device."""
        rgb = torch.as_tensor(rgb, device=self.device)
        seg = torch.as_tensor(seg, device=self.device)
        if rgb.shape[0] != self.cfg.num_views or seg.shape[0] != self.cfg.num_views:
            raise ValueError(f"expected {self.cfg.num_views} views, got rgb {tuple(rgb.shape)}, "
                             f"segmentation {tuple(seg.shape)}")
        return find_objects(rgb, seg, self.cfg.crop_size, object_ids, dummy_box)

    def box_features(self, boxes: torch.Tensor) -> torch.Tensor:
        """The box MLP's input: the box (N, 4), then sin / cos of 2^k pi times it per band."""
        if self.cfg.bbox_fourier_bands == 0:
            return boxes
        freqs = math.pi * 2.0 ** torch.arange(self.cfg.bbox_fourier_bands, device=boxes.device, dtype=boxes.dtype)
        angles = (boxes[:, :, None] * freqs).flatten(1)  # (N, 4 * bands)
        return torch.cat([boxes, angles.sin(), angles.cos()], dim=1)

    def forward(self, objs: Objects) -> torch.Tensor:
        if len(objs) == 0:
            return torch.zeros(0, self.cfg.embed_dim, device=self.device)
        image = self.vit(objs.crops)
        box = torch.zeros(len(objs), self.cfg.bbox_dim, device=self.device, dtype=image.dtype)
        features = self.box_features(objs.boxes)
        for v, box_mlp in enumerate(self.bbox_mlp):
            sel = objs.views == v
            box[sel] = box_mlp(features[sel]).to(box.dtype)  # under autocast the MLP's dtype may differ
        return self.proj(torch.cat([image, box], dim=1))


# ------------------------------------------------------------------------------ prompt
def _prompt_parts(prompt: Prompt) -> tuple[list, Mapping]:
    if isinstance(prompt, Mapping):
        return list(prompt["segments"]), prompt.get("assets", {})
    segments, assets = prompt
    return list(segments), assets


class PromptEncoder(nn.Module):
    """`forward(prompts) -> (tokens (B, L, embed_dim), mask (B, L) bool)`: the encoded
    multimodal prompt (see the module docstring). Loads nothing over the network.
    `object_encoder=None` makes a text-only encoder (a prompt image segment is refused)."""

    def __init__(self, cfg: PromptEncoderConfig, object_encoder: ObjectEncoder | None):
        super().__init__()
        self.cfg = cfg
        self.object_encoder = object_encoder
        for name in ("text_encoder_path", "tokenizer_path"):
            path = getattr(cfg, name)
            if path is not None and not os.path.isdir(path):
                raise FileNotFoundError(f"PromptEncoderConfig.{name}: no directory at {path}")
        self.tokenizer = self._make_tokenizer(cfg)
        if cfg.text_encoder_path is not None:
            self.t5 = T5EncoderModel.from_pretrained(cfg.text_encoder_path, local_files_only=True)
        else:
            self.t5 = T5EncoderModel(T5Config(
                vocab_size=len(self.tokenizer), d_model=cfg.d_model, d_kv=cfg.d_kv, d_ff=cfg.d_ff,
                num_layers=cfg.num_layers, num_heads=cfg.num_heads, dropout_rate=cfg.dropout,
                pad_token_id=self.tokenizer.pad_token_id, eos_token_id=self.tokenizer.eos_token_id,
                decoder_start_token_id=self.tokenizer.pad_token_id))
        if len(self.tokenizer) > self.t5.config.vocab_size:
            raise ValueError(f"the tokenizer has {len(self.tokenizer)} tokens, the T5 encoder's vocabulary "
                             f"{self.t5.config.vocab_size}")
        d_model = self.t5.config.d_model
        if cfg.freeze_text_encoder:
            self.t5.requires_grad_(False)
        self.adapter = None if object_encoder is None else mlp([object_encoder.cfg.embed_dim, cfg.adapter_hidden,
                                                                 d_model])
        self.out = nn.Identity() if d_model == cfg.embed_dim else nn.Linear(d_model, cfg.embed_dim)

    @staticmethod
    def _make_tokenizer(cfg: PromptEncoderConfig):
        """The tokenizer: `tokenizer_path` (a training run's, built from its data), else the
        pretrained T5's, else built offline from the fallback corpus (`agents.tokenizer`)."""
        path = cfg.tokenizer_path or cfg.text_encoder_path
        if path is not None:
            return load_tokenizer(path)
        return build_prompt_tokenizer(corpus_lines(vocab_file=cfg.vocab_file), cfg.max_vocab_size)

    def train(self, mode: bool = True):
        super().train(mode)
        if self.cfg.freeze_text_encoder:
            self.t5.eval()  # a frozen encoder keeps its dropout off
        return self

    @property
    def device(self) -> torch.device:
        return self.t5.get_input_embeddings().weight.device

    def forward(self, prompts: Sequence[Prompt]) -> tuple[torch.Tensor, torch.Tensor]:
        device = self.device
        parsed = [_prompt_parts(p) for p in prompts]
        # text pieces -> token ids (one batched tokenizer call)
        texts = [piece.strip() for segs, _ in parsed for kind, piece in segs if kind == "text"]
        text_ids = iter(self.tokenizer(texts, add_special_tokens=False)["input_ids"] if texts else [])
        # image pieces -> objects (one ViT call for every object of the batch)
        found, counts = [], []
        for segs, assets in parsed:
            for kind, name in segs:
                if kind == "image":
                    if self.object_encoder is None:
                        raise ValueError(f"a text-only prompt encoder was given the prompt image {{{name}}}")
                    objs = self._asset_objects(assets, name)
                    found.append(objs)
                    counts.append(len(objs))
        obj_tokens = iter(self.adapter(self.object_encoder(Objects.cat(found))).split(counts) if found else [])
        embed = self.t5.get_input_embeddings()
        eos = embed(torch.tensor([self.tokenizer.eos_token_id], device=device))
        seqs = []
        for segs, _ in parsed:
            pieces = []
            for kind, _ in segs:
                if kind == "text":
                    pieces.append(embed(torch.tensor(next(text_ids), dtype=torch.long, device=device)))
                elif kind == "image":
                    pieces.append(next(obj_tokens))
                else:
                    raise ValueError(f"prompt segment kind must be 'text' or 'image', got {kind!r}")
            seqs.append(torch.cat(pieces + [eos]))
        x, mask = pad_sequences(seqs, self.t5.config.d_model, device)
        hidden = self.t5(inputs_embeds=x, attention_mask=mask.long()).last_hidden_state
        return self.out(hidden), mask

    def _asset_objects(self, assets: Mapping, name: str) -> Objects:
        if name not in assets:
            raise KeyError(f"prompt image {{{name}}} has no asset; assets: {sorted(assets)}")
        a = assets[name]
        ids = a.get("segmentation_ids")
        return self.object_encoder.find(a["rgb"], a["segmentation"], object_ids=None if ids is None else list(ids),
                                        dummy_box=a.get("kind") == "object")


# ------------------------------------------------------------------------------ observation
class ObservationTokenizer(nn.Module):
    """`forward(rgb, seg, end_effector, object_ids=None) -> (tokens (B, N, embed_dim), mask)`.

    rgb (B, V, 3, H, W) uint8, seg (B, V, H, W) int, end_effector (B,) int (0 gripper,
    1 spatula); object_ids: per sample the ids that are objects (None: every nonzero id)."""

    def __init__(self, cfg: ObservationConfig, object_encoder: ObjectEncoder):
        super().__init__()
        self.cfg = cfg
        self.object_encoder = object_encoder
        self.proj = mlp([object_encoder.cfg.embed_dim + cfg.num_end_effectors, cfg.hidden, cfg.embed_dim])

    def forward(self, rgb, seg, end_effector, object_ids: Sequence[Sequence[int] | None] | None = None):
        if object_ids is not None and len(object_ids) != len(rgb):
            raise ValueError(f"object_ids has {len(object_ids)} entries for a batch of {len(rgb)}")
        found = [self.object_encoder.find(rgb[b], seg[b], None if object_ids is None else object_ids[b])
                 for b in range(len(rgb))]
        counts = [len(o) for o in found]
        ee = torch.as_tensor(end_effector, dtype=torch.long, device=self.object_encoder.device).reshape(-1)
        if ee.numel() != len(rgb) or ((ee < 0) | (ee >= self.cfg.num_end_effectors)).any():
            raise ValueError(f"end_effector must be {len(rgb)} ints in [0, {self.cfg.num_end_effectors}), got {ee}")
        one_hot = nn.functional.one_hot(ee, self.cfg.num_end_effectors).float()
        per_object = one_hot.repeat_interleave(torch.tensor(counts, device=ee.device), dim=0)
        tokens = self.proj(torch.cat([self.object_encoder(Objects.cat(found)), per_object], dim=1))
        return pad_sequences(tokens.split(counts), self.cfg.embed_dim, ee.device)


class MultimodalEncoder(nn.Module):
    """The prompt encoder and the observation tokens over one shared object encoder."""

    def __init__(self, object_cfg: ObjectEncoderConfig, prompt_cfg: PromptEncoderConfig, obs_cfg: ObservationConfig):
        super().__init__()
        dims = {"object_encoder": object_cfg.embed_dim, "prompt_encoder": prompt_cfg.embed_dim,
                "observation": obs_cfg.embed_dim}
        if len(set(dims.values())) > 1:
            raise ValueError(f"embed_dim differs between parts: {dims}")
        self.embed_dim = obs_cfg.embed_dim
        self.object_encoder = ObjectEncoder(object_cfg)
        self.prompt = PromptEncoder(prompt_cfg, self.object_encoder)
        self.observation = ObservationTokenizer(obs_cfg, self.object_encoder)

    def encode_prompt(self, prompts: Sequence[Prompt]) -> tuple[torch.Tensor, torch.Tensor]:
        return self.prompt(prompts)

    def encode_observation(self, rgb, seg, end_effector, object_ids=None) -> tuple[torch.Tensor, torch.Tensor]:
        return self.observation(rgb, seg, end_effector, object_ids)
